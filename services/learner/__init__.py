"""The learner: ingests segments exactly once into a durable data set, trains the policy, publishes weights."""

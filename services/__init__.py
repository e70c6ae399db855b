"""The services: actor, learner, overseer, monitor, the router, and the lab's experiments and proofs."""

# `common` sets torch's OpenMP wait policy before anything here imports torch
# (common/threads.py); `python -m services.…` runs this first.
import common  # noqa: F401

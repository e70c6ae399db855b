"""Which seeds drive which episodes: shared by the in-process experiment and the services.

Episode ids are the seeds episodes were reset with, and segment ids are built from
episode ids, so these ranges are what keeps ids unique within a run, and what makes one
actor on the bus collect exactly what the in-process experiment collects.
"""

EPISODES_PER_ITERATION = 100_000


def demonstration_seed(seed: int) -> int:
    """First episode seed of iteration 0's demonstrations."""
    return seed


def iteration_seed(seed: int, iteration: int) -> int:
    """First episode seed of an iteration's drive: ranges 100,000 episodes apart."""
    return seed + EPISODES_PER_ITERATION * (iteration + 1)

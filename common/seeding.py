"""Which seeds drive which episodes: shared by the in-process experiment and the services.

Episode ids are the seeds episodes were reset with, and segment ids are built from
episode ids, so these ranges are what keeps ids unique within a run, and what makes one
actor on the bus collect exactly what the in-process experiment collects.

The test bank (`bank_seed`, services/lab/experiments/evaluate.py) has a range of its own, above
every seed that drives training data: a run's seed is below `MAX_RUN_SEED`, an
iteration's index (the async actors' chunks included) below `MAX_ITERATION_INDEX`, so
every demonstration or iteration episode is below ``MAX_RUN_SEED +
EPISODES_PER_ITERATION * (MAX_ITERATION_INDEX + 1)`` (about 2**57), and the bank starts
at `BANK_SEED_BASE` (2**60): nothing a policy is trained on is ever a test episode.
"""

EPISODES_PER_ITERATION = 100_000

MAX_RUN_SEED = 2**32
"""Run (and actor) seeds are in [0, MAX_RUN_SEED)."""
MAX_ITERATION_INDEX = 2**40
"""Iteration indices (and the async actors' chunk indices) are in [0, MAX_ITERATION_INDEX)."""
BANK_SEED_BASE = 2**60
"""The first test-bank episode's seed; the bank's episodes follow it, one each."""


def _check(seed: int, iteration: int = 0) -> None:
    if not 0 <= seed < MAX_RUN_SEED:
        raise ValueError(f"a run's seed must be in [0, {MAX_RUN_SEED}), got {seed}")
    if not 0 <= iteration < MAX_ITERATION_INDEX:
        raise ValueError(f"an iteration index must be in [0, {MAX_ITERATION_INDEX}), got {iteration}")


def demonstration_seed(seed: int) -> int:
    """First episode seed of iteration 0's demonstrations."""
    _check(seed)
    return seed


def iteration_seed(seed: int, iteration: int) -> int:
    """First episode seed of an iteration's drive: ranges 100,000 episodes apart."""
    _check(seed, iteration)
    return seed + EPISODES_PER_ITERATION * (iteration + 1)


def bank_seed(i: int) -> int:
    """The reset seed of the test bank's episode `i` (0 ≤ i < EPISODES_PER_ITERATION), the same for every
    run and driver, and above any demonstration or iteration seed (the module docstring)."""
    if not 0 <= i < EPISODES_PER_ITERATION:
        raise ValueError(f"a bank episode's index must be in [0, {EPISODES_PER_ITERATION}), got {i}")
    return BANK_SEED_BASE + i

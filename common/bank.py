"""The fixed test bank's settings, apart from what drives it (services/lab/experiments/evaluate.py),
so that the experiment's settings can name a bank without loading a simulator.

A bank is `episodes` highway-env (or truck-sim) episodes of `episode_seconds` each, reset
with the seeds `common.seeding.bank_seed(0 .. episodes − 1)`: the same traffic for every
driver, run and iteration, and never a seed anything is trained on::

    bank = TestBank(episodes=2, episode_seconds=30.0)
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TestBank:
    """The fixed, seeded test episodes every policy version and reference driver is scored on."""

    __test__ = False  # not a pytest test class, whatever its name

    episodes: int = 6
    """Test episodes, each reset with its own bank seed (0: no bank scoring)."""
    episode_seconds: float = 120.0
    """Simulated seconds of each test episode (an episode a failure ends is shorter)."""

    def __post_init__(self):
        if self.episodes < 0:
            raise ValueError(f"a test bank cannot have {self.episodes} episodes")
        if not self.episode_seconds > 0:
            raise ValueError(f"a test episode must last a positive time, got {self.episode_seconds} s")

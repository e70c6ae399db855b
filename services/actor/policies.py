"""Scripted policies: deliberately poor drivers for exercising the overseer.

Learned policies live in `common.models`; these need no weights. Each has the
`Policy` shape the actor expects: a `version` (always 0) and `act(observation)`.
"""

from __future__ import annotations

from typing import cast

import numpy as np


class ZeroPolicy:
    """Never steers, never brakes: leaves the lane at the first bend or rear-ends the car ahead."""

    version = 0

    def act(self, observation: dict) -> np.ndarray:
        return np.zeros(2, dtype=np.float32)


class RandomPolicy:
    """Steers uniformly at random in ±max_steer, holding each choice for 1-5 steps; never brakes."""

    version = 0

    def __init__(self, seed: int = 0, max_steer: float = 0.3):
        self._rng = np.random.default_rng(seed)
        self._max_steer = max_steer
        self._steer, self._left = 0.0, 0

    def act(self, observation: dict) -> np.ndarray:
        if self._left == 0:
            self._steer = float(self._rng.uniform(-self._max_steer, self._max_steer))
            self._left = int(self._rng.integers(1, 6))
        self._left -= 1
        return np.array([self._steer, 0.0], dtype=np.float32)


SCRIPTED = {"zero": ZeroPolicy, "random": RandomPolicy}


def scripted_policy(name: str, seed: int = 0):
    if name not in SCRIPTED:
        raise ValueError(f"unknown scripted policy {name!r}; choose one of {sorted(SCRIPTED)}")
    return RandomPolicy(seed) if name == "random" else SCRIPTED[name]()


class CleanExpert:
    """The overseer's expert as the driver (any object whose `act(features)` gives an action):
    it acts on the privileged features of the step it is about to drive, which whoever runs
    the actor hands it after each step (`watching`); the first step of an episode goes
    straight ahead. `lfi rollout --policy expert` counts the overseer's false alarms with it."""

    version = 0

    def __init__(self, expert):
        self.expert = expert
        self.features = None

    def reset(self) -> None:
        self.features = None

    def act(self, _policy_input: dict) -> np.ndarray:
        return self.expert.act(self.features) if self.features is not None else np.zeros(2, dtype=np.float32)

    def watching(self, on_step=None):
        """An actor's `on_step` that keeps the next step's features (and calls `on_step` too)."""

        def hook(info: dict) -> None:
            self.features = info["observation"].features
            if on_step is not None:
                on_step(info)

        return hook


class LearnedPolicy:
    """A trained network driving: weights arrive as named tensors and are swapped in whole.

    `update(payload)` validates the whole payload against the model before it touches a
    single parameter (`common.weights.load_named_tensors`), so a bad set of weights is
    refused and the car keeps driving with the version it had.
    """

    def __init__(self, model_settings, payload: dict | None = None):
        import torch

        from common.models import build_model
        from common.weights import fingerprint

        # Batch-1 inference gains nothing from more threads, and extra OpenMP threads
        # spinning beside a training learner on the same cores slow everyone down.
        torch.set_num_threads(1)
        # The initial values are overwritten by the weights; drawing them must not move
        # the global torch generator that a learner in the same process trains with.
        with torch.random.fork_rng(devices=[]):
            self.model = build_model(model_settings)
        self.model.eval()
        self.fingerprint = fingerprint(self.model)
        """The architecture's names, dtypes and shapes, hashed: weights from the bus must carry the same."""
        self.version = -1
        self.subgoals: SubgoalDistance | None = None
        """Tracks the live sub-goal distance once `track_subgoals(k)` was called (sub-goal policies)."""
        if payload is not None:
            self.update(payload)

    def track_subgoals(self, k: int) -> None:
        """Compute ‖ĝ_{t−k} − g_t‖ while driving (a sub-goal policy only)."""
        if self.model.settings.policy == "subgoal" and k > 0:
            self.subgoals = SubgoalDistance(k)

    def reset(self) -> None:
        """A new episode: sub-goals of the last one say nothing about this one."""
        if self.subgoals is not None:
            self.subgoals.reset()

    def update(self, payload: dict) -> int:
        from common.weights import load_named_tensors

        self.version = load_named_tensors(self.model, payload)
        return self.version

    def act(self, observation: dict) -> np.ndarray:
        from common.models import SubgoalPolicy, act, act_with_goals

        frames, speed, command = observation["frames"], float(observation["speed"]), int(observation["command"])
        if self.subgoals is None:
            return act(self.model, frames, speed, command)
        # track_subgoals arms the distance for a sub-goal policy only.
        action, g_hat, g = act_with_goals(cast(SubgoalPolicy, self.model), frames, speed, command)
        self.subgoals.observe(g_hat, g)
        return action


class SubgoalDistance:
    """‖φ̂_k(s_{t−k}, c_{t−k}) − φ(s_t)‖: how far the state reached is from the sub-goal
    the top level predicted k steps ago (the monitor plots it beside the takeovers).

    `observe(ĝ_t, g_t)` once per policy step; `latest` is the distance at the last step,
    or None until k steps have been seen (or after `reset`, at an episode start)."""

    def __init__(self, k: int):
        from collections import deque

        self.k = k
        self._predicted: deque = deque(maxlen=k)
        self.latest: float | None = None

    def observe(self, g_hat: np.ndarray, g: np.ndarray) -> None:
        self.latest = float(np.linalg.norm(self._predicted[0] - g)) if len(self._predicted) == self.k else None
        self._predicted.append(g_hat)

    def reset(self) -> None:
        self._predicted.clear()
        self.latest = None

"""What drives an actor's car: scripted policies (deliberately poor drivers for exercising
the overseer; no weights, `version` always 0) and `LearnedPolicy`, the network of
`common.models` with the weights the learner sends, which never drives on weights that
fail: refused whole at load when they do not fit or their outputs are not finite, and
given up, braking, the first step one produces an action no vehicle may take. Each has
the `Policy` shape the actor expects: a `version` and `act(observation)`.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import logging
import threading
from typing import TYPE_CHECKING, cast

import numpy as np

if TYPE_CHECKING:
    from common.models import Policy
    from common.weights import NamedTensors

log = logging.getLogger(__name__)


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
        self.braking = False
        """Whether it braked at the last step: the expert's brake holds on until the road is clear (hysteresis)."""

    def reset(self) -> None:
        self.features, self.braking = None, False

    def act(self, _policy_input: dict) -> np.ndarray:
        if self.features is None:
            return np.zeros(2, dtype=np.float32)
        action = self.expert.act(self.features, braking=self.braking)
        self.braking = bool(action[1] >= 0.5)
        return action

    def watching(self, on_step=None):
        """An actor's `on_step` that keeps the next step's features (and calls `on_step` too)."""

        def hook(info: dict) -> None:
            self.features = info["observation"].features
            if on_step is not None:
                on_step(info)

        return hook


class ExpertBrake(CleanExpert):
    """Straight ahead, braking when the overseer's expert would (it needs the same privileged
    features, handed over the same way, `watching`): the reference driver that shows what
    braking alone is worth on a test bank (services/lab/experiments/evaluate.py)."""

    def act(self, policy_input: dict) -> np.ndarray:
        action = super().act(policy_input)  # the expert's brake, however `CleanExpert` keeps its state
        action[0] = 0.0
        return action


BRAKE = np.array([0.0, 1.0], dtype=np.float32)
"""What a learned policy does at a step its network could not decide: straight ahead, braking."""

PROBE_SPEEDS = (0.0, 15.0, 30.0)
"""m/s: standing, and the highway's usual speeds."""


class LearnedPolicy:
    """A trained network driving: weights arrive as named tensors and are swapped in whole.

    `update(payload)` is `take(try_out(payload))`. `try_out` validates the whole payload
    against the model (`common.weights.check_named_tensors`), copies it into a spare copy
    of the network and runs that on probe inputs (black, white and noise frames, every
    command, a few speeds), touching nothing of the model driving, so any thread may call
    it (the weight subscriber's, off the control loop); `take`, on the loop, refuses
    weights whose probe output was not finite and otherwise copies the checked values into
    the model's parameters in place (the values the probe ran on, so the same outputs).
    So a bad set of weights is refused and the car keeps driving with the version it had,
    its parameters never touched. The checked tensors of
    the version driving and of the one before it are kept (views of the bytes they
    arrived in) to put back.

    If a version that passed the probe still produces an action no vehicle may take
    (non-finite: the network overflowed on a real frame), `act` brakes for that step,
    refuses the version (`refused_up_to`, `refusals`), puts the version before it back
    and drives on with that. With no version left that did not fail, it brakes at every
    step until good weights arrive.
    """

    def __init__(self, model_settings, payload: dict | None = None):
        import torch

        from common.models import build_model
        from common.weights import NamedTensors, fingerprint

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
        self.refused_up_to = -1
        """The newest version refused, at load or while it drove: it and every older one are never taken again."""
        self.refusals = 0
        """Versions refused while they drove (their action was not one a vehicle may take)."""
        self.on_refused = None
        """Called with the reason when a driving version is refused (`Vehicle.fault`: a real truck brakes)."""
        self._spare: Policy | None = None
        """The network's spare copy that `try_out` probes weights on (made at the first call)."""
        self._spare_lock = threading.Lock()
        self._driving = NamedTensors.copy_of(self.model, self.version)
        """The version driving and its values: what the model is put back to when a new version fails the probe."""
        self._previous: NamedTensors | None = None
        """The version before the one driving and its values: what a refused version gives way to."""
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

    @property
    def braking(self) -> bool:
        """No version is left that did not fail: every step brakes."""
        return self.version < 0 and self.refused_up_to >= 0

    def update(self, payload: dict) -> int:
        """Swap in a weights payload whole and return its version.

        `WeightsError`, with the model as it was, if the payload does not fit the model or
        the network's outputs on the probe inputs are not finite."""
        return self.take(self.try_out(payload))

    def try_out(self, payload: dict) -> TriedWeights:
        """Check ``payload`` against the model and run it on the probe inputs in the spare copy of the network; any
        thread (the model driving is not touched). `WeightsError` if it does not fit the model."""
        from common.weights import check_named_tensors

        with self._spare_lock:  # the subscriber's thread and a fetch at start-up may both try weights
            spare = self._spare = self._spare or copy.deepcopy(self.model)  # the same architecture and eval mode; values replaced next
            weights = check_named_tensors(spare, payload)
            weights.load_into(spare)
            return TriedWeights(weights, probe_problem(spare))

    def take(self, tried: TriedWeights) -> int:
        """Drive on weights `try_out` passed (copied into the model's own parameters, in place) and return their
        version; `WeightsError`, with the model as it was, if their probe outputs were not finite."""
        from common.weights import WeightsError

        weights = tried.weights
        if tried.problem is not None:
            self.refused_up_to = max(self.refused_up_to, weights.version)
            raise WeightsError(f"version {weights.version}: {tried.problem}")
        weights.load_into(self.model)
        self.version, self._driving, self._previous = weights.version, weights, self._driving
        return self.version

    def act(self, observation: dict) -> np.ndarray:
        from common.driving import ActionError
        from common.models import SubgoalPolicy, act, act_with_goals

        if self.braking:
            return BRAKE.copy()
        frames, speed, command = observation["frames"], float(observation["speed"]), int(observation["command"])
        try:
            if self.subgoals is None:
                return act(self.model, frames, speed, command)
            # track_subgoals arms the distance for a sub-goal policy only.
            action, g_hat, g = act_with_goals(cast(SubgoalPolicy, self.model), frames, speed, command)
            if not (np.isfinite(g_hat).all() and np.isfinite(g).all()):
                raise ActionError("the sub-goal embeddings are not finite")
        except ActionError as e:
            self._refuse_driving(str(e))
            return BRAKE.copy()
        self.subgoals.observe(g_hat, g)
        return action

    def _refuse_driving(self, problem: str) -> None:
        bad, previous = self.version, self._previous
        self.refused_up_to, self.refusals, self._previous = max(self.refused_up_to, bad), self.refusals + 1, None
        if previous is None:
            # The version before failed too: nothing left to drive with (its values stay, unused).
            self.version, self._driving = -1, dataclasses.replace(self._driving, version=-1)
        else:
            previous.load_into(self.model)
            self.version, self._driving = previous.version, previous
        if self.subgoals is not None:
            self.subgoals.reset()
        now = f"driving on with version {self.version}" if not self.braking else "braking at every step until good weights arrive"
        log.error("weights version %d made the policy's action unusable (%s): braked this step, refused the version; %s", bad, problem, now)
        if self.on_refused is not None:
            self.on_refused(f"weights version {bad} refused while driving: {problem}")


@dataclasses.dataclass(frozen=True)
class TriedWeights:
    """Weights `LearnedPolicy.try_out` checked and probed: their values, and why their probe outputs were not finite (None if they were)."""

    weights: NamedTensors
    problem: str | None


def probe_problem(model) -> str | None:
    """Why ``model``'s outputs on the probe inputs are not all finite, or None if they are.

    The probes: black, white and fixed-seed noise frames, at every command and at each
    of `PROBE_SPEEDS`; one batched pass, in which each frame goes through the encoder's
    trunk once (the trunk is most of the cost) and its features then join every speed
    and command: about 3 ms on a CPU core for the sub-goal network."""
    import torch

    s = model.settings
    device = next(model.parameters()).device
    frames, frame_of, speed, command = (t.to(device) for t in _probe_inputs(s.frame_stack, s.frame_size, s.n_commands))
    was_training = model.training
    if was_training:  # a walk over every module each way: skipped for an actor's model, always in eval mode
        model.eval()
    try:
        with torch.no_grad():
            state = model.encoder.with_speed(model.encoder.image_features(frames)[frame_of], speed)
            outputs = model.outputs_from(state, command)
    finally:
        if was_training:
            model.train()
    names = ("steer", "brake logit", "sub-goal", "goal embedding")
    bad = [name for name, out in zip(names, outputs) if not bool(torch.isfinite(out).all())]
    return f"its {' and '.join(bad)} output is not finite on the probe inputs" if bad else None


@functools.cache
def _probe_inputs(frame_stack: int, frame_size: int, n_commands: int):
    """`probe_problem`'s inputs: the three frames, and for each case its frame's index, speed and command."""
    import torch

    shape = (frame_stack, frame_size, frame_size)
    frames = np.stack([np.zeros(shape, np.uint8), np.full(shape, 255, np.uint8), np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)])
    cases = [(f, v, c) for f in range(len(frames)) for v in PROBE_SPEEDS for c in range(n_commands)]
    frame_of = torch.tensor([f for f, _, _ in cases], dtype=torch.long)
    speed = torch.tensor([v for _, v, _ in cases], dtype=torch.float32)
    command = torch.tensor([c for _, _, c in cases], dtype=torch.long)
    return torch.from_numpy(frames), frame_of, speed, command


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

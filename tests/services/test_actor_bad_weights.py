"""An actor whose policy produces an action no vehicle may take brakes that step and drives on: the real actor
loop on a real highway-env, under the in-process overseer.

Weights ×10⁶ once turned the policy's output NaN and both actors died with an uncaught `ActionError`. The
load-time checks now refuse those weights (tests/services/test_weight_subscriber.py); here they are switched off,
so the weights stand for ones that fail only on frames the probe never showed, and the guard that acts while
driving is what is left.
"""

import numpy as np
import torch

import common.weights
import services.actor.policies
from common.models import ModelSettings, build_model
from common.oversight import overseer_profile
from common.weights import to_named_tensors
from services.actor.actor import Actor, LocalOverseerLink
from services.actor.backends import BackendSettings, backend_info, make_vehicle
from services.actor.policies import BRAKE, LearnedPolicy
from services.overseer.overseer import Overseer

SWAP_AT = 5
"""Steps driven with the good weights before the bad ones are swapped in."""


def drive(policy, seconds: float, between_steps=None) -> tuple[Actor, list[dict]]:
    settings = BackendSettings()
    vehicle = make_vehicle(settings, seed=3)
    steps: list[dict] = []
    overseer = LocalOverseerLink(Overseer(overseer_profile("car")), "car-0")
    actor = Actor("car-0", vehicle, policy, overseer, on_step=steps.append, between_steps=between_steps)
    try:
        actor.run(seconds)
    finally:
        vehicle.disconnect()
    return actor, steps


def model_settings() -> ModelSettings:
    info = backend_info(BackendSettings())
    return ModelSettings(policy="subgoal", frame_stack=info.frame_stack, frame_size=info.frame_size, n_commands=len(info.commands))


def test_weights_that_turn_the_output_nan_brake_one_step_and_give_way_to_the_last_good_version(monkeypatch):
    torch.manual_seed(0)
    good = build_model(model_settings())
    bad = build_model(model_settings())
    bad.load_state_dict(good.state_dict())
    with torch.no_grad():
        for p in bad.parameters():
            p.mul_(1e6)
    monkeypatch.setattr(common.weights, "MAX_ABS_WEIGHT", float("inf"))
    monkeypatch.setattr(services.actor.policies, "probe_problem", lambda model: None)
    policy = LearnedPolicy(model_settings(), to_named_tensors(good, 0))
    faults: list[str] = []
    policy.on_refused = faults.append
    seen = []

    def between_steps():
        seen.append(policy.version)
        if len(seen) == SWAP_AT + 1:
            assert policy.update(to_named_tensors(bad, 1)) == 1  # taken: nothing at load stops them now

    actor, steps = drive(policy, seconds=6.0, between_steps=between_steps)
    assert len(steps) == 30  # 6 s at 5 Hz: the whole drive, no episode cut short
    actions = np.stack([s["policy_action"] for s in steps])
    versions = [s["step"].policy_version for s in steps]
    assert np.array_equal(actions[SWAP_AT], BRAKE)  # the step version 1 drove: braked
    assert not any(np.array_equal(a, BRAKE) for a in actions[SWAP_AT + 1 :])  # version 0 drives on
    assert versions == [0] * 30  # the braked step is recorded under the version it gave way to
    assert (policy.version, policy.refused_up_to, policy.refusals) == (0, 1, 1)
    assert len(faults) == 1 and "version 1 refused while driving" in faults[0]
    assert all(torch.equal(a, b) for a, b in zip(policy.model.state_dict().values(), good.state_dict().values()))
    assert policy.update(to_named_tensors(good, 2)) == 2  # a later version is taken as usual


def test_with_no_good_version_left_every_step_brakes(monkeypatch):
    torch.manual_seed(0)
    bad = build_model(model_settings())
    with torch.no_grad():
        for p in bad.parameters():
            p.mul_(1e6)
    monkeypatch.setattr(common.weights, "MAX_ABS_WEIGHT", float("inf"))
    monkeypatch.setattr(services.actor.policies, "probe_problem", lambda model: None)
    policy = LearnedPolicy(model_settings(), to_named_tensors(bad, 0))  # the first version an actor ever gets
    _, steps = drive(policy, seconds=2.0)
    assert len(steps) == 10 and all(np.array_equal(s["policy_action"], BRAKE) for s in steps)
    assert (policy.version, policy.refused_up_to, policy.refusals, policy.braking) == (-1, 0, 1, True)


class NaNOnce:
    """A policy whose third action is NaN: what any policy's fault looks like to the actor."""

    version = 0

    def __init__(self):
        self.calls = 0

    def act(self, observation):
        self.calls += 1
        return np.array([np.nan if self.calls == 3 else 0.0, 0.0], np.float32)


def test_any_policys_unusable_action_is_braked_and_counted():
    actor, steps = drive(NaNOnce(), seconds=2.0)
    assert len(steps) == 10 and actor.unusable_actions == 1
    assert np.array_equal(steps[2]["policy_action"], BRAKE) and not np.array_equal(steps[3]["policy_action"], BRAKE)

"""The task a camera policy can learn: the expert's brake with hysteresis, its gains that fall with
speed (so its own driving keeps to the policy's steering rate), the anti-aliased anisotropic frame,
command-balanced batches and the steering term weighted by the labels' variance."""

import dataclasses

import numpy as np
import pytest
import torch

from common.driving import COMMAND_FOLLOW, Features
from common.oversight import ExpertSettings
from common.world import WorldSettings
from factories import make_segment
from services.actor.highway import DrivingEnv
from services.actor.steering_limit import policy_steering_limit
from services.learner.dataset import Sampler, SegmentStore
from services.overseer.expert import Expert

STEP = Features(
    step=0, sim_time=0.0, distance=0.0, speed=25.0, command=COMMAND_FOLLOW, lateral_offset=0.0, heading_error=0.0, lane_width=4.0,
    corridor_lo=-2.0, corridor_hi=2.0, curvature=0.0, gap=200.0, ttc=100.0, clear_left=10.0, clear_right=10.0, on_road=True,
    crashed=False, x=0.0, y=0.0, heading=0.0, yaw_rate=0.0, target_speed=25.0, max_steering=0.25, wheelbase_half=2.5,
)  # fmt: skip


def test_the_brake_holds_until_the_road_ahead_is_clear():
    expert = Expert()
    closing = dataclasses.replace(STEP, ttc=2.5, gap=60.0)  # on: under 3 s to the car ahead
    between = dataclasses.replace(STEP, ttc=4.0, gap=60.0)  # within the hysteresis band: 3 s < TTC < 5 s
    clear = dataclasses.replace(STEP, ttc=6.0, gap=40.0)  # TTC over 5 s, gap over 2 + 1.2 × 25 = 32 m
    near = dataclasses.replace(STEP, ttc=100.0, gap=25.0)  # not closing, but inside 2 + 1.2 × 25 m: not yet released
    assert expert.brake(closing) == 1.0 and expert.brake(between) == 0.0
    assert expert.brake(between, braking=True) == 1.0 and expert.brake(near, braking=True) == 1.0
    assert expert.brake(clear, braking=True) == 0.0
    bang_bang = Expert(ExpertSettings(brake_release_ttc_s=3.0, brake_release_headway_s=0.8))
    assert bang_bang.brake(between, braking=True) == 0.0


def test_the_gains_fall_with_speed_above_the_gain_speed():
    off = dataclasses.replace(STEP, lateral_offset=0.5)
    slow, fast = dataclasses.replace(off, speed=10.0), off
    steady = Expert(ExpertSettings(gain_speed=0.0))
    # At 10 m/s the same gains as an expert whose gains never fall; at 25 m/s the corrections ask for the
    # sideways acceleration they would at 10 m/s, so the wheel moves ~(10/25)² as far.
    assert Expert().steer(slow) == pytest.approx(steady.steer(slow))
    assert abs(Expert().steer(fast)) < 0.2 * abs(steady.steer(fast))
    assert Expert().steer(fast) < 0 < Expert().steer(dataclasses.replace(fast, lateral_offset=-0.5))


def test_the_expert_changes_lanes_within_the_policys_steering_rate():
    """60 s of the empty highway with the expert's steering held to the policy's limit: every lane change it is
    commanded it completes, the limit seldom binds and the car never swings more than 0.5 m off its lane's centre."""
    env = DrivingEnv(WorldSettings(traffic=0, lane_change_every_s=(4.0, 6.0)))
    _, info = env.reset(seed=7)
    expert, limit, previous = Expert(), policy_steering_limit(3.0, 5.0), 0.0
    commanded = completed = binds = 0
    offsets = []
    for _ in range(300):
        f = info["features"]
        wanted = float(expert.act(f)[0])
        steer = limit.apply(wanted, previous, f)
        binds += abs(steer - wanted) > 1e-6
        previous = steer
        _, _, terminated, _, info = env.step(np.array([steer, 0.0], dtype=np.float32))
        after = info["features"]
        commanded += after.command != COMMAND_FOLLOW and f.command == COMMAND_FOLLOW
        completed += after.command == COMMAND_FOLLOW and f.command != COMMAND_FOLLOW and abs(after.lateral_offset) < 0.5
        if after.command == COMMAND_FOLLOW:
            offsets.append(abs(after.lateral_offset))
        assert not terminated
    env.close()
    assert commanded >= 4 and completed >= commanded - 1  # the last one may still be under way
    assert binds / 300 < 0.1 and max(offsets) < 0.5


def test_the_highway_frame_is_anti_aliased_and_shows_the_lanes():
    env = DrivingEnv(WorldSettings(traffic=0))
    obs, _ = env.reset(seed=3)
    frame = obs["frames"][-1]
    assert env.settings.supersampling == (5, 2) and frame.shape == (84, 84)
    assert len(np.unique(frame)) > 12  # the paper's view has 7 grey levels
    # 4 lanes × 4 m at 4 px/m: the painted lines across the frame (axis 1) are 16 px apart.
    across = frame.astype(float).mean(axis=0)
    lines = np.flatnonzero(across > across.mean() + 2 * across.std())
    gaps = np.diff(lines)
    assert np.median(gaps[gaps > 2]) == pytest.approx(16, abs=1)
    env.close()


def test_the_camera_averages_each_block_of_the_rendered_image():
    env = DrivingEnv.__new__(DrivingEnv)
    env.settings = WorldSettings().resolved()
    rendered = np.arange(420 * 168, dtype=np.float64).reshape(420, 168) % 251
    frame = env._camera(rendered.astype(np.uint8))
    assert frame.shape == (84, 84) and frame.dtype == np.uint8
    assert frame[3, 7] == np.rint(rendered[15:20, 14:16].mean())


@pytest.mark.parametrize(
    "given, error",
    [({"render_scaling": 7.0}, "whole multiple"), ({"scaling_along": 0.0}, "positive"), ({"ego_at": 1.5}, "fraction")],
)
def test_a_camera_that_cannot_be_averaged_is_refused(given, error):
    with pytest.raises(ValueError, match=error):
        WorldSettings(**given).resolved()


def test_balanced_batches_draw_every_command_equally_and_balance_zero_draws_as_before():
    segments = [make_segment(i, n=40, labelled=np.ones(40, bool)) for i in range(6)]
    for seg in segments:  # 90 % follow, 5 % each lane change
        seg.command[:] = 0
        seg.command[:2], seg.command[2:4] = 1, 2
    sampler = Sampler(segments)
    balanced = sampler.sample_branched(6000, np.random.default_rng(0), balance=1.0)["command_t"]
    shares = np.bincount(balanced, minlength=3) / 6000
    assert shares == pytest.approx([1 / 3] * 3, abs=0.03)
    half = sampler.sample_branched(6000, np.random.default_rng(0), balance=0.5)["command_t"]
    assert (half == 0).mean() == pytest.approx(0.5 * 0.9 + 0.5 / 3, abs=0.03)
    uniform = sampler.sample_branched(64, np.random.default_rng(1))
    before = Sampler(segments).sample_branched(64, np.random.default_rng(1), balance=0.0)
    assert np.array_equal(uniform["t"], before["t"]) and np.array_equal(uniform["segment"], before["segment"])


def test_the_automatic_steer_weight_is_one_over_the_labels_variance(tmp_path):
    from services.learner.learner import Learner, LearnerSettings

    segments = [make_segment(i, n=30, hw=(36, 36)) for i in range(4)]
    labels = np.concatenate([seg.label[seg.labelled, 0] for seg in segments])
    with SegmentStore(tmp_path / "ds") as store:
        for seg in segments:
            store.add(seg)
        learner = Learner(LearnerSettings(policy="branched", threads=1, steer_weight=0.0), store)
        assert learner.steer_weight == pytest.approx(1.0 / labels.var(), rel=1e-5)
        fixed = Learner(LearnerSettings(policy="branched", threads=1, steer_weight=3.0), store)
        assert fixed.steer_weight == 3.0
    torch.set_num_threads(1)


def reference_run(tmp_path, collect):
    from common.bank import TestBank
    from services.lab.experiments.experiment import run_experiment
    from services.learner.settings import ExperimentSettings, LearnerSettings

    s = ExperimentSettings(
        run=collect, runs_dir=str(tmp_path), policy="branched", collect=collect, k=2, iterations=2, minutes_per_iteration=0.2, bc_minutes=0.2, seed=3,
        learner=LearnerSettings(bc_steps=2, steps_per_iteration=2, batch_size=8, threads=1), bank=TestBank(episodes=0),
    )  # fmt: skip
    lines = run_experiment(s)
    with SegmentStore(tmp_path / collect / "dataset") as store:
        driven = [seg for seg in store.segments() if seg.mode == collect]
    return lines, driven


def test_dagger_labels_the_policys_own_steps_with_the_experts_action(tmp_path):
    lines, driven = reference_run(tmp_path, "dagger")
    driver = np.concatenate([seg.driver[seg.labelled] for seg in driven])
    labelled = sum(int(seg.labelled.sum()) for seg in driven)
    # two drives (versions 0 and 1) of 0.2 min at 5 Hz: every step labelled but the look-ahead of an episode's end
    assert labelled == sum(line["frames_added"] for line in lines) >= 0.9 * 120 and (driver == 0).sum() > 0
    # where the policy drove, the label is the expert's brake (never the policy's own action, which a 2-step net
    # does not share with the expert step by step)
    policy_steps = np.concatenate([seg.label[seg.labelled & (seg.driver == 0)] for seg in driven])
    executed = np.concatenate([seg.action[seg.labelled & (seg.driver == 0)] for seg in driven])
    assert not np.allclose(policy_steps, executed)


def test_lfd_demonstrates_every_iteration_and_the_bus_refuses_it(tmp_path):
    from services.learner.settings import ExperimentSettings, LearnerServiceSettings

    lines, driven = reference_run(tmp_path, "lfd")
    assert driven and all((seg.driver == 1).all() for seg in driven)  # the expert drove every step
    assert sum(line["frames_added"] for line in lines) == sum(int(seg.labelled.sum()) for seg in driven) >= 110
    for collect in ("dagger", "lfd"):
        with pytest.raises(ValueError, match="reference mode"):
            LearnerServiceSettings(experiment=ExperimentSettings(collect=collect))

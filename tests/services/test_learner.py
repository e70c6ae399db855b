"""The learner: it learns, it is reproducible, and a checkpoint resumes it exactly."""

import numpy as np
import pytest
import torch

from common.models import ModelSettings
from common.policy_kind import PolicyKind
from factories import learner_segment, parameters
from services.learner.checkpoints import CheckpointError
from services.learner.dataset import SegmentStore
from services.learner.learner import Learner, LearnerSettings

STACK, SIDE = 4, 36


def make(tmp_path, policy, name="a", seed=0):
    settings = LearnerSettings(policy=policy, k=3, batch_size=16, seed=seed, threads=1, model=ModelSettings(frame_size=SIDE))
    store = SegmentStore(tmp_path / name)
    learner = Learner(settings, store)
    for i in range(4):
        learner.add(learner_segment(i))
    return learner, store


@pytest.mark.parametrize("policy", ["branched", "subgoal"])
def test_training_fits_a_constant_target(tmp_path, policy):
    learner, store = make(tmp_path, policy)
    first = learner.train(5, progress_every=0)["loss"]
    last = learner.train(60, progress_every=0)["loss"]
    store.close()
    assert last < 0.5 * first
    assert learner.gradient_steps == 65


def test_duplicates_are_not_sampled_twice(tmp_path):
    learner, store = make(tmp_path, "branched")
    assert learner.add(learner_segment(0)) is False
    learner.step()
    assert len(store) == 4 and learner.sampler.n_eligible() == 4 * 25
    store.close()


@pytest.mark.parametrize("policy", list(PolicyKind))  # as a command line or a config file gives it
def test_checkpoint_resumes_bit_for_bit(tmp_path, policy):
    a, store_a = make(tmp_path, policy, "a")
    a.train(3, progress_every=0)
    a.publish()
    a.save(tmp_path / "ckpt")
    a.train(4, progress_every=0)
    uninterrupted = parameters(a)
    store_a.close()

    b, store_b = make(tmp_path, policy, "b")
    b.train(1, progress_every=0)  # wander off first: restore must bring everything back
    assert b.restore(tmp_path / "ckpt")
    assert b.version == 0 and b.gradient_steps == 3
    b.train(4, progress_every=0)
    store_b.close()
    for x, y in zip(uninterrupted, parameters(b)):
        assert torch.equal(x, y)


def test_same_seed_same_weights_other_seed_other_weights(tmp_path):
    runs = []
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        learner, store = make(tmp_path, "subgoal", name, seed=seed)
        learner.train(3, progress_every=0)
        runs.append(parameters(learner))
        store.close()
    assert all(torch.equal(x, y) for x, y in zip(runs[0], runs[1]))
    assert not all(torch.equal(x, y) for x, y in zip(runs[0], runs[2]))


def test_restore_refuses_a_checkpoint_of_the_other_policy(tmp_path):
    a, store_a = make(tmp_path, "branched", "a")
    a.publish()
    a.save(tmp_path / "ckpt")
    store_a.close()
    b, store_b = make(tmp_path, "subgoal", "b")
    with pytest.raises(ValueError, match="branched policy"):
        b.restore(tmp_path / "ckpt")
    store_b.close()
    assert b.restore(tmp_path / "nothing-here") is False


def test_arrival_order_does_not_change_training(tmp_path):
    weights = []
    for name, order in (("fwd", [0, 1, 2, 3]), ("rev", [3, 1, 0, 2])):
        settings = LearnerSettings(policy="subgoal", k=3, batch_size=16, seed=0, threads=1, model=ModelSettings(frame_size=SIDE))
        store = SegmentStore(tmp_path / name)
        learner = Learner(settings, store)
        for i in order:
            learner.add(learner_segment(i))
        learner.train(3, progress_every=0)
        weights.append(parameters(learner))
        store.close()
    assert all(torch.equal(x, y) for x, y in zip(*weights))


def test_live_subgoal_distance_compares_the_prediction_of_k_steps_ago_with_the_goal_reached():
    from services.actor.policies import SubgoalDistance

    d = SubgoalDistance(k=2)
    g_hats = [np.array([float(t), 0.0]) for t in range(5)]
    goals = [np.array([0.0, float(t)]) for t in range(5)]
    seen = []
    for g_hat, g in zip(g_hats, goals):
        d.observe(g_hat, g)
        seen.append(d.latest)
    # step t compares ĝ_{t-2} = [t-2, 0] with g_t = [0, t]
    assert seen[:2] == [None, None]
    assert seen[2:] == pytest.approx([np.hypot(0, 2), np.hypot(1, 3), np.hypot(2, 4)])
    d.reset()
    d.observe(g_hats[0], goals[0])
    assert d.latest is None


def test_a_round_grows_with_the_data_only_when_epochs_are_asked_for():
    fixed = LearnerSettings(steps_per_iteration=250, batch_size=64)
    assert [fixed.round_steps(n) for n in (0, 1_000, 100_000)] == [250, 250, 250]
    grows = LearnerSettings(steps_per_iteration=250, batch_size=64, train_epochs=20)
    # 20 passes over 640 frames are 200 batches of 64: the floor of 250 holds; over 1,000 frames, 312.5 -> 313
    assert [grows.round_steps(n) for n in (640, 1_000, 6_400)] == [250, 313, 2_000]
    with pytest.raises(ValueError, match="train_epochs"):
        LearnerSettings(train_epochs=-1)


def test_resuming_from_a_dangling_latest_is_an_error_not_a_fresh_start(tmp_path):
    a, store_a = make(tmp_path, "branched", "a")
    for _ in range(2):
        a.publish()
        a.save(tmp_path / "ckpt")
    store_a.close()
    (tmp_path / "ckpt" / "learner-v1.pt").unlink()
    b, store_b = make(tmp_path, "branched", "b")
    with pytest.raises(CheckpointError, match="points to learner-v1.pt, which does not exist"):
        b.restore(tmp_path / "ckpt")
    assert b.version == -1 and b.gradient_steps == 0  # nothing half-restored
    store_b.close()


def test_the_steering_weight_scales_only_the_steering_term():
    from common.losses import bottom_loss

    steer, brake_logit = torch.tensor([0.1, -0.2]), torch.tensor([0.0, 2.0])
    target = torch.tensor([[0.3, 0.0], [-0.2, 1.0]])
    plain, weighted = bottom_loss(steer, brake_logit, target), bottom_loss(steer, brake_logit, target, steer_weight=20.0)
    # the first sample's squared steering error is 0.04: 20 times it adds 19 * 0.04; the second's is 0
    assert (weighted - plain).tolist() == pytest.approx([19 * 0.04, 0.0], abs=1e-6)
    with pytest.raises(ValueError, match="steer_weight"):
        LearnerSettings(steer_weight=-1.0)


def train_six_steps(learner, max_s):
    """Six gradient steps in calls of `train(..., max_s)`, a fifth segment arriving before the fourth (as over the bus,
    between steps); the sampler sizes `on_refresh` saw and the number of calls."""
    refreshed = []

    def arrive():
        if learner.gradient_steps == 3 and len(learner.store) == 4:
            learner.add(learner_segment(4))

    calls = 0
    while learner.gradient_steps < 6:
        learner.train(
            6 - learner.gradient_steps, progress_every=0, between_steps=arrive, on_refresh=lambda: refreshed.append(len(learner.sampler)), max_s=max_s
        )
        calls += 1
    return refreshed, calls


def test_a_round_cut_by_time_trains_the_same_weights_and_says_when_new_segments_are_drawn(tmp_path):
    """`max_s` splits a round into calls (the async learner publishes between them): same steps, same draws, same weights."""
    runs = []
    for name, max_s, calls in (("whole", None, 1), ("cut", 0.0, 6)):  # max_s=0: one step per call (the first always runs)
        learner, store = make(tmp_path, "subgoal", name)
        assert train_six_steps(learner, max_s) == ([4, 5], calls)  # the first step draws from the 4 segments, the fourth from 5
        runs.append(parameters(learner))
        store.close()
    assert all(torch.equal(x, y) for x, y in zip(*runs))

"""Sample classes and their weights: the classes of segments the real Backtracker cuts,
each preset's weight per class on hand-computed counts, and the sampler drawing in those
proportions."""

import numpy as np
import pytest
import torch

from common.collection import BacktrackSettings
from common.driving import DRIVER_EXPERT, DRIVER_POLICY
from common.models import ModelSettings
from factories import learner_segment
from services.actor.backtracker import Backtracker, Step
from services.learner.dataset import Sampler, SegmentStore
from services.learner.learner import Learner
from services.learner.sample_classes import UNLABELLED, class_weights, classify_all, classify_episode, counts_of, expert_labels, weights_table
from services.learner.settings import LearnerSettings
from services.learner.weighting import CLASS_NAMES, WEIGHTINGS, SampleClass, parse_weighting

D, INT, PRE, B, POST, P, U = (*SampleClass, UNLABELLED)


def cut(drivers: str, mode: str, episode: int = 0, segment_steps: int = 100, m: int = 3, m_post: int = 2, k: int = 2, command=lambda t: 0):
    """The segments the Backtracker cuts from one episode, "p"/"e" per step; every policy step has the expert's opinion."""
    out = []
    bt = Backtracker(BacktrackSettings(mode=mode, m=m, m_post=m_post, k=k, demo_segment_steps=segment_steps), out.append, actor_id="car")
    bt.add_first(episode)
    for t, d in enumerate(drivers):
        driver = DRIVER_EXPERT if d == "e" else DRIVER_POLICY
        action = np.array([-0.5, 1.0] if d == "e" else [0.1, 0.0], np.float32)
        frames = np.full((2, 1, 1), t % 256, np.uint8)
        bt.add(Step(t, frames, 10.0, command(t), action, driver, 1, 0.2 * t, 2.0 * t, expert_opinion=np.array([0.2, 0.0], np.float32)))
    bt.reset()
    return out


def by_step(segments, classes) -> dict[int, int]:
    """Episode step -> class of every labelled step."""
    out = {}
    for seg, c in zip(segments, classes):
        for s, v in zip(seg.steps.tolist(), c.tolist()):
            if v != U:
                out[s] = v
    return out


def test_a_demonstration_is_every_step_of_an_expert_drive():
    segs = cut("e" * 25, "demo", segment_steps=10)
    assert len(segs) == 3
    assert set(by_step(segs, classify_episode(segs)).values()) == {D}


def test_demo_mode_marks_the_policy_steps_before_a_takeover_across_segments():
    # A takeover at steps 22-24 of an episode cut every 10 steps: the 4 steps before it
    # (18, 19 in the first segment, 20, 21 in the second) are pre-intervention.
    segs = cut("p" * 22 + "eee" + "p" * 10, "demo", segment_steps=10)
    got = by_step(segs, classify_episode(segs))
    assert [got[s] for s in range(16, 27)] == [P, P, PRE, PRE, PRE, PRE, INT, INT, INT, P, P]
    assert sorted(got) == list(range(35))
    # The episode's segments in another order give the same classes.
    reordered = by_step(segs[::-1], classify_episode(segs[::-1]))
    assert reordered == got


def test_lbb_classes_are_backtracked_intervention_and_post():
    segs = cut("p" * 10 + "eee" + "p" * 18, "lbb", m=3, m_post=2)
    got = by_step(segs, classify_episode(segs))
    assert got == {7: B, 8: B, 9: B, 10: INT, 11: INT, 12: INT, 13: POST, 14: POST}


def test_col_keeps_interventions_and_dagger_labels_policy_steps():
    segs = cut("p" * 10 + "eee" + "p" * 18, "col")
    assert set(by_step(segs, classify_episode(segs)).values()) == {INT}
    segs = cut("p" * 10 + "eee" + "p" * 18, "dagger")
    got = by_step(segs, classify_episode(segs))
    assert [got[s] for s in (9, 10, 12, 13)] == [P, INT, INT, P]  # dagger marks no pre-intervention: its labels are the expert's
    assert len(got) == 31


def test_expert_labels_count_what_the_expert_drove_or_labelled():
    drivers = "p" * 10 + "eee" + "p" * 18
    assert sum(expert_labels(s) for s in cut(drivers, "lbb")) == 3  # the backtracked and post steps cost the expert nothing
    assert sum(expert_labels(s) for s in cut(drivers, "demo")) == 3
    assert sum(expert_labels(s) for s in cut(drivers, "dagger")) == 31  # its opinion at every step


def test_classify_all_groups_by_episode():
    demo = cut("e" * 12, "demo", episode=0)
    policy = cut("p" * 10 + "ee" + "p" * 5, "demo", episode=1)
    segments = [policy[0], demo[0]]
    classes = classify_all(segments)
    assert set(classes[1][classes[1] != U].tolist()) == {D}
    assert counts_of(classes[0]).tolist() == [0, 2, 4, 0, 0, 11]


# -- the presets: their weight per class on hand-computed counts --------------------------

COUNTS = np.array([300, 150, 40, 0, 0, 510])  # demonstration, intervention, pre, backtracked, post, policy; N = 1000


def test_uniform_gives_every_class_weight_one():
    assert class_weights(WEIGHTINGS["uniform"], COUNTS).tolist() == [1, 1, 1, 0, 0, 1]


def test_iwr_gives_interventions_half_of_the_weight():
    w = class_weights(WEIGHTINGS["iwr"], COUNTS)
    np.testing.assert_allclose(w, [0.5 / 0.85, 0.5 / 0.15, 0.5 / 0.85, 0, 0, 0.5 / 0.85])
    assert w[INT] * COUNTS[INT] / (w * COUNTS).sum() == pytest.approx(0.5)
    assert (w * COUNTS).sum() == pytest.approx(COUNTS.sum())  # mean weight 1


def test_sirius_keeps_demonstrations_and_gives_interventions_half_and_pre_interventions_a_fifth_of_a_percent():
    w = class_weights(WEIGHTINGS["sirius"], COUNTS)
    # Demonstrations 1 (their 30 %), interventions 0.5 / 0.15, pre-interventions 0.002 / 0.04,
    # the policy's other steps (1 - 0.5 - 0.3 - 0.002) / 0.51.
    np.testing.assert_allclose(w, [1.0, 0.5 / 0.15, 0.002 / 0.04, 0, 0, 0.198 / 0.51])
    shares = w * COUNTS / (w * COUNTS).sum()
    np.testing.assert_allclose(shares[[D, INT, PRE, P]], [0.3, 0.5, 0.002, 0.198])


def test_sirius_with_demonstrations_above_half_leaves_the_rest_nothing():
    counts = np.array([900, 150, 40, 0, 0, 410])  # demonstrations 60 %: Sirius' formula would weigh the rest negative
    w = class_weights(WEIGHTINGS["sirius"], counts)
    assert w[P] == 0
    shares = w * counts / (w * counts).sum()
    np.testing.assert_allclose(shares[[D, INT, PRE]], np.array([0.6, 0.5, 0.002]) / 1.102)


def test_fixed_weights_are_relative_per_sample():
    spec = parse_weighting("intervention=2, pre_intervention=0.1")
    w = class_weights(spec, COUNTS)
    scale = 1000 / (300 + 300 + 4 + 510)
    np.testing.assert_allclose(w, np.array([1, 2, 0.1, 0, 0, 1]) * scale)


def test_a_weighting_names_a_preset_or_known_classes():
    for bad, words in [("bogus", "name a preset"), ("expert=2", "unknown class 'expert'"), ("policy=x", "not a number"), ("policy=-1", ">= 0")]:
        with pytest.raises(ValueError, match=words):
            parse_weighting(bad)
    with pytest.raises(ValueError, match="every class weighs 0"):
        parse_weighting(",".join(f"{c}=0" for c in CLASS_NAMES))
    with pytest.raises(ValueError, match="name a preset"):
        LearnerSettings(sample_weights="sirus")
    assert LearnerSettings(sample_weights="iwr").sample_weights == "iwr"


def test_the_export_table_lists_each_presets_weights():
    table = weights_table(np.repeat(np.arange(6), COUNTS))
    assert set(table) == set(WEIGHTINGS)
    assert table["iwr"]["intervention"] == pytest.approx(0.5 / 0.15, abs=1e-6)


# -- the sampler draws in those proportions ------------------------------------------------


def lane_change(t: int) -> int:
    return 1 if t % 40 < 6 else 0


@pytest.fixture(scope="module")
def sampler():
    demo = cut("e" * 200, "demo", episode=0, command=lane_change)
    policy = cut(("p" * 30 + "eeeee") * 8, "demo", episode=1, command=lane_change)
    return Sampler(demo + policy)


def drawn_classes(sampler, weighting, balance=0.0, n=40_000, seed=0):
    out = sampler.sample_branched(n, np.random.default_rng(seed), balance, weighting)
    classes = sampler._class.values[sampler._starts.values[out["segment"]] + out["t"]]
    return np.bincount(classes, minlength=6) / n


def test_the_sampler_draws_each_class_in_its_share(sampler):
    counts = sampler.class_counts()
    assert counts.tolist() == [200, 40, 32, 0, 0, 208]
    for name in ("iwr", "sirius"):
        w = class_weights(WEIGHTINGS[name], counts)
        expected = w * counts / (w * counts).sum()
        np.testing.assert_allclose(drawn_classes(sampler, WEIGHTINGS[name]), expected, atol=0.01)
    # With half of each batch command-balanced the class shares still follow the weights within each command.
    got = drawn_classes(sampler, WEIGHTINGS["iwr"], balance=0.5)
    assert got[INT] == pytest.approx(0.5, abs=0.02)


def test_segments_added_one_by_one_get_the_classes_of_a_sampler_built_at_once(sampler):
    # The policy episode's segments arrive last to first: a later takeover re-marks steps already indexed.
    one_by_one = Sampler()
    for seg in cut("e" * 200, "demo", episode=0, command=lane_change) + cut(("p" * 30 + "eeeee") * 8, "demo", episode=1, command=lane_change)[::-1]:
        one_by_one.add(seg)
    assert one_by_one.class_counts().tolist() == sampler.class_counts().tolist() == [200, 40, 32, 0, 0, 208]


def test_uniform_weighting_draws_what_no_weighting_draws(sampler):
    a = sampler.sample_branched(64, np.random.default_rng(3), 0.5)
    b = sampler.sample_branched(64, np.random.default_rng(3), 0.5, WEIGHTINGS["uniform"])
    assert a["segment"].tolist() == b["segment"].tolist() and a["t"].tolist() == b["t"].tolist()


def test_demonstrations_alone_draw_as_unweighted_whatever_the_weighting():
    # Iteration 0 has one class: every weighting gives it the same weight, so behaviour cloning draws the
    # same batches in every mode and versions 0 pair across them (common random numbers).
    demos = Sampler(cut("e" * 120, "demo", command=lane_change))
    plain = demos.sample_branched(64, np.random.default_rng(5), 0.5)
    for name in ("iwr", "sirius"):
        weighted = demos.sample_branched(64, np.random.default_rng(5), 0.5, WEIGHTINGS[name])
        assert weighted["t"].tolist() == plain["t"].tolist()


def test_a_class_weighing_zero_is_never_drawn(sampler):
    got = drawn_classes(sampler, parse_weighting("pre_intervention=0,demonstration=0"), balance=0.5, n=5000)
    assert got[PRE] == 0 and got[D] == 0 and got[INT] + got[P] == pytest.approx(1.0)


# -- the learner trains by the weights --------------------------------------------------------


def two_class_segment(i: int, steer: float, driver: int):
    """An LbB segment whose labelled steps are all interventions (the expert drove) or all post-intervention."""
    seg = learner_segment(i, steer=steer)
    seg.driver[:] = driver
    seg.label[:, 1] = 0.0
    return seg


@pytest.mark.parametrize(("weights", "target"), [("post_intervention=0", 0.5), ("intervention=0", -0.5)])
def test_the_learner_fits_the_class_its_weights_keep(tmp_path, caplog, weights, target):
    # Interventions steer +0.5, post-intervention steps -0.5, on random frames: unweighted the fit is the mean (0);
    # a class weighing 0 is never drawn, so the fit is the other class's target.
    settings = LearnerSettings(policy="branched", batch_size=16, threads=1, sample_weights=weights, steer_weight=1.0, model=ModelSettings(frame_size=36))
    with SegmentStore(tmp_path / "d") as store:
        learner = Learner(settings, store)
        for i in range(4):
            learner.add(two_class_segment(i, 0.5 if i % 2 else -0.5, DRIVER_EXPERT if i % 2 else DRIVER_POLICY))
        with caplog.at_level("INFO", logger="services.learner.learner"):
            learner.train(150, progress_every=0)
        assert f"sample weights {weights}:" in caplog.text
        batch = {k: torch.from_numpy(v) for k, v in learner.sampler.sample_branched(64, np.random.default_rng(9)).items() if v.dtype.kind in "uif"}
        learner.model.eval()
        with torch.no_grad():
            steer, _brake = learner.model(batch["frames_t"], batch["speed_t"], batch["command_t"])
    assert float(steer.mean()) == pytest.approx(target, abs=0.15)

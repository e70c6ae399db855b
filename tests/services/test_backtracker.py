"""Backtracking and the collection modes, on hand-computed episodes."""

import numpy as np
import pytest

from common.collection import BacktrackSettings
from common.driving import DRIVER_EXPERT, DRIVER_POLICY
from services.actor.backtracker import PIECE_STEPS, Backtracker, Step, backtrack

STACK = 2


def frame(t):
    return np.full((1, 1), t % 256, dtype=np.uint8)


def obs(t):
    return np.stack([frame(max(t - j, 0)) for j in reversed(range(STACK))])


def run(drivers, settings, policy_action=lambda t: [round(0.1 * t, 6) % 1.0, 0.0], expert_action=lambda t: [-0.5, 1.0], episodes=None, piece_steps=None):
    """Feed one episode per driver string ("p"/"e" per step); return the segments."""
    out = []
    bt = Backtracker(settings, out.append, actor_id="car", piece_steps=piece_steps)
    for episode, ds in enumerate(drivers if isinstance(drivers, list) else [drivers]):
        bt.add_first(episode)
        for t, d in enumerate(ds):
            expert = d == "e"
            a = expert_action(t) if expert else policy_action(t)
            bt.add(Step(t, obs(t), 10.0, 0, np.array(a, np.float32), DRIVER_EXPERT if expert else DRIVER_POLICY, 7, 0.2 * t, 2.0 * t))
        bt.reset()
    return out


def labelled_steps(seg):
    return [int(s) for s in seg.steps[seg.labelled]]


def test_backtrack_interpolates_and_thresholds_brake():
    anchor, star = np.array([0.0, 0.0]), np.array([1.0, 1.0])
    got = [backtrack(star, anchor, j, 4).tolist() for j in (1, 2, 3, 4)]
    assert got == [[0.75, 1.0], [0.5, 1.0], [0.25, 0.0], [0.0, 0.0]]
    with pytest.raises(ValueError):
        backtrack(star, anchor, 0, 4)


def test_lbb_relabels_m_steps_keeps_post_and_lookahead():
    ds = "p" * 10 + "eee" + "p" * 18
    (seg,) = run(ds, BacktrackSettings(mode="lbb", m=3, m_post=2, k=2))
    assert seg.segment_id == "car/0/7"
    assert seg.steps.tolist() == list(range(7, 17))
    assert labelled_steps(seg) == list(range(7, 15))
    assert seg.backtracked.tolist() == [True] * 3 + [False] * 7
    # anchor a_7 = [0.7, 0], a*_10 = [-0.5, 1], m = 3
    np.testing.assert_allclose(seg.label[:3, 0], [0.7, 0.7 - 1.2 / 3, 0.7 - 2 * 1.2 / 3], atol=1e-6)
    assert seg.label[:3, 1].tolist() == [0.0, 0.0, 1.0]
    assert seg.label[3:6].tolist() == [[-0.5, 1.0]] * 3
    np.testing.assert_allclose(seg.label[6:8, 0], [0.3, 0.4], atol=1e-6)  # post: executed
    assert seg.driver.tolist() == [0, 0, 0, 1, 1, 1, 0, 0, 0, 0]
    np.testing.assert_allclose(seg.action[:3, 0], [0.7, 0.8, 0.9], atol=1e-6)  # executed kept apart from label
    seg.validate()


def test_frames_are_compact_and_rebuild_each_observation():
    ds = "p" * 10 + "eee" + "p" * 18
    (seg,) = run(ds, BacktrackSettings(mode="lbb", m=3, m_post=2, k=2))
    assert seg.frames.shape == (STACK - 1 + len(seg), 1, 1)
    for i, t in enumerate(seg.steps):
        np.testing.assert_array_equal(seg.observation(i), obs(int(t)))


def test_takeover_fewer_than_m_steps_into_episode():
    (seg,) = run("pp" + "e" + "p" * 20, BacktrackSettings(mode="lbb", m=5, m_post=0, k=1))
    assert seg.steps[0] == 0 and labelled_steps(seg) == [0, 1, 2]
    # m = 2 steps exist: anchor a_0 = [0, 0]; step 1 = a_0 + (a* - a_0) / 2
    assert seg.label[:2].tolist() == [[0.0, 0.0], [-0.25, 1.0]]
    (seg,) = run("e" * 3 + "p" * 20, BacktrackSettings(mode="lbb", m=5, m_post=0, k=1))
    assert labelled_steps(seg) == [0, 1, 2] and not seg.backtracked.any()


def test_back_to_back_takeovers_merge_without_relabelling_expert_steps():
    ds = "p" * 10 + "ee" + "pp" + "ee" + "p" * 20
    (seg,) = run(ds, BacktrackSettings(mode="lbb", m=3, m_post=2, k=2))
    assert seg.steps.tolist() == list(range(7, 20))
    assert labelled_steps(seg) == list(range(7, 18))
    # Second takeover at 14: its pre-window stops after the expert's step 11 -> steps 12, 13
    # relabelled with anchor a_12 = [0.2, 0] (m = 2), overriding their post labels.
    i12 = 12 - 7
    assert seg.backtracked[i12 : i12 + 2].tolist() == [True, True]
    np.testing.assert_allclose(seg.label[i12 : i12 + 2, 0], [0.2, 0.2 + (-0.5 - 0.2) / 2], atol=1e-6)
    assert seg.label[i12 : i12 + 2, 1].tolist() == [0.0, 1.0]
    assert seg.label[10 - 7 : 12 - 7].tolist() == [[-0.5, 1.0]] * 2


def test_separate_takeovers_never_share_a_labelled_step():
    ds = "p" * 10 + "ee" + "p" * 6 + "ee" + "p" * 20
    segs = run(ds, BacktrackSettings(mode="lbb", m=3, m_post=2, k=2))
    assert [s.segment_id for s in segs] == ["car/0/7", "car/0/15"]
    a, b = labelled_steps(segs[0]), labelled_steps(segs[1])
    assert a == list(range(7, 14)) and b == list(range(15, 22))
    # The second pre-window (15..17) overlaps the first look-ahead (14, 15) only as context.
    assert segs[0].steps.tolist() == list(range(7, 16))


def test_takeover_running_at_episode_end_and_lookahead_stops_at_boundary():
    segs = run(["p" * 10 + "eeee", "p" * 3 + "e" + "p"], BacktrackSettings(mode="lbb", m=2, m_post=2, k=5))
    assert [s.segment_id for s in segs] == ["car/0/8", "car/1/1"]
    assert segs[0].steps.tolist() == list(range(8, 14)) and labelled_steps(segs[0]) == list(range(8, 14))
    assert segs[1].steps.tolist() == [1, 2, 3, 4] and labelled_steps(segs[1]) == [1, 2, 3, 4]
    assert all(s.episode == e for s, e in zip(segs, (0, 1)))


def test_col_keeps_expert_steps_only():
    ds = "p" * 10 + "eee" + "p" * 4 + "e" + "p" * 10
    segs = run(ds, BacktrackSettings(mode="col", m=3, k=2))
    assert [labelled_steps(s) for s in segs] == [[10, 11, 12], [17]]
    assert [s.steps.tolist() for s in segs] == [[10, 11, 12, 13, 14], [17, 18, 19]]
    assert not any(s.backtracked.any() for s in segs)


def test_demo_chunks_every_step_with_overlapping_lookahead():
    segs = run("p" * 120 + "e" * 30 + "p" * 100, BacktrackSettings(mode="demo", k=5, demo_segment_steps=100))
    assert [s.steps[0] for s in segs] == [0, 100, 200]
    assert [len(s) for s in segs] == [105, 105, 50]
    assert [s.n_labelled for s in segs] == [100, 100, 50]
    assert segs[1].driver[20:50].tolist() == [1] * 30


@pytest.mark.parametrize("mode", ["demo", "col", "lbb"])
def test_random_interventions_label_each_kept_step_exactly_once(mode):
    rng = np.random.default_rng(0)
    settings = BacktrackSettings(mode=mode, m=4, m_post=3, k=5, demo_segment_steps=37)
    episodes = []
    for _ in range(30):
        n = int(rng.integers(1, 120))
        episodes.append("".join("e" if x < 0.25 else "p" for x in rng.random(n)))
    # bursts: make takeovers several steps long
    episodes = ["".join(c * int(rng.integers(1, 6)) for c in ep)[: len(ep)] for ep in episodes]
    segs = run(episodes, settings)
    seen = set()
    for s in segs:
        s.validate()
        for t in labelled_steps(s):
            key = (s.episode, t)
            assert key not in seen
            seen.add(key)
        assert s.steps[-1] < len(episodes[s.episode])  # never past the episode
        last = max(labelled_steps(s))
        assert s.steps[-1] == min(last + settings.k, len(episodes[s.episode]) - 1)
    expert = {(e, t) for e, ep in enumerate(episodes) for t, d in enumerate(ep) if d == "e"}
    if mode == "demo":
        assert seen == {(e, t) for e, ep in enumerate(episodes) for t in range(len(ep))}
    elif mode == "col":
        assert seen == expert
    else:
        assert expert <= seen
        for e, t in seen - expert:
            ep = episodes[e]
            near = any(ep[u] == "e" for u in range(t + 1, min(t + 5, len(ep)))) or any(ep[u] == "e" for u in range(max(t - 3, 0), t))
            assert near, (e, t)


def test_noisy_demonstration_is_labelled_with_the_clean_expert_action():
    out = []
    bt = Backtracker(BacktrackSettings(mode="demo", k=0, demo_segment_steps=3), out.append, actor_id="car")
    bt.add_first(0)
    for t in range(3):
        clean, noisy = np.array([0.1 * t, 0.0], np.float32), np.array([0.1 * t + 0.3, 0.0], np.float32)
        bt.add(Step(t, obs(t), 10.0, 0, noisy, DRIVER_EXPERT, 0, 0.2 * t, 2.0 * t, expert_action=clean))
    bt.reset()
    (seg,) = out
    np.testing.assert_allclose(seg.label[:, 0], [0.0, 0.1, 0.2], atol=1e-6)
    np.testing.assert_allclose(seg.action[:, 0], [0.3, 0.4, 0.5], atol=1e-6)


def labels_by_step(segs):
    """(episode, step) -> (label, backtracked) of every labelled step, and its look-ahead's last step."""
    out = {}
    for s in segs:
        for i in np.flatnonzero(s.labelled):
            out[(s.episode, int(s.steps[i]))] = (tuple(s.label[i].tolist()), bool(s.backtracked[i]), int(s.steps[-1]))
    return out


@pytest.mark.parametrize("mode", ["col", "lbb"])
def test_long_cuts_go_out_in_pieces_with_the_labels_and_look_ahead_of_the_whole(mode):
    rng = np.random.default_rng(1)
    settings = BacktrackSettings(mode=mode, m=4, m_post=3, k=5)
    # runs of takeovers a few policy steps apart (one long cut each), and long takeovers
    episodes = ["".join(("e" * int(rng.integers(1, 8)) + "p" * int(rng.integers(1, 9))) for _ in range(int(rng.integers(2, 40)))) for _ in range(20)]
    episodes += ["p" * 10 + "e" * 80 + "p" * 20]
    whole = labels_by_step(run(episodes, settings))
    for piece_steps in (1, 7, PIECE_STEPS):
        segs = run(episodes, settings, piece_steps=piece_steps)
        pieces = labels_by_step(segs)
        assert {key: v[:2] for key, v in pieces.items()} == {key: v[:2] for key, v in whole.items()}
        for (episode, t), (_, _, last) in pieces.items():
            assert last == min(t + settings.k, len(episodes[episode]) - 1) or last >= t + settings.k  # its look-ahead is there
        for s in segs:
            s.validate()
            assert s.steps[0] == min(labelled_steps(s))
        assert len(segs) > len(run(episodes, settings))  # there were long cuts to send in pieces


def test_a_long_takeover_reaches_the_sink_within_piece_steps_of_its_start():
    out, sent_at = [], []
    bt = Backtracker(BacktrackSettings(mode="lbb", m=3, m_post=2, k=2), lambda seg: (out.append(seg), sent_at.append(t)), actor_id="car", piece_steps=10)
    bt.add_first(0)
    ds = "p" * 10 + "e" * 60 + "p" * 10
    for t, d in enumerate(ds):
        expert = d == "e"
        bt.add(
            Step(
                t, obs(t), 10.0, 0, np.array([-0.5, 1.0] if expert else [0.1, 0.0], np.float32), DRIVER_EXPERT if expert else DRIVER_POLICY, 7, 0.2 * t, 2.0 * t
            )
        )
    bt.reset()
    # the cut starts at 7 (M = 3 before the takeover at 10); its first piece, steps 7..16 labelled, goes out at step 18
    assert (out[0].steps[0], labelled_steps(out[0])[-1], sent_at[0]) == (7, 16, 18)
    assert [labelled_steps(s)[0] for s in out] == [7, 17, 27, 37, 47, 57, 67]
    assert sum(s.n_labelled for s in out) == 3 + 60 + 2


def test_dagger_labels_every_step_with_the_experts_action_where_it_has_one():
    """The policy's steps carry the expert's opinion (what it would have done there); its own steps their action;
    a policy step with no opinion stays unlabelled context."""
    out = []
    bt = Backtracker(BacktrackSettings(mode="dagger", k=2, demo_segment_steps=5), out.append, actor_id="car")
    bt.add_first(0)
    for t, d in enumerate("ppeepppp"):
        expert = d == "e"
        opinion = None if t == 6 else np.array([0.01 * t, 1.0], np.float32)
        action = np.array([-0.5, 1.0] if expert else [0.3, 0.0], np.float32)
        bt.add(Step(t, obs(t), 10.0, 0, action, DRIVER_EXPERT if expert else DRIVER_POLICY, 7, 0.2 * t, 2.0 * t, expert_opinion=None if expert else opinion))
    bt.reset()
    assert [seg.segment_id for seg in out] == ["car/0/0", "car/0/5"] and out[0].mode == "dagger"
    first, second = out
    assert labelled_steps(first) == [0, 1, 2, 3, 4] and labelled_steps(second) == [5, 7]
    labels = first.label[first.labelled]
    np.testing.assert_allclose(labels[:, 0], [0.0, 0.01, -0.5, -0.5, 0.04], atol=1e-6)
    assert labels[:, 1].tolist() == [1.0] * 5  # the expert's brake, not the policy's
    np.testing.assert_allclose(first.action[:2], [[0.3, 0.0], [0.3, 0.0]])  # what was executed is kept apart


def test_lfd_cuts_as_demo():
    (seg,) = run("eeee", BacktrackSettings(mode="lfd", k=1))
    assert seg.mode == "lfd" and labelled_steps(seg) == [0, 1, 2, 3]

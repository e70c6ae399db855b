"""The statistics of `lfi bench`'s alternating rounds: per-round ratios, their median and spread, and the verdict."""

import pytest

from services.lab.proofs.rounds import ratio_stats, verdict


def test_a_drifting_machine_cancels_out_of_the_per_round_ratio():
    # The machine halves its speed between rounds; within each round B is 0.9 of A.
    a = [50.0, 25.0, 40.0]
    b = [45.0, 22.5, 36.0]
    r = ratio_stats(a, b)
    assert r.ratios == pytest.approx((0.9, 0.9, 0.9))
    assert (r.median, r.low, r.high) == pytest.approx((0.9, 0.9, 0.9))
    assert r.verdict == "clear" and r.text() == "0.90 (0.90-0.90 over 3 rounds)"


def test_median_quartiles_and_range_of_five_rounds():
    r = ratio_stats([10.0] * 5, [9.0, 9.5, 9.2, 9.4, 9.3])
    assert r.median == pytest.approx(0.93)
    assert (r.low, r.high) == pytest.approx((0.90, 0.95))
    assert (r.q1, r.q3) == pytest.approx((0.92, 0.94))
    assert r.verdict == "clear" and r.text() == "0.93 (0.90-0.95 over 5 rounds)"


def test_rounds_that_disagree_by_more_than_the_tolerance_are_unstable():
    r = ratio_stats([50.0, 50.0, 50.0], [30.0, 48.0, 55.0])  # 0.60, 0.96, 1.10: a spread of 0.5 on a median of 0.96
    assert r.verdict == "unstable"
    assert r.text() == "unstable: 0.96 (0.60-1.10 over 3 rounds)"
    assert verdict([0.90, 1.03], tolerance=0.15) == "not separable"  # 0.13 of 0.965: within it
    assert verdict([0.90, 1.05], tolerance=0.15) == "unstable"  # 0.15 of 0.975: past it


def test_rounds_that_agree_across_one_cannot_tell_the_sides_apart():
    r = ratio_stats([40.0, 41.0, 39.0], [39.6, 41.4, 39.2])  # 0.99, 1.0098, 1.0051
    assert r.verdict == "not separable"
    assert r.text() == "not separable: 1.01 (0.99-1.01 over 3 rounds)"


def test_one_round_has_no_spread_and_says_so():
    r = ratio_stats([20.0], [10.0])
    assert (r.median, r.verdict) == (0.5, "one round") and r.text() == "0.50 (one round: no spread)"


def test_rounds_must_pair_up_and_a_must_be_positive():
    with pytest.raises(ValueError, match="one A and one B per round"):
        ratio_stats([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="one A and one B per round"):
        ratio_stats([], [])
    with pytest.raises(ValueError, match="must be positive"):
        ratio_stats([0.0], [1.0])

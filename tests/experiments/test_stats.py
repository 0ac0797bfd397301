"""The report's statistics against hand-computed values (rliable's definitions)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plcql_ray.experiments import stats


def test_iqm_is_the_mean_of_the_middle_half():
    assert stats.iqm([1, 2, 3, 4]) == pytest.approx(2.5)  # middle two: 2, 3
    assert stats.iqm([7, 0, 5, 1, 6, 2, 4, 3]) == pytest.approx(3.5)  # 2, 3, 4, 5
    # an outlier in the top quarter does not move it
    assert stats.iqm([0, 1, 2, 3, 4, 5, 6, 1000]) == pytest.approx(3.5)
    # pooled over tasks: a (runs, tasks) array is flattened
    assert stats.iqm(np.array([[0, 4], [1, 5], [2, 6], [3, 7]])) == pytest.approx(3.5)


def test_bootstrap_of_two_values_spans_both():
    # resampling [0, 10] twice: means 0 (1/4), 5 (1/2), 10 (1/4): the 95% percentile
    # interval is [0, 10] and about half the resamples give 5
    m, lo, hi = stats.bootstrap_mean_ci([0.0, 10.0], reps=4000, seed=1)
    assert (m, lo, hi) == (5.0, 0.0, 10.0)


def test_stratified_bootstrap_resamples_within_each_task():
    # one run per task: every stratified resample is the original data, so the interval
    # has no width (a pooled bootstrap would mix tasks and give a wide one)
    point, lo, hi = stats.stratified_bootstrap_ci([[0.0], [100.0]], stats.mean, reps=500)
    assert point == lo == hi == 50.0
    # constant tasks: any aggregate is that constant
    assert stats.stratified_bootstrap_ci([[3.0, 3.0], [3.0]], stats.iqm) == (3.0, 3.0, 3.0)


def test_stratified_bootstrap_interval_of_the_mean_matches_its_distribution():
    # task A [0, 10], task B [20]: the mean over the 3 pooled runs of a resample is
    # (a1 + a2 + 20) / 3 with a1 + a2 in {0, 10, 20} (prob 1/4, 1/2, 1/4)
    point, lo, hi = stats.stratified_bootstrap_ci(
        [[0.0, 10.0], [20.0]], stats.mean, reps=4000, seed=2
    )
    assert point == pytest.approx(10.0)
    assert lo == pytest.approx(20 / 3) and hi == pytest.approx(40 / 3)


def test_wilson_interval_against_hand_values():
    # 8 wins of 10 at 95%: z = 1.959964; centre (0.8 + z^2/20) / (1 + z^2/10) = 0.71674,
    # half-width z sqrt(0.016 + z^2/400) / (1 + z^2/10) = z 0.16 / 1.38415 = 0.22656
    # (the textbook Wilson interval for 8/10: 0.490 to 0.943)
    lo, hi = stats.binomial_ci(8, 10)
    assert lo == pytest.approx(0.71674 - 0.22656, abs=2e-4)
    assert hi == pytest.approx(0.71674 + 0.22656, abs=2e-4)
    assert stats.binomial_ci(0, 20)[0] == pytest.approx(0.0, abs=1e-12)
    assert all(math.isnan(x) for x in stats.binomial_ci(0, 0))


def test_empty_inputs_are_nan_not_errors():
    assert math.isnan(stats.iqm([]))
    assert all(math.isnan(x) for x in stats.stratified_bootstrap_ci([[], []]))


def test_below_five_seeds_the_interval_is_the_range_and_says_so():
    assert stats.seed_interval([3.0, 1.0, 2.0]) == (2.0, 1.0, 3.0, "range")
    assert stats.seed_interval([4.0]) == (4.0, 4.0, 4.0, "range")
    m, lo, hi, what = stats.seed_interval([0.0, 1.0, 2.0, 3.0, 10.0])
    assert what == "95% CI" and m == 3.2
    # a bootstrap interval of the mean: inside the seeds' range, narrower than it
    assert 0.0 <= lo < m < hi <= 10.0 and hi - lo < 10.0
    assert all(math.isnan(x) for x in stats.seed_interval([])[:3])

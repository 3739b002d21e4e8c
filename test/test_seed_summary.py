"""The seed tables of bench/loops.py: sim.metrics seed_summary, seeds_worse, paired_difference."""

import math

import numpy as np
import pytest
from slam_py.sim.metrics import mean_interval, paired_difference, seed_summary, seeds_worse


def test_seed_summary_gives_mean_and_worst():
    # seed -> (loop edges, false, ATE): the worst is the fewest loops, most false, highest ATE
    s = seed_summary({0: (10, 0, 0.2), 1: (7, 2, 0.5), 3: (13, 1, 0.1)})
    assert s['seeds'] == 3
    assert s['loops_mean'] == pytest.approx(10.0)
    assert s['loops_min'] == 7
    assert s['false_mean'] == pytest.approx(1.0)
    assert s['false_max'] == 2
    assert s['ate_mean'] == pytest.approx(0.8 / 3)
    assert s['ate_worst'] == pytest.approx(0.5)


def test_seed_summary_of_one_seed_is_that_seed():
    s = seed_summary({5: (4, 1, 0.25)})
    assert (s['seeds'], s['loops_min'], s['false_max']) == (1, 4, 1)
    assert s['ate_mean'] == s['ate_worst'] == pytest.approx(0.25)


def test_seed_summary_refuses_no_seeds():
    with pytest.raises(ValueError, match='at least one seed'):
        seed_summary({})


def test_seeds_worse_counts_only_common_seeds_and_direction():
    refined = {0: 0.30, 1: 0.10, 2: 0.20, 3: 0.50}
    lattice = {0: 0.25, 1: 0.15, 2: 0.20}  # seed 3 missing: not compared
    assert seeds_worse(refined, lattice) == (1, 3)  # seed 0 only; seed 2 is a tie
    assert seeds_worse(lattice, refined) == (1, 3)  # seed 1
    # loop edges: fewer is worse
    assert seeds_worse({0: 5, 1: 9}, {0: 7, 1: 8}, higher_is_worse=False) == (1, 2)
    assert seeds_worse({0: 5, 1: 9}, {0: 7, 1: 8}) == (1, 2)  # as ATE: seed 1 is worse


def test_seeds_worse_tolerance_makes_small_differences_ties():
    a, b = {0: 0.1004, 1: 0.1030}, {0: 0.1000, 1: 0.1000}
    assert seeds_worse(a, b) == (2, 2)
    assert seeds_worse(a, b, tolerance=0.001) == (1, 2)
    with pytest.raises(ValueError, match='tolerance'):
        seeds_worse(a, b, tolerance=-1.0)


def test_paired_difference_is_a_t_interval_over_the_common_seeds():
    # seed 3 of a has no partner: left out; differences 0.1, 0.3, 0.2 over seeds 0 to 2
    a = {0: 1.1, 1: 1.3, 2: 1.2, 3: 9.0}
    b = {0: 1.0, 1: 1.0, 2: 1.0}
    mean, low, high, n = paired_difference(a, b)
    assert n == 3
    assert mean == pytest.approx(0.2)
    half = 4.30 * 0.1 / math.sqrt(3)  # t(2 degrees of freedom), sample deviation 0.1
    assert (low, high) == (pytest.approx(0.2 - half), pytest.approx(0.2 + half))
    assert low < 0 < high  # three seeds this spread do not tell the two apart
    # the same gap on every seed: the interval shrinks onto it
    assert paired_difference({0: 2.0, 1: 3.0}, {0: 1.5, 1: 2.5})[:3] == \
        (pytest.approx(0.5), pytest.approx(0.5), pytest.approx(0.5))


def test_paired_difference_of_one_seed_has_no_interval_and_of_none_refuses():
    mean, low, high, n = paired_difference({4: 0.3}, {4: 0.1, 5: 0.2})
    assert (mean, n) == (pytest.approx(0.2), 1)
    assert math.isnan(low) and math.isnan(high)
    with pytest.raises(ValueError, match='share no seed'):
        paired_difference({0: 1.0}, {1: 1.0})


def test_mean_interval_uses_the_tables_last_quantile_past_30_degrees_of_freedom():
    values = np.linspace(0.0, 1.0, 61)  # 60 degrees of freedom: the table's last, 2.04 (t at 30)
    mean, low, high = mean_interval(values)
    assert mean == pytest.approx(0.5)
    assert high - mean == pytest.approx(2.04 * values.std(ddof=1) / math.sqrt(61))
    with pytest.raises(ValueError, match='at least one value'):
        mean_interval([])

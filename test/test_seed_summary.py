"""The multi-seed aggregation of bench/loops.py (sim.metrics.seed_summary, seeds_worse)."""

import pytest
from slam_py.sim.metrics import seed_summary, seeds_worse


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

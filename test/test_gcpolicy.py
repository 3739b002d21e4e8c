"""The mapping process's garbage-collector policy (slam_py.gcpolicy)."""

import gc
import weakref

import pytest
from slam_py.gcpolicy import LongLivedFreezer


def test_freezes_once_per_step_of_nodes():
    """What is alive is frozen when the map passes each step, not on every scan."""
    freezer = LongLivedFreezer(step=10)
    try:
        assert [freezer(n) for n in (1, 9)] == [False, False]
        kept = [[] for _ in range(100)]  # tracked objects alive at the freeze
        assert freezer(10)
        assert gc.get_freeze_count() >= len(kept)
        assert [freezer(n) for n in (11, 19, 20, 25)] == [False, False, True, False]
        assert freezer.freezes == 2
    finally:
        gc.unfreeze()


def test_a_step_below_one_is_refused():
    """A step of zero nodes would freeze on every scan: a clear error instead."""
    with pytest.raises(ValueError, match='step'):
        LongLivedFreezer(step=0)


class _Cycle:
    """An object in a reference cycle: only the cyclic collector can free it."""

    def __init__(self) -> None:
        self.me = self


def test_release_frees_the_cycles_of_a_dropped_map():
    """Frozen cyclic garbage is never collected; release() unfreezes and collects it."""
    freezer = LongLivedFreezer(step=1)
    try:
        dropped = _Cycle()
        probe = weakref.ref(dropped)
        assert freezer(1)
        del dropped
        gc.collect()
        assert probe() is not None  # frozen: a full collection skips it
        freezer.release()
        assert gc.get_freeze_count() == 0
        assert probe() is None
    finally:
        gc.unfreeze()

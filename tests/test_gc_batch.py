"""rig.runtime.gc_batch: the collector during a lockstep run, and as it was afterwards."""

from __future__ import annotations

import gc
import weakref

from rig.runtime.gc_batch import batched_collection


class _Cyclic:
    def __init__(self) -> None:
        self.me = self


def test_a_run_freezes_start_up_raises_the_threshold_and_restores_both() -> None:
    before = gc.get_threshold()
    assert gc.get_freeze_count() == 0
    with batched_collection(12345):
        assert gc.get_threshold() == (12345, before[1], before[2])
        assert gc.get_freeze_count() > 0
        ref = weakref.ref(_Cyclic())  # a cycle made during the run is still garbage to the collector
        gc.collect()
        assert ref() is None
    assert gc.get_threshold() == before
    assert gc.get_freeze_count() == 0


def test_threshold_zero_leaves_the_collector_alone_and_an_earlier_freeze_stays() -> None:
    before = gc.get_threshold()
    with batched_collection(0):
        assert gc.get_threshold() == before
        assert gc.get_freeze_count() == 0
    gc.freeze()
    try:
        frozen = gc.get_freeze_count()
        with batched_collection(5000):
            assert gc.get_threshold()[0] == 5000
        assert gc.get_threshold() == before
        assert gc.get_freeze_count() >= frozen  # the process's own freeze is not undone
    finally:
        gc.unfreeze()

"""rig.runtime.gc_batch: the collector during a lockstep run, and as it was afterwards."""

from __future__ import annotations

import gc
import weakref

from protocol import codec
from protocol import messages as m
from protocol.message_classes import CLASSES
from rig.runtime.gc_batch import batched_collection, long_lived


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


def test_long_lived_objects_are_frozen_inside_a_batched_run_and_collected_after_it() -> None:
    with batched_collection(20000):
        frozen = gc.get_freeze_count()
        with long_lived():
            assert not gc.isenabled()
            kept = [_Cyclic() for _ in range(100)]
            ref = weakref.ref(kept[0])
        assert gc.isenabled()
        assert gc.get_freeze_count() >= frozen + 100  # no young collection walks them again
        del kept
        gc.collect()
        assert ref() is not None  # frozen: a cycle among them waits for the end of the run
    assert gc.get_freeze_count() == 0
    gc.collect()
    assert ref() is None


def test_long_lived_outside_a_batched_run_leaves_the_collector_alone() -> None:
    with long_lived():
        assert gc.isenabled()
        assert gc.get_freeze_count() == 0
    assert gc.get_freeze_count() == 0


def test_decoded_messages_hold_no_cycles_so_a_read_back_can_freeze_them() -> None:
    msgs = [cls() for cls in CLASSES.values()]
    msgs.append(m.LinkState(owner="controller", links=[m.LinkStatus(topic="rig/flow"), m.LinkStatus(topic="rig/imu")]))
    payloads = [(type(x), codec.encode(x)) for x in msgs]
    for cls, payload in payloads:  # (the codec's first use of a type builds its functions)
        codec.decode(cls, payload)
    gc.collect()
    gc.disable()
    try:
        for _ in range(3):
            for cls, payload in payloads:
                codec.decode(cls, payload)
        assert gc.collect() == 0  # nothing unreachable: reference counting freed every decoded message
    finally:
        gc.enable()

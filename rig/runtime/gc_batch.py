"""The garbage collector during a lockstep run (lockstep.gc_threshold).

A lockstep loop allocates tens of thousands of short-lived message objects a second of wall time,
and Python's default threshold (700 net allocations) runs a young collection every few hundred of
them, each also walking the start-up objects of the generations it reaches. For the run: the
objects that exist are frozen (gc.freeze: never scanned again; a cycle among them that is garbage
already waits for the end of the run) and the youngest generation is
collected past `threshold` net allocations; afterwards both are as they were, so that a process
that runs many rigs (a sweep's worker) does not keep one run's objects frozen into the next.
Reference counting frees the messages either way; only cycles wait for a collection. Outputs do
not depend on when the collector runs.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

_open = 0  # batched_collection blocks open in this process


def run_threshold(cfg: dict[str, Any]) -> int:
    """The batched collection's threshold for a rig of `cfg`: lockstep.gc_threshold in lockstep, else 0."""
    return int(cfg["lockstep"]["gc_threshold"]) if cfg["run"]["clock"] == "lockstep" else 0


@contextmanager
def batched_collection(threshold: int) -> Iterator[None]:
    """Freeze what exists and raise the youngest generation's threshold to `threshold` for the block;
    threshold 0: the collector as it is."""
    if threshold <= 0:
        yield
        return
    global _open
    old = gc.get_threshold()
    frozen_before = gc.get_freeze_count()
    gc.freeze()  # without a collection first: in a sweep's worker a full one cost 80 ms a run
    gc.set_threshold(threshold, old[1], old[2])
    _open += 1
    try:
        yield
    finally:
        _open -= 1
        gc.set_threshold(*old)
        if not frozen_before:  # (a process that froze its own start-up keeps it frozen)
            gc.unfreeze()


@contextmanager
def long_lived() -> Iterator[None]:
    """For a block that builds many objects without cycles that live to the end of the run (a recording
    read back for its summary). Inside batched_collection: no collection while they are built, then
    they are frozen with the rest, so that no young collection walks them again (in a sweep's worker
    the read-back's collections cost 50 ms a run, 8 ms so). Outside one the collector is left alone:
    a pause alone would end in one collection of them all, costlier than the ones it saved."""
    if not _open:
        yield
        return
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was:
            gc.enable()

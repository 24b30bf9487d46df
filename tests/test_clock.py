"""The rig clock (rig.runtime.clock): one offset per host and boot, the supervisor's adopted by the
processes it starts. The step of the wall clock itself: tests/test_clock_step.py (make test-faults)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from rig.runtime import clock
from tests.conftest import run_rig


@pytest.fixture
def own_offset() -> Iterator[int]:
    saved = clock.offset_ns()
    yield saved
    clock.adopt(saved, clock.boot_id())


def test_the_rig_clock_reads_the_wall_clock_while_it_does_not_step() -> None:
    assert abs(clock.wall_departure_ns()) < 50_000_000
    assert abs(clock.measure_offset() - clock.offset_ns()) < 50_000_000
    a = clock.now_ns()
    b = clock.now_ns()
    assert b >= a


def test_an_offset_is_adopted_only_on_the_boot_it_was_read_on(own_offset: int) -> None:
    assert clock.boot_id()
    assert not clock.adopt(own_offset + 7_000_000_000, "another-boot")
    assert not clock.adopt(0, clock.boot_id())  # 0: none given
    assert clock.offset_ns() == own_offset
    assert clock.adopt(own_offset + 7_000_000_000, clock.boot_id())
    assert abs(clock.now_ns() - time.time_ns() - 7_000_000_000) < 50_000_000
    assert abs(clock.wall_departure_ns() + 7_000_000_000) < 50_000_000


def test_a_real_time_rig_hands_its_clock_to_its_services(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    res = run_rig(out, "--clock", "realtime", "--set", "flow.mode=oracle", "--duration", "3",
                  "--without", "ground-station")
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    run = json.loads((out / "config.resolved.json").read_text())["run"]
    assert run["clock_boot_id"] == clock.boot_id()
    assert abs(run["clock_offset_ns"] - clock.offset_ns()) < 50_000_000
    lockstep = tmp_path / "ls"
    res = run_rig(lockstep, "--set", "flow.mode=oracle", "--duration", "1", "--without", "ground-station")
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert json.loads((lockstep / "config.resolved.json").read_text())["run"]["clock_offset_ns"] == 0

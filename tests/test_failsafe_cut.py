"""Flow cut to the controller mid-landing (lockstep, in-process, oracle flow): the land failsafe touches
down softly from every height, over a still deck and over the default sea state.

The cut is a link window (rig/flow, subscriber controller, drop 1.0 from `start` on) placed at the
instant the same deterministic landing without a cut passes each height. Speeds come from the
recording: the first rig/vehicle/contact carries the velocity relative to the deck.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rig.experiments.common import experiment_config
from rig.record.analysis import height_series, messages, stamp_s
from rig.supervise.supervisor import Supervisor

HEIGHTS = (3.0, 2.0, 1.2, 0.6, 0.3)  # (m)
DECKS = {"still": "[]", "sea": f"[{{amplitude=0.1, frequency_hz=0.3, phase={-math.pi / 2}}}]"}  # the default
SAFE = 0.5  # (m/s) relative touchdown speed


def sets(deck: str, cut_at: float | None) -> list[str]:
    out = ["flow.mode=oracle", "vehicle.initial_position=[0.0, 0.0, -3.2]", f"deck.vertical={DECKS[deck]}",
           "scenario.land_at=5.0", "scenario.stop_after_touchdown=0.2", "run.duration=60"]
    if cut_at is not None:
        out.append(f'links=[{{topic="rig/flow", subscriber="controller", drop=1.0, start={cut_at}}}]')
    return out


def run(tmp: Path, deck: str, cut_at: float | None) -> Path:
    cfg = experiment_config(sets(deck, cut_at), [], "lockstep")
    assert Supervisor(cfg, tmp, in_process=True).run() == 0
    return tmp / "rig.mcap"


def first_contact(mcap: Path) -> tuple[float, float]:
    c = next(c for c in messages(mcap, "rig/vehicle/contact") if c.in_contact)
    return stamp_s(c), c.relative_velocity.z


_uncut: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def uncut_heights(tmp_path_factory: pytest.TempPathFactory, deck: str) -> tuple[np.ndarray, np.ndarray]:
    if deck not in _uncut:
        mcap = run(tmp_path_factory.mktemp(f"uncut-{deck}"), deck, None)
        h = height_series(messages(mcap, "rig/vehicle/odom"), messages(mcap, "rig/deck/odom"))
        _uncut[deck] = (h.t, h.values[:, 0])
    return _uncut[deck]


@pytest.mark.parametrize("height", HEIGHTS)
@pytest.mark.parametrize("deck", list(DECKS))
def test_flow_cut_mid_landing_touches_down_softly(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path,
                                                  deck: str, height: float) -> None:
    t, h = uncut_heights(tmp_path_factory, deck)
    cut_at = float(t[np.argmax((t > 5.0) & (h < height))])  # the uncut landing passes `height` here
    assert cut_at > 5.0
    mcap = run(tmp_path, deck, round(cut_at, 3))
    t_td, v_rel = first_contact(mcap)
    assert 0.0 < v_rel <= SAFE, (deck, height, v_rel)
    phases = [(stamp_s(s), s.phase) for s in messages(mcap, "rig/controller/status")]
    flying = [p for ts, p in phases if cut_at + 0.5 < ts < t_td - 0.1]
    assert flying and set(flying) == {"failsafe"}  # landed on the failsafe, not on the flow
    hs = height_series(messages(mcap, "rig/vehicle/odom"), messages(mcap, "rig/deck/odom"))
    after = hs.values[hs.t >= cut_at, 0]
    assert after.max() < height + 0.2 + 0.05  # never climbs away (0.2: the deck's travel)


@pytest.mark.parametrize("deck", list(DECKS))
def test_without_flow_and_without_the_contact_the_vehicle_stays_on_the_deck(
        tmp_path_factory: pytest.TempPathFactory, tmp_path: Path, deck: str) -> None:
    """The flow cut at 0.6 m and the contact never reaching the controller (a dropped link; a flight
    controller's land detector that never reports): the failsafe lands and stays on the deck. Its
    velocity estimate integrates the IMU, whose sample after the touchdown carries the impact; a point
    sample missed it, the estimate went on descending at the touchdown speed, and the failsafe's
    velocity loop climbed away at that speed (0.6 m above the deck 17 s later, still climbing)."""
    t, h = uncut_heights(tmp_path_factory, deck)
    cut_at = round(float(t[np.argmax((t > 5.0) & (h < 0.6))]), 3)
    links = (f'links=[{{topic="rig/flow", subscriber="controller", drop=1.0, start={cut_at}}}, '
             '{topic="rig/vehicle/contact", subscriber="controller", drop=1.0}]')
    cfg = experiment_config([*sets(deck, None)[:-1], "run.duration=40", links], [], "lockstep")
    assert Supervisor(cfg, tmp_path / "cut", in_process=True).run() == 0
    mcap = tmp_path / "cut" / "rig.mcap"
    t_td, v_rel = first_contact(mcap)
    assert 0.0 < v_rel <= SAFE and t_td < 30.0, (t_td, v_rel)
    hs = height_series(messages(mcap, "rig/vehicle/odom"), messages(mcap, "rig/deck/odom"))
    after = hs.values[hs.t > t_td, 0]
    assert hs.t[-1] - t_td > 10.0
    # Without flow the failsafe cannot follow the deck: it may float while the deck falls away below it.
    assert after.max() < 0.05 + 0.2 + 0.02, after.max()  # gear height + the deck's travel
    assert after[-1] == pytest.approx(0.05, abs=1e-6)  # on the deck at the end
    assert {s.phase for s in messages(mcap, "rig/controller/status") if stamp_s(s) > t_td} == {"failsafe"}

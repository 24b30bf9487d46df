"""The paper's closed forms checked on recorded runs, for parameter sets other than the paper's.

Landing (Theorem 4.1, eq 29): h decays at alpha = omega* + Delta_z / (m k) and w_z stays positive;
zeta = h exp(hdot / k) decays at exactly alpha on average (eqs 30-31). Hover (Theorem 3.1, eq 11):
d converges to d0 exp(-Delta_z / k_I) and the velocity relative to the deck to zero.
Runs are lockstep, in-process, oracle flow; both plant models.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from rig.experiments import fig1, hover
from rig.experiments.common import experiment_config
from rig.supervise.supervisor import Supervisor

RATE = 960  # Hz: the loop delay (about 1 ms) puts the delay-limited height 2 k tau / pi below 8 mm


def landing_sets(model: str, mass: float, k: float, dz: float, omega: float, deck: str) -> list[str]:
    return [f"vehicle.model={model}", f"vehicle.mass={mass}", f"vehicle.disturbance=[0.0, 0.0, {dz}]",
            "vehicle.initial_position=[0.0, 0.0, -3.0]", "vehicle.gear_height=0.008",
            f"vehicle.odom_rate_hz={RATE}", f"vehicle.imu_rate_hz={RATE}", f"deck.vertical={deck}",
            f"deck.rate_hz={RATE}", "flow.mode=oracle", f"flow.rate_hz={RATE}", "flow.noise=0.0",
            f"controller.rate_hz={RATE}", f"controller.landing.k={k}", f"controller.landing.omega_star={omega}",
            f"controller.landing.disturbance_bound={abs(dz)}", "controller.landing.final_height=0.0",
            "controller.limits.max_thrust=30", "vehicle.thrust_max=32",
            "scenario.land_at=0", "scenario.stop_after_touchdown=0.2", "run.duration=30"]


LANDINGS = [
    # model, m, k, Delta_z, omega*, deck (multi-tone or single)
    ("translational", 1.2, 8.0, 0.5, 0.4,
     "[{amplitude=0.05, frequency_hz=0.2}, {amplitude=0.03, frequency_hz=0.5, phase=1.0}]"),
    ("rigid", 0.6, 12.0, -0.4, 0.6, f"[{{amplitude=0.1, frequency_hz=0.3, phase={-math.pi / 2}}}]"),
    ("rigid", 1.5, 6.0, 0.8, 0.35, "[{amplitude=0.04, frequency_hz=0.25}, {amplitude=0.02, frequency_hz=0.6}]"),
]


@pytest.mark.parametrize("model, mass, k, dz, omega, deck", LANDINGS)
def test_landing_decays_at_alpha(tmp_path: Path, model: str, mass: float, k: float, dz: float, omega: float,
                                 deck: str) -> None:
    cfg = experiment_config(landing_sets(model, mass, k, dz, omega, deck), [], "lockstep")
    assert Supervisor(cfg, tmp_path, in_process=True).run() == 0
    res = fig1.analyse(tmp_path, cfg, fit_heights=(0.3, 0.015))
    alpha = omega + dz / (mass * k)  # eq 29
    assert res["alpha_predicted"] == pytest.approx(alpha)
    assert abs(res["decay_rate_measured"] - alpha) / alpha < 0.02, res
    assert abs(res["zeta_decay_rate"] - alpha) / alpha < 0.005, res  # eq 31
    assert res["min_wz_after_0_5s"] > 0.0
    assert res["touchdown_s"] is not None


HOVERS = [
    ("rigid", 1.1, 3.0, 2.0, [-0.3, 0.2, -0.4]),
    ("translational", 0.7, 2.5, 1.0, [0.1, -0.2, 0.2]),
    ("translational", 0.85, 3.0, 1.5, [0.0, 0.0, 0.6]),
]


@pytest.mark.parametrize("model, mass, kp, ki, dist", HOVERS)
def test_hover_converges_to_d_inf(tmp_path: Path, model: str, mass: float, kp: float, ki: float,
                                  dist: list[float]) -> None:
    sets = [*hover.BASE, f"vehicle.model={model}", f"vehicle.mass={mass}", f"controller.hover.kp={kp}",
            f"controller.hover.ki={ki}", f"vehicle.disturbance={dist}", "run.duration=90"]
    cfg = experiment_config(sets, [], "lockstep")
    assert Supervisor(cfg, tmp_path, in_process=True).run() == 0
    res = hover.analyse(tmp_path, cfg)
    d_inf = res["d0"] * math.exp(-dist[2] / ki)  # eq 11
    assert res["d_inf_predicted"] == pytest.approx(d_inf)
    assert abs(res["d_end_measured"] - d_inf) / d_inf < 0.01, res
    assert res["horizontal_speed_end"] < 1e-3, res

"""fig1: the paper's simulation of vertical landing with controller (25) (Section V, Fig 1).

m = 0.85 kg, k = 10, Delta_z = -0.9 N, z_G = 0.1 sin(2 pi 0.3 t), omega* = 0.5 1/s, translational
model (eq 27), oracle flow. Eq 29 predicts that h decays exponentially at
alpha = omega* + Delta_z / (m k) (the deck term averages out), and that w_z stays positive.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from protocol.topics import DECK_ODOM, FLOW, VEHICLE_CONTACT, VEHICLE_ODOM
from rig.experiments.common import pyplot, run_simple
from rig.presets import FIG1_CONTROLLER, as_sets
from rig.record.analysis import fit_decay_rate, height_series, messages, stamp_s

BASE = [
    "vehicle.model=translational", "vehicle.mass=0.85", "vehicle.disturbance=[0.0, 0.0, -0.9]",
    "vehicle.initial_position=[0.0, 0.0, -10.0]", "vehicle.gear_height=0.02",
    "vehicle.odom_rate_hz=480", "vehicle.imu_rate_hz=480",
    f"deck.vertical=[{{amplitude=0.1, frequency_hz=0.3, phase={-math.pi / 2}}}]", "deck.rate_hz=480",
    "flow.mode=oracle", "flow.rate_hz=480", "flow.noise=0.0",
    "controller.rate_hz=480", *as_sets(FIG1_CONTROLLER),
    "scenario.land_at=0", "scenario.stop_after_touchdown=0.5", "run.duration=40",
    "scenario.fit_heights=[0.03, 0.3]",
]
# (m) window of the decay fit: low enough that the hddot/k term of eq 29 is negligible (the local rate
# is about alpha (1 + alpha h / k)), above the height where the 480 Hz loop's 2 ms delay destabilises
# it (h* = 2 k tau / pi = 0.013 m, docs/theory.md) and above the 0.02 m touchdown height.
FIT_HEIGHTS = (0.3, 0.03)


def analyse(out: Path, cfg: dict[str, Any], fit_heights: tuple[float, float] = FIT_HEIGHTS) -> dict[str, Any]:
    rec = out / "rig.mcap"
    vehicle, deck = messages(rec, VEHICLE_ODOM), messages(rec, DECK_ODOM)
    flow = messages(rec, FLOW)
    h = height_series(vehicle, deck)
    t, hv = h.t, h.values[:, 0]
    lc = cfg["controller"]["landing"]
    alpha = lc["omega_star"] + cfg["vehicle"]["disturbance"][2] / (cfg["vehicle"]["mass"] * lc["k"])
    sel = (hv <= fit_heights[0]) & (hv >= fit_heights[1])
    rate = fit_decay_rate(t[sel], hv[sel])
    # Eq 30-31: zeta = h exp(hdot / k) decays with alpha(t) exactly, at every height.
    deck_t = np.array([stamp_s(d) for d in deck])
    hdot = np.interp(t, deck_t, [d.twist.twist.linear.z for d in deck]) - \
        np.array([o.twist.twist.linear.z for o in vehicle])
    zeta_rate = fit_decay_rate(t[sel], hv[sel] * np.exp(hdot[sel] / lc["k"]))
    contact = [c for c in messages(rec, VEHICLE_CONTACT) if c.in_contact]
    t_touch = stamp_s(contact[0]) if contact else float("inf")
    tf = np.array([stamp_s(f) for f in flow])
    wz = np.array([f.w.z for f in flow])
    airborne = (tf > 0.5) & (tf < t_touch)
    summary = {
        "alpha_predicted": alpha, "decay_rate_measured": rate,
        "decay_rate_error": (rate - alpha) / alpha,
        "zeta_decay_rate": zeta_rate,
        "fit_window_s": [float(t[sel][0]), float(t[sel][-1])] if sel.any() else None,
        "fit_heights_m": list(fit_heights),
        "min_wz_after_0_5s": float(wz[airborne].min()) if airborne.any() else None,
        "touchdown_s": t_touch if contact else None,
        "h0": float(hv[0]), "samples": len(t),
    }
    plot(out / "fig1.png", t, hv, tf, wz, float(hv[0]), lc["omega_star"], alpha)
    return summary


def plot(path: Path, t: np.ndarray, h: np.ndarray, tf: np.ndarray, wz: np.ndarray, h0: float,
         omega: float, alpha: float) -> None:
    plt = pyplot()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    a1.plot(t, h, label="h = z_G - z")
    a1.plot(t, h0 * np.exp(-omega * t), "r--", label=f"desired h0 exp(-omega* t), omega* = {omega}")
    a1.plot(t, h0 * np.exp(-alpha * t), "k:", label=f"eq 29: h0 exp(-alpha t), alpha = {alpha:.3f}")
    a1.set_ylabel("height h (m)")
    a1.legend(fontsize=8)
    a1.set_title("Vertical landing with controller (25) (paper Fig 1)")
    a2.plot(tf, wz, label="w_z")
    a2.axhline(omega, color="r", ls="--", label="omega*")
    a2.set_ylabel("w_z (1/s)")
    a2.set_xlabel("time (s)")
    a2.set_ylim(-0.1, max(1.0, omega * 2))
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    return run_simple("fig1", __doc__ or "", argv, BASE, analyse, lambda r: (
        f"decay rate {r['decay_rate_measured']:.4f} 1/s vs alpha {r['alpha_predicted']:.4f} "
        f"({100 * r['decay_rate_error']:+.2f}%), min w_z after 0.5 s {r['min_wz_after_0_5s']:.4f}"))

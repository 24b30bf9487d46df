"""wind-gust without Zenoh: the gust shapes, the plant's external force, and Theorem 3.1 through the real
controller and plant classes (the force held after the 1-cosine rise is a constant Delta)."""

from __future__ import annotations

import itertools
import math
import statistics

import pytest

from services.controller.config import ControllerConfig
from services.controller.controller import Controller
from services.vehicle_plant.disturbance import Disturbance, DisturbanceParams
from services.vehicle_plant.dynamics import Plant
from services.vehicle_plant.params import PlantParams
from services.wind_gust.gust import Gust, GustParams, one_minus_cosine

# ---- gust shapes --------------------------------------------------------------------------------


def test_one_minus_cosine_rises_then_holds() -> None:
    gust = Gust(GustParams(force=(0.4, -0.2, 0.3), start=2.0, rise_time=1.5))
    assert gust.at(0.0) == gust.at(2.0) == (0.0, 0.0, 0.0)
    half = gust.at(2.75)  # half-way through the rise: (1 - cos(pi / 2)) / 2 = 1/2
    assert half == pytest.approx((0.2, -0.1, 0.15))
    rise = [gust.at(2.0 + 1.5 * k / 20)[0] for k in range(21)]
    assert all(b > a for a, b in itertools.pairwise(rise))  # monotone
    assert rise[1] < 0.01 * 0.4  # smooth start: zero slope at start
    for t in (3.5, 4.0, 100.0):
        assert gust.at(t) == (0.4, -0.2, 0.3)  # held: a constant Delta afterwards
    assert gust.turbulence(50.0) == (0.0, 0.0, 0.0)


def test_one_minus_cosine_shape() -> None:
    assert one_minus_cosine(1.0, 1.0, 2.0) == 0.0
    assert one_minus_cosine(1.5, 1.0, 2.0) == pytest.approx((1.0 - math.cos(math.pi / 4)) / 2)
    assert one_minus_cosine(3.0, 1.0, 2.0) == 1.0


DRYDEN = GustParams(mode="dryden", force=(0.0, 0.0, 0.0), start=0.0, intensity=0.3, length_scale=5.0,
                    airspeed=5.0, rate_hz=50.0, seed=3)


def test_dryden_is_deterministic_for_a_seed_and_step() -> None:
    times = [k * 0.013 for k in range(2000)]  # off the 50 Hz grid: interpolated
    a = [Gust(DRYDEN).at(t) for t in times[:5]]
    g1, g2 = Gust(DRYDEN), Gust(DRYDEN)
    forward = [g1.at(t) for t in times]
    backward = [g2.at(t) for t in reversed(times)][::-1]  # query order does not matter
    assert forward == backward
    assert forward[:5] == a
    other = Gust(GustParams(**{**DRYDEN.__dict__, "seed": 4}))
    assert [other.at(t) for t in times] != forward
    finer = Gust(GustParams(**{**DRYDEN.__dict__, "rate_hz": 100.0}))
    assert [finer.at(t) for t in times] != forward


def test_dryden_variance_matches_intensity() -> None:
    gust = Gust(DRYDEN)
    samples = [gust.at(k / 50.0) for k in range(100_000)]  # 2000 s = 2000 time constants L / V
    for axis in range(3):
        values = [s[axis] for s in samples]
        # About 1000 independent stretches of 2 tau: the sample std is within ~2.2 % (1 sigma) of sigma.
        assert statistics.pstdev(values) == pytest.approx(0.3, rel=0.08), axis
        assert abs(statistics.fmean(values)) < 0.05
    # The Dryden correlations (tau = L / V = 1 s = 50 samples): longitudinal (x) exp(-s / tau), lateral
    # and vertical (y, z) exp(-s / tau) (1 - s / (2 tau)). Seen over seeds 3-5: within 0.03 of them.
    lag_tau = [_autocorrelation([s[axis] for s in samples], 50) for axis in range(3)]
    lag_2tau = [_autocorrelation([s[axis] for s in samples], 100) for axis in range(3)]
    assert lag_tau == pytest.approx([math.exp(-1.0), 0.5 * math.exp(-1.0), 0.5 * math.exp(-1.0)], abs=0.06)
    assert lag_2tau == pytest.approx([math.exp(-2.0), 0.0, 0.0], abs=0.06)


def _autocorrelation(values: list[float], lag: int) -> float:
    m = statistics.fmean(values)
    c = [v - m for v in values]
    n = len(c) - lag
    return sum(c[i] * c[i + lag] for i in range(n)) / n / statistics.fmean(v * v for v in c)


def test_dryden_adds_to_the_mean_gust_from_start() -> None:
    p = GustParams(mode="dryden", force=(1.0, 0.0, 0.0), start=5.0, rise_time=1.0, intensity=0.2)
    gust = Gust(p)
    assert gust.at(4.9) == (0.0, 0.0, 0.0)
    late = [gust.at(10.0 + k * 0.02)[0] for k in range(5000)]
    assert statistics.fmean(late) == pytest.approx(1.0, abs=0.1)
    assert statistics.pstdev(late) > 0.1


def test_bad_params_are_refused() -> None:
    with pytest.raises(ValueError):
        GustParams(mode="sine")  # type: ignore[arg-type]  # (the point: a mode outside the Literal)
    with pytest.raises(ValueError):
        GustParams(rise_time=0.0)
    with pytest.raises(ValueError):
        GustParams(intensity=-1.0)


# ---- the plant's external force -------------------------------------------------------------------


def _fly(plant: Plant, external: tuple[float, float, float] | None, steps: int = 300) -> list[object]:
    out: list[object] = []
    for k in range(steps):
        t = k / 100.0
        if k % 7 == 0:
            plant.set_command((0.3 * math.sin(t), -0.2, 8.5 + 0.5 * math.cos(2 * t)), 0.1 * t, t)
        if external is not None and k % 2 == 0:
            plant.set_external_force(*external, t=t)
        out.append((plant.advance_to(t), plant.specific_force_body()))
    return out


@pytest.mark.parametrize("model", ["rigid", "translational"])
@pytest.mark.parametrize("gusty", [False, True])
def test_zero_external_force_changes_nothing(model: str, gusty: bool) -> None:
    def plant() -> Plant:
        dist = Disturbance(DisturbanceParams(disturbance=(0.1, 0.0, -0.3), gust_std=0.2 if gusty else 0.0, seed=5))
        return Plant(PlantParams(model=model), dist, initial_position=(0.0, 0.0, -2.0))

    assert _fly(plant(), (0.0, 0.0, 0.0)) == _fly(plant(), None)  # bit-identical


@pytest.mark.parametrize("model", ["rigid", "translational"])
def test_a_held_external_force_is_a_constant_disturbance(model: str) -> None:
    force = (0.3, -0.2, 0.4)
    with_delta = Plant(PlantParams(model=model), Disturbance.constant(force), initial_position=(0.0, 0.0, -2.0))
    external = Plant(PlantParams(model=model), initial_position=(0.0, 0.0, -2.0))
    external.set_external_force(*force)
    assert external.external_force == force
    assert _fly(external, None) == _fly(with_delta, None)


def test_the_external_force_applies_from_its_time_and_adds_to_delta() -> None:
    m = 0.85
    plant = Plant(PlantParams(model="translational", mass=m), Disturbance.constant((0.0, 0.2, 0.0)))
    reference = Plant(PlantParams(model="translational", mass=m), Disturbance.constant((0.0, 0.2, 0.0)))
    plant.set_external_force(0.5, 0.0, 0.0, t=1.0)  # hold thrust m g: only Delta accelerates the vehicle
    assert plant.state == reference.advance_to(1.0)
    s = plant.advance_to(3.0)
    assert s.position[0] == pytest.approx(0.5 * (0.5 / m) * 2.0**2, rel=1e-9)  # from t = 1 on
    assert s.position[1] == pytest.approx(0.5 * (0.2 / m) * 3.0**2, rel=1e-9)  # Delta kept
    plant.set_external_force(0.0, 0.0, 0.0)
    assert plant.external_force == (0.0, 0.0, 0.0)
    v = plant.state.velocity[0]
    assert plant.advance_to(4.0).velocity[0] == pytest.approx(v, abs=1e-12)  # removed


# ---- Theorem 3.1 through the controller and the plant ----------------------------------------------
#
# The rig's hover law is eq 8 as it stands: controller.hover.kp and .ki are k_P (N s) and k_I (N) of
# eq 8 unscaled (ControllerConfig.kp/ki -> HoverPI(kp, ki), u = kP w + kI I + m g e3, I the trapezoid
# of w over the flow stamps). With w = v / d (eq 7, NED, eta = e3, d = h = z_G - z) and a static deck:
#   vertical: int w_z = -ln(d / d_before), and at rest kI I_z = Delta_z, so a force step dF_z held after
#             d had settled at d_before gives d_inf = d_before exp(-dF_z / kI)   (eq 11 from d_before);
#   lateral:  at constant d, int w_x = (x - x_before) / d, and kI I_x = Delta_x at rest, so the hover
#             point moves by d dF_x / kI (downwind).
# The plant already has a constant Delta (0.1, 0, 0.2) N, so d_before = 2 exp(-0.2 / kI) and the gust is
# the change on top of it.

BASE_DELTA = (0.1, 0.0, 0.2)
GUST_START = 15.0
RATE = 240  # Hz: the plant's IMU rate; flow every 8th tick (30 Hz), controller every 16th (15 Hz)


def _hover(force: tuple[float, float, float], model: str) -> tuple[Controller, list[tuple[float, ...]]]:
    ctl = Controller(ControllerConfig(land_at=None))  # the schema's defaults; hover only
    plant = Plant(PlantParams(model=model), Disturbance.constant(BASE_DELTA), initial_position=(0.0, 0.0, -2.0))
    plant.set_deck(0.0, 0.0, 0.0)
    gust = Gust(GustParams(force=force, start=GUST_START, rise_time=1.0))
    track: list[tuple[float, ...]] = []
    for i in range(int(45.0 * RATE) + 1):
        t = i / RATE
        s = plant.advance_to(t)
        if i % 5 == 0:  # the gust at 48 Hz, held in between as the node's messages are
            plant.set_external_force(*gust.at(t))
        ctl.on_imu(t, t, plant.specific_force_body(), s.quaternion)
        if i % 8 == 0:
            h = -s.position[2]
            ctl.on_flow(t, (s.velocity[0] / h, s.velocity[1] / h, s.velocity[2] / h))  # oracle flow, eq 7
        if i % 16 == 0:
            out = ctl.step(t)
            plant.set_command(out.u, out.yaw)
        track.append((t, *s.position))
    return ctl, track


def _mean_position(track: list[tuple[float, ...]], t0: float, t1: float) -> tuple[float, float, float]:
    window = [p for p in track if t0 <= p[0] < t1]
    return (statistics.fmean(p[1] for p in window), statistics.fmean(p[2] for p in window),
            statistics.fmean(p[3] for p in window))


@pytest.mark.parametrize("model", ["rigid", "translational"])
@pytest.mark.parametrize("force", [(0.0, 0.0, 0.3), (0.0, 0.0, -0.4), (0.5, 0.0, 0.0), (0.0, -0.4, 0.0)])
def test_a_held_gust_shifts_the_hover_as_theorem_3_1_predicts(force: tuple[float, float, float],
                                                               model: str) -> None:
    ctl, track = _hover(force, model)
    assert str(ctl.phase) == "hover"
    ki = ctl.hover_law.ki
    assert ki == ControllerConfig().ki == 1.5
    x0, y0, z0 = _mean_position(track, GUST_START - 5.0, GUST_START)
    x1, y1, z1 = _mean_position(track, 40.0, 45.0)  # 24 s after the rise: the transient (about 0.9 1/s) is gone
    d_before, d_inf = -z0, -z1
    assert d_before == pytest.approx(2.0 * math.exp(-BASE_DELTA[2] / ki), rel=1e-3)
    fx, fy, fz = force
    predicted = (d_before * fx / ki, d_before * fy / ki, d_before * math.exp(-fz / ki) - d_before)
    measured = (x1 - x0, y1 - y0, d_inf - d_before)
    # Seen: 1e-4 to 5e-4 of the shift off, both models (the trapezoid of eq 8's integral at the controller's
    # 15 Hz over a ~1 s transient, error ~ (dt w)^2 / 12 = 4e-4). 0.5 % of the shift still fails a gain
    # off by a factor, a missing or mis-signed force, or the shift measured from d0 instead of d_before.
    for axis in range(3):
        assert measured[axis] == pytest.approx(predicted[axis], rel=5e-3, abs=1e-4), (axis, measured, predicted)
    assert max(abs(p) for p in predicted) > 0.3

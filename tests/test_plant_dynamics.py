"""vehicle-plant logic: eqs 1-5, attitude loop, contact, disturbance and IMU."""

from __future__ import annotations

import math
import statistics

import pytest

from protocol.frames import quaternion_to_rotation, thrust_to_attitude
from services.vehicle_plant.contact import first_crossing
from services.vehicle_plant.disturbance import Disturbance, DisturbanceParams
from services.vehicle_plant.dynamics import Plant
from services.vehicle_plant.imu import Imu, ImuParams
from services.vehicle_plant.params import MIN_STEP_HZ, PlantParams, limit_thrust_vector

M, G = 0.85, 9.81
MG = M * G


def _norm(v: tuple[float, ...]) -> float:
    return math.sqrt(sum(c * c for c in v))


def _sub(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(x - y for x, y in zip(a, b, strict=True))


# ---- equilibrium, free fall, closed forms ---------------------------------------------------


@pytest.mark.parametrize("model", ["rigid", "translational"])
def test_hover_equilibrium_with_disturbance(model: str) -> None:
    delta = (0.3, -0.2, -0.9)
    u = (delta[0], delta[1], MG + delta[2])  # m v' = -u + m g e3 + Delta = 0
    _, q_d = thrust_to_attitude(u, 0.4)
    plant = Plant(PlantParams(model=model), Disturbance.constant(delta), (1.0, 2.0, -3.0),
                  initial_quaternion=q_d)  # fmt: skip
    plant.set_command(u, 0.4, 0.0)
    s = plant.advance_to(10.0)
    assert _norm(_sub(s.position, (1.0, 2.0, -3.0))) < 1e-9
    assert _norm(s.velocity) < 1e-9
    assert _norm(s.omega) < 1e-9
    # The accelerometer reads R^T (-g e3): thrust and Delta together balance gravity.
    r = quaternion_to_rotation(s.quaternion)
    f = plant.specific_force_body()
    assert f == pytest.approx(tuple(-G * r[2][j] for j in range(3)), abs=1e-9)


@pytest.mark.parametrize("model", ["rigid", "translational"])
def test_free_fall_without_hold(model: str) -> None:
    plant = Plant(
        PlantParams(model=model, hold_until_first_command=False), None, (0, 0, -100.0), (1.0, 0, -2.0)
    )
    s = plant.advance_to(2.5)
    assert s.time == 2.5
    assert s.position == pytest.approx((2.5, 0.0, -100.0 - 5.0 + 0.5 * G * 2.5**2), abs=1e-10)
    assert s.velocity == pytest.approx((1.0, 0.0, -2.0 + G * 2.5), abs=1e-10)
    assert plant.specific_force_body() == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_hold_until_first_command_hovers() -> None:
    plant = Plant(PlantParams(), None, (0, 0, -5.0))
    s = plant.advance_to(3.0)
    assert not plant.has_command
    assert s.position == pytest.approx((0, 0, -5.0), abs=1e-12)
    assert plant.command.thrust == pytest.approx(MG)
    assert plant.specific_force_body() == pytest.approx((0.0, 0.0, -G), abs=1e-12)  # level hover


def test_translational_matches_closed_form_constant_u() -> None:
    delta = (0.1, 0.05, -0.9)
    u = (0.8, -0.6, 7.0)
    plant = Plant(
        PlantParams(model="translational"), Disturbance.constant(delta), (1, 2, -3), (0.5, -0.5, 0.2)
    )
    plant.set_command(u, 0.0, 0.0)
    t = 3.21234  # not a multiple of the step: the last step is partial
    s = plant.advance_to(t)
    a = tuple((-u[i] + (G * M if i == 2 else 0.0) + delta[i]) / M for i in range(3))  # eq 5
    expected_p = tuple(
        p0 + v0 * t + 0.5 * ai * t * t for p0, v0, ai in zip((1, 2, -3), (0.5, -0.5, 0.2), a, strict=True)
    )
    expected_v = tuple(v0 + ai * t for v0, ai in zip((0.5, -0.5, 0.2), a, strict=True))
    assert s.time == t
    assert s.position == pytest.approx(expected_p, abs=1e-11)
    assert s.velocity == pytest.approx(expected_v, abs=1e-11)
    # The attitude follows R_d instantly.
    assert s.quaternion == pytest.approx(thrust_to_attitude(u, 0.0)[1], abs=1e-15)


def test_set_command_integrates_to_its_time_first() -> None:
    a = Plant(PlantParams(model="translational"), None, (0, 0, -10.0))
    b = Plant(PlantParams(model="translational"), None, (0, 0, -10.0))
    a.set_command((0.0, 0.0, 5.0), 0.0, 0.7)
    a.advance_to(1.5)
    b.advance_to(0.7)
    b.set_command((0.0, 0.0, 5.0), 0.0)
    b.advance_to(1.5)
    assert a.state.position == pytest.approx(b.state.position, abs=1e-14)
    # Ballistic check of the composite: hover until 0.7 s, then a = g - 5/m for 0.8 s.
    assert a.state.position[2] == pytest.approx(-10.0 + 0.5 * (G - 5.0 / M) * 0.8**2, abs=1e-10)
    with pytest.raises(ValueError):
        a.advance_to(1.0)


def test_params_refuse_slow_step_and_unstable_gain() -> None:
    with pytest.raises(ValueError):
        PlantParams(step_hz=MIN_STEP_HZ / 2)
    with pytest.raises(ValueError):
        PlantParams(step_hz=240.0, attitude_wn=600.0)
    PlantParams(step_hz=MIN_STEP_HZ)


def test_thrust_limits_and_tilt() -> None:
    p = PlantParams(thrust_max=12.0, max_tilt_deg=30.0)
    ux, uy, uz = limit_thrust_vector((10.0, 0.0, 8.0), p)  # 51 deg tilt: horizontal cut, vertical kept
    assert math.atan2(math.hypot(ux, uy), uz) == pytest.approx(math.radians(30.0))
    assert uz == pytest.approx(8.0)
    u = limit_thrust_vector((0.0, 0.0, 30.0), p)
    assert u == pytest.approx((0.0, 0.0, 12.0))
    assert limit_thrust_vector((1.0, 1.0, -3.0), p) == (0.0, 0.0, 0.0)
    plant = Plant(p, None, (0, 0, -5.0))
    cmd = plant.set_command((10.0, 0.0, 8.0), 0.0)
    assert cmd.thrust == pytest.approx(_norm(cmd.u))
    assert cmd.requested == (10.0, 0.0, 8.0)


# ---- rigid body ---------------------------------------------------------------------------


def test_rigid_converges_to_translational_as_gain_grows() -> None:
    u = (0.9, -0.5, MG)
    tr = Plant(PlantParams(model="translational"), None, (0, 0, -10.0))
    tr.set_command(u, 0.2, 0.0)
    ref = tr.advance_to(2.0)
    a_h = math.hypot(u[0], u[1]) / M
    errors = []
    for wn in (10.0, 40.0, 160.0):
        plant = Plant(PlantParams(attitude_wn=wn, attitude_zeta=1.0), None, (0, 0, -10.0))
        plant.set_command(u, 0.2, 0.0)
        plant.advance_to(1.9)
        v0 = plant.state.velocity
        s = plant.advance_to(2.0)
        # After the attitude transient the tilt gives the commanded horizontal acceleration -u/m.
        acc = tuple((b - a) / 0.1 for a, b in zip(v0, s.velocity, strict=True))
        assert acc[0] == pytest.approx(-u[0] / M, rel=1e-3)
        assert acc[1] == pytest.approx(-u[1] / M, rel=1e-3)
        # The second-order loop lags by 2 zeta / wn: that is the velocity deficit left behind.
        dv = math.hypot(s.velocity[0] - ref.velocity[0], s.velocity[1] - ref.velocity[1])
        assert dv == pytest.approx(a_h * 2.0 / wn, rel=0.1)
        errors.append(_norm(_sub(s.position, ref.position)))
    assert 3.5 < errors[0] / errors[1] < 4.5
    assert 3.5 < errors[1] / errors[2] < 4.5


def test_quaternion_norm_stays_one() -> None:
    plant = Plant(
        PlantParams(), Disturbance(DisturbanceParams(gust_std=(0.2, 0.2, 0.2), seed=3)), (0, 0, -10.0)
    )
    worst = 0.0
    for k in range(40):
        plant.set_command((3.0 * math.sin(k), 2.0 * math.cos(1.3 * k), MG), 0.5 * k, 0.05 * k)
        q = plant.advance_to(0.05 * k + 0.05).quaternion
        worst = max(worst, abs(_norm(q) - 1.0))
    assert worst < 1e-14
    assert _norm(plant.state.omega) > 0.0


def test_torque_free_rotation_conserves_energy_and_momentum() -> None:
    inertia = (0.009, 0.012, 0.017)
    params = PlantParams(inertia=inertia, attitude_wn=0.0)  # no loop: Gamma = 0 in eq 4
    q0 = (0.1, -0.2, 0.3, 0.9)
    plant = Plant(params, None, (0, 0, -10.0), initial_quaternion=q0, initial_omega=(0.4, -1.5, 2.0))

    def invariants() -> tuple[float, tuple[float, ...]]:
        s = plant.state
        w = s.omega
        energy = 0.5 * sum(i * c * c for i, c in zip(inertia, w, strict=True))
        r = quaternion_to_rotation(s.quaternion)
        hb = [i * c for i, c in zip(inertia, w, strict=True)]
        return energy, tuple(sum(r[i][j] * hb[j] for j in range(3)) for i in range(3))

    e0, h0 = invariants()
    assert _norm(_sub(plant.advance_to(3.0).omega, (0.4, -1.5, 2.0))) > 1.0  # it does tumble
    plant.advance_to(10.0)
    e1, h1 = invariants()
    assert abs(e1 - e0) / e0 < 1e-9
    assert _norm(_sub(h1, h0)) / _norm(h0) < 1e-9


def test_rk4_convergence_order() -> None:
    def run(hz: float) -> tuple[float, ...]:
        params = PlantParams(step_hz=hz, attitude_wn=30.0, attitude_zeta=0.5)
        plant = Plant(params, Disturbance.constant((0.2, 0.0, -0.5)), (0, 0, -10.0),
                      initial_quaternion=(0.2, -0.1, 0.0, 1.0), initial_omega=(1.0, -2.0, 0.5))  # fmt: skip
        plant.set_command((1.5, -1.0, MG), 0.3, 0.0)
        s = plant.advance_to(0.5)
        return (*s.position, *s.velocity, *s.quaternion, *s.omega)

    ref = run(32000.0)
    e1 = _norm(_sub(run(500.0), ref))
    e2 = _norm(_sub(run(1000.0), ref))
    e3 = _norm(_sub(run(2000.0), ref))
    assert 12.0 < e1 / e2 < 20.0
    assert 12.0 < e2 / e3 < 20.0


def test_default_step_is_within_a_micrometre_of_the_converged_solution() -> None:
    """The default step (240 Hz, the IMU's rate) against 32 kHz: a tumbling start under the attitude
    loop, a disturbance and a new thrust vector every 1/15 s for 2.7 s. The IMU's noise is orders above."""
    def run(hz: float | None) -> tuple[float, ...]:
        params = PlantParams() if hz is None else PlantParams(step_hz=hz)
        plant = Plant(params, Disturbance.constant((0.2, 0.0, -0.5)), (0, 0, -10.0),
                      initial_quaternion=(0.2, -0.1, 0.0, 1.0), initial_omega=(1.0, -2.0, 0.5))  # fmt: skip
        for k in range(40):
            plant.set_command((1.5 * math.sin(k / 3), -math.cos(k / 5), MG + 0.5 * math.sin(k / 2)), 0.3, 0.0)
            s = plant.advance_to((k + 1) / 15)
        return (*s.position, *s.velocity, *s.quaternion, *s.omega)

    ref, got = run(32000.0), run(None)
    assert PlantParams().step_hz == 240.0
    assert max(abs(a - b) for a, b in zip(got[0:3], ref[0:3], strict=True)) < 1e-6  # m
    assert max(abs(a - b) for a, b in zip(got[3:6], ref[3:6], strict=True)) < 1e-6  # m/s
    assert max(abs(a - b) for a, b in zip(got[10:13], ref[10:13], strict=True)) < 1e-5  # rad/s
    assert max(abs(a - b) for a, b in zip(got, ref, strict=True)) > 0.0  # (a different step, not the same one)


def test_torque_limit_slows_attitude() -> None:
    u = (2.0, 0.0, MG)
    fast = Plant(PlantParams(), None, (0, 0, -10.0))
    slow = Plant(PlantParams(torque_max=(0.005, 0.005, 0.005)), None, (0, 0, -10.0))
    for p in (fast, slow):
        p.set_command(u, 0.0, 0.0)
        p.advance_to(0.1)
    tilt = [2.0 * math.asin(math.hypot(p.state.quaternion[0], p.state.quaternion[1])) for p in (fast, slow)]
    assert tilt[1] < 0.5 * tilt[0]


# ---- contact ----------------------------------------------------------------------------------


def test_first_crossing_of_hermite_gap() -> None:
    # g(s) = s - 0.25 written as a Hermite cubic: root at 0.25.
    assert first_crossing(-0.25, 1.0, 0.75, 1.0) == pytest.approx(0.25, abs=1e-10)
    assert first_crossing(0.0, 1.0, 1.0, 1.0) == 0.0


@pytest.mark.parametrize("hz", [240.0, 500.0, 1000.0])
def test_no_tunnelling_at_10_m_s(hz: float) -> None:
    z0, v0, gear = -1.0, 10.0, 0.05
    plant = Plant(PlantParams(step_hz=hz, hold_until_first_command=False, gear_height=gear), None,
                  (0, 0, z0), (0, 0, v0))  # fmt: skip
    plant.set_deck(0.0, 0.0, 0.0)
    s = plant.advance_to(5.0)  # one call, far beyond touchdown
    assert plant.in_contact
    assert s.position[2] == pytest.approx(-gear, abs=1e-12)
    assert s.velocity == (0.0, 0.0, 0.0)
    (ev,) = plant.pop_contact_events()
    # Free fall from z0 at v0 down to z = -gear.
    d = -gear - z0
    v_hit = math.sqrt(v0 * v0 + 2.0 * G * d)
    t_hit = (v_hit - v0) / G
    assert ev.kind == "touchdown" and ev.in_contact
    assert ev.time == pytest.approx(t_hit, abs=1e-9)
    assert ev.relative_velocity == pytest.approx((0.0, 0.0, v_hit), abs=1e-8)
    assert ev.height == pytest.approx(gear, abs=1e-12)
    assert plant.pop_contact_events() == []


def test_contact_against_moving_deck_and_carried() -> None:
    gear = 0.05
    events = []
    params = PlantParams(model="translational", gear_height=gear)
    plant = Plant(params, None, (0.0, 0.0, -2.0), (0.0, 0.0, 1.0), on_contact=events.append)
    # Hover thrust held: the vehicle keeps descending at 1 m/s; the deck rises at 0.5 m/s and slides in x.
    plant.set_deck(0.0, 0.0, -0.5, x=0.0, vx=0.3)
    plant.advance_to(3.0)
    t_c = (2.0 - gear) / 1.5
    (ev,) = events
    assert ev.time == pytest.approx(t_c, abs=1e-9)
    assert ev.relative_velocity == pytest.approx((-0.3, 0.0, 1.5), abs=1e-9)
    assert ev.position[2] == pytest.approx(-2.0 + t_c, abs=1e-9)
    s = plant.state
    deck_z = -0.5 * 3.0
    assert deck_z - s.position[2] == pytest.approx(gear, abs=1e-12)
    assert s.velocity == (0.3, 0.0, -0.5)
    assert s.position[0] == pytest.approx(0.3 * (3.0 - t_c), abs=1e-9)


def test_the_imu_sample_after_a_touchdown_carries_the_impact() -> None:
    """Integrated at 240 Hz, the accelerometer gives the velocity change through a touchdown on a
    rising, sliding deck: the impact is in the sample after it (a point sample would miss the 1.5 m/s)."""
    params = PlantParams(model="translational", gear_height=0.05)
    plant = Plant(params, None, (0.0, 0.0, -2.0), (0.0, 0.0, 1.0))
    plant.set_deck(0.0, 0.0, -0.5, x=0.0, vx=0.3)
    v, dt = [0.0, 0.0, 1.0], 1.0 / 240
    n = 0
    for k in range(1, 721):
        plant.advance_to(k * dt)
        sf = plant.sampled_specific_force(dt)  # level: body FRD = world NED
        n += abs(sf[2] + G) > 1.0
        v = [v[0] + sf[0] * dt, v[1] + sf[1] * dt, v[2] + (sf[2] + G) * dt]
    assert plant.in_contact and n == 1  # one sample holds the impact: 1.5 m/s in 1/240 s
    assert v == pytest.approx(list(plant.state.velocity), abs=1e-9)  # (0.3, 0, -0.5): the deck's
    assert plant.sampled_specific_force(dt) == plant.specific_force_body() == (0.0, 0.0, -G)


def test_liftoff_when_net_force_is_upward() -> None:
    plant = Plant(PlantParams(), None, (0.0, 0.0, -0.05))
    plant.set_deck(0.0, 0.0, 0.0)
    plant.advance_to(1.0)  # resting on the deck at hover thrust: no net force, stays
    assert plant.in_contact
    plant.set_command((0.0, 0.0, 0.9 * MG), 0.0, 1.0)
    plant.advance_to(2.0)
    assert plant.in_contact
    plant.set_command((0.0, 0.0, 1.2 * MG), 0.0, 2.0)
    s = plant.advance_to(3.0)
    assert not plant.in_contact
    kinds = [e.kind for e in plant.contact_events]
    assert kinds == ["touchdown", "liftoff"]
    assert plant.contact_events[1].time == pytest.approx(2.0, abs=1e-3)
    assert s.position[2] == pytest.approx(-0.05 - 0.5 * 0.2 * G * 1.0**2, abs=1e-3)


# ---- disturbance ----------------------------------------------------------------------------


def test_disturbance_constant_and_drift() -> None:
    d = Disturbance(DisturbanceParams(disturbance=(0.0, 0.1, -0.9), disturbance_drift=(0.0, 0.0, 0.01)))
    assert not d.is_constant
    assert d.at(10.0) == pytest.approx((0.0, 0.1, -0.8))
    assert d.max_abs_z(100.0) == pytest.approx(0.9)
    assert d.max_abs_z(200.0) == pytest.approx(1.1)
    assert Disturbance.constant((1.0, 2.0, 3.0)).is_constant


def test_gust_statistics_determinism_and_bound() -> None:
    params = DisturbanceParams(
        gust_std=(0.0, 0.0, 0.3), gust_tau=0.5, gust_sample_period=0.01, seed=7
    )
    d = Disturbance(params)
    times = [0.01 * k for k in range(200_000)]
    z = [d.at(t)[2] for t in times]
    # Correlated samples: about T / (2 tau) independent ones.
    n_eff = 2000.0 / (2.0 * 0.5)
    assert abs(statistics.fmean(z)) < 5.0 * 0.3 / math.sqrt(n_eff)
    assert statistics.pstdev(z) == pytest.approx(0.3, rel=5.0 / math.sqrt(2.0 * n_eff))
    # Lag-tau autocorrelation of a first-order process is exp(-1).
    lag = 50
    zm = statistics.fmean(z)
    c0 = sum((a - zm) ** 2 for a in z)
    c1 = sum((a - zm) * (b - zm) for a, b in zip(z[:-lag], z[lag:], strict=True))
    assert c1 / c0 == pytest.approx(math.exp(-1.0), abs=0.1)
    assert d.at(12.345)[:2] == (0.0, 0.0)
    # Same seed, queried in another order: same values. Another seed: different.
    d2 = Disturbance(params)
    assert d2.at(1234.567) == d.at(1234.567)
    assert d2.at(3.0) == d.at(3.0)
    assert Disturbance(DisturbanceParams(gust_std=(0.0, 0.0, 0.3), seed=8)).at(3.0) != d.at(3.0)
    # max_abs_z is the exact maximum of the realisation (piecewise linear between samples).
    dense = max(abs(d.at(0.001 * k)[2]) for k in range(20_001))
    assert d.max_abs_z(20.0) == pytest.approx(dense, abs=1e-12)


def test_plant_with_gusts_is_deterministic() -> None:
    def run() -> tuple[float, ...]:
        dist = Disturbance(DisturbanceParams(disturbance=(0, 0, -0.9), gust_std=(0.3, 0.3, 0.3), seed=11))
        plant = Plant(PlantParams(), dist, (0, 0, -5.0))
        plant.set_command((0.0, 0.0, MG), 0.0, 0.0)
        return plant.advance_to(2.0).position

    a, b = run(), run()
    assert a == b
    assert abs(a[0]) > 1e-6  # the gust did push it


# ---- IMU ----------------------------------------------------------------------------------


def test_imu_bias_and_noise_statistics() -> None:
    params = ImuParams(
        gyro_bias=(0.01, -0.02, 0.0),
        accel_bias=(0.0, 0.3, 0.0),
        gyro_noise=(0.005, 0.005, 0.01),
        accel_noise=(0.05, 0.1, 0.2),
        seed=5,
    )
    imu = Imu(params)
    n = 20_000
    omega, force = (0.1, 0.2, -0.3), (0.0, 0.0, -G)
    samples = [imu.sample(omega, force) for _ in range(n)]
    for axis in range(3):
        for values, truth, bias, std in (
            (
                [s.gyro[axis] for s in samples],
                omega[axis],
                params.gyro_bias[axis],
                params.gyro_noise[axis],
            ),
            (
                [s.accel[axis] for s in samples],
                force[axis],
                params.accel_bias[axis],
                params.accel_noise[axis],
            ),
        ):
            assert statistics.fmean(values) == pytest.approx(truth + bias, abs=5.0 * std / math.sqrt(n))
            assert statistics.stdev(values) == pytest.approx(std, rel=5.0 / math.sqrt(2.0 * n))


def test_imu_determinism_per_seed() -> None:
    def seq(seed: int) -> list:
        imu = Imu(ImuParams(gyro_noise=(0.01,) * 3, accel_noise=(0.1,) * 3, seed=seed))
        return [imu.sample((0, 0, 0), (0, 0, -G)) for _ in range(5)]

    assert seq(1) == seq(1)
    assert seq(1) != seq(2)
    noiseless = Imu(ImuParams(accel_bias=(0.0, 0.3, 0.0))).sample((0.1, 0, 0), (0, 0, -G))
    assert noiseless.gyro == (0.1, 0.0, 0.0) and noiseless.accel == (0.0, 0.3, -G)


def test_a_plant_started_late_starts_at_that_time_with_its_initial_state() -> None:
    # A restarted plant service is built at the run's current scenario time: it must not first
    # integrate the whole run from t = 0 (with no command it would fall and report a touchdown).
    from rig.config import defaults
    from services.vehicle_plant.node import plant_from_config

    cfg = defaults()
    plant = plant_from_config(cfg, 42.5)
    assert plant.time == pytest.approx(42.5)
    assert plant.state.position == pytest.approx(tuple(cfg["vehicle"]["initial_position"]))

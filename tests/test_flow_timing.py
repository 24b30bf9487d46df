"""Vision flow estimator under irregular frame timing (a busy machine delays frames, a late camera
exposes two almost at once) and in the final approach near the deck, on rendered images."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from protocol import messages as m
from protocol.frames import rotation_to_quaternion
from protocol.stamps import to_time
from services.camera_renderer.node import extrapolate_pose, odom_acceleration
from services.camera_renderer.render import Renderer
from services.camera_renderer.trajectory import Trajectory, euler_to_matrix
from services.flow_estimator.estimator import FlowStatus, VisionFlowEstimator
from services.flow_estimator.imu import quat_to_matrix, so3_exp
from services.flow_estimator.vision_node import attitude_at


@dataclass(frozen=True)
class LinearDescent(Trajectory):
    """h(t) = h0 - speed t: the final approach's constant descent rate (w_z = speed / h grows)."""

    speed: float = 0.15

    def height(self, t: float) -> float:
        return self.h0 - self.speed * t


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(seed=1)


def frame(renderer: Renderer, tr: Trajectory, t: float, index: int) -> np.ndarray:
    return renderer.render(tr.position(t), tr.quaternion(t), tr.deck(t), frame_index=index)


def test_a_repeated_or_too_close_frame_is_not_measured_and_the_older_frame_stays_the_reference(
        renderer: Renderer) -> None:
    """Two frames 0.9 ms apart gave w_z = 6.8 1/s in a real-time run (noise / dt). Here: stamps
    repeated and 1 ms apart are dropped; the next frame is measured over the whole interval since the
    last measured one and matches the truth of that interval."""
    tr = Trajectory(h0=1.0, wz=0.3, v_xy=(0.1, -0.05))
    est = VisionFlowEstimator(renderer.intrinsics())
    assert est.process(frame(renderer, tr, 0.0, 0), 0.0) is None
    assert est.process(frame(renderer, tr, 0.0, 1), 0.0) is None  # same stamp
    assert est.process(frame(renderer, tr, 0.001, 2), 0.001) is None  # 1 ms later
    assert est.dropped == 2
    res = est.process(frame(renderer, tr, 1 / 30, 3), 1 / 30)
    assert res is not None and res.status == FlowStatus.OK
    assert res.stamp_prev == 0.0 and res.dt == pytest.approx(1 / 30)
    assert np.allclose(res.w, tr.w_interval(0.0, 1 / 30), atol=0.01)
    assert est.process(frame(renderer, tr, 0.02, 4), 0.02) is None  # older than the last measured
    assert est.dropped == 3


def test_a_long_frame_gap_is_degraded_with_its_quality_scaled(renderer: Renderer) -> None:
    """A 0.3 s gap (frames delayed by a busy machine) during a slow descent: tracked (w matches the
    interval's truth) but flagged DEGRADED, quality scaled by bridge_dt / dt = 1/3."""
    tr = Trajectory(h0=1.0, wz=0.2, v_xy=(0.05, 0.0))
    est = VisionFlowEstimator(renderer.intrinsics())
    ts = [0.0, 1 / 30, 2 / 30]
    for i, t in enumerate(ts):
        res = est.process(frame(renderer, tr, t, i), t)
    assert res is not None and res.status == FlowStatus.OK
    q_regular = res.quality
    t_late = ts[-1] + 0.3
    res = est.process(frame(renderer, tr, t_late, 9), t_late)
    assert res is not None and res.status == FlowStatus.DEGRADED and "gap" in res.reason
    assert np.allclose(res.w, tr.w_interval(ts[-1], t_late), atol=0.01)
    assert res.quality == pytest.approx(q_regular / 3.0, rel=0.15)


def test_flow_beyond_the_plausible_motion_per_interval_fails(renderer: Renderer) -> None:
    """|w| dt bounds the relative motion T / h between two frames: with max_motion = 0.05 a pair
    whose true |w| dt is 0.1 is refused as implausible, and accepted with the default 0.35."""
    tr = Trajectory(h0=1.0, wz=3.0)  # w_z dt = 0.1 at 30 Hz
    imgs = [frame(renderer, tr, i / 30, i) for i in range(3)]
    results = {}
    for bound in (0.05, 0.35):
        est = VisionFlowEstimator(renderer.intrinsics(), max_motion=bound)
        for i, img in enumerate(imgs):  # the third pair is predicted from the second's estimate
            results[bound] = est.process(img, i / 30)
    strict, default = results[0.05], results[0.35]
    assert strict is not None and strict.status == FlowStatus.FAILED and strict.reason == "implausible flow"
    assert default is not None and default.status == FlowStatus.OK
    assert default.w[2] == pytest.approx(3.0, rel=0.02)


@pytest.mark.parametrize("rock", [0.0, 0.05])
def test_final_approach_tracks_from_0_3_m_down_to_0_07_m(renderer: Renderer, rock: float) -> None:
    """The final approach's 0.15 m/s descent from 0.3 m (w_z = 0.5 1/s) down to 0.07 m (2.1 1/s), also
    rocking at 0.05 rad, 2 Hz (the gyro derotates): every estimate OK and within 3 % of the truth."""
    tr = LinearDescent(h0=0.3, speed=0.15, v_xy=(0.02, -0.01), roll_amp=rock, pitch_amp=rock, att_freq=2.0)
    est = VisionFlowEstimator(renderer.intrinsics())
    n = round((0.3 - 0.07) / 0.15 * 30) + 1
    checked = 0
    for f in tr.frames(n):
        res = est.process(renderer.render(f.position, f.quaternion, f.deck, f.index), f.t, f.gyro, f.quaternion)
        if res is None:
            continue
        assert f.w_true is not None
        assert res.status == FlowStatus.OK, (f.h, res.reason)
        assert abs(res.w[2] - f.w_true[2]) < 0.03 * f.w_true[2], f.h
        assert np.abs(res.w[:2] - f.w_true[:2]).max() < 0.03 * f.w_true[2], f.h
        checked += 1
    assert checked == n - 1 and f.h == pytest.approx(0.07)


def test_attitude_past_the_newest_imu_sample_is_carried_forward_with_its_rate() -> None:
    """A late IMU message (busy machine): the frame's attitude is the newest sample's, rotated by its
    body rate over the gap (eq 3: R(t + dt) = R Exp(omega dt)), up to 0.1 s, then held."""
    r0 = euler_to_matrix(0.1, -0.05, 0.3)
    q0 = rotation_to_quaternion(tuple(tuple(float(v) for v in row) for row in r0))
    rate = (0.8, -0.5, 0.3)
    imu = [(0.0, rate, q0)]
    for dt in (0.02, 0.1):
        q = attitude_at(imu, dt)
        assert q is not None
        assert np.allclose(quat_to_matrix(q), r0 @ so3_exp(np.array(rate) * dt), atol=1e-12)
    assert np.allclose(quat_to_matrix(attitude_at(imu, 0.5)), r0 @ so3_exp(np.array(rate) * 0.1), atol=1e-12)
    # Between two samples: the slerp, at the samples themselves exactly them.
    q1 = rotation_to_quaternion(tuple(tuple(float(v) for v in row) for row in r0 @ so3_exp(np.array(rate) * 0.01)))
    imu.append((0.01, rate, q1))
    assert np.allclose(quat_to_matrix(attitude_at(imu, 0.005)), r0 @ so3_exp(np.array(rate) * 0.005), atol=1e-9)
    assert attitude_at([], 0.0) is None


def _odom(t: float, p: tuple[float, float, float], v: tuple[float, float, float]) -> m.Odometry:
    return m.Odometry(header=m.Header(stamp=to_time(round(t * 1e9)), frame_id="world"), child_frame_id="body",
                      pose=m.PoseWithCovariance(pose=m.Pose(position=m.Point(x=p[0], y=p[1], z=p[2]),
                                                            orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))),
                      twist=m.TwistWithCovariance(twist=m.Twist(linear=m.Vector3(x=v[0], y=v[1], z=v[2]))))


def test_camera_pose_past_a_late_odometry_follows_the_held_thrust() -> None:
    """The plant stalled 0.4 s on a busy machine: it integrates that time with the thrust it holds
    (constant acceleration). The camera extrapolates the newest odometry to second order with the
    acceleration of the last two, so the pose it renders 0.4 s on is the plant's, to rounding."""
    a = (0.1, -0.05, -0.4)  # braking a descent (NED: up is -z)
    v0 = (0.02, 0.01, 0.25)

    def state(t: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return (tuple(v0[i] * t + 0.5 * a[i] * t * t for i in range(3)), tuple(v0[i] + a[i] * t for i in range(3)))

    prev, last = _odom(1.0, *state(1.0)), _odom(1.0 + 1 / 120, *state(1.0 + 1 / 120))  # type: ignore[arg-type]
    acc = odom_acceleration(prev, last)
    assert np.allclose(acc, a, atol=1e-9)
    t_last = 1.0 + 1 / 120
    pos, _ = extrapolate_pose(last, 0.4, acc)
    assert np.allclose(pos, state(t_last + 0.4)[0], atol=1e-9)
    first_order, _ = extrapolate_pose(last, 0.4)
    assert np.abs(np.subtract(first_order, state(t_last + 0.4)[0])).max() > 0.03  # 0.5 |a_z| 0.4^2 = 3.2 cm
    assert odom_acceleration(last, prev) == (0.0, 0.0, 0.0)  # out of order: no acceleration

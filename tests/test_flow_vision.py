"""Vision flow estimator: exact plane model, derotation, tilt, gyro integration, failures, end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.frames import rotation_to_quaternion
from services.camera_renderer.render import Renderer
from services.camera_renderer.texture import random_board
from services.camera_renderer.trajectory import Trajectory, euler_to_matrix, truth_w
from services.flow_estimator.camera import CameraModel
from services.flow_estimator.estimator import FlowStatus, VisionFlowEstimator
from services.flow_estimator.fit import robust_fit
from services.flow_estimator.flow_model import (
    derotate,
    inverse_depth_scale,
    linear_system,
    tau_from_w,
    w_from_tau,
)
from services.flow_estimator.grid import aperture_grid
from services.flow_estimator.imu import GyroBuffer, so3_exp

CAM = CameraModel.from_fov(320, 240, 30.0)
E3 = np.array([0.0, 0.0, 1.0])


def _q(r: np.ndarray) -> tuple[float, float, float, float]:
    return rotation_to_quaternion(tuple(tuple(float(v) for v in row) for row in r))


def _two_views(
    r_wb1: np.ndarray, r_wb2: np.ndarray, c1: np.ndarray, c2: np.ndarray, z_deck: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact normalised projections in both views of the deck points seen at the grid of view 1.

    Returns (x1, x2, R21, n_c1)."""
    r_bc = CAM.r_body_camera
    r_wc1, r_wc2 = r_wb1 @ r_bc, r_wb2 @ r_bc
    x1 = CAM.normalise(aperture_grid(CAM))
    rays = np.column_stack([x1, np.ones(len(x1))]) @ r_wc1.T
    lam = (z_deck - c1[2]) / rays[:, 2]
    pts = c1 + rays * lam[:, None]  # on the deck
    pc2 = (pts - c2) @ r_wc2
    x2 = pc2[:, :2] / pc2[:, 2:3]
    return x1, x2, r_wc2.T @ r_wc1, r_wc1.T @ E3


@pytest.mark.parametrize(
    ("att1", "att2", "dr"),
    [
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.02, -0.01, 0.03)),  # level, translation only
        ((0.15, -0.1, 0.4), (0.17, -0.08, 0.45), (0.03, 0.02, -0.02)),  # tilted, rotating, climbing
        ((-0.17, 0.17, -1.0), (-0.12, 0.12, -0.9), (-0.05, 0.04, 0.01)),
    ],
)
def test_plane_model_exact(att1, att2, dr) -> None:
    """Projected points satisfy (M1), (M2) exactly and the fit returns T / h1 to rounding."""
    r1, r2 = euler_to_matrix(*att1), euler_to_matrix(*att2)
    h1 = 1.3
    c1 = np.array([0.2, -0.4, -h1])
    c2 = c1 + np.array(dr)
    x1, x2, r21, n_c1 = _two_views(r1, r2, c1, c2)
    x2d = derotate(x2, r21)
    s = inverse_depth_scale(x1, n_c1)
    t_true = (r1 @ CAM.r_body_camera).T @ np.array(dr) / h1
    a, b = linear_system(x1, x2d, s)
    assert np.abs(np.einsum("nkj,j->nk", a, t_true) - b).max() < 1e-12
    fit = robust_fit(x1, x2d, s, 0.5 / CAM.fx, np.random.default_rng(0))
    assert fit.ok and fit.n_inliers == len(x1)
    assert np.allclose(fit.t, t_true, atol=1e-12, rtol=1e-9)
    # w of eq 6 over the interval: the exact discrete definition (D1), (D2).
    dt = 1.0 / 30.0
    w = w_from_tau((r1 @ CAM.r_body_camera) @ fit.t, dt)
    assert np.allclose(w, truth_w(h1, c1[2] * -1 - dr[2], np.array(dr[:2]), dt), rtol=1e-9, atol=1e-12)


def test_tilted_camera_depth_varies_and_stays_exact() -> None:
    r1 = euler_to_matrix(0.17, 0.17, 0.0)  # 10 deg roll and pitch: h / Z varies over the image
    c1 = np.array([0.0, 0.0, -0.8])
    c2 = c1 + np.array([0.01, 0.02, 0.015])
    x1, x2, r21, n_c1 = _two_views(r1, r1, c1, c2)
    s = inverse_depth_scale(x1, n_c1)
    assert s.max() - s.min() > 0.1  # h/Z clearly not constant
    fit = robust_fit(x1, derotate(x2, r21), s, 0.5 / CAM.fx, np.random.default_rng(0))
    t_true = (r1 @ CAM.r_body_camera).T @ (c2 - c1) / 0.8
    assert np.allclose(fit.t, t_true, atol=1e-12)


def test_pure_rotation_gives_zero_translation() -> None:
    r1 = euler_to_matrix(0.05, -0.02, 0.3)
    r2 = r1 @ so3_exp(np.array([0.05, -0.06, 0.07]))  # ~0.1 rad, 3 rad/s over a frame
    c = np.array([0.3, 0.1, -1.5])
    x1, x2, r21, n_c1 = _two_views(r1, r2, c, c)
    x2d = derotate(x2, r21)
    assert np.abs(x2d - x1).max() < 1e-12  # derotation removes all the flow
    assert np.abs(x2 - x1).max() * CAM.fx > 20.0  # while the raw flow is tens of pixels
    fit = robust_fit(x1, x2d, inverse_depth_scale(x1, n_c1), 0.5 / CAM.fx, np.random.default_rng(0))
    assert np.abs(fit.t).max() < 1e-12


def test_fit_rejects_outliers() -> None:
    r1 = euler_to_matrix(0.1, 0.0, 0.0)
    c1 = np.array([0.0, 0.0, -1.0])
    x1, x2, r21, n_c1 = _two_views(r1, r1, c1, c1 + np.array([0.02, 0.0, 0.01]))
    rng = np.random.default_rng(1)
    x2 = x2 + rng.normal(0.0, 0.05 / CAM.fx, x2.shape)
    bad = rng.choice(len(x1), 60, replace=False)  # 30 % gross outliers
    x2[bad] += rng.uniform(-20, 20, (60, 2)) / CAM.fx
    s = inverse_depth_scale(x1, n_c1)
    fit = robust_fit(x1, derotate(x2, r21), s, 0.5 / CAM.fx, np.random.default_rng(0))
    t_true = (r1 @ CAM.r_body_camera).T @ np.array([0.02, 0.0, 0.01])
    assert fit.n_inliers >= 140 and not fit.inliers[bad].any()
    assert np.abs(fit.t - t_true).max() < 2e-5


def test_discrete_vertical_flow_is_exact_for_constant_w() -> None:
    """h2 / h1 = exp(-w_z dt): the estimator's conversion is exact, not first order."""
    w = np.array([0.7, -0.4, 1.5])
    dt = 1.0 / 15.0
    tau = tau_from_w(w, dt)
    assert tau[2] == pytest.approx(1.0 - math.exp(-1.5 * dt))
    assert np.allclose(w_from_tau(tau, dt), w, rtol=1e-12)
    tr = Trajectory(h0=2.0, wz=1.5, v_xy=(0.0, 0.0))
    assert tr.w_interval(0.0, dt)[2] == pytest.approx(1.5, rel=1e-12)


def test_gyro_integration() -> None:
    # Constant rate: exact.
    om = np.array([0.4, -1.2, 0.9])
    gb = GyroBuffer()
    gb.add([(k / 200.0, *om) for k in range(20)])
    assert np.allclose(gb.delta_rotation(0.013, 0.061), so3_exp(om * 0.048), atol=1e-12)
    # Coning at 2 rad/s, 400 Hz samples, frame end past the last sample.
    tr = Trajectory(roll_amp=0.17, pitch_amp=0.17, att_freq=1.8, yaw_rate=0.5)
    gb = GyroBuffer()
    prev = None
    worst = 0.0
    for fr in tr.frames(20, imu_rate=400.0):
        gb.add(fr.gyro)
        if prev is not None:
            d = gb.delta_rotation(prev.t, fr.t)
            truth = tr.rotation(prev.t).T @ tr.rotation(fr.t)
            worst = max(worst, float(np.linalg.norm(d - truth)))
            gb.discard_before(fr.t)
        prev = fr
    assert worst < 1e-6


def test_aperture_grid() -> None:
    g = aperture_grid(CAM, 210, 30.0, 9.0)
    assert g.shape == (210, 2)
    xn = CAM.normalise(g)
    assert np.hypot(xn[:, 0], xn[:, 1]).max() <= math.tan(math.radians(15.0)) + 1e-9
    assert g[:, 0].min() >= 9 and g[:, 0].max() <= 310 and g[:, 1].min() >= 9 and g[:, 1].max() <= 230


# -- images -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(texture=random_board(seed=4, size_px=2048, metres_per_pixel=0.001, max_square_px=512))


def _run(renderer: Renderer, traj: Trajectory, n: int, **kw) -> tuple[np.ndarray, list]:
    est = VisionFlowEstimator(renderer.intrinsics(), **kw)
    errs, results = [], []
    for fr in traj.frames(n, 30.0, 400.0):
        res = est.process(renderer.render(fr.position, fr.quaternion, fr.deck, fr.index), fr.t, fr.gyro, fr.quaternion)
        if res is None:
            assert fr.index == 0
            continue
        results.append(res)
        errs.append(res.w - fr.w_true)
    return np.array(errs), results


def test_end_to_end_combined_motion(renderer: Renderer) -> None:
    traj = Trajectory(
        h0=1.5, wz=0.3, v_xy=(0.6, -0.3), roll_amp=0.17, pitch_amp=0.17, att_freq=1.8, yaw_rate=0.5,
        deck_amp=(0.2, 0.1, 0.1), deck_freq=0.3,
    )  # fmt: skip
    err, results = _run(renderer, traj, 25)
    assert all(r.status == FlowStatus.OK for r in results)
    rmse = np.sqrt(np.mean(err**2, axis=0))
    assert rmse[0] < 0.002 and rmse[1] < 0.002 and rmse[2] < 0.003, rmse
    assert abs(err[:, 2].mean()) < 0.015 * 0.3
    r = results[-1]
    assert r.rotation_source == "gyro" and r.n_grid == 210 and r.n_inliers > 150
    assert r.flow.shape == (210, 2) and np.isfinite(r.flow[r.tracked]).all()
    assert np.allclose(r.w_body, traj.rotation(r.stamp).T @ r.w, atol=1e-9)  # body FRD at the stamp
    f = r.message_fields()
    assert f["status"] == 0 and f["n_points"] == r.n_inliers and f["source"] == "vision"


def test_end_to_end_without_gyro_uses_attitudes(renderer: Renderer) -> None:
    traj = Trajectory(h0=0.8, v_xy=(0.3, 0.2), roll_amp=0.1, pitch_amp=0.1, att_freq=1.0)
    est = VisionFlowEstimator(renderer.intrinsics())
    for fr in traj.frames(6):
        res = est.process(renderer.render(fr.position, fr.quaternion, fr.deck, fr.index), fr.t, None, fr.quaternion)
        if res is not None:
            assert res.rotation_source == "attitude" and res.status == FlowStatus.OK
            assert np.abs(res.w - fr.w_true).max() < 0.01


def test_large_flow_is_tracked(renderer: Renderer) -> None:
    """60 px per frame of lateral flow plus fast rotation: tracking holds."""
    fx = renderer.intrinsics().fx
    v = 60.0 * 30.0 / fx  # at h = 1 m
    traj = Trajectory(h0=1.0, v_xy=(v, 0.0), yaw_rate=1.0, roll_amp=0.1, pitch_amp=0.1, att_freq=1.5)
    err, results = _run(renderer, traj, 8)
    assert all(r.valid for r in results)
    assert np.nanmedian(np.linalg.norm(results[-1].flow_derotated, axis=1)) > 55.0  # translational part
    assert np.abs(err).max() < 0.03 * 2.0  # 3 % of |w| = 2 1/s


def test_blank_image_fails(renderer: Renderer) -> None:
    est = VisionFlowEstimator(renderer.intrinsics())
    rng = np.random.default_rng(0)
    blank = (128 + rng.normal(0, 1.0, (240, 320))).astype(np.uint8)
    assert est.process(blank, 0.0) is None
    res = est.process(blank, 1 / 30)
    assert res is not None and res.status == FlowStatus.FAILED and "blank" in res.reason
    assert not np.isfinite(res.w).any() and res.quality == 0.0


def test_unrelated_images_fail(renderer: Renderer) -> None:
    est = VisionFlowEstimator(renderer.intrinsics())
    rng = np.random.default_rng(2)
    statuses = []
    for i in range(8):
        pos = (rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.5, 2.5))
        img = renderer.render(pos, _q(euler_to_matrix(*rng.uniform(-0.2, 0.2, 3))), (0.0, 0.0, 0.0), i)
        res = est.process(img, i / 30)
        if res is not None:
            statuses.append(res.status)
    for i in range(4):  # and pure noise
        res = est.process(rng.integers(0, 256, (240, 320)).astype(np.uint8), (10 + i) / 30)
        assert res is not None
        statuses.append(res.status)
    assert statuses and all(s == FlowStatus.FAILED for s in statuses)


def test_stamps_and_inputs(renderer: Renderer) -> None:
    est = VisionFlowEstimator(renderer.camera_info())  # CameraInfo-like dict accepted
    img = renderer.render((0.0, 0.0, -1.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 0)
    assert est.process(img, 1.0) is None
    assert est.process(img, 1.0) is None and est.dropped == 1  # a repeated stamp is not measured
    res = est.process(np.dstack([img] * 3), 1.0 + 1 / 30)  # colour converted
    assert res is not None and res.status == FlowStatus.OK and np.abs(res.w).max() < 0.01
    assert res.stamp_prev == 1.0 and res.dt == pytest.approx(1 / 30)
    with pytest.raises(ValueError):
        est.process(np.zeros((10, 10), np.uint8), 2.0)

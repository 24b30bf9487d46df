"""Vision estimate of the inertial average optical flow w of eq 6 from camera images and the IMU.

Pipeline per frame pair (Section VI of the paper):

1. a fixed grid of ``n_points`` points in a ``aperture_deg`` cone around the optical axis of the
   older frame (grid.py);
2. prediction of each point in the newer frame from the gyro rotation over the interval and the
   translational flow of the previous estimate (flow_model.predict), used as the initial guess of
   pyramidal Lucas-Kanade (tracking.py), so flows of tens of pixels per frame track; when the
   predicted plane homography is more than a translation (rotation, scale change, tilt), the older
   frame is first warped by it so that the LK windows match (VisionFlowEstimator._track);
3. derotation of the tracked points with the gyro rotation (flow_model.derotate);
4. robust least squares (MSAC, then least squares weighted by the texture strength of each window)
   of the exact plane model (M1), (M2) for t = T / h (fit.py), rotated into
   the world with the attitude and converted to w by (D1), (D2) (flow_model.w_from_tau), so that
   w = (v - v_deck) / h with w_z = -hdot / h (eqs 7, 23);
5. status OK / DEGRADED / FAILED from the number of inliers, the fit residual and image checks.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from protocol.schema_fields import schema_field

from .camera import CameraModel
from .fit import robust_fit
from .flow_model import derotate, inverse_depth_scale, predict, tau_from_w, w_from_tau
from .grid import aperture_grid
from .imu import GyroBuffer, quat_to_matrix
from .tracking import LKParams, LKTracker, image_contrast

__all__ = ["EstimatorConfig", "FlowResult", "FlowStatus", "VisionFlowEstimator"]

_E3 = np.array([0.0, 0.0, 1.0])


def _median(v: np.ndarray) -> float:
    """np.median of a 1-D array without NaN, by partition (a tenth of np.median's cost at N = 210)."""
    n = len(v)
    k = n // 2
    if n % 2:
        return float(np.partition(v, k)[k])
    p = np.partition(v, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2)


class FlowStatus(enum.IntEnum):
    """Same values as rig_msgs/OpticalFlow STATUS_*."""

    OK = 0
    DEGRADED = 1
    FAILED = 2


@dataclass(frozen=True)
class EstimatorConfig:
    """Tuning of :class:`VisionFlowEstimator` (defaults: 210 points, 30 deg, LK 17x17, 4 levels)."""

    n_points: int = schema_field("flow", 210)  # flow.* of the schema (defaults equal the schema's)
    aperture_deg: float = schema_field("flow", 30.0)  # full cone angle around the optical axis
    margin_px: float = 10.0  # grid points stay this far from the border (at least win_size // 2 + 1)
    prewarp: bool = True  # track against the older frame warped by the predicted homography ...
    eig_weight_cap: float | None = 2.0  # weight tracks by texture strength (capped); None: equal weights
    prewarp_min_px: float = 1.0  # ... when it departs from a translation by more than this (pixels)
    lk: LKParams = field(default_factory=LKParams)
    inlier_threshold_px: float = 0.5  # reprojection error bound of an inlier (pixels)
    n_hypotheses: int = 48  # MSAC minimal samples
    min_contrast: float = 3.0  # grey levels (image_contrast); below: blank / uniform image
    min_inliers: int = 20  # absolute floor of inliers for a valid fit
    failed_inlier_fraction: float = 0.3  # inliers / trackable points below this: FAILED
    degraded_inlier_fraction: float = 0.6  # below this: DEGRADED
    failed_residual_px: float = 0.3  # inlier RMS reprojection error above this: FAILED
    degraded_residual_px: float = 0.2  # above this: DEGRADED
    max_dt: float = 0.5  # s; longer gaps: no prediction from the previous estimate
    max_w: float = 20.0  # 1/s; larger |w| is taken as a failed fit
    # Frame timing (a busy machine delays frames, and a late camera can expose two almost at once):
    min_dt: float = 0.01  # s; a closer pair is not measured (w's noise grows as 1/dt): frame dropped
    bridge_dt: float = 0.1  # s; a longer gap: DEGRADED, quality scaled by bridge_dt / dt
    max_motion: float = 0.35  # |w| dt above this (T / h per interval) is taken as a failed fit
    gyro_max_gap: float = 0.05  # s; gyro samples sparser than this: fall back to attitudes
    seed: int = 0  # MSAC sampling (deterministic results)


@dataclass(frozen=True)
class FlowResult:
    """Estimate for the frame pair (stamp_prev, stamp). Arrays are per grid point (N = n_grid).

    Mapping onto rig_msgs/OpticalFlow: w, w_body, n_points = n_inliers, n_tracked = n_grid
    (tracks attempted), quality, residual, status, source = "vision".
    """

    stamp: float  # s, newer frame
    stamp_prev: float  # s, older frame
    status: FlowStatus
    reason: str  # "" when OK, else why DEGRADED / FAILED
    w: np.ndarray  # (3,) 1/s, world NED: (v - v_deck) / h, w_z = -hdot / h (eqs 7, 23)
    w_body: np.ndarray  # (3,) 1/s, the same vector in body FRD at ``stamp``
    t_camera: np.ndarray  # (3,) T / h1 over the interval, camera axes of the older frame
    n_grid: int  # points of the grid (tracks attempted)
    n_tracked: int  # LK converged and the point stayed in the image
    n_inliers: int  # tracks consistent with the plane model (used in the final fit)
    quality: float  # 0..1: inlier fraction of the grid, scaled down by the residual
    residual: float  # 1/s, RMS inlier reprojection error / dt (normalised image units per s)
    residual_px: float  # pixels, RMS inlier reprojection error
    dt: float  # s
    points_prev: np.ndarray  # (N, 2) px, grid in the older frame
    points: np.ndarray  # (N, 2) px, tracked positions in the newer frame (NaN if lost)
    flow: np.ndarray  # (N, 2) px, raw displacement points - points_prev (NaN if lost)
    flow_derotated: np.ndarray  # (N, 2) px, displacement after derotation (translational part)
    tracked: np.ndarray  # (N,) bool
    inliers: np.ndarray  # (N,) bool
    rotation_source: str  # "gyro" or "attitude"

    @property
    def valid(self) -> bool:
        return self.status != FlowStatus.FAILED

    def message_fields(self) -> dict[str, Any]:
        """Field values of rig_msgs/OpticalFlow (without header): ready for a node to publish."""
        return {
            "stamp": self.stamp,
            "stamp_prev": self.stamp_prev,
            "w": tuple(float(v) for v in self.w),
            "w_body": tuple(float(v) for v in self.w_body),
            "n_points": int(self.n_inliers),
            "n_tracked": int(self.n_grid),
            "quality": float(self.quality),
            "residual": float(self.residual),
            "status": int(self.status),
            "source": "vision",
        }


class VisionFlowEstimator:
    """Average optical flow w (eq 6) from a downward camera and the IMU.

    Parameters
    ----------
    intrinsics : a :class:`CameraModel`, a CameraInfo-like mapping (``k``, ``width``, ``height``) or
        any object with fx, fy, cx, cy, width, height (e.g. ``Renderer.intrinsics()``).
    mounting : camera -> body rotation (3x3); default that of ``intrinsics`` if it has one, else
        x_c = body y, y_c = -body x, z_c = body z.
    config : :class:`EstimatorConfig`; keyword overrides of its fields are accepted too, e.g.
        ``VisionFlowEstimator(cam, n_points=150, lk=LKParams(win_size=15))``.

    Call :meth:`process` once per frame, in time order.
    """

    def __init__(
        self,
        intrinsics: Any,
        mounting: np.ndarray | None = None,
        config: EstimatorConfig | None = None,
        **overrides: Any,
    ) -> None:
        cfg = config or EstimatorConfig()
        if overrides:
            cfg = dataclasses.replace(cfg, **overrides)
        self.config = cfg
        self.camera = CameraModel.coerce(intrinsics, mounting)
        self.tracker = LKTracker(cfg.lk)
        self.grid = aperture_grid(
            self.camera, cfg.n_points, cfg.aperture_deg, max(cfg.margin_px, cfg.lk.win_size // 2 + 1.0)
        )
        self._x1 = self.camera.normalise(self.grid)
        self._f = 0.5 * (self.camera.fx + self.camera.fy)
        self._k = self.camera.K
        self._k_inv = np.linalg.inv(self._k)
        self._centre = np.array([self.camera.cx, self.camera.cy, 1.0])
        self._border = cfg.lk.win_size // 2 + 1.0  # LK windows must stay inside the image
        self._gyro = GyroBuffer()
        self._rng = np.random.default_rng(cfg.seed)
        self.dropped = 0  # frames not measured (stamp within min_dt of the previous frame, or older)
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame, the prediction prior and the buffered gyro samples."""
        self._prev_img: np.ndarray | None = None
        self._prev_stamp = 0.0
        self._prev_r_wb = np.eye(3)
        self._prev_contrast = 0.0
        self._w_prior: np.ndarray | None = None
        self._gyro = GyroBuffer()

    # ------------------------------------------------------------------------------------------
    def process(
        self,
        image: np.ndarray,
        stamp: float,
        gyro_samples: Sequence[Sequence[float]] | np.ndarray | None = None,
        attitude_q: Sequence[float] | None = None,
    ) -> FlowResult | None:
        """Process a new frame; returns the estimate for (previous frame, this frame), None at first.

        image : (H, W) uint8 grey (a colour (H, W, 3) image is converted), exposure time ``stamp``.
        gyro_samples : (t, wx, wy, wz) body-frame rates (rad/s) received since the previous call,
            any rate (>= ~50 Hz); they must span the frame interval. Without them (None / empty /
            gaps), the rotation over the interval comes from the two attitudes.
        attitude_q : (x, y, z, w) body -> world attitude at ``stamp`` (IMU orientation); None means
            level (identity).
        """
        img = self._as_grey(image)
        r_wb = np.eye(3) if attitude_q is None else quat_to_matrix(attitude_q)
        self._gyro.add(gyro_samples)
        contrast = image_contrast(img)
        if self._prev_img is None:
            self._store(img, stamp, r_wb, contrast)
            return None
        dt = float(stamp) - self._prev_stamp
        if not dt >= self.config.min_dt:
            # Repeated, out-of-order or too close to the previous frame: not measured (no estimate
            # shares a stamp or divides noise by a tiny dt); the previous frame stays the reference.
            self.dropped += 1
            return None
        result = self._estimate(img, float(stamp), dt, r_wb, contrast)
        self._w_prior = result.w if result.valid else None
        self._gyro.discard_before(float(stamp))
        self._store(img, stamp, r_wb, contrast)
        return result

    # ------------------------------------------------------------------------------------------
    def _estimate(self, img: np.ndarray, stamp: float, dt: float, r_wb2: np.ndarray, contrast: float) -> FlowResult:
        cfg = self.config
        cam = self.camera
        t1 = self._prev_stamp
        if min(contrast, self._prev_contrast) < cfg.min_contrast:
            return self._failed(stamp, t1, dt, r_wb2, "blank or uniform image")

        # Rotation over the interval: gyro (eq 3 integrated) or attitude difference.
        r_wb1 = self._prev_r_wb
        if self._gyro.covers(t1, stamp, cfg.gyro_max_gap):
            d_r = self._gyro.delta_rotation(t1, stamp)
            rot_src = "gyro"
        else:
            d_r = r_wb1.T @ r_wb2
            rot_src = "attitude"
        r_bc = cam.r_body_camera
        r21 = r_bc.T @ d_r.T @ r_bc  # camera 1 -> camera 2
        r_wc1 = r_wb1 @ r_bc
        n_c1 = r_wc1.T @ _E3  # deck normal in camera 1
        s = inverse_depth_scale(self._x1, n_c1)  # h1 / Z1 per point

        # Prediction: rotation from the gyro + translation of the previous estimate.
        t_prior = None
        if self._w_prior is not None and dt <= cfg.max_dt:
            t_prior = r_wc1.T @ tau_from_w(self._w_prior, dt)
        t_pred = np.zeros(3) if t_prior is None else t_prior
        p2_pred = cam.to_pixels(predict(self._x1, s, t_pred, r21))
        p2, ok, min_eig = self._track(img, r21, t_pred, n_c1, p2_pred)
        n_expected = max(int(self._inside(p2_pred, self._border).sum()), 1)
        n_grid = len(self.grid)
        n_tracked = int(ok.sum())

        x2 = cam.normalise(p2)
        x2d = derotate(x2, r21)
        flow = np.where(ok[:, None], p2 - self.grid, np.nan)
        flow_derot = np.where(ok[:, None], (x2d - self._x1) * self._f, np.nan)
        points = np.where(ok[:, None], p2, np.nan)

        def fail(reason: str, inl: np.ndarray | None = None) -> FlowResult:
            return self._failed(
                stamp, t1, dt, r_wb2, reason, points=points, flow=flow, flow_derotated=flow_derot,
                tracked=ok, inliers=inl, n_tracked=n_tracked, rot_src=rot_src,
            )  # fmt: skip

        min_inl = max(cfg.min_inliers, 3)
        if n_tracked < min_inl:
            return fail("too few tracked points")
        idx = np.flatnonzero(ok)
        fit = robust_fit(
            self._x1[idx], x2d[idx], s[idx], cfg.inlier_threshold_px / self._f, self._rng,
            t_prior=t_prior, n_hypotheses=cfg.n_hypotheses, min_inliers=min_inl,
            weights=None if cfg.eig_weight_cap is None else self._weights(min_eig[idx]),
        )  # fmt: skip
        inliers = np.zeros(n_grid, bool)
        inliers[idx[fit.inliers]] = True
        if not fit.ok:
            return fail("too few inliers" if fit.n_inliers < min_inl else "fit failed", inliers)
        residual_px = fit.rms * self._f
        frac = fit.n_inliers / n_expected
        tau_w = r_wc1 @ fit.t  # dr / h1 in the world
        if not tau_w[2] < 0.9:
            return fail("implausible scale change", inliers)
        w = w_from_tau(tau_w, dt)  # (D1), (D2)
        if not np.all(np.isfinite(w)) or float(np.linalg.norm(w)) > min(cfg.max_w, cfg.max_motion / dt):
            return fail("implausible flow", inliers)
        if fit.n_inliers < min_inl or frac < cfg.failed_inlier_fraction:
            return fail("too few inliers", inliers)
        if residual_px > cfg.failed_residual_px:
            return fail("fit residual too large", inliers)
        status, reason = FlowStatus.OK, ""
        if frac < cfg.degraded_inlier_fraction:
            status, reason = FlowStatus.DEGRADED, "few inliers"
        elif residual_px > cfg.degraded_residual_px:
            status, reason = FlowStatus.DEGRADED, "large residual"
        quality = (fit.n_inliers / n_grid) / (1.0 + (residual_px / cfg.degraded_residual_px) ** 2)
        if dt > cfg.bridge_dt:
            # A frame gap longer than the tracker is sure to bridge: the estimate is an average over
            # the gap and what it predicts of now is older; flag it and let its weight fall with dt.
            status, reason = FlowStatus.DEGRADED, f"frame gap {dt * 1e3:.0f} ms"
            quality *= cfg.bridge_dt / dt
        return FlowResult(
            stamp=stamp,
            stamp_prev=t1,
            status=status,
            reason=reason,
            w=w,
            w_body=r_wb2.T @ w,
            t_camera=fit.t.copy(),
            n_grid=n_grid,
            n_tracked=n_tracked,
            n_inliers=fit.n_inliers,
            quality=float(min(max(quality, 0.0), 1.0)),
            residual=float(fit.rms / dt),
            residual_px=float(residual_px),
            dt=dt,
            points_prev=self.grid.astype(float),
            points=points,
            flow=flow,
            flow_derotated=flow_derot,
            tracked=ok,
            inliers=inliers,
            rotation_source=rot_src,
        )

    # ------------------------------------------------------------------------------------------
    def _track(
        self, img: np.ndarray, r21: np.ndarray, t_pred: np.ndarray, n_c1: np.ndarray, p2_pred: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """LK from the older frame to ``img`` starting at the predictions; (p2, ok, min_eig)."""
        cfg = self.config
        cam = self.camera
        assert self._prev_img is not None
        prev, p_src = self._prev_img, self.grid
        if cfg.prewarp:
            # Predicted plane homography H = K R21 (I - t n^T) K^-1 (frame 1 -> frame 2 pixels).
            hmg = self._k @ r21 @ (np.eye(3) - np.outer(t_pred, n_c1)) @ self._k_inv
            hc = hmg @ self._centre
            d = hc[:2] / hc[2] - self._centre[:2]  # translation at the image centre
            x_w = self._apply_h(hmg, self.grid)
            if float(np.max(np.abs(x_w - self.grid - d))) > cfg.prewarp_min_px:
                # Track against the older frame warped by the prediction, so that each LK window
                # sees the local geometry (rotation, scale, tilt) of the newer frame and only a
                # small residual translation is measured. The centre translation is snapped to
                # whole pixels: a pure translation stays an exact pixel copy (no interpolation
                # phase bias; below prewarp_min_px no warp at all, for the same reason).
                snap = np.eye(3)
                snap[:2, 2] = np.round(d) - d
                prev = cv2.warpPerspective(
                    self._prev_img, snap @ hmg, (cam.width, cam.height),
                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE,
                )  # fmt: skip
                p_src = x_w + snap[:2, 2]
        p2, ok, min_eig = self.tracker.track(prev, img, p_src, p2_pred)
        # A window reaching past the border sees OpenCV's replicated border: drop such tracks.
        ok &= np.all(np.isfinite(p2), axis=1) & self._inside(p2, self._border)
        if p_src is not self.grid:
            ok &= self._inside(p_src, self._border)
        return p2, ok, min_eig

    def _weights(self, eig: np.ndarray) -> np.ndarray:
        """Track weights for the final least squares: texture strength (min eigenvalue of the LK
        gradient matrix, inverse to the track variance) relative to the median, capped."""
        assert self.config.eig_weight_cap is not None
        m = _median(eig)
        return np.minimum(eig / max(m, 1e-12), self.config.eig_weight_cap)

    @staticmethod
    def _apply_h(hmg: np.ndarray, p: np.ndarray) -> np.ndarray:
        q = np.column_stack([p, np.ones(len(p))]) @ hmg.T
        return q[:, :2] / q[:, 2:3]

    def _inside(self, p: np.ndarray, margin: float) -> np.ndarray:
        cam = self.camera
        return (
            (p[:, 0] >= margin)
            & (p[:, 0] <= cam.width - 1 - margin)
            & (p[:, 1] >= margin)
            & (p[:, 1] <= cam.height - 1 - margin)
        )

    def _as_grey(self, image: np.ndarray) -> np.ndarray:
        img = np.asarray(image)
        if img.ndim == 3:
            img = img.mean(axis=2) if img.shape[2] != 1 else img[:, :, 0]
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        if img.shape != (self.camera.height, self.camera.width):
            expected = (self.camera.height, self.camera.width)
            raise ValueError(f"image shape {img.shape} does not match the camera {expected}")
        return np.ascontiguousarray(img)

    def _store(self, img: np.ndarray, stamp: float, r_wb: np.ndarray, contrast: float) -> None:
        self._prev_img = img
        self._prev_stamp = float(stamp)
        self._prev_r_wb = r_wb
        self._prev_contrast = contrast

    def _failed(
        self,
        stamp: float,
        stamp_prev: float,
        dt: float,
        r_wb: np.ndarray,
        reason: str,
        points: np.ndarray | None = None,
        flow: np.ndarray | None = None,
        flow_derotated: np.ndarray | None = None,
        tracked: np.ndarray | None = None,
        inliers: np.ndarray | None = None,
        n_tracked: int = 0,
        rot_src: str = "",
    ) -> FlowResult:
        n = len(self.grid)
        nan2 = np.full((n, 2), np.nan)
        nan3 = np.full(3, np.nan)
        return FlowResult(
            stamp=float(stamp),
            stamp_prev=float(stamp_prev),
            status=FlowStatus.FAILED,
            reason=reason,
            w=nan3,
            w_body=nan3.copy(),
            t_camera=nan3.copy(),
            n_grid=n,
            n_tracked=n_tracked,
            n_inliers=0 if inliers is None else int(inliers.sum()),
            quality=0.0,
            residual=float("nan"),
            residual_px=float("nan"),
            dt=float(dt),
            points_prev=self.grid.astype(float),
            points=nan2 if points is None else points,
            flow=nan2.copy() if flow is None else flow,
            flow_derotated=nan2.copy() if flow_derotated is None else flow_derotated,
            tracked=np.zeros(n, bool) if tracked is None else tracked,
            inliers=np.zeros(n, bool) if inliers is None else inliers,
            rotation_source=rot_src,
        )

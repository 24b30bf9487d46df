"""Exact two-view model of the flow of a plane, linear in t = T / h.

Notation (all for one frame pair, older frame 1 at t1, newer frame 2 at t2 = t1 + dt):

* ``R_wc_i`` camera -> world rotation at frame i (attitude times mounting), ``R21 = R_wc2^T R_wc1``;
* the deck is the plane with unit normal e3 (world, pointing down from the camera to the deck) at
  height h_i = z_G - z_camera > 0 below the camera; n = R_wc1^T e3 is that normal in camera 1;
* ``dr`` = relative displacement of the camera with respect to the deck over the interval (world);
* for an image point with normalised coordinates p1 = (x1, y1, 1) in frame 1,
  s = n . p1 = h1 / Z1 (inverse depth times height: a tilted camera has s varying over the image).

A deck point seen at p1 is seen in frame 2 at p2 ~ R21 (I - t n^T) p1 with t = R_wc1^T dr / h1.
Derotating frame 2 with the gyro, q = R21^T p2 ~ p1 - s t, i.e. (x~2, y~2) = (x1 - s tx, y1 - s ty)
/ (1 - s tz). Multiplying out gives two equations per track that are exactly linear in t:

    s tx - s x~2 tz = x1 - x~2                                                  (M1)
    s ty - s y~2 tz = y1 - y~2                                                  (M2)

(no small-motion or small-interval approximation). The world vector tau = R_wc1 t = dr / h1 gives
w of eq 6 / eq 23 for the interval, taking w constant over it (h2 / h1 = exp(-w_z dt)):

    h2 / h1 = 1 - tau_z,   w_z = -ln(1 - tau_z) / dt                           (D1)
    w_xy = tau_xy / dt * (-ln(1 - tau_z) / tau_z) = (dr_xy / dt) / hbar        (D2)

where hbar = (h1 - h2) / ln(h1 / h2) is the logarithmic mean height of the interval, so w = (v -
v_deck) / h (eqs 7, 23) exactly when w is constant over the interval.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "derotate",
    "inverse_depth_scale",
    "linear_system",
    "predict",
    "reprojection_error",
    "tau_from_w",
    "w_from_tau",
]


def _hom(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def derotate(x2: np.ndarray, r21: np.ndarray) -> np.ndarray:
    """Remove the rotation from frame-2 normalised points: (x~2, y~2) of q = R21^T p2 (N, 2)."""
    q = _hom(np.asarray(x2, float)) @ r21  # rows: (R21^T p2)^T = p2^T R21
    return q[:, :2] / q[:, 2:3]


def inverse_depth_scale(x1: np.ndarray, n_c: np.ndarray) -> np.ndarray:
    """s = n . (x1, y1, 1) = h1 / Z1 for each frame-1 point (N,)."""
    return _hom(np.asarray(x1, float)) @ np.asarray(n_c, float)


def linear_system(x1: np.ndarray, x2_derot: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Equations (M1), (M2): A (N, 2, 3), b (N, 2) with A[i] @ t = b[i] for a perfect track."""
    n = len(x1)
    a = np.zeros((n, 2, 3))
    a[:, 0, 0] = s  # (M1)
    a[:, 0, 2] = -s * x2_derot[:, 0]
    a[:, 1, 1] = s  # (M2)
    a[:, 1, 2] = -s * x2_derot[:, 1]
    b = x1 - x2_derot
    return a, b


def reprojection_error(x1: np.ndarray, x2_derot: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Derotated image-plane error (N, 2) of the model prediction (x1 - s t_xy) / (1 - s tz)."""
    den = (1.0 - s * t[2])[:, None]
    pred = (x1 - s[:, None] * t[None, :2]) / den
    return x2_derot - pred


def predict(x1: np.ndarray, s: np.ndarray, t: np.ndarray, r21: np.ndarray) -> np.ndarray:
    """Frame-2 normalised positions (N, 2) of frame-1 points: p2 ~ R21 (p1 - s t)."""
    q = _hom(np.asarray(x1, float)) - s[:, None] * np.asarray(t, float)[None, :]
    p2 = q @ r21.T
    return p2[:, :2] / p2[:, 2:3]


def _log_ratio_factor(tau_z: float) -> float:
    """-ln(1 - tau_z) / tau_z (-> 1 as tau_z -> 0)."""
    if abs(tau_z) < 1e-9:
        return 1.0 + 0.5 * tau_z
    return float(-np.log1p(-tau_z) / tau_z)


def w_from_tau(tau: np.ndarray, dt: float) -> np.ndarray:
    """World tau = dr / h1 over an interval dt -> w (1/s) by (D1), (D2). Needs tau_z < 1."""
    tau = np.asarray(tau, float)
    if not tau[2] < 1.0:
        raise ValueError("tau_z >= 1: the camera would have reached the deck")
    f = _log_ratio_factor(float(tau[2]))
    return tau * (f / dt)  # (D1): f * tau_z = -ln(1 - tau_z); (D2) for x, y


def tau_from_w(w: np.ndarray, dt: float) -> np.ndarray:
    """Inverse of :func:`w_from_tau` for constant w: tau_z = 1 - exp(-w_z dt), tau_xy = w_xy dt / f."""
    w = np.asarray(w, float)
    tau_z = -np.expm1(-w[2] * dt)
    f = _log_ratio_factor(float(tau_z))
    return w * (dt / f)

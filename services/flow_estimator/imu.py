"""IMU helpers: attitude quaternions and integration of body angular rates over a frame interval.

Attitude R (body -> world) obeys R' = R Omega_x (eq 3), so over [t1, t2]

    R(t2) = R(t1) * prod_k Exp(Omega_k dt_k)                                    (eq 3, discretised)

with the product taken in time order. :class:`GyroBuffer` keeps the rate samples and returns
dR = R(t1)^T R(t2) for any interval: the rate is interpolated by local cubics through the samples
(linear with fewer than 4 samples; held constant outside the covered span) and each step between
knots is integrated by the fourth-order Magnus expansion with two Gauss-Legendre nodes,

    phi = h/2 (w_a + w_b) + (sqrt(3)/12) h^2 (w_a x w_b),   R <- R Exp(phi)        (eq 3, Magnus-4)

so that coning motion at 2 rad/s with 400 Hz samples leaves errors of ~1e-7 rad per frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from protocol.frames import quaternion_to_rotation

__all__ = ["GyroBuffer", "quat_to_matrix", "so3_exp"]

_ARANGE4 = np.arange(4)


def quat_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w), body -> world, to a 3x3 rotation matrix (normalised first)."""
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)  # (np.linalg.norm's value, at a fifth of the cost)
    if not n > 0.0:
        raise ValueError("zero quaternion")
    return np.array(quaternion_to_rotation((x / n, y / n, z / n, w / n)), dtype=float)


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector(s) (..., 3) -> rotation matrix(es) Exp(phi_x) (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    th2 = np.sum(phi * phi, axis=-1)[..., None, None]
    th = np.sqrt(th2)
    k = np.zeros((*phi.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = phi[..., 2], -phi[..., 1], phi[..., 0]
    small = th2 < 1e-12
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    return np.eye(3) + a * k + b * (k @ k)


class GyroBuffer:
    """Time-ordered body angular-rate samples (t, wx, wy, wz) in rad/s, body FRD.

    Feed it the samples received since the last call with :meth:`add` (duplicates and overlaps are
    harmless), ask for the body rotation over an interval with :meth:`delta_rotation`, then
    :meth:`discard_before` to drop what is no longer needed (the last sample at or before the
    given time is kept so that the next interval can be interpolated from its start).
    """

    def __init__(self) -> None:
        self._s = np.empty((0, 4))

    def __len__(self) -> int:
        return len(self._s)

    def add(self, samples: Sequence[Sequence[float]] | np.ndarray | None) -> None:
        if samples is None:
            return
        s = np.asarray(samples, dtype=float).reshape(-1, 4)
        if not len(s):
            return
        ts = s[:, 0]
        if (not len(self._s) or ts[0] > self._s[-1, 0]) and bool(np.all(ts[1:] > ts[:-1])):
            self._s = np.concatenate([self._s, s])  # the usual case: newer samples, in order
            return
        s = np.vstack([self._s, s])
        s = s[np.argsort(s[:, 0], kind="stable")]
        keep = np.ones(len(s), bool)
        keep[1:] = np.diff(s[:, 0]) > 0.0  # drop repeated stamps
        self._s = s[keep]

    def covers(self, t1: float, t2: float, max_gap: float = 0.05) -> bool:
        """True if samples span [t1, t2] to within ``max_gap`` seconds at both ends and inside."""
        s = self._s
        if len(s) == 0:
            return False
        ts = s[:, 0]
        if ts[0] > t1 + max_gap or ts[-1] < t2 - max_gap:
            return False
        inside = ts[(ts >= t1) & (ts <= t2)]
        knots = np.concatenate([[t1], inside, [t2]])
        return bool(np.all(np.diff(knots) <= 2.0 * max_gap))

    def rate_at(self, t: np.ndarray) -> np.ndarray:
        """Interpolated rate (N, 3) at times t: local cubic (Lagrange on the 4 nearest samples),
        extrapolated up to one sample spacing past the first / last sample and held beyond (an
        image stamped just after the last delivered sample is thus integrated to third order);
        linear interpolation with fewer than 4 samples."""
        s = self._s
        t = np.atleast_1d(np.asarray(t, dtype=float))
        ts = s[:, 0]
        if len(s) < 4:
            return np.stack([np.interp(t, ts, s[:, i]) for i in (1, 2, 3)], axis=-1)
        tc = np.clip(t, 2.0 * ts[0] - ts[1], 2.0 * ts[-1] - ts[-2])
        i = np.clip(np.searchsorted(ts, tc, side="right") - 2, 0, len(s) - 4)  # nodes i .. i+3
        idx = i[:, None] + _ARANGE4
        nodes = ts[idx]  # (N, 4)
        # Lagrange weights: w_a = prod_{b != a} (t - t_b) / (t_a - t_b), one (N, 4, 4) array of the
        # factors with 1 on the diagonal, multiplied in the order of b.
        den = nodes[:, :, None] - nodes[:, None, :]
        den[:, _ARANGE4, _ARANGE4] = 1.0
        fac = (tc[:, None] - nodes)[:, None, :] / den
        fac[:, _ARANGE4, _ARANGE4] = 1.0
        wts = fac[..., 0] * fac[..., 1] * fac[..., 2] * fac[..., 3]
        return np.einsum("na,nak->nk", wts, s[idx, 1:])

    def delta_rotation(self, t1: float, t2: float) -> np.ndarray:
        """dR = R(t1)^T R(t2) from the rates over [t1, t2] (eq 3, Magnus-4); identity if empty."""
        s = self._s
        if len(s) == 0 or t2 <= t1:
            return np.eye(3)
        ts = s[:, 0]
        knots = np.concatenate([[t1], ts[(ts > t1) & (ts < t2)], [t2]])
        h = np.diff(knots)
        c = np.sqrt(3.0) / 6.0
        nodes = np.concatenate([knots[:-1] + (0.5 - c) * h, knots[:-1] + (0.5 + c) * h])  # Gauss-Legendre
        rates = self.rate_at(nodes)
        wa, wb = rates[: len(h)], rates[len(h) :]
        cross = np.empty_like(wa)  # wa x wb
        cross[:, 0] = wa[:, 1] * wb[:, 2] - wa[:, 2] * wb[:, 1]
        cross[:, 1] = wa[:, 2] * wb[:, 0] - wa[:, 0] * wb[:, 2]
        cross[:, 2] = wa[:, 0] * wb[:, 1] - wa[:, 1] * wb[:, 0]
        phi = (0.5 * h)[:, None] * (wa + wb) + (np.sqrt(3.0) / 12.0 * h * h)[:, None] * cross
        r = np.eye(3)
        for e in so3_exp(phi):
            r = r @ e
        return r

    def discard_before(self, t: float) -> None:
        """Drop samples older than the last one at or before t."""
        ts = self._s[:, 0]
        i = int(np.searchsorted(ts, t, side="right")) - 1
        if i > 0:
            self._s = self._s[i:]

"""Robust least-squares fit of t = T / h to the track equations (M1), (M2) of flow_model.

MSAC (RANSAC with a truncated quadratic score) over minimal samples of two tracks (four equations
for the three unknowns), seeded also with the all-track and the predicted solutions (the random
samples are skipped when one of these already explains almost all tracks), then weighted
least squares on the inliers, repeated: the weights 1 / (1 - s tz)^2 turn the algebraic residual of
(M1), (M2) into the image-plane reprojection error, so the final fit is the geometric one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FitResult", "robust_fit"]


@dataclass(frozen=True)
class FitResult:
    """Robust fit outcome. ``rms`` is in normalised image units (multiply by f for pixels)."""

    t: np.ndarray  # (3,) T / h1 in camera-1 axes
    inliers: np.ndarray  # (N,) bool
    n_inliers: int
    rms: float  # RMS of the inliers' 2D reprojection error
    ok: bool


def _errors(x2: np.ndarray, b: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Squared reprojection errors (M, N) of hypotheses t (M, 3): the algebraic residual A t - b
    of (M1), (M2) divided by (1 - s tz)."""
    tx, ty, tz = t[:, 0:1], t[:, 1:2], t[:, 2:3]
    rx = s * (tx - x2[:, 0] * tz) - b[:, 0]  # (M1)
    ry = s * (ty - x2[:, 1] * tz) - b[:, 1]  # (M2)
    den = 1.0 - s * tz
    return (rx * rx + ry * ry) / (den * den)


def _features(x2: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Per-track terms (N, 7) of the normal equations of (M1), (M2), whose rows of A are
    (s, 0, -s x~2) and (0, s, -s y~2): s^2, s^2 x~2, s^2 y~2, s^2 |x~2|^2, s bx, s by, s x~2.b."""
    s2 = s * s
    x, y, bx, by = x2[:, 0], x2[:, 1], b[:, 0], b[:, 1]
    f = np.empty((len(s), 7))
    f[:, 0] = s2
    np.multiply(s2, x, out=f[:, 1])
    np.multiply(s2, y, out=f[:, 2])
    np.multiply(s2, x * x + y * y, out=f[:, 3])
    np.multiply(s, bx, out=f[:, 4])
    np.multiply(s, by, out=f[:, 5])
    np.multiply(s, x * bx + y * by, out=f[:, 6])
    return f


def _solve_sums(f: np.ndarray) -> np.ndarray:
    """Solve A^T W A t = A^T W b from summed features f (..., 7) -> t (..., 3).

    A^T W A = [[f0, 0, -f1], [0, f0, -f2], [-f1, -f2, f3]], regularised by 1e-12 of its trace."""
    f0, f1, f2, f3 = f[..., 0], f[..., 1], f[..., 2], f[..., 3]
    reg = 1e-12 * (f0 + f0 + f3 + 1e-30)
    ata = np.zeros((*f.shape[:-1], 3, 3))
    ata[..., 0, 0] = f0 + reg
    ata[..., 1, 1] = f0 + reg
    ata[..., 2, 2] = f3 + reg
    ata[..., 0, 2] = ata[..., 2, 0] = -f1
    ata[..., 1, 2] = ata[..., 2, 1] = -f2
    atb = np.empty((*f.shape[:-1], 3, 1))
    atb[..., 0, 0] = f[..., 4]
    atb[..., 1, 0] = f[..., 5]
    atb[..., 2, 0] = -f[..., 6]
    return np.linalg.solve(ata, atb)[..., 0]


def robust_fit(
    x1: np.ndarray,
    x2_derot: np.ndarray,
    s: np.ndarray,
    threshold: float,
    rng: np.random.Generator,
    t_prior: np.ndarray | None = None,
    n_hypotheses: int = 48,
    n_refits: int = 3,
    min_inliers: int = 3,
    early_accept: float = 0.9,
    weights: np.ndarray | None = None,
) -> FitResult:
    """Fit t to tracks (frame-1 points ``x1``, derotated frame-2 points ``x2_derot``, scales ``s``).

    ``threshold`` is the inlier bound on the reprojection error (normalised units). The random
    minimal samples are skipped when the all-track or the prior solution already explains
    ``early_accept`` of the tracks.
    """
    n = len(x1)
    if n < max(2, min_inliers):
        return FitResult(np.zeros(3), np.zeros(n, bool), 0, float("inf"), False)
    b = x1 - x2_derot  # right-hand side of (M1), (M2)
    x2 = x2_derot
    thr2 = threshold * threshold

    feat = _features(x2, b, s)
    hyps = [_solve_sums(feat.sum(axis=0))]
    if t_prior is not None:
        hyps.append(np.asarray(t_prior, float))
    t_all = np.asarray(hyps)
    e2 = _errors(x2, b, s, t_all)
    inl_counts = np.sum(e2 < thr2, axis=1)
    if inl_counts.max() < early_accept * n:  # not an almost clean set: MSAC on minimal samples
        i = rng.integers(0, n, n_hypotheses)
        j = (i + 1 + rng.integers(0, n - 1, n_hypotheses)) % n  # two distinct tracks per sample
        hyps_pairs = _solve_sums(feat[i] + feat[j])
        t_all = np.vstack([t_all, hyps_pairs])
        e2 = np.vstack([e2, _errors(x2, b, s, hyps_pairs)])
    score = np.sum(np.minimum(e2, thr2), axis=1)  # MSAC
    score[~np.isfinite(score)] = np.inf
    best = int(np.argmin(score))
    t = t_all[best]
    inl = e2[best] < thr2

    for _ in range(n_refits):
        if int(inl.sum()) < min_inliers:
            break
        den = 1.0 - s * t[2]
        wts = inl / (den * den) if weights is None else inl * weights / (den * den)
        t = _solve_sums(wts @ feat)  # weighted LS = geometric error
        new_inl = _errors(x2, b, s, t[None])[0] < thr2
        if np.array_equal(new_inl, inl):
            break
        inl = new_inl
    e2_t = _errors(x2, b, s, t[None])[0]
    inl = e2_t < thr2
    k = int(inl.sum())
    rms = float(np.sqrt(np.mean(e2_t[inl]))) if k else float("inf")
    ok = k >= min_inliers and bool(np.all(np.isfinite(t)))
    return FitResult(t, inl, k, rms, ok)

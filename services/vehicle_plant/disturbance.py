"""The disturbance force Delta(t) of eq 2 (world NED, newtons).

Delta(t) = constant + drift * t + gust(t), with t the simulation time (drift counts from t = 0).
The gust on each axis is a first-order Gauss-Markov process (white noise through a first-order
low-pass, correlation time tau, stationary standard deviation sigma), discretised exactly on a fixed
grid t_k = k * sample_period and linearly interpolated in between. Sample k depends only on the seed
and k, never on the order or spacing of the queries, so a run is reproducible for a seed.
"""

from __future__ import annotations

import math
import random
from array import array
from dataclasses import dataclass
from typing import Protocol

from protocol.schema_fields import schema_field

Vec3 = tuple[float, float, float]


class DisturbanceModel(Protocol):
    """What the plant needs: the force at time t. is_constant lets it skip the per-stage calls."""

    @property
    def is_constant(self) -> bool: ...

    def at(self, t: float) -> Vec3: ...


@dataclass(frozen=True)
class DisturbanceParams:
    # Schema fields (vehicle.*, rig/config_schema.py; defaults equal the schema's).
    disturbance: Vec3 = schema_field("vehicle", (0.0, 0.0, 0.0))  # N, world NED (the paper's: (0, 0, -0.9))
    disturbance_drift: Vec3 = schema_field("vehicle", (0.0, 0.0, 0.0))  # N/s
    gust_std: Vec3 | float = schema_field("vehicle", 0.0)  # N, stationary std per axis; a float = same on each
    gust_tau: float = schema_field("vehicle", 1.0)  # s, gust correlation time
    # Run-time fields (the node derives them).
    gust_sample_period: float = 0.01  # s
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.gust_std, int | float):
            object.__setattr__(self, "gust_std", (float(self.gust_std),) * 3)
        object.__setattr__(self, "disturbance", tuple(self.disturbance))
        object.__setattr__(self, "disturbance_drift", tuple(self.disturbance_drift))
        if any(s < 0.0 for s in self.gust_std):  # type: ignore[union-attr]  # (a float was made a 3-vector above)
            raise ValueError("gust_std must be >= 0")
        if self.gust_tau <= 0.0 or self.gust_sample_period <= 0.0:
            raise ValueError("gust_tau and gust_sample_period must be > 0")
        if self.gust_sample_period > 0.2 * self.gust_tau:
            raise ValueError("gust_sample_period must be <= gust_tau / 5 (band-limited gust)")


class Disturbance:
    """Delta(t) = constant + drift t + gust(t). Query with at(t); any order of t is allowed."""

    def __init__(self, params: DisturbanceParams | None = None) -> None:
        self.params = params or DisturbanceParams()
        p = self.params
        self._c = p.disturbance
        self._d = p.disturbance_drift
        self._has_drift = any(x != 0.0 for x in p.disturbance_drift)
        self._has_gust = any(s != 0.0 for s in p.gust_std)  # type: ignore[union-attr]  # (a 3-vector after __post_init__)
        self._ts = p.gust_sample_period
        self._a = math.exp(-p.gust_sample_period / p.gust_tau)
        self._b = math.sqrt(1.0 - self._a * self._a)
        self._rng = random.Random(p.seed)
        self._g: tuple[array, array, array] = (array("d"), array("d"), array("d"))

    @classmethod
    def constant(cls, force: Vec3) -> Disturbance:
        return cls(DisturbanceParams(disturbance=force))

    @property
    def is_constant(self) -> bool:
        return not (self._has_drift or self._has_gust)

    def at(self, t: float) -> Vec3:
        cx, cy, cz = self._c
        if self._has_drift:
            dx, dy, dz = self._d
            cx += dx * t
            cy += dy * t
            cz += dz * t
        if self._has_gust:
            gx, gy, gz = self.gust(t)
            cx += gx
            cy += gy
            cz += gz
        return (cx, cy, cz)

    def gust(self, t: float) -> Vec3:
        """The gust part alone (zero mean). Before t = 0 it holds its t = 0 value."""
        if not self._has_gust:
            return (0.0, 0.0, 0.0)
        s = t / self._ts
        if s <= 0.0:
            k, f = 0, 0.0
        else:
            k = int(s)
            f = s - k
        self._extend(k + 1)
        gx, gy, gz = self._g
        f0 = 1.0 - f
        return (
            f0 * gx[k] + f * gx[k + 1],
            f0 * gy[k] + f * gy[k + 1],
            f0 * gz[k] + f * gz[k + 1],
        )

    def max_abs_z(self, horizon: float, start: float = 0.0) -> float:
        """max |Delta_z(t)| over [start, start + horizon] for this realisation (exact).

        Delta_z is piecewise linear between gust grid points (the drift is linear too), so the
        maximum is reached on a grid point or an end of the interval. This is the |Delta_z|max of
        the gain condition eq 26.
        """
        if horizon < 0.0:
            raise ValueError("horizon must be >= 0")
        end = start + horizon
        times = [start, end]
        if self._has_gust:
            k0 = max(0, math.ceil(start / self._ts))
            k1 = math.floor(end / self._ts)
            times.extend(k * self._ts for k in range(k0, k1 + 1))
        return max(abs(self.at(t)[2]) for t in times)

    def _extend(self, k: int) -> None:
        gx, gy, gz = self._g
        sx, sy, sz = self.params.gust_std  # type: ignore[misc]  # (a 3-vector after __post_init__)
        gauss = self._rng.gauss
        if not gx:
            # Start from the stationary distribution so the gust statistics do not depend on t.
            gx.append(sx * gauss(0.0, 1.0))
            gy.append(sy * gauss(0.0, 1.0))
            gz.append(sz * gauss(0.0, 1.0))
        a, b = self._a, self._b
        while len(gx) <= k:
            # Exact discretisation of tau x' = -x + white noise: x_{k+1} = a x_k + sqrt(1-a^2) sigma n_k.
            gx.append(a * gx[-1] + b * sx * gauss(0.0, 1.0))
            gy.append(a * gy[-1] + b * sy * gauss(0.0, 1.0))
            gz.append(a * gz[-1] + b * sz * gauss(0.0, 1.0))

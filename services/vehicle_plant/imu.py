"""Gyroscope and accelerometer: true value + constant bias + white noise per sample (body FRD).

The accelerometer measures the specific force R^T (a - g e3) (Plant.specific_force_body), which is
(0, 0, -g) when hovering level. The Fig 3 experiment had a bias in y; give it with accel_bias.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import NamedTuple, cast

from protocol.schema_fields import schema_field

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ImuParams:
    # Schema fields (vehicle.imu.*, rig/config_schema.py; defaults equal the schema's).
    gyro_bias: Vec3 = schema_field("vehicle.imu", (0.0, 0.0, 0.0))  # rad/s
    accel_bias: Vec3 = schema_field("vehicle.imu", (0.0, 0.0, 0.0))  # m/s^2
    gyro_noise: Vec3 | float = schema_field("vehicle.imu", 0.0)  # rad/s std per sample; a float = every axis
    accel_noise: Vec3 | float = schema_field("vehicle.imu", 0.0)  # m/s^2 std per sample; a float = every axis
    seed: int = 0  # run-time (the node derives it from run.seed)

    def __post_init__(self) -> None:
        for name in ("gyro_noise", "accel_noise"):
            value = getattr(self, name)
            if isinstance(value, int | float):
                object.__setattr__(self, name, (float(value),) * 3)
        object.__setattr__(self, "gyro_bias", tuple(self.gyro_bias))
        object.__setattr__(self, "accel_bias", tuple(self.accel_bias))
        stds = cast(tuple[float, ...], self.gyro_noise) + cast(tuple[float, ...], self.accel_noise)
        if any(s < 0.0 for s in stds):  # (floats were made 3-vectors above)
            raise ValueError("noise std must be >= 0")


class ImuSample(NamedTuple):
    gyro: Vec3  # rad/s, body FRD
    accel: Vec3  # m/s^2, body FRD


class Imu:
    """Noisy IMU. Each sample() draws six normals (gyro x y z, then accel x y z) from one seeded
    stream, so the sequence is fixed by the seed and the number of samples taken."""

    def __init__(self, params: ImuParams | None = None) -> None:
        self.params = params or ImuParams()
        self._rng = random.Random(self.params.seed)

    def sample(self, omega_body: Vec3, specific_force_body: Vec3) -> ImuSample:
        p = self.params
        gauss = self._rng.gauss
        (wx, wy, wz), (fx, fy, fz) = omega_body, specific_force_body
        gb, ab = p.gyro_bias, p.accel_bias
        gs, as_ = cast(Vec3, p.gyro_noise), cast(Vec3, p.accel_noise)  # (3-vectors after __post_init__)
        # Unrolled, in the draw order gyro x y z, then accel x y z (each term's own expression).
        gx = wx + gb[0] + gs[0] * gauss(0.0, 1.0)
        gy = wy + gb[1] + gs[1] * gauss(0.0, 1.0)
        gz = wz + gb[2] + gs[2] * gauss(0.0, 1.0)
        ax = fx + ab[0] + as_[0] * gauss(0.0, 1.0)
        ay = fy + ab[1] + as_[1] * gauss(0.0, 1.0)
        az = fz + ab[2] + as_[2] * gauss(0.0, 1.0)
        return ImuSample((gx, gy, gz), (ax, ay, az))

"""Scripted vehicle and deck motions with exact truth, for rendering test and benchmark sequences.

The motion is given relative to the deck (the only thing the camera can see) plus a deck motion in
the world (which only moves both in the renderer's world coordinates):

* height above the deck h(t) = h0 exp(-wz t) + a_h sin(2 pi f_h t)    (a constant-w_z descent when
  a_h = 0: w_z = -hdot / h = wz, eq 23);
* lateral position relative to the deck r_xy(t) = r0 + v_xy t + acc_xy t^2 / 2 + a_xy sin(2 pi f_xy t);
* attitude roll, pitch = amplitude sin(2 pi f t + phase), yaw = yaw_rate t;
* deck (x_G, y_G, z_G)(t) = deck_amp * sin(2 pi deck_freq t) per axis.

Truth of w over a frame interval [t1, t2] (what the estimator measures, flow_model (D1), (D2)):

    w_z = -ln(h2 / h1) / dt,   w_xy = (r_xy(t2) - r_xy(t1)) / dt / hbar,
    hbar = (h1 - h2) / ln(h1 / h2)  (logarithmic mean height; h1 if h1 = h2)

which equals (v - v_deck) / h (eqs 7, 23) whenever w is constant over the interval. Body rates
(gyro truth) come from Omega_x = R^T Rdot (eq 3), differentiated numerically.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from protocol.frames import rotation_to_quaternion

__all__ = ["Frame", "Trajectory", "euler_to_matrix", "truth_w"]


def euler_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> world rotation R = Rz(yaw) Ry(pitch) Rx(roll) (aerospace ZYX)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def truth_w(h1: float, h2: float, dr_xy: np.ndarray, dt: float) -> np.ndarray:
    """Exact interval definition of w (see module docstring)."""
    wz = -math.log(h2 / h1) / dt
    hbar = h1 if abs(h1 - h2) < 1e-12 * h1 else (h1 - h2) / math.log(h1 / h2)
    return np.array([dr_xy[0] / dt / hbar, dr_xy[1] / dt / hbar, wz])


@dataclass(frozen=True)
class Frame:
    """One camera frame of a scripted sequence."""

    index: int
    t: float  # s
    position: np.ndarray  # (3,) camera/body position, world NED
    quaternion: tuple[float, float, float, float]  # body -> world (x, y, z, w)
    deck: np.ndarray  # (3,) deck position (texture origin, deck height z_G)
    gyro: np.ndarray  # (K, 4) (t, wx, wy, wz) body rates since the previous frame (exclusive)
    w_true: np.ndarray | None  # (3,) truth over (previous frame, this frame); None at the first
    h: float  # height above the deck


@dataclass(frozen=True)
class Trajectory:
    """Scripted relative motion over the deck (see module docstring)."""

    h0: float = 1.0
    wz: float = 0.0  # 1/s, exponential descent rate of h
    h_amp: float = 0.0  # m, height oscillation
    h_freq: float = 0.0  # Hz
    v_xy: tuple[float, float] = (0.0, 0.0)  # m/s, relative lateral velocity (world x, y)
    acc_xy: tuple[float, float] = (0.0, 0.0)  # m/s^2, relative lateral acceleration
    xy_amp: tuple[float, float] = (0.0, 0.0)  # m, lateral oscillation amplitude
    xy_freq: float = 0.0  # Hz
    roll_amp: float = 0.0  # rad
    pitch_amp: float = 0.0  # rad
    att_freq: float = 0.0  # Hz (roll: sin, pitch: cos at the same frequency)
    yaw0: float = 0.0  # rad
    yaw_rate: float = 0.0  # rad/s
    deck_amp: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m
    deck_freq: float = 0.0  # Hz
    start_xy: tuple[float, float] = (0.3, -0.2)  # m, initial relative lateral position

    # -- continuous motion -------------------------------------------------------------------
    def height(self, t: float) -> float:
        return self.h0 * math.exp(-self.wz * t) + self.h_amp * math.sin(2 * math.pi * self.h_freq * t)

    def rel_xy(self, t: float) -> np.ndarray:
        s = math.sin(2 * math.pi * self.xy_freq * t)
        return np.array(
            [
                self.start_xy[0] + self.v_xy[0] * t + 0.5 * self.acc_xy[0] * t * t + self.xy_amp[0] * s,
                self.start_xy[1] + self.v_xy[1] * t + 0.5 * self.acc_xy[1] * t * t + self.xy_amp[1] * s,
            ]
        )

    def deck(self, t: float) -> np.ndarray:
        return np.asarray(self.deck_amp, float) * math.sin(2 * math.pi * self.deck_freq * t)

    def position(self, t: float) -> np.ndarray:
        d = self.deck(t)
        xy = self.rel_xy(t)
        return np.array([d[0] + xy[0], d[1] + xy[1], d[2] - self.height(t)])

    def rotation(self, t: float) -> np.ndarray:
        ph = 2 * math.pi * self.att_freq * t
        return euler_to_matrix(
            self.roll_amp * math.sin(ph), self.pitch_amp * math.cos(ph), self.yaw0 + self.yaw_rate * t
        )

    def quaternion(self, t: float) -> tuple[float, float, float, float]:
        r = self.rotation(t)
        rows = tuple((float(row[0]), float(row[1]), float(row[2])) for row in r)
        return rotation_to_quaternion((rows[0], rows[1], rows[2]))

    def body_rate(self, t: float, eps: float = 1e-5) -> np.ndarray:
        """Omega (body) from Omega_x = R^T Rdot (eq 3), central difference."""
        rd = (self.rotation(t + eps) - self.rotation(t - eps)) / (2 * eps)
        om = self.rotation(t).T @ rd
        return np.array([om[2, 1] - om[1, 2], om[0, 2] - om[2, 0], om[1, 0] - om[0, 1]]) * 0.5

    def w_interval(self, t1: float, t2: float) -> np.ndarray:
        return truth_w(self.height(t1), self.height(t2), self.rel_xy(t2) - self.rel_xy(t1), t2 - t1)

    def w_instant(self, t: float, eps: float = 1e-5) -> np.ndarray:
        """(v - v_deck) / h at time t (eqs 7, 23)."""
        v = (self.position(t + eps) - self.position(t - eps) - self.deck(t + eps) + self.deck(t - eps)) / (2 * eps)
        return v / self.height(t)

    # -- sampled sequence --------------------------------------------------------------------
    def frames(
        self,
        n_frames: int,
        frame_rate: float = 30.0,
        imu_rate: float = 400.0,
        t0: float = 0.0,
        gyro_noise: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> Iterator[Frame]:
        """Frames at ``frame_rate`` with the gyro samples (``imu_rate``) since the previous frame."""
        rng = rng or np.random.default_rng(0)
        t_prev: float | None = None
        imu_dt = 1.0 / imu_rate
        k_next = math.floor(t0 / imu_dt)  # first IMU sample index not yet delivered
        for i in range(n_frames):
            t = t0 + i / frame_rate
            k_end = math.floor(t / imu_dt + 1e-9)
            samples = []
            for k in range(k_next, k_end + 1):
                tk = k * imu_dt
                om = self.body_rate(tk)
                if gyro_noise > 0.0:
                    om = om + rng.normal(0.0, gyro_noise, 3)
                samples.append((tk, *om))
            k_next = k_end + 1
            yield Frame(
                index=i,
                t=t,
                position=self.position(t),
                quaternion=self.quaternion(t),
                deck=self.deck(t),
                gyro=np.array(samples, float).reshape(-1, 4),
                w_true=None if t_prev is None else self.w_interval(t_prev, t),
                h=self.height(t),
            )
            t_prev = t

"""The plant's RK4 steps: the rigid body of eqs 1-4 under the inner attitude loop, and the reduced eq 5.
Plain floats and unrolled arithmetic (dynamics.py says why)."""

from __future__ import annotations

import math
from collections.abc import Callable

from services.vehicle_plant.params import PlantParams, Vec3

# Packed step state: px py pz vx vy vz qx qy qz qw wx wy wz.
State = tuple[float, float, float, float, float, float, float, float, float, float, float, float, float]
StepFn = Callable[[State, float, tuple[float, ...], Vec3, Vec3, Vec3], State]


def rigid_step(params: PlantParams) -> StepFn:
    """RK4 step of eqs 1-4 under the inner attitude loop. cmd = (T, R_d row-major)."""
    inv_m = 1.0 / params.mass
    g = params.gravity
    ix, iy, iz = params.inertia
    # (Omega x I Omega) / I per axis, diagonal inertia.
    cx, cy, cz = (iz - iy) / ix, (ix - iz) / iy, (iy - ix) / iz
    wn, zeta = params.attitude_wn, params.attitude_zeta
    kp, kd = wn * wn, 2.0 * zeta * wn
    limited = params.torque_max is not None
    tx, ty, tz = params.torque_max if params.torque_max is not None else (0.0, 0.0, 0.0)
    sqrt = math.sqrt

    def step(
        s: State, dt: float, cmd: tuple[float, ...], dist0: Vec3, dist_half: Vec3, dist1: Vec3
    ) -> State:
        px, py, pz, vx, vy, vz, qx, qy, qz, qw, wx, wy, wz = s
        thrust, d00, d01, d02, d10, d11, d12, d20, d21, d22 = cmd

        def rhs(
            qx: float, qy: float, qz: float, qw: float, wx: float, wy: float, wz: float, dist: Vec3
        ) -> tuple[float, ...]:
            # R(q) scaled by 2/|q|^2 so it stays a rotation for the unnormalised RK4 stages.
            k = 2.0 / (qx * qx + qy * qy + qz * qz + qw * qw)
            xx, yy, zz = k * qx * qx, k * qy * qy, k * qz * qz
            xy, xz, yz = k * qx * qy, k * qx * qz, k * qy * qz
            xw, yw, zw = k * qx * qw, k * qy * qw, k * qz * qw
            r00, r01, r02 = 1.0 - yy - zz, xy - zw, xz + yw
            r10, r11, r12 = xy + zw, 1.0 - xx - zz, yz - xw
            r20, r21, r22 = xz - yw, yz + xw, 1.0 - xx - yy
            dx, dy, dz = dist
            ax = (dx - thrust * r02) * inv_m  # eq 2
            ay = (dy - thrust * r12) * inv_m
            az = g + (dz - thrust * r22) * inv_m
            # Attitude error e_R = 1/2 vee(R_d^T R - R^T R_d).
            ex = 0.5 * (d02 * r01 + d12 * r11 + d22 * r21 - d01 * r02 - d11 * r12 - d21 * r22)
            ey = 0.5 * (d00 * r02 + d10 * r12 + d20 * r22 - d02 * r00 - d12 * r10 - d22 * r20)
            ez = 0.5 * (d01 * r00 + d11 * r10 + d21 * r20 - d00 * r01 - d10 * r11 - d20 * r21)
            # Gamma = I (-wn^2 e_R - 2 zeta wn Omega), then eq 4.
            if limited:
                gx = max(-tx, min(tx, -ix * (kp * ex + kd * wx)))
                gy = max(-ty, min(ty, -iy * (kp * ey + kd * wy)))
                gz = max(-tz, min(tz, -iz * (kp * ez + kd * wz)))
                dwx = gx / ix - cx * wy * wz
                dwy = gy / iy - cy * wz * wx
                dwz = gz / iz - cz * wx * wy
            else:
                dwx = -kp * ex - kd * wx - cx * wy * wz  # eq 4
                dwy = -kp * ey - kd * wy - cy * wz * wx
                dwz = -kp * ez - kd * wz - cz * wx * wy
            return (
                ax,
                ay,
                az,
                0.5 * (qw * wx + qy * wz - qz * wy),  # eq 3: q' = 1/2 q (x) (Omega, 0)
                0.5 * (qw * wy + qz * wx - qx * wz),
                0.5 * (qw * wz + qx * wy - qy * wx),
                -0.5 * (qx * wx + qy * wy + qz * wz),
                dwx,
                dwy,
                dwz,
            )

        h2 = 0.5 * dt
        a1x, a1y, a1z, q1x, q1y, q1z, q1w, w1x, w1y, w1z = rhs(qx, qy, qz, qw, wx, wy, wz, dist0)
        a2x, a2y, a2z, q2x, q2y, q2z, q2w, w2x, w2y, w2z = rhs(
            qx + h2 * q1x, qy + h2 * q1y, qz + h2 * q1z, qw + h2 * q1w,
            wx + h2 * w1x, wy + h2 * w1y, wz + h2 * w1z, dist_half,
        )  # fmt: skip
        a3x, a3y, a3z, q3x, q3y, q3z, q3w, w3x, w3y, w3z = rhs(
            qx + h2 * q2x, qy + h2 * q2y, qz + h2 * q2z, qw + h2 * q2w,
            wx + h2 * w2x, wy + h2 * w2y, wz + h2 * w2z, dist_half,
        )  # fmt: skip
        a4x, a4y, a4z, q4x, q4y, q4z, q4w, w4x, w4y, w4z = rhs(
            qx + dt * q3x, qy + dt * q3y, qz + dt * q3z, qw + dt * q3w,
            wx + dt * w3x, wy + dt * w3y, wz + dt * w3z, dist1,
        )  # fmt: skip
        h6 = dt / 6.0
        hh6 = dt * h6
        # xi' = v (eq 1) has no stage of its own: p1 = p + h v + h^2/6 (a1 + a2 + a3).
        px += dt * vx + hh6 * (a1x + a2x + a3x)
        py += dt * vy + hh6 * (a1y + a2y + a3y)
        pz += dt * vz + hh6 * (a1z + a2z + a3z)
        vx += h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
        vy += h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
        vz += h6 * (a1z + 2.0 * (a2z + a3z) + a4z)
        qx += h6 * (q1x + 2.0 * (q2x + q3x) + q4x)
        qy += h6 * (q1y + 2.0 * (q2y + q3y) + q4y)
        qz += h6 * (q1z + 2.0 * (q2z + q3z) + q4z)
        qw += h6 * (q1w + 2.0 * (q2w + q3w) + q4w)
        wx += h6 * (w1x + 2.0 * (w2x + w3x) + w4x)
        wy += h6 * (w1y + 2.0 * (w2y + w3y) + w4y)
        wz += h6 * (w1z + 2.0 * (w2z + w3z) + w4z)
        n = 1.0 / sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        return (px, py, pz, vx, vy, vz, qx * n, qy * n, qz * n, qw * n, wx, wy, wz)

    return step


def translational_step(params: PlantParams) -> StepFn:
    """RK4 step of eq 5. cmd = (u_x, u_y, u_z, R_d quaternion); the attitude is set to R_d."""
    inv_m = 1.0 / params.mass
    g = params.gravity

    def step(
        s: State, dt: float, cmd: tuple[float, ...], dist0: Vec3, dist_half: Vec3, dist1: Vec3
    ) -> State:
        px, py, pz, vx, vy, vz = s[:6]
        ux, uy, uz, qx, qy, qz, qw = cmd
        a0x, a0y, a0z = (dist0[0] - ux) * inv_m, (dist0[1] - uy) * inv_m, g + (dist0[2] - uz) * inv_m  # eq 5
        ahx, ahy, ahz = (
            (dist_half[0] - ux) * inv_m, (dist_half[1] - uy) * inv_m, g + (dist_half[2] - uz) * inv_m
        )  # fmt: skip
        a1x, a1y, a1z = (dist1[0] - ux) * inv_m, (dist1[1] - uy) * inv_m, g + (dist1[2] - uz) * inv_m
        # RK4 with acceleration independent of the state: stages 2 and 3 coincide.
        h6 = dt / 6.0
        hh6 = dt * h6
        return (
            px + dt * vx + hh6 * (a0x + 2.0 * ahx),
            py + dt * vy + hh6 * (a0y + 2.0 * ahy),
            pz + dt * vz + hh6 * (a0z + 2.0 * ahz),
            vx + h6 * (a0x + 4.0 * ahx + a1x),
            vy + h6 * (a0y + 4.0 * ahy + a1y),
            vz + h6 * (a0z + 4.0 * ahz + a1z),
            qx, qy, qz, qw, 0.0, 0.0, 0.0,
        )  # fmt: skip

    return step

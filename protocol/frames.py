"""Frames and conventions of the contract (Section II of the paper).

World frame I: NED, e3 points down, gravity is +g e3. Body frame B: FRD, at the centre of mass
(the camera centre, as in the paper). Quaternions are (x, y, z, w) as in ROS, rotating body
vectors into the world (R of eq 3).
"""

from __future__ import annotations

import math

WORLD = "world_ned"
BODY = "body_frd"
DECK = "deck_frd"
CAMERA = "camera_optical"  # x right, y down in the image, z along the optical axis (body z)


def thrust_to_attitude(u: tuple[float, float, float], yaw: float) -> tuple[float, tuple[float, float, float, float]]:
    """Split the thrust vector u = T R_d e3 of eq 5 into T and R_d with the given yaw held.

    Returns (T, (qx, qy, qz, qw)). With u along +e3 (hover) R_d is a pure yaw rotation.
    A zero or upward-pointing u keeps the body z axis vertical (the vehicle cannot pull down).
    """
    ux, uy, uz = u
    thrust = math.sqrt(ux * ux + uy * uy + uz * uz)
    b3 = (0.0, 0.0, 1.0) if thrust < 1e-9 or uz <= 0.0 else (ux / thrust, uy / thrust, uz / thrust)
    # Body x axis: heading direction projected orthogonal to b3 (yaw held).
    c = (math.cos(yaw), math.sin(yaw), 0.0)
    b2 = _normalize(_cross(b3, c))
    b1 = _cross(b2, b3)
    return thrust, rotation_to_quaternion(
        ((b1[0], b2[0], b3[0]), (b1[1], b2[1], b3[1]), (b1[2], b2[2], b3[2]))
    )


def rotation_to_quaternion(r: tuple[tuple[float, float, float], ...]) -> tuple[float, float, float, float]:
    """Rotation matrix (rows) to quaternion (x, y, z, w) with w >= 0."""
    m00, m01, m02 = r[0]
    m10, m11, m12 = r[1]
    m20, m21, m22 = r[2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    if q[3] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quaternion_to_rotation(q: tuple[float, float, float, float]) -> tuple[tuple[float, float, float], ...]:
    """Quaternion (x, y, z, w) to rotation matrix rows (body -> world)."""
    x, y, z, w = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def _cross(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _normalize(a: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return (a[0] / n, a[1] / n, a[2] / n)

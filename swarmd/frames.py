"""Frame conventions used everywhere in swarmd, and the elementary conversions between them.

Frames (every vector's name says its frame by suffix):

* ``_ned``  -- local level frame, North-East-Down, metres. The drones' compasses are aligned at
  start, so all local NED frames share orientation; the *common* frame is local NED with the
  origin fixed by the initialization (drone 0's start position unless configured otherwise).
  Relative positions ``x_ij`` are ``pos_j - pos_i`` expressed in NED.
* ``_frd``  -- body frame, Forward-Right-Down (PX4 convention). Body -> NED is the yaw-pitch-roll
  rotation ``R_ned_frd = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
* ``_cam``  -- camera optical frame, OpenCV convention: x right, y down, z forward (optical axis).
* ``_t265`` -- RealSense T265 pose frame: x right, y up, z backward (out of the lens).
* ``_enu``  -- East-North-Up, only at the edges that need it.

Angles are radians in code, degrees only in configuration and human output (``_deg`` suffix).
Yaw is measured from North towards East (positive clockwise seen from above), as PX4 does.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]


# The matrices below are built from one flat tuple (a single numpy call; nested lists make numpy
# discover the shape first), laid out row by row.


def rot_x(angle_rad: float) -> Mat3:
    """Rotation matrix about x by ``angle_rad`` (right-handed)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array((
        1.0, 0.0, 0.0,
        0.0, c, -s,
        0.0, s, c,
    )).reshape(3, 3)  # fmt: skip


def rot_y(angle_rad: float) -> Mat3:
    """Rotation matrix about y by ``angle_rad`` (right-handed)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array((
        c, 0.0, s,
        0.0, 1.0, 0.0,
        -s, 0.0, c,
    )).reshape(3, 3)  # fmt: skip


def rot_z(angle_rad: float) -> Mat3:
    """Rotation matrix about z by ``angle_rad`` (right-handed; in NED, positive = clockwise from above)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array((
        c, -s, 0.0,
        s, c, 0.0,
        0.0, 0.0, 1.0,
    )).reshape(3, 3)  # fmt: skip


def r_ned_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Mat3:
    """Body FRD -> local NED rotation for PX4 Euler angles (z-y-x intrinsic): ``v_ned = R @ v_frd``.

    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, multiplied out (``c``/``s``: cosine/sine of roll ``r``,
    pitch ``p``, yaw ``y``)::

        [ cy cp   cy sp sr - sy cr   cy sp cr + sy sr ]
        [ sy cp   sy sp sr + cy cr   sy sp cr - cy sr ]
        [ -sp     cp sr              cp cr            ]

    (the product of :func:`rot_z`, :func:`rot_y`, :func:`rot_x` to rounding).
    """
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array((
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    )).reshape(3, 3)  # fmt: skip


def ned_to_enu(v_ned: Vec3) -> Vec3:
    """NED vector -> ENU vector (swap x/y, negate z)."""
    v = np.asarray(v_ned, dtype=np.float64)
    return np.array([v[1], v[0], -v[2]])


def enu_to_ned(v_enu: Vec3) -> Vec3:
    """ENU vector -> NED vector (the map is its own inverse)."""
    return ned_to_enu(v_enu)


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def bearing_ned(rel_ned: Vec3) -> float:
    """Horizontal bearing (yaw, from North towards East) of a NED vector, radians in [-pi, pi]."""
    return math.atan2(float(rel_ned[1]), float(rel_ned[0]))

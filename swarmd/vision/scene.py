"""The simulated scene a camera looks at: true drone poses and which markers face the camera.

Shared by the rendered camera (:mod:`swarmd.vision.render`) and the geometric camera
(:mod:`swarmd.vision.geometric`). World positions are in the common NED frame; each drone's
markers follow :mod:`swarmd.vision.markers` (body FRD, rotated to NED by the drone's attitude).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import Attitude, CameraMount
from swarmd.vision.markers import NORMALS_FRD, R_FRD_MK, drone_marker_corners_frd

Array = NDArray[np.float64]
_SQRT2 = math.sqrt(2.0)
_add = np.add.reduce  # ndarray.sum / .all / .any without their Python wrappers (same reduction)
_all = np.logical_and.reduce
_any = np.logical_or.reduce


@dataclass(frozen=True, slots=True)
class DronePose:
    """True pose of one drone: body centre in the common NED frame, attitude, marker id."""

    marker_id: int
    pos_ned: Array
    attitude: Attitude = field(default_factory=Attitude)


@dataclass(frozen=True, slots=True)
class CameraPose:
    """Where a camera is in the world: ``p_ned = origin_ned + r_ned_cam @ p_cam``."""

    r_ned_cam: Array
    origin_ned: Array

    @classmethod
    def of(cls, observer: DronePose, mount: CameraMount, servo_angle_rad: float) -> CameraPose:
        r_ned_frd = _r_ned_frd(observer.attitude)
        origin = np.asarray(observer.pos_ned, dtype=np.float64) + r_ned_frd @ mount.lens_frd(
            servo_angle_rad
        )
        return cls(r_ned_frd @ mount.r_frd_cam(servo_angle_rad), origin)

    def to_cam(self, points_ned: Array) -> Array:
        return (np.asarray(points_ned, dtype=np.float64) - self.origin_ned) @ self.r_ned_cam


@dataclass(frozen=True, slots=True)
class VisibleMarker:
    """One marker face turned towards the camera, with its image projection."""

    drone: int  # position in the drones sequence
    marker_id: int
    face: int  # 0 forward, 1 right, 2 back, 3 left (target body)
    corners_cam: Array  # (4, 3)
    corners_px: Array  # (4, 2)
    r_cam_mk: Array  # (3, 3) marker axes in the camera frame
    centre_cam: Array  # (3,)
    cos_view: float  # cosine between the marker normal and the direction to the camera


def facing_markers(
    pose: CameraPose,
    camera: CameraModel,
    drones: Sequence[DronePose],
    *,
    marker_size_m: float,
    body_radius_m: float,
    skip_marker_id: int | None = None,
    min_cos_view: float = 0.05,
    corners_frd: Array | None = None,
) -> list[VisibleMarker]:
    """Markers facing the camera whose four corners project inside the image.

    ``corners_frd``: the precomputed :func:`~swarmd.vision.markers.drone_marker_corners_frd`.
    """
    if corners_frd is None:
        corners_frd = drone_marker_corners_frd(body_radius_m, marker_size_m)
    out: list[VisibleMarker] = []
    keep = [j for j, d in enumerate(drones) if d.marker_id != skip_marker_id]
    if not keep:
        return out
    origin, r_ned_cam = pose.origin_ned, pose.r_ned_cam
    # all drones at once: r[n] body FRD -> NED, normals[n, k] of face k in NED
    r = np.stack([_r_ned_frd(drones[j].attitude) for j in keep])
    pos = np.array([drones[j].pos_ned for j in keep], dtype=np.float64)
    normals = np.einsum("nij,kj->nki", r, NORMALS_FRD)
    centres = pos[:, None, :] + body_radius_m * normals
    to_cam = origin - centres
    cos_view = _add(normals * to_cam, axis=2) / np.maximum(
        np.sqrt(_add(to_cam * to_cam, axis=2)), 1e-9
    )
    rows, faces = np.nonzero(cos_view >= min_cos_view)  # by drone, then face: the loop's order
    if rows.size == 0:
        return out
    corners_ned = pos[rows, None, :] + np.einsum("mij,mcj->mci", r[rows], corners_frd[faces])
    c_cam = (corners_ned - origin) @ r_ned_cam  # (M, 4, 3)
    px, valid = camera.project(c_cam.reshape(-1, 3))
    inside = _all((valid & camera.contains(px, margin_px=1.0)).reshape(-1, 4), axis=1)
    px = px.reshape(-1, 4, 2)
    for m in np.flatnonzero(inside).tolist():
        n, k = int(rows[m]), int(faces[m])
        j = keep[n]
        out.append(
            VisibleMarker(
                drone=j,
                marker_id=drones[j].marker_id,
                face=k,
                corners_cam=c_cam[m],
                corners_px=px[m],
                r_cam_mk=r_ned_cam.T @ r[n] @ R_FRD_MK[k],
                centre_cam=(centres[n, k] - origin) @ r_ned_cam,
                cos_view=float(cos_view[n, k]),
            )
        )
    return out


def occluded(
    marker: VisibleMarker,
    pose: CameraPose,
    drones: Sequence[DronePose],
    body_radius_m: float,
    skip_marker_id: int | None = None,
) -> bool:
    """Whether another drone's body (a sphere of radius ``body_radius * sqrt 2``) hides the
    marker centre from the camera."""
    return occluded_markers([marker], pose, drones, body_radius_m, skip_marker_id)[0]


def occluded_markers(
    markers: Sequence[VisibleMarker],
    pose: CameraPose,
    drones: Sequence[DronePose],
    body_radius_m: float,
    skip_marker_id: int | None = None,
) -> list[bool]:
    """:func:`occluded` for every marker at once: a drone's sphere hides a marker when its
    centre lies between the camera and the marker centre, closer than the radius to that ray."""
    if not markers:
        return []
    others = [j for j, d in enumerate(drones) if d.marker_id != skip_marker_id]
    if not others:
        return [False] * len(markers)
    centres = (np.array([drones[j].pos_ned for j in others]) - pose.origin_ned) @ pose.r_ned_cam
    target = np.array([m.centre_cam for m in markers])  # (M, 3)
    length = np.sqrt(_add(target * target, axis=1))
    u = target / np.maximum(length, 1e-9)[:, None]
    along = u @ centres.T  # (M, N): distance along each ray of each drone centre
    off = centres[None, :, :] - along[:, :, None] * u[:, None, :]
    near = np.sqrt(_add(off * off, axis=2)) < body_radius_m * _SQRT2
    hit = (along > 0.0) & (along < length[:, None]) & near
    hit &= np.array(others)[None, :] != np.array([m.drone for m in markers])[:, None]
    return _any(hit, axis=1).tolist()  # type: ignore[no-any-return]


@functools.lru_cache(maxsize=256)
def _r_ned_frd(attitude: Attitude) -> Array:
    """``attitude.r_ned_frd()``, memoised: every camera of a swarm looks at the same poses."""
    r = attitude.r_ned_frd()
    r.setflags(write=False)
    return r

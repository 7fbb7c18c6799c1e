"""Camera intrinsics: projection of camera-frame points to pixels and back to rays.

Frames: points and rays are in the camera optical frame (``_cam``, OpenCV: x right, y down,
z forward); pixels are ``(u, v)`` with the centre of the top-left pixel at ``(0, 0)``.

Two lens models, both OpenCV's:

* ``pinhole`` -- ``x' = X/Z, y' = Y/Z``, then OpenCV's radial-tangential distortion
  (``k1 k2 p1 p2 [k3 [k4 k5 k6]]``), ``u = fx x'' + cx``, ``v = fy y'' + cy``.
* ``fisheye`` -- OpenCV's equidistant fisheye model: ``theta = atan2(sqrt(X^2+Y^2), Z)``,
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``,
  ``u = fx theta_d X / rho + cx``, ``v = fy theta_d Y / rho + cy`` with ``rho = sqrt(X^2+Y^2)``.
  Written here directly (rather than through ``cv2.fisheye.projectPoints``, which goes via
  ``X/Z``) so that rays beyond 90 deg off-axis -- the corners of a 150 deg lens -- project correctly.

Detection undistorts marker corners with OpenCV (``cv2.undistortPoints`` /
``cv2.fisheye.undistortPoints``) to normalized pinhole coordinates ``(X/Z, Y/Z)``, which the
``solvePnP`` path consumes with an identity camera matrix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from swarmd.jit import jit

if TYPE_CHECKING:
    from swarmd.vision.config import CameraConfig

Array = NDArray[np.float64]

_PINHOLE_DIST_LENGTHS = (0, 4, 5, 8)
FISHEYE_MAX_ANGLE_RAD = math.radians(100.0)
"""Rays further than this off the optical axis are outside the fisheye model's valid range."""
_add = np.add.reduce  # ndarray.sum / .all / .any without their Python wrappers (same reduction)
_all = np.logical_and.reduce
_any = np.logical_or.reduce


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Intrinsics of one camera (pixels) and its lens model; immutable and cheap to share."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 800
    height: int = 600
    distortion: tuple[float, ...] = ()
    model: Literal["pinhole", "fisheye"] = "pinhole"
    # derived once in __post_init__ (read-only): the camera matrix and OpenCV's coefficients
    _k: Array = field(init=False, repr=False, compare=False)
    _dist: Array = field(init=False, repr=False, compare=False)
    _f_xy: Array = field(init=False, repr=False, compare=False)
    _c_xy: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, *self.distortion)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"camera parameters must be finite, got {values}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be > 0 px, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if self.model == "fisheye":
            if len(self.distortion) not in (0, 4):
                raise ValueError("fisheye distortion needs 4 coefficients (k1..k4) or none")
        elif self.model == "pinhole":
            if len(self.distortion) not in _PINHOLE_DIST_LENGTHS:
                raise ValueError(
                    f"pinhole distortion needs {_PINHOLE_DIST_LENGTHS} coefficients, "
                    f"got {len(self.distortion)}"
                )
        else:
            raise ValueError(f"unknown camera model {self.model!r}")
        k = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        n = 4 if self.model == "fisheye" else max(4, len(self.distortion))
        dist = np.zeros(n)
        dist[: len(self.distortion)] = self.distortion
        k.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "_k", k)
        object.__setattr__(self, "_dist", dist)
        for name, pair in (("_f_xy", (self.fx, self.fy)), ("_c_xy", (self.cx, self.cy))):
            arr = np.array(pair, dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def from_config(cls, cfg: CameraConfig) -> CameraModel:
        """The model described by a drone's ``[drones.camera]`` config section."""
        return cls(
            fx=cfg.fx_px,
            fy=cfg.fy_px,
            cx=cfg.cx_px,
            cy=cfg.cy_px,
            width=cfg.width_px,
            height=cfg.height_px,
            distortion=tuple(cfg.distortion),
            model=cfg.model,
        )

    @property
    def K(self) -> Array:  # noqa: N802 (OpenCV's name for the camera matrix)
        """The 3x3 camera matrix (read-only)."""
        return self._k

    @property
    def dist_coeffs(self) -> Array:
        """Distortion coefficients as OpenCV wants them (zeros when none were given; read-only)."""
        return self._dist

    @property
    def max_angle_rad(self) -> float:
        """Largest off-axis ray angle the model projects (pinhole: just under 90 deg)."""
        return FISHEYE_MAX_ANGLE_RAD if self.model == "fisheye" else math.radians(89.0)

    def contains(self, px: Array, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """Which of the ``(N, 2)`` pixels lie inside the image, ``margin_px`` from the border."""
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        lo = -0.5 + margin_px
        return (
            (p[:, 0] >= lo)
            & (p[:, 0] <= self.width - 0.5 - margin_px)
            & (p[:, 1] >= lo)
            & (p[:, 1] <= self.height - 0.5 - margin_px)
        )

    def project(self, points_cam: Array) -> tuple[Array, NDArray[np.bool_]]:
        """Project ``(N, 3)`` camera-frame points: ``(N, 2)`` pixels and a validity mask.

        A point is valid when it lies within :attr:`max_angle_rad` of the optical axis
        (for the pinhole model: in front of the camera). Invalid rows hold NaN.
        """
        p = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        out = np.empty((p.shape[0], 2))
        valid = np.empty(p.shape[0], np.bool_)
        if self.model == "fisheye":
            _fisheye_project_kernel(
                p, self._f_xy, self._c_xy, self._dist, self.max_angle_rad, out, valid
            )
            return out, valid
        # arctan2 is finite or NaN, and NaN fails the comparison: no separate finiteness test
        valid[:] = np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2]) < self.max_angle_rad
        out[:] = np.nan
        if _any(valid, axis=None):
            pts = np.ascontiguousarray(p[valid]).reshape(-1, 1, 3)
            img, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist_coeffs)
            out[valid] = img.reshape(-1, 2)
        return out, valid

    def normalize(self, px: Array) -> Array:
        """Undistort ``(N, 2)`` pixels to normalized pinhole coordinates ``(X/Z, Y/Z)`` (OpenCV).

        Only meaningful for rays less than 90 deg off-axis; callers check with :meth:`ray_angles`.
        """
        pts = np.ascontiguousarray(np.asarray(px, dtype=np.float64).reshape(-1, 1, 2))
        if self.model == "fisheye":
            und = cv2.fisheye.undistortPoints(pts, self.K, self.dist_coeffs)
        else:
            und = cv2.undistortPoints(pts, self.K, self.dist_coeffs)
        return np.asarray(und, dtype=np.float64).reshape(-1, 2)

    def rays(self, px: Array) -> Array:
        """Unit camera-frame rays ``(N, 3)`` through ``(N, 2)`` pixels (valid beyond 90 deg)."""
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if self.model != "fisheye":
            n = self.normalize(p)
            v = np.column_stack([n, np.ones(len(n))])
            unit: Array = v / np.linalg.norm(v, axis=1, keepdims=True)
            return unit
        out = np.empty((p.shape[0], 3))
        _fisheye_rays_kernel(np.ascontiguousarray(p), self._f_xy, self._c_xy, self._dist, out)
        return out

    def _theta_d(self, theta: float) -> float:
        """Fisheye distorted angle ``theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``."""
        return _theta_d_kernel(theta, self._dist)

    def beyond_angle(self, px: Array, angle_rad: float) -> NDArray[np.bool_]:
        """Which ``(N, 2)`` pixels see rays more than ``angle_rad`` off the optical axis."""
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        mx = (p[:, 0] - self.cx) / self.fx
        my = (p[:, 1] - self.cy) / self.fy
        if self.model == "fisheye":  # theta_d(theta) increases monotonically over the lens's range
            limit = self._theta_d(angle_rad)
            return np.asarray(np.hypot(mx, my) > limit)
        return np.asarray(self.ray_angles(p) > angle_rad)

    def ray_angles(self, px: Array) -> Array:
        """Off-axis angle (rad) of the rays through ``(N, 2)`` pixels."""
        r = self.rays(px)
        return np.asarray(np.arccos(np.clip(r[:, 2], -1.0, 1.0)), dtype=np.float64)


@jit
def _theta_d_kernel(theta: float, k: Array) -> float:
    """``theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` (Horner in ``theta^2``)."""
    t2 = theta * theta
    return float(theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))))


@jit
def _fisheye_project_kernel(
    p: Array,
    f_xy: Array,
    c_xy: Array,
    k: Array,
    max_angle: float,
    out: Array,
    valid: NDArray[np.bool_],
) -> None:
    """Fisheye projection of the ``(N, 3)`` camera-frame points ``p``: ``rho = |(x, y)|``,
    ``theta = atan2(rho, z)``, valid when ``theta < max_angle`` (NaN fails it); then
    ``(u, v) = f (x, y) theta_d / rho + c`` (``theta_d / rho`` taken as 1 on the axis), NaN for
    invalid rows."""
    for n in range(p.shape[0]):
        x, y = p[n, 0], p[n, 1]
        rho = math.hypot(x, y)
        theta = math.atan2(rho, p[n, 2])
        valid[n] = theta < max_angle
        if not valid[n]:
            out[n, 0] = out[n, 1] = np.nan
            continue
        scale = _theta_d_kernel(theta, k) / rho if rho > 1e-12 else 1.0
        out[n, 0] = f_xy[0] * x * scale + c_xy[0]
        out[n, 1] = f_xy[1] * y * scale + c_xy[1]


@jit
def _fisheye_rays_kernel(px: Array, f_xy: Array, c_xy: Array, k: Array, out: Array) -> None:
    """Fisheye rays: ``m = (px - c) / f``, ``theta_d = |m|``, ``theta`` from ``theta_d`` (Newton,
    :func:`_invert_fisheye_kernel`), ``out = (m sin(theta) / theta_d, cos(theta))``.

    Bit-identical to the numpy expression (same IEEE operations, the same libm functions).
    Separate loops, as numpy would run them, let the divisions vectorise and the libm calls
    pipeline (``sin`` and ``cos`` of one angle share a ``sincos`` call); one fused loop runs at
    half the speed."""
    n_px = px.shape[0]
    for n in range(n_px):
        out[n, 0] = (px[n, 0] - c_xy[0]) / f_xy[0]
        out[n, 1] = (px[n, 1] - c_xy[1]) / f_xy[1]
    theta_d = np.empty(n_px)
    for n in range(n_px):
        theta_d[n] = math.hypot(out[n, 0], out[n, 1])
    theta = np.empty(n_px)
    _invert_fisheye_kernel(theta_d, k, theta)
    for n in range(n_px):
        out[n, 2] = math.cos(theta[n])
        scale = math.sin(theta[n]) / theta_d[n] if theta_d[n] > 1e-12 else 1.0
        out[n, 0] *= scale
        out[n, 1] *= scale


@jit
def _invert_fisheye_kernel(theta_d: Array, k: Array, out: Array) -> None:
    """Solve ``theta (1 + k1 theta^2 + ... + k4 theta^8) = theta_d`` for theta (Newton from
    ``theta = theta_d``, at most 12 steps, stopping once a step is below 1e-15 rad)."""
    k1, k2, k3, k4 = k[0], k[1], k[2], k[3]
    if k1 == 0.0 and k2 == 0.0 and k3 == 0.0 and k4 == 0.0:  # no distortion: Newton's 1st step is 0
        out[:] = theta_d
        return
    for n in range(theta_d.shape[0]):
        target = theta_d[n]
        theta = target
        for _ in range(12):
            t2 = theta * theta
            f = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - target
            df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            if abs(df) < 1e-9:
                df = 1e-9
            step = f / df
            theta -= step
            if abs(step) < 1e-15:
                break
        out[n] = theta

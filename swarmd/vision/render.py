"""Rendered camera for simulation: the grayscale frame the real detector then runs on.

Given the true poses of all drones, the camera model and mount, and the servo angle, each frame
is painted far-to-near (painter's order, so nearer drones hide farther ones):

1. background: a cluttered panorama (blurred noise, rectangles, lines, marker-like dark
   squares) indexed by the camera's world yaw, so it turns with the camera;
2. per drone: a body silhouette (the convex hull of the projected marker prism, plus arms);
3. per marker facing the camera: the real ``cv2.aruco`` marker image with a one-cell white
   border, mapped *exactly* through the lens model. For every (super-sampled) pixel ``q`` of the
   marker's bounding box, the ray ``r = rays(q)`` (kept from recent boxes: it depends on the
   camera only) is intersected with the marker plane through the plane homography
   ``H = [a b o]`` (texture ``(u, v, 1)`` -> camera-frame point), i.e. ``(u, v, 1) ~ H^-1 r``;
   the texture is sampled there and box-filtered back to pixel size, which anti-aliases small
   markers. Brightness follows the viewing angle (Lambert-like);
4. optional horizontal motion blur of ``|omega| * exposure * fx`` pixels (camera yaw rate);
5. Gaussian sensor noise.

Pixel convention: the centre of pixel ``(i, j)`` is at ``(u, v) = (i, j)``, as in OpenCV.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from swarmd.jit import jit
from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import CameraMount
from swarmd.vision.markers import MARKERS_PER_DRONE, aruco_dictionary, drone_marker_corners_frd
from swarmd.vision.markers import NEXT_CORNER as _NEXT
from swarmd.vision.scene import CameraPose, DronePose, VisibleMarker, facing_markers

Array = NDArray[np.float64]
Image = NDArray[np.uint8]

_CELL_PX = 8  # texture pixels per marker cell
_MARKER_CELLS = 6  # 4x4 data bits + 1-cell black border each side (DICT_4X4_*)
_BLACK = 30.0
_WHITE = 215.0
_BODY_GREY = 65.0
_KEPT_MAX_SUBPX = 1 << 19  # 12 MB of rays: larger (very near) marker boxes are not kept
_PLATE_CORNERS = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])  # (x, y) signs


def _body_points_frd(radius_m: float, half_height_m: float) -> Array:
    """Body silhouette points in body FRD: 40 on the edges of the ``2 radius`` square prism of
    height ``2 half_height`` (its hull is the silhouette), then the inner and outer end of each
    arm (``radius`` and ``2.6 radius`` out along the diagonals, at the top of the body)."""
    r, z = radius_m, half_height_m
    s = np.linspace(-1.0, 1.0, 5)
    edge = [(a * r, b * r, c * z) for a in (-1, 1) for b in s for c in (-1, 1)]
    edge += [(b * r, a * r, c * z) for a in (-1, 1) for b in s for c in (-1, 1)]
    arms = []
    for k in range(MARKERS_PER_DRONE):
        a = (k + 0.5) * math.pi / 2
        d = np.array([math.cos(a), math.sin(a), 0.0])
        arms += [r * d - (0, 0, z), 2.6 * r * d - (0, 0, z)]
    return np.vstack([np.array(edge), np.array(arms)])


@jit
def _texture_coords(
    hom: Array, lim: float, tex_map: NDArray[np.float32], mask: NDArray[np.float32]
) -> None:
    """Texture pixel ``(u, v) = (h_x, h_y) / h_z`` of each homogeneous ``h = H^-1 r`` (N, 3) and
    ``mask`` 1 where the ray meets the plate in front of the camera (``h_z > 0``) inside the
    texture (``-0.5 <= u, v <= lim``); elsewhere mask 0 and ``(0, 0)``, a cheap texel to sample
    (inside the texture: no border handling) that the mask then zeroes."""
    for n in range(hom.shape[0]):
        hz = hom[n, 2]
        u = hom[n, 0] / hz if hz > 1e-12 else -1.0
        v = hom[n, 1] / hz if hz > 1e-12 else -1.0
        inside = -0.5 <= u <= lim and -0.5 <= v <= lim
        tex_map[n, 0] = u if inside else 0.0
        tex_map[n, 1] = v if inside else 0.0
        mask[n] = 1.0 if inside else 0.0


@jit
def _expose(
    frame: NDArray[np.float32], noise: NDArray[np.float32], dy: int, dx: int, out: Image
) -> None:
    """``out = uint8(clip(frame + noise[dy:, dx:], 0, 255))`` (float32 sum, truncation), in one
    pass over the frame instead of numpy's three."""
    lo, hi = np.float32(0.0), np.float32(255.0)
    for i in range(frame.shape[0]):
        for j in range(frame.shape[1]):
            out[i, j] = np.uint8(min(max(frame[i, j] + noise[dy + i, dx + j], lo), hi))


def _subpixel_grid(x0: int, y0: int, x1: int, y1: int, ss: int) -> Array:
    """Centres ``(u, v)`` of the ``ss x ss`` sub-pixels of pixels ``[x0, x1) x [y0, y1)``,
    ``(h ss, w ss, 2)``; exact binary fractions, so any sub-box equals its own grid."""
    grid = np.empty(((y1 - y0) * ss, (x1 - x0) * ss, 2))
    grid[:, :, 0] = x0 + (np.arange((x1 - x0) * ss) + 0.5) / ss - 0.5
    grid[:, :, 1] = (y0 + (np.arange((y1 - y0) * ss) + 0.5) / ss - 0.5)[:, None]
    return grid


@dataclass(frozen=True, slots=True, eq=False)
class _RayWindow:
    """Rays ``(h ss, w ss, 3)`` (read-only) through the sub-pixels of ``[x0, x1) x [y0, y1)``."""

    ss: int
    x0: int
    y0: int
    x1: int
    y1: int
    rays: Array

    def holds(self, x0: int, y0: int, x1: int, y1: int, ss: int) -> bool:
        return ss == self.ss and self.x0 <= x0 and self.y0 <= y0 and x1 <= self.x1 and y1 <= self.y1


class _GridRays:
    """Camera rays through the sub-pixel grids of marker boxes, reusing recent ones.

    A marker's box moves a few pixels a frame: each box is computed widened by ``margin_px`` and
    kept (the ``windows`` most recently used, up to ``_KEPT_MAX_SUBPX`` sub-pixels each); a box
    inside a kept window is sliced from it, equal to computing it afresh.
    """

    def __init__(self, camera: CameraModel, windows: int = 8, margin_px: int = 4) -> None:
        self._camera = camera
        self._windows = windows
        self._margin = margin_px
        self._kept: list[_RayWindow] = []  # least recently used first

    def __call__(self, x0: int, y0: int, x1: int, y1: int, ss: int) -> Array:
        """Rays ``(N, 3)`` through the box's sub-pixels, row-major (as :func:`_subpixel_grid`)."""
        win = next((w for w in self._kept if w.holds(x0, y0, x1, y1, ss)), None)
        if win is not None:
            self._kept.remove(win)
        else:
            cam, m = self._camera, self._margin
            wx0, wy0 = max(0, x0 - m), max(0, y0 - m)
            wx1, wy1 = min(cam.width, x1 + m), min(cam.height, y1 + m)
            grid = _subpixel_grid(wx0, wy0, wx1, wy1, ss)
            rays = cam.rays(grid).reshape(grid.shape[0], grid.shape[1], 3)
            rays.setflags(write=False)
            win = _RayWindow(ss, wx0, wy0, wx1, wy1, rays)
        if win.rays.shape[0] * win.rays.shape[1] <= _KEPT_MAX_SUBPX:
            self._kept.append(win)
            del self._kept[: max(0, len(self._kept) - self._windows)]
        box = win.rays[
            (y0 - win.y0) * ss : (y1 - win.y0) * ss, (x0 - win.x0) * ss : (x1 - win.x0) * ss
        ]
        return np.ascontiguousarray(box).reshape(-1, 3)


class RenderedCamera:
    """Renders ``camera``-sized grayscale frames of a scene of drones carrying ArUco markers."""

    def __init__(
        self,
        camera: CameraModel,
        mount: CameraMount,
        *,
        marker_size_m: float,
        body_radius_m: float,
        dictionary: str = "DICT_4X4_50",
        noise_sigma: float = 2.0,
        exposure_s: float = 0.008,
        background: str = "clutter",
        seed: int | None = None,
    ) -> None:
        if background not in ("clutter", "plain"):
            raise ValueError(f"background must be 'clutter' or 'plain', got {background!r}")
        self.camera = camera
        self.mount = mount
        self.marker_size_m = marker_size_m
        self.body_radius_m = body_radius_m
        self.noise_sigma = noise_sigma
        self.exposure_s = exposure_s
        self._dictionary = aruco_dictionary(dictionary)
        self._cells = self._dictionary.markerSize + 2
        self._rng = np.random.default_rng(seed)
        self._textures: dict[int, NDArray[np.float32]] = {}
        self._pano_width = max(camera.width, round(2 * math.pi * camera.fx))
        self._pano = self._make_background(background)
        self._body_frd = _body_points_frd(body_radius_m, 0.75 * marker_size_m)
        self._corners_frd = drone_marker_corners_frd(body_radius_m, marker_size_m)
        self._tex_px = (self._cells + 2) * _CELL_PX  # texture side: the plate's cells + border
        self._plate_m = marker_size_m * (self._cells + 2) / self._cells
        self._grid_rays = _GridRays(camera)
        pad = 32
        self._noise = self._rng.normal(
            0.0, max(noise_sigma, 1e-6), (camera.height + pad, camera.width + pad)
        ).astype(np.float32)
        if noise_sigma <= 0:
            self._noise[:] = 0.0

    # -- scene pieces -------------------------------------------------------------------------

    def _make_background(self, kind: str) -> NDArray[np.float32]:
        h, w = self.camera.height, self._pano_width
        rng = self._rng
        if kind == "plain":
            pano = np.full((h, w), 120.0, np.float32)
        else:
            low = rng.normal(0.0, 1.0, (h // 8 + 1, w // 8 + 1)).astype(np.float32)
            pano = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC) * 30.0 + 125.0
            for _ in range(w // 12):
                x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
                sx, sy = int(rng.integers(4, 90)), int(rng.integers(4, 90))
                cv2.rectangle(pano, (x, y), (x + sx, y + sy), float(rng.uniform(20, 235)), -1)
            for _ in range(w // 20):
                p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                cv2.line(pano, p0, p1, float(rng.uniform(0, 255)), int(rng.integers(1, 4)))
            for _ in range(w // 40):  # marker-like candidates: dark squares with bright blobs
                x, y, s = int(rng.integers(0, w)), int(rng.integers(0, h)), int(rng.integers(8, 30))
                cv2.rectangle(pano, (x, y), (x + s, y + s), 25.0, -1)
                c = s // 4
                cv2.rectangle(pano, (x + c, y + c), (x + 2 * c, y + 3 * c), 220.0, -1)
            pano = np.asarray(cv2.GaussianBlur(pano, (0, 0), 0.8), dtype=np.float32)
        ext = np.concatenate([pano, pano[:, : self.camera.width]], axis=1)
        return np.ascontiguousarray(np.clip(ext, 0, 255).astype(np.float32))

    def _texture(self, marker_id: int) -> NDArray[np.float32]:
        tex = self._textures.get(marker_id)
        if tex is None:
            img = cv2.aruco.generateImageMarker(
                self._dictionary, marker_id, self._cells * _CELL_PX, borderBits=1
            )
            img = cv2.copyMakeBorder(
                img, _CELL_PX, _CELL_PX, _CELL_PX, _CELL_PX, cv2.BORDER_CONSTANT, value=255
            )
            tex = (img.astype(np.float32) / 255.0) * (_WHITE - _BLACK) + _BLACK
            self._textures[marker_id] = tex
        return tex

    def _background(self, pose: CameraPose) -> NDArray[np.float32]:
        axis = pose.r_ned_cam[:, 2]
        yaw = math.atan2(float(axis[1]), float(axis[0]))
        x0 = round(yaw / (2 * math.pi) * self._pano_width) % self._pano_width
        return self._pano[:, x0 : x0 + self.camera.width].copy()

    def _bodies(
        self, pose: CameraPose, drones: Sequence[DronePose]
    ) -> tuple[Array, Array, NDArray[np.bool_]]:
        """Every drone's silhouette and arm points (:func:`_body_points_frd`) in the camera frame
        (J, P, 3), their pixels (J, P, 2) and whether they project (J, P)."""
        r_ned_frd = np.array([d.attitude.r_ned_frd() for d in drones]).reshape(-1, 3, 3)
        pos = np.array([d.pos_ned for d in drones], dtype=np.float64).reshape(-1, 1, 3)
        pts_cam = pose.to_cam(pos + self._body_frd @ r_ned_frd.transpose(0, 2, 1))
        px, valid = self.camera.project(pts_cam.reshape(-1, 3))
        n = len(self._body_frd)
        return pts_cam, px.reshape(-1, n, 2), valid.reshape(-1, n)

    def _paint_body(
        self, frame: NDArray[np.float32], pts_cam: Array, px: Array, valid: NDArray[np.bool_]
    ) -> None:
        """Paint one drone from its :meth:`_bodies` points: the hull, then the arms."""
        n_hull = len(self._body_frd) - 2 * MARKERS_PER_DRONE
        hull_px, hull_valid = px[:n_hull], valid[:n_hull]
        if hull_valid.sum() >= 3:
            # a point barely in front of a pinhole lens projects far out: keep it within int32
            fixed = np.clip(hull_px[hull_valid] * 16, -(2.0**30), 2.0**30).astype(np.int32)
            hull = cv2.convexHull(fixed)
            cv2.fillConvexPoly(frame, hull, _BODY_GREY, lineType=cv2.LINE_AA, shift=4)
        for k in range(n_hull, len(px), 2):
            if valid[k] and valid[k + 1]:
                mid = (pts_cam[k] + pts_cam[k + 1]) / 2
                depth = math.sqrt(mid.dot(mid))
                width = max(1, round(0.02 * self.camera.fx / max(depth, 0.1)))
                p0, p1 = (px[k : k + 2] * 16).astype(np.int64).tolist()
                cv2.line(frame, p0, p1, _BODY_GREY, width, cv2.LINE_AA, shift=4)

    def _plates(self, visible: Sequence[VisibleMarker]) -> tuple[Array, Array, NDArray[np.bool_]]:
        """Geometry of each visible marker's plate (the marker and its white border), all at once.

        Texture pixel ``(u, v)``'s centre is the camera-frame point ``o + u a + v b`` (``a``,
        ``b``: one texture pixel along the marker's x and -y axes, ``o``: the top-left pixel's
        centre), i.e. ``H = [a b o]`` maps ``(u, v, 1)`` to it. Returns ``H^-1`` (M, 3, 3), the
        plate corner pixels (M, 4, 2) and whether each corner projects (M, 4).
        """
        r_cam_mk = np.array([vm.r_cam_mk for vm in visible]).reshape(-1, 3, 3)
        centre = np.array([vm.centre_cam for vm in visible]).reshape(-1, 3)
        x_axis, y_axis = r_cam_mk[:, :, 0], r_cam_mk[:, :, 1]
        half, step = self._plate_m / 2, self._plate_m / self._tex_px
        o = centre - (half - step / 2) * x_axis + (half - step / 2) * y_axis
        h_inv = np.linalg.inv(np.stack([step * x_axis, -step * y_axis, o], axis=2))
        corners = centre[:, None] + half * (
            _PLATE_CORNERS[:, :1] * x_axis[:, None] + _PLATE_CORNERS[:, 1:] * y_axis[:, None]
        )
        px, valid = self.camera.project(corners.reshape(-1, 3))
        return h_inv, px.reshape(-1, 4, 2), valid.reshape(-1, 4)

    def _paint_marker(
        self, frame: NDArray[np.float32], vm: VisibleMarker, h_inv: Array, plate_px: Array
    ) -> None:
        tex = self._texture(vm.marker_id)
        cam = self.camera
        x0 = max(0, math.floor(plate_px[:, 0].min()) - 2)
        y0 = max(0, math.floor(plate_px[:, 1].min()) - 2)
        x1 = min(cam.width, math.ceil(plate_px[:, 0].max()) + 3)
        y1 = min(cam.height, math.ceil(plate_px[:, 1].max()) + 3)
        w, h = x1 - x0, y1 - y0
        if w <= 0 or h <= 0:
            return
        side_px = float(np.max(np.linalg.norm(plate_px - plate_px[_NEXT], axis=1)))
        ss = 4 if side_px < 32 else 2
        hom = self._grid_rays(x0, y0, x1, y1, ss) @ h_inv.T
        tex_map = np.empty((h * ss, w * ss, 2), np.float32)
        mask = np.empty((h * ss, w * ss), np.float32)
        _texture_coords(hom, self._tex_px - 0.5, tex_map.reshape(-1, 2), mask.reshape(-1))
        sampled = np.asarray(
            cv2.remap(tex, tex_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
            dtype=np.float32,
        )
        sampled *= mask
        sampled *= 0.55 + 0.45 * max(0.0, vm.cos_view)  # shade
        premul = cv2.resize(sampled, (w, h), interpolation=cv2.INTER_AREA)
        alpha = cv2.resize(mask, (w, h), interpolation=cv2.INTER_AREA)
        roi = frame[y0:y1, x0:x1]
        roi *= 1.0 - alpha
        roi += premul

    # -- public -------------------------------------------------------------------------------

    def render(
        self,
        observer: DronePose,
        servo_angle_rad: float,
        drones: Sequence[DronePose],
        *,
        angular_rate_rad_s: float = 0.0,
    ) -> Image:
        """The frame ``observer``'s camera sees (``drones`` may include the observer itself).

        ``angular_rate_rad_s``: the camera's yaw rate relative to the scene (servo rate plus body
        yaw rate minus the bearing rate of the target), for motion blur.
        """
        pose = CameraPose.of(observer, self.mount, servo_angle_rad)
        frame = self._background(pose)
        others = [d for d in drones if d.marker_id != observer.marker_id]
        visible = facing_markers(
            pose,
            self.camera,
            others,
            marker_size_m=self.marker_size_m,
            body_radius_m=self.body_radius_m,
            min_cos_view=0.0,
            corners_frd=self._corners_frd,
        )
        h_inv, plate_px, plate_valid = self._plates(visible)
        body_cam, body_px, body_valid = self._bodies(pose, others)
        centres = [pose.to_cam(np.asarray(d.pos_ned, dtype=np.float64)) for d in others]
        depth = [float(np.linalg.norm(c)) for c in centres]
        for j in sorted(range(len(others)), key=lambda i: -depth[i]):
            if depth[j] < 1e-3:
                continue
            self._paint_body(frame, body_cam[j], body_px[j], body_valid[j])
            faces = [m for m, vm in enumerate(visible) if vm.drone == j]
            for m in sorted(faces, key=lambda m: -float(np.linalg.norm(visible[m].centre_cam))):
                if plate_valid[m].all():
                    self._paint_marker(frame, visible[m], h_inv[m], plate_px[m])
        blur_px = abs(angular_rate_rad_s) * self.exposure_s * self.camera.fx
        if blur_px >= 1.5:
            frame = np.asarray(cv2.blur(frame, (round(blur_px), 1)), dtype=np.float32)
        dy = dx = 0  # without noise the noise image is zero
        if self.noise_sigma > 0:
            dy = int(self._rng.integers(0, self._noise.shape[0] - self.camera.height + 1))
            dx = int(self._rng.integers(0, self._noise.shape[1] - self.camera.width + 1))
        image = np.empty(frame.shape, np.uint8)
        _expose(np.ascontiguousarray(frame), self._noise, dy, dx, image)
        return image

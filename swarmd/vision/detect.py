"""ArUco marker detection and single-marker 3-D position in the camera frame.

Detection runs ``cv2.aruco.ArucoDetector`` (sub-pixel corner refinement) on the raw image, for
both lens models. The four corners are then undistorted to normalized pinhole coordinates (for
the fisheye lens with ``cv2.fisheye.undistortPoints``) and ``solvePnP`` with
``SOLVEPNP_IPPE_SQUARE`` (through ``cv2.solvePnPGeneric``, which returns both IPPE solutions)
recovers the marker pose ``X_cam = R x_mk + t``. ``t`` -- the marker centre -- is well determined
by the corner scale; the rotation of a small distant marker is not (the two IPPE solutions mirror
each other about the line of sight), so it is reported but never used for the drone centre.

Per-marker quality: distance ``|t|``, the mean side length in pixels, and the RMS reprojection
error in raw-image pixels (the solution projected back through the real lens model).
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from swarmd.jit import jit
from swarmd.vision.camera import CameraModel
from swarmd.vision.markers import NEXT_CORNER as _NEXT
from swarmd.vision.markers import aruco_dictionary, marker_corners_mk

Array = NDArray[np.float64]

PNP_MAX_ANGLE_RAD = np.radians(85.0)
"""Corners further off-axis than this are not undistorted to pinhole coordinates (tan blows up)."""
_add = np.add.reduce  # ndarray.sum / .all / .any without their Python wrappers (same reduction)
_all = np.logical_and.reduce
_any = np.logical_or.reduce


_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


@functools.lru_cache(maxsize=8)
def _corners_mk(size_m: float) -> Array:
    """:func:`marker_corners_mk`, built once per marker size (read-only)."""
    c = marker_corners_mk(size_m)
    c.setflags(write=False)
    return c


def _argmin(values: list[float]) -> int:
    """``np.argmin`` of a short list (the first NaN wins, as in numpy)."""
    best = 0
    for i, v in enumerate(values):
        if v != v:
            return i
        if v < values[best]:
            best = i
    return best


def _nanmin(values: list[float]) -> float:
    """``np.min`` of a short list (NaN propagates, as in numpy)."""
    return math.nan if any(v != v for v in values) else min(values)


def _nanmax(values: list[float]) -> float:
    """``np.max`` of a short list (NaN propagates, as in numpy)."""
    return math.nan if any(v != v for v in values) else max(values)


@dataclass(frozen=True, slots=True)
class MarkerQuality:
    """How trustworthy one marker's position is."""

    distance_m: float
    side_px: float
    reproj_err_px: float
    ambiguity: float = 1.0  # reprojection error ratio second/best IPPE solution (>= 1)


@dataclass(frozen=True, slots=True)
class MarkerDetection:
    """One detected marker: id, raw-image corners (TL, TR, BR, BL) and its camera-frame pose."""

    marker_id: int
    corners_px: Array  # (4, 2)
    position_cam: Array  # (3,) marker centre, camera frame (x right, y down, z forward), m
    rotation_cam: Array  # (3, 3) best IPPE solution R_cam_mk (ambiguous at range)
    quality: MarkerQuality


def estimate_marker_pose(
    corners_px: Array, camera: CameraModel, marker_size_m: float, marker_id: int = -1
) -> MarkerDetection | None:
    """Pose of one marker from its four raw-image corners; ``None`` when it cannot be solved.

    This is the one PnP path: the detector and the geometric (image-free) camera both use it.
    """
    corners = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    if not _all(np.isfinite(corners), axis=None):
        return None
    if camera.model == "fisheye" and camera.beyond_angle(corners, PNP_MAX_ANGLE_RAD).any():
        return None
    norm = camera.normalize(corners)
    object_mk = _corners_mk(marker_size_m)
    ok, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        object_mk, norm.reshape(4, 1, 2), _EYE3, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if not ok or len(tvecs) == 0:
        return None
    errs_list = np.asarray(errs, dtype=np.float64).ravel().tolist()
    best = _argmin(errs_list) if len(errs_list) == len(tvecs) else 0
    t = np.asarray(tvecs[best], dtype=np.float64).reshape(3)
    t0, t1, t2 = t.tolist()
    if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2)) or t2 <= 0.0:
        return None
    rot, _ = cv2.Rodrigues(np.asarray(rvecs[best], dtype=np.float64))
    reproj, valid = camera.project(object_mk @ rot.T + t)
    if not _all(valid, axis=None):
        return None
    d = reproj - corners
    reproj_err = math.sqrt(
        float(_add(_add(d * d, axis=1), axis=None)) / 4.0
    )  # RMS over the 4 corners
    ambiguity = 1.0
    if len(errs_list) >= 2:
        lo, hi = _nanmin(errs_list), _nanmax(errs_list)
        ambiguity = hi / max(lo, 1e-12)
    s = corners - corners[_NEXT]
    sides = np.sqrt(_add(s * s, axis=1))
    quality = MarkerQuality(
        distance_m=math.sqrt(float(t @ t)),
        side_px=float(_add(sides, axis=None)) / 4.0,
        reproj_err_px=reproj_err,
        ambiguity=ambiguity,
    )
    return MarkerDetection(marker_id, corners, t, np.asarray(rot, dtype=np.float64), quality)


def refine_corners(
    gray: NDArray[np.uint8], corners_px: Array, cells: int = 6, iterations: int = 2
) -> Array:
    """Re-locate markers' corners as intersections of their four fitted outer edges.

    ``cv2.aruco``'s sub-pixel refinement pulls the corners of small markers (10-20 px) 0.3-0.6 px
    inwards (its window reaches the data bits), which biases the distance by several percent.
    Here each side's edge between the black border and the white margin is located along its
    outward normal ``n`` at 12 points of the middle 60 % of the side, as the centroid of the
    positive intensity gradient over ``+-0.8`` cell; a line is fitted through those points
    (principal axis) and adjacent lines are intersected; a second iteration re-centres the
    search on the refined sides. Corners that would move by more than half a cell keep their
    previous position. ``corners_px``: ``(4, 2)`` or ``(N, 4, 2)``, all markers in one batch.
    """
    c = np.asarray(corners_px, dtype=np.float64)
    single = c.ndim == 2
    c = c.reshape(-1, 4, 2)
    if c.shape[0] == 0:
        return c
    for _ in range(iterations):
        c = _refine_once(gray, c, cells)
    return c[0] if single else c


_ALONG = np.linspace(0.2, 0.8, 12)
_ACROSS = np.linspace(-0.8, 0.8, 13)  # x cell size
_ACROSS_MID = (_ACROSS[:-1] + _ACROSS[1:]) / 2


def _refine_once(gray: NDArray[np.uint8], c: Array, cells: int) -> Array:
    """One edge-fit pass over ``(N, 4, 2)`` corners: sample points (kernel), the intensity
    profiles across the edges (``cv2.remap``, bilinear), the line fits (kernel)."""
    n, k, m = c.shape[0], _ALONG.size, _ACROSS.size
    map_x = np.empty((n * 4 * k, m), np.float32)
    map_y = np.empty((n * 4 * k, m), np.float32)
    base = np.empty((n, 4, k, 2))
    normal = np.empty((n, 4, 2))
    cell = np.empty(n)
    usable = np.empty(n, np.bool_)
    _edge_sample_points(c, float(cells), _ALONG, _ACROSS, map_x, map_y, base, normal, cell, usable)
    prof = cv2.remap(gray, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = np.empty_like(c)
    _fit_corners(np.asarray(prof, np.uint8), c, base, normal, cell, usable, _ACROSS_MID, out)
    return out


@jit
def _edge_sample_points(
    c: Array,
    cells: float,
    along: Array,
    across: Array,
    map_x: NDArray[np.float32],
    map_y: NDArray[np.float32],
    base: Array,
    normal: Array,
    cell: Array,
    usable: NDArray[np.bool_],
) -> None:
    """Where to sample each side's edge profile. Side ``i`` runs from corner ``i`` to ``i + 1``
    (length ``L``); cell ``= mean(L) / cells``; ``n`` is its unit normal pointing away from the
    corners' centroid. ``base[q, i, a] = c_i + along[a] (c_{i+1} - c_i)``; profile row
    ``(q, i, a)`` samples ``base + across[b] cell n`` (into ``map_x``/``map_y``)."""
    n_along, n_across = along.shape[0], across.shape[0]
    for q in range(c.shape[0]):
        mx = (c[q, 0, 0] + c[q, 1, 0] + c[q, 2, 0] + c[q, 3, 0]) / 4.0
        my = (c[q, 0, 1] + c[q, 1, 1] + c[q, 2, 1] + c[q, 3, 1]) / 4.0
        total, shortest = 0.0, np.inf
        for i in range(4):
            vx, vy = c[q, (i + 1) % 4, 0] - c[q, i, 0], c[q, (i + 1) % 4, 1] - c[q, i, 1]
            length = math.sqrt(vx * vx + vy * vy)
            total += length
            shortest = min(shortest, length)
            d = max(length, 1e-9)
            nx, ny = vy / d, -vx / d
            if nx * (c[q, i, 0] - mx) + ny * (c[q, i, 1] - my) < 0.0:
                nx, ny = -nx, -ny
            normal[q, i, 0], normal[q, i, 1] = nx, ny
        cell[q] = total / 4.0 / cells
        usable[q] = cell[q] >= 1.0 and shortest > 1e-6
        for i in range(4):
            vx, vy = c[q, (i + 1) % 4, 0] - c[q, i, 0], c[q, (i + 1) % 4, 1] - c[q, i, 1]
            nx, ny = normal[q, i, 0], normal[q, i, 1]
            for a in range(n_along):
                bx = c[q, i, 0] + along[a] * vx
                by = c[q, i, 1] + along[a] * vy
                base[q, i, a, 0], base[q, i, a, 1] = bx, by
                row = (q * 4 + i) * n_along + a
                for b in range(n_across):
                    off = across[b] * cell[q]
                    map_x[row, b] = bx + off * nx
                    map_y[row, b] = by + off * ny


@jit
def _fit_corners(
    prof: NDArray[np.uint8],
    c: Array,
    base: Array,
    normal: Array,
    cell: Array,
    usable: NDArray[np.bool_],
    across_mid: Array,
    out: Array,
) -> None:
    """Corners from the edge profiles of :func:`_edge_sample_points`.

    Along each profile the edge is the centroid of the positive intensity steps
    ``g_b = max(0, p_{b+1} - p_b)`` at the steps' mid offsets: ``s = sum g_b across_mid_b /
    sum g_b`` cells along ``n`` from the base point (profiles without a step are skipped; a
    marker needs >= 3 per side). A line is fitted through each side's edge points (their mean
    and principal direction ``0.5 atan2(2 Sxy, Sxx - Syy)``), and corner ``i`` is where the
    lines of sides ``i - 1`` and ``i`` cross; it is kept only if it moves by <= half a cell."""
    n_along, n_steps = base.shape[2], across_mid.shape[0]
    mean = np.empty((4, 2))
    direction = np.empty((4, 2))
    edge = np.empty((n_along, 2))
    ok = np.empty(n_along, np.bool_)
    for q in range(c.shape[0]):
        good = usable[q]
        for i in range(4):
            count = 0
            sx, sy = 0.0, 0.0
            for a in range(n_along):
                row = (q * 4 + i) * n_along + a
                weight, moment = 0.0, 0.0
                for b in range(n_steps):
                    g = max(float(prof[row, b + 1]) - float(prof[row, b]), 0.0)
                    weight += g
                    moment += g * across_mid[b]
                ok[a] = weight > 1e-6
                shift = moment / max(weight, 1e-12) * cell[q]
                edge[a, 0] = base[q, i, a, 0] + shift * normal[q, i, 0]
                edge[a, 1] = base[q, i, a, 1] + shift * normal[q, i, 1]
                if ok[a]:
                    count += 1
                    sx += edge[a, 0]
                    sy += edge[a, 1]
            if count < 3:
                good = False
            mean[i, 0], mean[i, 1] = sx / max(count, 1), sy / max(count, 1)
            sxx, syy, sxy = 0.0, 0.0, 0.0
            for a in range(n_along):
                if ok[a]:
                    dx, dy = edge[a, 0] - mean[i, 0], edge[a, 1] - mean[i, 1]
                    sxx += dx * dx
                    syy += dy * dy
                    sxy += dx * dy
            angle = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
            direction[i, 0], direction[i, 1] = math.cos(angle), math.sin(angle)
        for i in range(4):
            out[q, i, 0], out[q, i, 1] = c[q, i, 0], c[q, i, 1]
            if not good:
                continue
            p = (i + 3) % 4  # corner i = side p (p1 + s d1) crossing side i (p2 + u d2)
            d1x, d1y, d2x, d2y = direction[p, 0], direction[p, 1], direction[i, 0], direction[i, 1]
            det = d2x * d1y - d1x * d2y
            if abs(det) < 1e-6:
                continue
            rx, ry = mean[i, 0] - mean[p, 0], mean[i, 1] - mean[p, 1]
            s = (d2x * ry - d2y * rx) / det
            x, y = mean[p, 0] + s * d1x, mean[p, 1] + s * d1y
            if math.hypot(x - c[q, i, 0], y - c[q, i, 1]) <= 0.5 * cell[q]:
                out[q, i, 0], out[q, i, 1] = x, y


def prepare() -> None:
    """Compile the detection path's kernels now (or load them from the disk cache): corner
    refinement and the fisheye lens model's projections (pose check, rays, angle limit)."""
    gray = np.zeros((32, 32), np.uint8)
    gray[8:24, 8:24] = 255
    square = np.array([[8.0, 8.0], [24.0, 8.0], [24.0, 24.0], [8.0, 24.0]])
    refine_corners(gray, square)
    lens = CameraModel(20.0, 20.0, 16.0, 16.0, 32, 32, (0.0,) * 4, "fisheye")
    estimate_marker_pose(square, lens, 0.1)
    lens.rays(square)


def _detector_parameters() -> cv2.aruco.DetectorParameters:
    """Detector settings tuned for small (10-40 px) markers on an 800x600 frame in <= 5 ms.

    Two adaptive-threshold passes (window 3 and 13 px, constant 12) instead of OpenCV's three
    (measured: same detection rate of small markers, less than half the time); 8 px per cell
    when sampling the bits (better decoding of 10 px markers); sub-pixel corner refinement as the
    starting point of :func:`refine_corners` (together: lowest centre error on rendered frames).
    """
    p = cv2.aruco.DetectorParameters()
    p.adaptiveThreshWinSizeMin = 3
    p.adaptiveThreshWinSizeMax = 13
    p.adaptiveThreshWinSizeStep = 10
    p.adaptiveThreshConstant = 12
    p.perspectiveRemovePixelPerCell = 8
    p.perspectiveRemoveIgnoredMarginPerCell = 0.2
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    p.cornerRefinementWinSize = 3
    p.cornerRefinementMinAccuracy = 0.01
    p.cornerRefinementMaxIterations = 30
    return p


Roi = tuple[int, int, int, int]
"""Region of interest ``(x0, y0, x1, y1)`` in pixels, half-open."""


class MarkerDetector:
    """A reusable detector for one camera: holds the ``cv2.aruco`` detector (not thread-safe:
    one instance per thread).

    ``wanted_ids`` (optional): only these ids get corner refinement and a pose; the others --
    clutter that happens to decode, markers of other swarms -- are counted per id in
    :attr:`unwanted` and left out.
    """

    def __init__(
        self,
        camera: CameraModel,
        marker_size_m: float,
        dictionary: str = "DICT_4X4_50",
        *,
        min_side_px: float = 6.0,
        edge_refinement: bool = True,
        wanted_ids: Collection[int] | None = None,
    ) -> None:
        if marker_size_m <= 0:
            raise ValueError(f"marker size must be > 0 m, got {marker_size_m}")
        self.camera = camera
        self.marker_size_m = marker_size_m
        self.dictionary = dictionary
        self.min_side_px = min_side_px
        self.edge_refinement = edge_refinement
        self.wanted_ids = None if wanted_ids is None else frozenset(wanted_ids)
        self.unwanted: Counter[int] = Counter()
        self._params = _detector_parameters()
        aruco_dict = aruco_dictionary(dictionary)
        self._cells = aruco_dict.markerSize + 2
        self._detector = cv2.aruco.ArucoDetector(aruco_dict, self._params)
        self._perimeter_rate = -1.0

    def _set_min_perimeter(self, image_max_side_px: int) -> None:
        rate = min(1.0, 4.0 * self.min_side_px / max(1, image_max_side_px))
        if abs(rate - self._perimeter_rate) > 1e-9:
            self._params.minMarkerPerimeterRate = rate
            self._detector.setDetectorParameters(self._params)
            self._perimeter_rate = rate

    def detect(
        self, gray: NDArray[np.uint8], roi: Roi | None = None, *, upscale: int = 1
    ) -> list[MarkerDetection]:
        """Detect markers in ``gray`` (optionally only inside ``roi``, ``upscale``-times enlarged).

        Corners are always returned in full-image pixel coordinates. Markers whose pose cannot
        be solved are left out.
        """
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"expected a 2-D uint8 grayscale image, got {gray.dtype} {gray.shape}")
        x0, y0 = 0, 0
        img: NDArray[np.uint8] = gray
        if roi is not None:
            x0, y0 = max(0, int(roi[0])), max(0, int(roi[1]))
            x1, y1 = min(gray.shape[1], int(roi[2])), min(gray.shape[0], int(roi[3]))
            if x1 - x0 < 8 or y1 - y0 < 8:
                return []
            img = gray[y0:y1, x0:x1]
        if upscale > 1:
            img = np.asarray(
                cv2.resize(img, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_LINEAR),
                dtype=np.uint8,
            )
        self._set_min_perimeter(max(img.shape))
        corners_list, ids, _ = self._detector.detectMarkers(img)
        if ids is None:
            return []
        id_list = [int(i) for i in ids.ravel()]
        all_corners = np.array(corners_list, dtype=np.float64).reshape(-1, 4, 2)
        if self.wanted_ids is not None:
            keep = [k for k, i in enumerate(id_list) if i in self.wanted_ids]
            for k in set(range(len(id_list))) - set(keep):
                self.unwanted[id_list[k]] += 1
            id_list = [id_list[k] for k in keep]
            all_corners = all_corners[keep]
            if not id_list:
                return []
        if upscale > 1:
            all_corners = (all_corners + 0.5) / upscale - 0.5  # pixel centres at integers
        all_corners += (x0, y0)
        if self.edge_refinement:
            all_corners = refine_corners(gray, all_corners, self._cells)
        out: list[MarkerDetection] = []
        for c, marker_id in zip(all_corners, id_list, strict=True):
            det = estimate_marker_pose(c, self.camera, self.marker_size_m, marker_id)
            if det is not None:
                out.append(det)
        return out


def detect_markers(
    gray: NDArray[np.uint8],
    camera: CameraModel,
    marker_size_m: float = 0.1,
    dictionary: str = "DICT_4X4_50",
    *,
    roi: Roi | None = None,
) -> list[MarkerDetection]:
    """Detect every marker of ``dictionary`` in ``gray`` and solve its camera-frame position.

    A convenience over :class:`MarkerDetector` (which the camera task keeps, one per thread).
    """
    return MarkerDetector(camera, marker_size_m, dictionary).detect(gray, roi)


def group_by_id(detections: Sequence[MarkerDetection]) -> dict[int, list[MarkerDetection]]:
    """Detections grouped by marker id (each drone's markers share one id)."""
    groups: dict[int, list[MarkerDetection]] = {}
    for d in detections:
        groups.setdefault(d.marker_id, []).append(d)
    return groups

"""Per-frame marker search: full frame, or regions of interest around where markers should be.

A full-frame ArUco search costs a few milliseconds on 800x600; the markers of the tracked
neighbours occupy a few hundred pixels of it. :class:`DetectionPipeline` searches only windows
around the markers found in the previous frame (and around externally supplied predictions),
and the whole frame every ``full_frame_every`` frames or whenever nothing is being tracked.
A window around a small drone in which nothing was found is searched again at twice the
resolution, which decodes some far (~10 px) markers the native pass misses. Pure and
synchronous: the camera task runs it in its worker thread.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence

import numpy as np
from numpy.typing import NDArray

from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import Attitude, CameraMount
from swarmd.vision.detect import MarkerDetection, MarkerDetector, Roi

_DRONE_PER_MARKER = 2.5  # drone width / marker side, for windows around tracked markers
_UPSCALE_BELOW_PX = 16.0 * _DRONE_PER_MARKER  # drones this small (markers < 16 px): x2 search


def _merge(rois: Sequence[Roi]) -> list[Roi]:
    """Union overlapping windows until none overlap."""
    boxes = [list(r) for r in rois]
    merged = True
    while merged:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    boxes[i] = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return [(b[0], b[1], b[2], b[3]) for b in boxes]


class DetectionPipeline:
    """Marker detection with ROI tracking and a periodic full-frame pass (one per thread)."""

    def __init__(
        self,
        camera: CameraModel,
        marker_size_m: float,
        dictionary: str = "DICT_4X4_50",
        *,
        min_side_px: float = 6.0,
        full_frame_every: int = 20,
        roi_margin: float = 1.5,
        wanted_ids: Collection[int] | None = None,
    ) -> None:
        self.camera = camera
        self.detector = MarkerDetector(
            camera, marker_size_m, dictionary, min_side_px=min_side_px, wanted_ids=wanted_ids
        )
        self.full_frame_every = max(1, full_frame_every)
        self.roi_margin = roi_margin
        self._tracked: list[tuple[NDArray[np.float64], float]] = []  # (centre_px, drone_size_px)
        self._since_full = 0  # a first frame with hints is searched in windows
        self.full_passes = 0
        self.roi_passes = 0
        self.upscaled_passes = 0

    def _window(self, centre: NDArray[np.float64], size_px: float) -> tuple[Roi, bool]:
        """Window of half-size ``roi_margin * drone size`` and whether to search it upscaled."""
        half = max(24.0, self.roi_margin * size_px)
        x, y = float(centre[0]), float(centre[1])
        roi = (int(x - half), int(y - half), math.ceil(x + half), math.ceil(y + half))
        return roi, size_px < _UPSCALE_BELOW_PX

    def process(
        self, gray: NDArray[np.uint8], hints: Sequence[tuple[float, float, float]] = ()
    ) -> list[MarkerDetection]:
        """Markers in ``gray``; ``hints``: predicted ``(u_px, v_px, drone_size_px)`` windows."""
        windows = [self._window(c, s) for c, s in self._tracked]
        windows += [self._window(np.array([u, v]), s) for u, v, s in hints]
        if self._since_full >= self.full_frame_every or not windows:
            self._since_full = 1
            self.full_passes += 1
            found = self.detector.detect(gray)
        else:
            self._since_full += 1
            self.roi_passes += 1
            found = []
            small = {r for r, up in windows if up}
            for roi in _merge([r for r, _ in windows]):
                in_roi = self.detector.detect(gray, roi)
                if not in_roi and any(_inside(s, roi) for s in small):
                    in_roi = self.detector.detect(gray, roi, upscale=2)
                    self.upscaled_passes += 1
                found += in_roi
            found = _dedupe(found)
        self._tracked = [
            (d.corners_px.mean(axis=0), max(d.quality.side_px, 8.0) * _DRONE_PER_MARKER)
            for d in found
        ]
        return found


def _inside(a: Roi, b: Roi) -> bool:
    return a[0] >= b[0] and a[1] >= b[1] and a[2] <= b[2] and a[3] <= b[3]


def _dedupe(found: list[MarkerDetection]) -> list[MarkerDetection]:
    out: list[MarkerDetection] = []
    for d in found:
        c = d.corners_px.mean(axis=0)
        if all(
            o.marker_id != d.marker_id or float(np.linalg.norm(o.corners_px.mean(axis=0) - c)) > 2
            for o in out
        ):
            out.append(d)
    return out


def predicted_windows(
    rel_pos_ned: NDArray[np.float64],
    camera: CameraModel,
    mount: CameraMount,
    servo_angle_rad: float,
    attitude: Attitude,
    body_radius_m: float,
) -> list[tuple[float, float, float] | None]:
    """Where drones at the ``(M, 3)`` rows of ``rel_pos_ned`` (level NED, from the own body
    centre) appear: ``(u, v, size_px)`` per row, ``None`` for a row outside the image (or not
    finite). ``p_cam = (p_ned - lens_ned) R_ned_cam`` with one rotation for all rows, and
    ``size_px = 2 r fx / |p_cam|``. Feed to :meth:`DetectionPipeline.process`."""
    r_ned_frd = attitude.r_ned_frd()
    lens_ned = r_ned_frd @ mount.lens_frd(servo_angle_rad)
    r_ned_cam = r_ned_frd @ mount.r_frd_cam(servo_angle_rad)
    p_cam = (np.asarray(rel_pos_ned, dtype=np.float64).reshape(-1, 3) - lens_ned) @ r_ned_cam
    px, valid = camera.project(p_cam)
    seen = valid & camera.contains(px)
    dist = np.sqrt(np.einsum("ij,ij->i", p_cam, p_cam))
    size = 2.0 * body_radius_m * camera.fx / np.maximum(dist, 0.05)
    return [
        (float(px[k, 0]), float(px[k, 1]), float(size[k])) if seen[k] else None
        for k in range(p_cam.shape[0])
    ]

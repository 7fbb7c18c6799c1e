"""Fast image-free camera for large simulation sweeps.

For every marker facing the camera and not hidden behind another drone: project its corners
exactly, add Gaussian corner noise (``pixel_sigma_px`` per axis), keep it with probability

    P(detect) = 1 / (1 + exp(-(s - s_min) / s_soft)),   s = shortest projected side in px,

and run the very same PnP path as the real detector
(:func:`swarmd.vision.detect.estimate_marker_pose`). Output: the detector's
:class:`~swarmd.vision.detect.MarkerDetection` list, so everything downstream is identical.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import CameraMount
from swarmd.vision.detect import MarkerDetection, estimate_marker_pose
from swarmd.vision.markers import NEXT_CORNER as _NEXT
from swarmd.vision.markers import drone_marker_corners_frd
from swarmd.vision.scene import CameraPose, DronePose, facing_markers, occluded_markers

_NEXT_INDEX: tuple[int, ...] = tuple(_NEXT.tolist())


def _shortest_side_sq(corners: list[list[float]]) -> float:
    """Smallest squared side ``min_k |c_k - c_next(k)|^2`` of four finite corners (px^2).

    The sums ``dx^2 + dy^2`` in floats are those of ``ndarray.sum(axis=1)`` over ``(4, 2)``.
    """
    sides = []
    for (x0, y0), k in zip(corners, _NEXT_INDEX, strict=True):
        x1, y1 = corners[k]
        dx, dy = x0 - x1, y0 - y1
        sides.append(dx * dx + dy * dy)
    return min(sides)


class GeometricCamera:
    """Simulated detections from true poses, without an image."""

    def __init__(
        self,
        camera: CameraModel,
        mount: CameraMount,
        *,
        marker_size_m: float,
        body_radius_m: float,
        pixel_sigma_px: float = 0.5,
        min_marker_px: float = 7.0,
        softness_px: float = 1.5,
        seed: int | None = None,
    ) -> None:
        self.camera = camera
        self.mount = mount
        self.marker_size_m = marker_size_m
        self.body_radius_m = body_radius_m
        self.pixel_sigma_px = pixel_sigma_px
        self.min_marker_px = min_marker_px
        self.softness_px = softness_px
        self._rng = np.random.default_rng(seed)
        self._corners_frd = drone_marker_corners_frd(body_radius_m, marker_size_m)

    def detect_probability(self, shortest_side_px: float) -> float:
        """The probability of detecting a marker whose shortest side is ``shortest_side_px``."""
        z = (shortest_side_px - self.min_marker_px) / self.softness_px
        return 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z))))

    def observe(
        self, observer: DronePose, servo_angle_rad: float, drones: Sequence[DronePose]
    ) -> list[MarkerDetection]:
        """The markers ``observer``'s camera detects (``drones`` may include ``observer``)."""
        pose = CameraPose.of(observer, self.mount, servo_angle_rad)
        out: list[MarkerDetection] = []
        facing = facing_markers(
            pose,
            self.camera,
            drones,
            marker_size_m=self.marker_size_m,
            body_radius_m=self.body_radius_m,
            skip_marker_id=observer.marker_id,
            corners_frd=self._corners_frd,
        )
        hidden = occluded_markers(facing, pose, drones, self.body_radius_m, observer.marker_id)
        for vm, is_hidden in zip(facing, hidden, strict=True):
            if is_hidden:
                continue
            shortest = math.sqrt(_shortest_side_sq(vm.corners_px.tolist()))
            if self._rng.random() >= self.detect_probability(shortest):
                continue
            noisy = vm.corners_px + self._rng.normal(0.0, self.pixel_sigma_px, (4, 2))
            det = estimate_marker_pose(noisy, self.camera, self.marker_size_m, vm.marker_id)
            if det is not None:
                out.append(det)
        return out

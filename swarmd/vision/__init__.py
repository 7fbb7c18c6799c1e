"""Active vision: ArUco detection, the camera model and frame chain, rendered/geometric cameras.

Public entry points::

    from swarmd.vision import CameraModel, detect_markers
    camera = CameraModel(fx=305.6, fy=305.6, cx=400, cy=300, model="fisheye", distortion=(0,) * 4)
    for d in detect_markers(gray, camera, marker_size_m=0.1, dictionary="DICT_4X4_50"):
        d.marker_id, d.corners_px, d.position_cam, d.quality

Names are imported lazily, so loading the configuration schema (which imports
:mod:`swarmd.vision.config`) does not pull in OpenCV.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from swarmd.vision.camera import CameraModel as CameraModel
    from swarmd.vision.chain import Attitude as Attitude
    from swarmd.vision.chain import CameraMount as CameraMount
    from swarmd.vision.detect import MarkerDetection as MarkerDetection
    from swarmd.vision.detect import MarkerDetector as MarkerDetector
    from swarmd.vision.detect import MarkerQuality as MarkerQuality
    from swarmd.vision.detect import detect_markers as detect_markers
    from swarmd.vision.detect import estimate_marker_pose as estimate_marker_pose
    from swarmd.vision.geometric import GeometricCamera as GeometricCamera
    from swarmd.vision.history import AttitudeHistory as AttitudeHistory
    from swarmd.vision.history import HistoryError as HistoryError
    from swarmd.vision.history import ServoHistory as ServoHistory
    from swarmd.vision.history import TimeHistory as TimeHistory
    from swarmd.vision.measure import CentreEstimate as CentreEstimate
    from swarmd.vision.measure import DetectionBuilder as DetectionBuilder
    from swarmd.vision.pipeline import DetectionPipeline as DetectionPipeline
    from swarmd.vision.pipeline import predicted_windows as predicted_windows
    from swarmd.vision.render import RenderedCamera as RenderedCamera
    from swarmd.vision.scene import CameraPose as CameraPose
    from swarmd.vision.scene import DronePose as DronePose
    from swarmd.vision.task import CameraError as CameraError
    from swarmd.vision.task import CameraTask as CameraTask
    from swarmd.vision.task import Frame as Frame
    from swarmd.vision.task import FrameSource as FrameSource
    from swarmd.vision.task import OpenCvFrameSource as OpenCvFrameSource
    from swarmd.vision.task import PushFrameSource as PushFrameSource
    from swarmd.vision.task import camera_task_from_config as camera_task_from_config
    from swarmd.vision.task import topic_publisher as topic_publisher

_EXPORTS = {
    "CameraModel": "swarmd.vision.camera",
    "Attitude": "swarmd.vision.chain",
    "CameraMount": "swarmd.vision.chain",
    "MarkerDetection": "swarmd.vision.detect",
    "MarkerDetector": "swarmd.vision.detect",
    "MarkerQuality": "swarmd.vision.detect",
    "detect_markers": "swarmd.vision.detect",
    "estimate_marker_pose": "swarmd.vision.detect",
    "GeometricCamera": "swarmd.vision.geometric",
    "AttitudeHistory": "swarmd.vision.history",
    "HistoryError": "swarmd.vision.history",
    "ServoHistory": "swarmd.vision.history",
    "TimeHistory": "swarmd.vision.history",
    "CentreEstimate": "swarmd.vision.measure",
    "DetectionBuilder": "swarmd.vision.measure",
    "DetectionPipeline": "swarmd.vision.pipeline",
    "predicted_windows": "swarmd.vision.pipeline",
    "RenderedCamera": "swarmd.vision.render",
    "CameraPose": "swarmd.vision.scene",
    "DronePose": "swarmd.vision.scene",
    "CameraError": "swarmd.vision.task",
    "CameraTask": "swarmd.vision.task",
    "Frame": "swarmd.vision.task",
    "FrameSource": "swarmd.vision.task",
    "OpenCvFrameSource": "swarmd.vision.task",
    "PushFrameSource": "swarmd.vision.task",
    "camera_task_from_config": "swarmd.vision.task",
    "topic_publisher": "swarmd.vision.task",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)

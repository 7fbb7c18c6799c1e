"""Camera intrinsics, mounting and detector settings (per drone and swarm-wide)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from swarmd.config.base import Section

Vec3Tuple = tuple[float, float, float]


class CameraConfig(Section):
    """One drone's camera: intrinsics (pixels) and its mounting on the servo (body FRD, metres).

    Defaults model the paper's camera: monochrome 800x600, ~150 deg horizontal FOV through an
    equidistant fisheye lens (``fx = 400 px / 75 deg``).
    """

    model: Literal["pinhole", "fisheye"] = "fisheye"
    width_px: int = Field(800, gt=0)
    height_px: int = Field(600, gt=0)
    fx_px: float = Field(305.6, gt=0)
    fy_px: float = Field(305.6, gt=0)
    cx_px: float = Field(400.0, ge=0)
    cy_px: float = Field(300.0, ge=0)
    distortion: tuple[float, ...] = Field((0.0, 0.0, 0.0, 0.0), description="OpenCV coefficients")
    servo_offset_frd_m: Vec3Tuple = Field(
        (0.0, 0.0, -0.08), description="servo axis position in the body frame, m"
    )
    lens_offset_m: float = Field(0.03, ge=0, description="lens distance from the servo axis, m")
    mount_yaw_deg: float = Field(0.0, description="camera yaw in the body at servo angle 0, deg")
    mount_pitch_deg: float = Field(
        0.0, ge=-90, le=90, description="camera tilt on the servo, positive = looking up, deg"
    )
    device: str = Field(
        "/dev/video0", description="V4L2 device, GStreamer pipeline (contains '!') or video file"
    )
    exposure: float | None = Field(None, description="manual exposure (driver units), None = auto")
    gain: float | None = Field(None, description="manual gain (driver units), None = auto")
    fps: float = Field(30.0, gt=0, le=240)
    capture_latency_s: float = Field(
        0.02,
        ge=0,
        le=0.5,
        description="mid-exposure to frame-grab delay, subtracted from stamps (a 30 fps USB "
        "camera: half the exposure, the readout and the transfer, ~20 ms; measure yours), s",
    )

    @model_validator(mode="after")
    def _principal_point_inside(self) -> CameraConfig:
        if not (self.cx_px < self.width_px and self.cy_px < self.height_px):
            raise ValueError(
                f"principal point (cx_px, cy_px) = ({self.cx_px}, {self.cy_px}) must lie inside "
                f"the {self.width_px}x{self.height_px} image"
            )
        if self.model == "fisheye" and len(self.distortion) != 4:
            raise ValueError("fisheye distortion needs exactly 4 coefficients (k1..k4)")
        if self.model == "pinhole" and len(self.distortion) not in (0, 4, 5, 8):
            raise ValueError("pinhole distortion needs 0, 4, 5 or 8 coefficients (k1 k2 p1 p2 ...)")
        return self


class ServoConfig(Section):
    """The camera's yaw servo (Dynamixel-class bus servo, 300 deg range with encoder)."""

    id: int = Field(1, ge=0, le=252, description="bus id")
    min_deg: float = Field(-150.0, description="lowest reachable angle from the mount, deg")
    max_deg: float = Field(150.0, description="highest reachable angle from the mount, deg")
    max_rate_dps: float = Field(240.0, gt=0, description="commanded slew-rate limit, deg/s")
    model: Literal["x", "mx", "ax"] = Field(
        "x", description="Dynamixel family (control table, ticks per rev); see swarmd.servo"
    )
    ticks_ccw_from_above: bool = Field(
        True, description="rising position ticks turn the camera counter-clockwise seen from above"
    )

    @model_validator(mode="after")
    def _range(self) -> ServoConfig:
        if self.min_deg >= self.max_deg:
            raise ValueError(f"min_deg {self.min_deg} must be below max_deg {self.max_deg}")
        if self.max_deg - self.min_deg > 360.0:
            raise ValueError(
                f"range min_deg {self.min_deg} .. max_deg {self.max_deg} exceeds 360 deg"
            )
        return self


class VisionConfig(Section):
    """Swarm-wide marker and pointing settings."""

    mode: Literal["active", "fixed"] = Field("active", description="fixed = paper's baseline")
    dictionary: str = "DICT_4X4_50"
    marker_size_m: float = Field(0.1, gt=0, description="printed marker side, m")
    body_radius_m: float = Field(0.12, ge=0, description="marker plane to drone centre, m")
    max_range_m: float = Field(6.0, gt=0, description="detections beyond this are dropped, m")
    min_marker_px: float = Field(
        6.0, gt=0, description="detector ignores markers with a shorter side, px"
    )
    corner_sigma_px: float = Field(
        0.25, gt=0, description="corner noise floor used for a detection's sigma, px"
    )
    max_reproj_err_px: float = Field(
        3.0, gt=0, description="markers with a larger PnP reprojection error are dropped, px"
    )
    sigma_floor_m: float = Field(
        0.01, gt=0, description="smallest 1-sigma a detection reports per axis, m"
    )
    history_max_gap_s: float = Field(
        0.1, gt=0, description="servo/attitude samples further apart are not interpolated, s"
    )
    history_max_extrapolation_s: float = Field(
        0.05, ge=0, description="servo/attitude are extrapolated at most this far, s"
    )
    sync_wait_s: float = Field(
        0.03, ge=0, description="wait this long for servo/attitude samples newer than a frame, s"
    )
    opencv_threads: int = Field(
        1,
        ge=0,
        le=64,
        description="OpenCV's worker threads (process-wide); 0 or 1 = none: detection runs on "
        "its own thread only (two threads cut a full-frame search by 16 % for 65 % more CPU)",
    )
    roi_full_frame_every: int = Field(
        20,
        ge=1,
        description="search windows around tracked and predicted drones, the whole frame every "
        "N frames (simulated at 1-2 m/s: 10, 20 and 30 find the same share of detections)",
    )
    roi_margin: float = Field(
        1.5,
        gt=0,
        description="ROI half-size as a multiple of the predicted drone size in px (a window "
        "around a prediction 0.1 m off finds the drone at 1-3 m: 1.25 92.8 %, 1.5 97.8 %, "
        "2.0 99.5 %; the smaller, the less CPU)",
    )
    servo_port: str = Field("/dev/ttyUSB1", description="servo bus serial port")
    servo_baud: int = Field(57600, gt=0)
    servo_protocol: Literal[1, 2] = 2
    servo_rate_hz: float = Field(50.0, gt=0, le=500, description="pointing loop rate, Hz")
    servo_timeout_s: float = Field(0.05, gt=0, description="status packet timeout per try, s")
    servo_retries: int = Field(2, ge=0, le=10, description="extra tries after a failed request")
    servo_unresponsive_s: float = Field(
        0.5, gt=0, description="no good encoder reading for this long = servo unresponsive, s"
    )
    dwell_s: float = Field(1.0, ge=0, description="minimum time on a target before switching, s")

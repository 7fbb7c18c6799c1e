"""The data that passes between the daemon's tasks: frozen, stamped, frame-explicit.

Every datum carries ``t`` (daemon-clock seconds the measurement refers to, e.g. the image capture
time, not the processing time) and ``source`` (the producing task or driver). Vectors are float64
numpy arrays named with their frame suffix (see :mod:`swarmd.frames`). Drone indices are the
swarm's 0-based indices from the config (``DroneConfig.index``), never UWB node ids or marker ids.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]


class VioStatus(enum.Enum):
    """Health of an odometry source."""

    OK = "ok"
    DEGRADED = "degraded"  # low confidence: estimator lowers VIO weight
    RESET = "reset"  # the VIO re-initialised or jumped: its origin changed
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class VioSample:
    """Own odometry: position/velocity of the body in the drone's own local NED frame."""

    t: float
    source: str
    pos_ned: Vec3
    vel_ned: Vec3
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    confidence: float = 1.0  # 0 (failed) .. 1 (high), T265 tracker confidence / 3
    status: VioStatus = VioStatus.OK
    reset_count: int = 0


@dataclass(frozen=True, slots=True)
class RangeSample:
    """UWB range from this drone to ``peer``: raw and Savitzky-Golay filtered, metres."""

    t: float
    source: str
    peer: int
    raw_m: float
    filtered_m: float | None  # None while the filter window fills or the sample was rejected
    rx_rssi_dbm: float = float("nan")
    fp_rssi_dbm: float = float("nan")


@dataclass(frozen=True, slots=True)
class Detection:
    """A neighbour seen by this drone's camera: ``p_ij`` in this drone's local NED frame.

    ``rel_pos_ned`` is the neighbour's body centre minus this drone's body centre. ``sigma_m``
    is the 1-sigma position uncertainty per axis the estimator weights the block with.
    """

    t: float
    source: str
    peer: int
    rel_pos_ned: Vec3
    sigma_m: float
    n_markers: int = 1
    reproj_err_px: float = 0.0

    def at(self, t: float, rel_vel_ned: Vec3) -> Detection:
        """This detection carried to time ``t`` at the relative velocity ``v_j - v_i`` (local
        NED, m/s): ``p_ij(t) = p_ij(self.t) + (v_j - v_i) (t - self.t)``."""
        return replace(self, t=t, rel_pos_ned=self.rel_pos_ned + rel_vel_ned * (t - self.t))


@dataclass(frozen=True, slots=True)
class PeerReport:
    """What a neighbour broadcast about itself, received over the swarm link.

    ``t`` is the sender's measurement time mapped onto *this* daemon's clock (clock-offset
    corrected); ``pos_ned``/``vel_ned`` are in the *sender's* own VIO frame; ``detections`` maps
    the drones the sender sees to ``p_peer,k`` in the sender's local NED frame (so the entry for
    this drone is ``p_ji``); ``frame_offset_ned`` is the sender's local -> common frame offset
    (``None`` before it initialized).
    """

    t: float
    source: str
    peer: int
    seq: int
    pos_ned: Vec3
    vel_ned: Vec3
    yaw_rad: float
    detections: Mapping[int, Vec3] = field(default_factory=dict)
    phase: str = "idle"
    plan_version: int = 0
    vio_ok: bool = True
    vio_reset_count: int = 0  # the sender's VIO origin changes (mod 16)
    frame_offset_ned: Vec3 | None = None


@dataclass(frozen=True, slots=True)
class RelativeEstimate:
    """The estimator's output: ``rel_pos_ned[j] = x_ij`` (row ``self_index`` is zero).

    Rows are NaN where the neighbour is unknown; ``stale[j]`` is set once no measurement of ``j``
    arrived within the configured timeout (the row then is prediction only).
    """

    t: float
    source: str
    rel_pos_ned: NDArray[np.float64]  # (N, 3)
    stale: tuple[bool, ...]
    blocks_used: tuple[frozenset[str], ...] = ()


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Controller output for PX4 offboard: velocity + acceleration feed-forward, fixed yaw (NED)."""

    t: float
    source: str
    vel_ned: Vec3
    acc_ned: Vec3
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class ServoReading:
    """Camera servo encoder reading: camera yaw relative to the body, radians (0 = mount angle)."""

    t: float
    source: str
    angle_rad: float
    moving: bool = False
    hardware_error: int = 0


def zeros3() -> Vec3:
    """A fresh zero 3-vector (float64)."""
    return np.zeros(3, dtype=np.float64)

"""What drones and the operator exchange over the swarm link: plain, frozen message values.

The wire layout lives in :mod:`swarmd.comms.codec`; these classes are what the rest of the daemon
builds and consumes. Every vector is in the **sender's** own local NED frame (metres, m/s).

``sender`` and ``seq`` are header fields: leave them ``None`` when building a message to send
(the codec stamps its own index and next sequence number); decoded messages carry the values
read from the wire. ``t`` is the sender's clock time the content refers to (seconds); a decoded
message keeps the sender's time, :class:`swarmd.comms.link.SwarmLink` maps it onto the
receiver's clock.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]

OPERATOR = 255
"""Sender index reserved for the operator (ground station / CLI); also the 'all drones' target."""

ALL_DRONES = 255
"""Command target meaning every drone of the swarm."""

PHASES: tuple[str, ...] = (
    "idle",
    "initializing",
    "ready",
    "taking_off",
    "hold",
    "formation",
    "landing",
    "landed",
    "failsafe",
)
"""Flight phases a drone can report, in wire-code order (append only: the index is the code)."""

PHASE_CODES: dict[str, int] = {name: code for code, name in enumerate(PHASES)}


class CommandKind(enum.IntEnum):
    """Operator commands."""

    TAKEOFF = 1
    FORMATION_START = 2  # with speed_mps
    FORMATION_STOP = 3
    LAND = 4
    HOLD = 5
    STATUS_REQUEST = 6


class Reason(enum.IntEnum):
    """Why a command was refused (``OK`` when accepted, or for a status reply)."""

    OK = 0
    BAD_PHASE = 1  # not allowed in the current flight phase
    ESTIMATE_NOT_READY = 2
    VIO_UNHEALTHY = 3
    LOW_BATTERY = 4
    LINK_DEGRADED = 5
    SAFETY = 6  # geofence, separation or a failsafe forbids it
    BUSY = 7  # another command is being executed
    BAD_ARGUMENT = 8
    INTERNAL = 9
    STOPPING = 10  # the daemon is stopping: it lands and takes no new flight command


@dataclass(frozen=True, slots=True)
class StateMessage:
    """A drone's periodic broadcast (link rate, 25 Hz on the paper's LinkTrack).

    ``detections`` maps each neighbour ``k`` the sender's camera currently sees to
    ``p_sender,k`` (neighbour minus sender, sender's local NED, metres); receiver ``i`` uses the
    entry ``k == i`` as ``p_ji``. ``vio_ok`` is the sender's VIO health (status OK or DEGRADED);
    ``vio_reset_count`` its VIO origin-reset counter, sent modulo 16: a change between two
    messages tells the receivers that the sender's positions moved to a new origin.
    ``frame_offset_ned`` maps the sender's local NED frame onto the swarm's common frame
    (``pos_common = pos_ned + frame_offset_ned``); ``None`` until the sender has initialized.
    """

    t: float
    pos_ned: Vec3
    vel_ned: Vec3
    yaw_rad: float
    vio_ok: bool = True
    detections: Mapping[int, Vec3] = field(default_factory=dict)
    phase: str = "idle"
    plan_version: int = 0
    vio_reset_count: int = 0
    frame_offset_ned: Vec3 | None = None
    sender: int | None = None
    seq: int | None = None


@dataclass(frozen=True, slots=True)
class Command:
    """An operator command to one drone (``target``) or to all (``ALL_DRONES``).

    ``speed_mps`` is the formation speed for ``FORMATION_START`` (0 elsewhere).
    ``start_positions_ned`` (``FORMATION_START``): every drone's position in the common NED frame
    when the operator started the formation, row ``i`` = drone ``i``; all drones build the same
    reference from it (1 cm resolution on the wire). ``start_t`` (``FORMATION_START``): the
    reference's time zero, on the sender's clock like ``t`` (1 us on the wire, relative to
    ``t``); the receiving link maps it onto its own clock, so every drone starts the reference at
    the same instant, whichever of the operator's re-sends reached it. ``None``: at ``t``.
    """

    t: float
    command_id: int
    kind: CommandKind
    target: int = ALL_DRONES
    speed_mps: float = 0.0
    start_positions_ned: tuple[tuple[float, float, float], ...] | None = None
    start_t: float | None = None
    sender: int | None = None
    seq: int | None = None


@dataclass(frozen=True, slots=True)
class Ack:
    """A drone's answer to a command (or to ``STATUS_REQUEST``), addressed to the operator.

    ``battery_v`` is NaN when unknown; ``estimate_quality`` and ``link_quality`` are 0..1
    (transmitted with 1/255 resolution); ``pos_ned`` is the drone's position in the common NED
    frame (1 cm resolution; ``None`` when unknown).
    """

    t: float
    command_id: int
    kind: CommandKind
    accepted: bool
    reason: Reason = Reason.OK
    phase: str = "idle"
    battery_v: float = float("nan")
    estimate_quality: float = 0.0
    link_quality: float = 0.0
    pos_ned: tuple[float, float, float] | None = None
    sender: int | None = None
    seq: int | None = None


Message = StateMessage | Command | Ack

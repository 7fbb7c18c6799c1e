"""``DroneState``: the typed shared state of one drone's daemon, and who writes what.

Every topic has exactly one writer task; any task may read. Times are daemon-clock seconds.

================  ==========================  =================================================
topic             writer                      content
================  ==========================  =================================================
``vio``           vio task                    own odometry, own local NED (VioSample)
``servo``         servo task                  camera servo encoder angle (ServoReading)
``detections``    camera task                 neighbours seen in the last frame (DetectionFrame)
``ranges[j]``     ranging task                UWB range to drone j, raw + filtered (RangeSample)
``peers[j]``      link task                   drone j's broadcast state (PeerReport)
``estimate``      estimator task              relative positions x_ij (RelativeEstimate)
``plan``          planner task                GAP observation targets (PlanDatum)
``setpoint``      controller task             offboard velocity/acceleration (Setpoint)
``phase``         flight task                 current flight phase (PhaseDatum)
``frame``         estimator task              own VIO -> common frame offset (FrameOffset)
================  ==========================  =================================================

Operator commands arrive on :attr:`DroneState.commands` (link task -> flight task), and the
flight task answers each through the link's ack queue :attr:`DroneState.acks`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmd.control.formation import FormationReference
from swarmd.runtime.datums import (
    Detection,
    PeerReport,
    RangeSample,
    RelativeEstimate,
    ServoReading,
    Setpoint,
    VioSample,
)
from swarmd.runtime.state import Topic


@dataclass(frozen=True, slots=True)
class DetectionFrame:
    """All neighbours detected in one camera frame (``t`` = image capture time)."""

    t: float
    source: str
    detections: Mapping[int, Detection]


@dataclass(frozen=True, slots=True)
class PlanDatum:
    """The GAP plan in force: ``targets[i]`` is the drone that drone ``i`` observes."""

    t: float
    source: str
    targets: tuple[int, ...]
    version: int
    cost: float


@dataclass(frozen=True, slots=True)
class FormationOrder:
    """An accepted formation start: the reference every drone flies, and when it starts.

    ``reference`` is built from the start positions the operator sent with the command, so all
    drones fly the identical reference; ``t0`` is the daemon-clock time of its ``t = 0``.
    """

    t0: float
    reference: FormationReference
    speed_mps: float


@dataclass(frozen=True, slots=True)
class PhaseDatum:
    """The flight phase, why it was entered, and in formation the order being flown."""

    t: float
    source: str
    phase: str
    reason: str
    formation: FormationOrder | None = None


@dataclass(frozen=True, slots=True)
class FrameOffset:
    """Own VIO frame -> common NED frame: ``pos_common = pos_vio + offset_ned``.

    Before initialization it comes from the config's nominal ``start_ned`` (source ``config``);
    the initialization replaces it with ``start_ned[0] - x_i0 - vio_i(t_init)`` (source ``init``);
    then an own VIO reset shifts it by the jump (``vio_reset``) and the frame consensus moves it
    (``consensus``, see :class:`~swarmd.daemon.estimator_task.EstimatorTask`). It is broadcast
    from ``init`` on.
    """

    t: float
    source: str
    offset_ned: NDArray[np.float64]

    def to_common(self, pos_vio_ned: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(pos_vio_ned, dtype=np.float64) + self.offset_ned


@dataclass(frozen=True, slots=True)
class OperatorRequest:
    """A verified operator command delivered to the flight task."""

    t: float
    source: str
    command_id: int
    command: str
    speed_mps: float | None = None
    start_positions_ned: NDArray[np.float64] | None = None  # (N, 3) common frame
    start_t: float | None = None  # formation: the reference's time zero, our clock (None: now)


@dataclass(frozen=True, slots=True)
class OperatorAck:
    """The flight task's answer to an :class:`OperatorRequest`."""

    t: float
    source: str
    command_id: int
    command: str
    accepted: bool
    reason: str
    #: "ok" or why not: bad_phase, estimate_not_ready, vio_unhealthy, safety, bad_argument, stopping
    code: str
    phase: str


@dataclass
class DroneState:
    """All topics of one drone (see the module docstring for the writer of each)."""

    self_index: int
    n_drones: int
    vio: Topic[VioSample] = field(default_factory=lambda: Topic("vio"))
    servo: Topic[ServoReading] = field(default_factory=lambda: Topic("servo"))
    detections: Topic[DetectionFrame] = field(default_factory=lambda: Topic("detections"))
    estimate: Topic[RelativeEstimate] = field(default_factory=lambda: Topic("estimate"))
    plan: Topic[PlanDatum] = field(default_factory=lambda: Topic("plan"))
    setpoint: Topic[Setpoint] = field(default_factory=lambda: Topic("setpoint"))
    phase: Topic[PhaseDatum] = field(default_factory=lambda: Topic("phase"))
    frame: Topic[FrameOffset] = field(default_factory=lambda: Topic("frame"))
    ranges: dict[int, Topic[RangeSample]] = field(default_factory=dict)
    peers: dict[int, Topic[PeerReport]] = field(default_factory=dict)
    commands: asyncio.Queue[OperatorRequest] = field(default_factory=lambda: asyncio.Queue(16))
    acks: asyncio.Queue[OperatorAck] = field(default_factory=lambda: asyncio.Queue(16))

    def __post_init__(self) -> None:
        for j in range(self.n_drones):
            if j != self.self_index:
                self.ranges[j] = Topic(f"range[{j}]")
                self.peers[j] = Topic(f"peer[{j}]")

    @property
    def neighbours(self) -> list[int]:
        return [j for j in range(self.n_drones) if j != self.self_index]

"""The fault matrix: named, timed fault injections for simulated flights.

Each :class:`Fault` starts ``at_s`` seconds after the formation starts (the moment the drones
accept the operator's formation start), lasts ``for_s`` seconds (``inf``: for good), and acts
on the simulator's models -- never on the daemons' code: the daemons see what real drivers would
show them. The expected outcome of each row is in ``EXPECTED`` and in the README; the tests in
``tests/test_faults.py`` fly every row.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from swarmd.runtime.clock import Timer, VirtualClock
from swarmd.sim.runner import Simulation


class OffsetClock:
    """One drone's view of the virtual clock, shifted by ``offset`` (which may jump)."""

    def __init__(self, base: VirtualClock) -> None:
        self.base = base
        self.offset = 0.0

    def now(self) -> float:
        return self.base.now() + self.offset

    async def sleep(self, seconds: float) -> None:
        await self.base.sleep(seconds)

    async def sleep_until(self, deadline: float) -> None:
        await self.base.sleep_until(deadline - self.offset)

    def call_at(self, deadline: float, callback: Callable[[], object]) -> Timer:
        return self.base.call_at(deadline - self.offset, callback)


def formation_t0(sim: Simulation) -> float | None:
    """When the formation started (the first drone that accepted it), on the shared clock."""
    for d in sim.drones:
        order = d.runtime.flight.formation
        if order is not None and d.index not in sim.killed:
            return order.t0 - sim.drone_clock(d.index).now() + sim.clock.now()
    return None


@dataclass
class Fault:
    """A fault of kind ``kind`` on ``drones`` from ``at_s`` after the formation start."""

    kind: str
    drones: tuple[int, ...] = (1,)
    at_s: float = 4.0
    for_s: float = math.inf
    magnitude: float = 0.0
    started: bool = False
    ended: bool = False
    _state: dict[str, object] = field(default_factory=dict)

    def prepare(self, sim: Simulation) -> None:
        if self.kind == "clock_jump":
            for i in self.drones:
                sim.drone_clocks[i] = OffsetClock(sim.clock)
        if self.kind == "never_initializes":
            self._apply(sim, on=True)  # from the very start
            self.started = True

    def hook(self, sim: Simulation) -> Callable[[float], None]:
        def step(now: float) -> None:
            if self.ended or self.kind == "never_initializes":
                return
            t0 = formation_t0(sim)
            if t0 is None:
                return
            if not self.started and now >= t0 + self.at_s:
                self.started = True
                self._apply(sim, on=True)
            elif self.started and now >= t0 + self.at_s + self.for_s:
                self.ended = True
                self._apply(sim, on=False)
            elif self.started and self.kind == "estimator_diverges":
                for i in self.drones:  # a solver running away, every step
                    est = sim.drones[i].runtime.estimator.estimator
                    est._x[np.arange(sim.cfg.n_drones) != i] *= 1.02

        return step

    def _apply(self, sim: Simulation, *, on: bool) -> None:
        world = sim.world
        for i in self.drones:
            d = sim.drones[i] if sim.drones else None
            k = self.kind
            if k == "camera_blackout" and d is not None and d.camera is not None:
                d.camera.blind = on
            elif k == "servo_unresponsive" and d is not None:
                d.servo.muted = on
            elif k == "servo_hardware_error" and d is not None and on:
                d.servo.inject_hardware_error(0x04)  # overheating
            elif k == "uwb_outliers":
                world.uwb[i].outlier_boost = self.magnitude if on else 0.0
            elif k == "uwb_silent_pair" and d is not None:
                peer = int(self.magnitude)
                for a, b in ((i, peer), (peer, i)):
                    ranging = sim.drones[a].ranging
                    if on:
                        ranging.silent_peers.add(b)
                    else:
                        ranging.silent_peers.discard(b)
            elif k == "uwb_silent_all":
                world.uwb[i].silent = on
            elif k == "radio_loss":
                if on:
                    world.radio.loss_override[i] = self.magnitude
                else:
                    world.radio.loss_override.pop(i, None)
            elif k == "vio_jump" and on:
                world.vio[i].jump(np.array([self.magnitude, 0.0, 0.0]))
            elif k == "own_vio_lost" and d is not None:
                d.vio.blackout_until = math.inf if on else -math.inf
            elif k == "own_vio_tracking_lost" and d is not None:
                d.vio.tracking_lost = on
            elif k == "px4_link_lost" and d is not None:
                d.autopilot.connected = not on
            elif k == "daemon_killed" and on:
                sim.kill(i)
            elif k == "clock_jump" and on:
                clock = sim.drone_clocks[i]
                assert isinstance(clock, OffsetClock)
                clock.offset += self.magnitude
            elif k == "never_initializes":  # blind, and its markers covered: no vision either way
                sim.hidden_markers.add(sim.cfg.drone(i).marker_id)
                sim.blind_from_start.add(i)
            elif k == "operator_loss":
                if on:
                    world.radio.loss_override[sim.cfg.n_drones] = self.magnitude
                else:
                    world.radio.loss_override.pop(sim.cfg.n_drones, None)


#: The matrix: name -> (fault, expected outcome). Drone 1 is the faulty one unless stated.
MATRIX: dict[str, tuple[Fault, str]] = {
    "camera_blackout_3s": (
        Fault("camera_blackout", (0, 1, 2, 3), for_s=3.0),
        "keep formation; estimate from UWB + VIO + prior during the blackout",
    ),
    "camera_blackout_30s": (
        Fault("camera_blackout", (0, 1, 2, 3), for_s=30.0),
        "keep formation; VIO drift grows the error, bounded by UWB",
    ),
    "servo_unresponsive": (
        Fault("servo_unresponsive", (1,)),
        "keep formation; the servo is reported unresponsive, the camera stays where it is",
    ),
    "servo_hardware_error": (
        Fault("servo_hardware_error", (2,)),
        "keep formation; servo hardware fault latched (torque off), camera stays",
    ),
    "uwb_outlier_burst": (
        Fault("uwb_outliers", (0, 1, 2, 3), for_s=2.0, magnitude=0.3),
        "keep formation; outliers gated by the range filter and the Huber loss",
    ),
    "uwb_silent_pair": (
        Fault("uwb_silent_pair", (0,), magnitude=1),
        "keep formation; that pair relies on vision + VIO",
    ),
    "uwb_silent_all": (
        Fault("uwb_silent_all", (0, 1, 2, 3)),
        "keep formation; vision + VIO only (the paper's 'without UWB')",
    ),
    "radio_loss_50": (
        Fault("radio_loss", (1,), magnitude=0.5),
        "keep formation; half of drone 1's exchanges lost",
    ),
    "radio_loss_100": (
        Fault("radio_loss", (1,), for_s=10.0, magnitude=1.0),
        "formation stops (drone 1 silent > peer timeout): everyone holds; drone 1 holds too",
    ),
    "neighbour_vio_jump": (
        Fault("vio_jump", (2,), magnitude=0.5),
        "keep formation; the jump is flagged, drone 2 keeps its frame continuous, peers re-anchor",
    ),
    "own_vio_lost": (
        Fault("own_vio_lost", (3,)),
        "drone 3: failsafe hold, then land; the others hold (neighbour in failsafe)",
    ),
    "own_vio_tracking_lost": (
        Fault("own_vio_tracking_lost", (3,)),
        "drone 3's VIO keeps streaming, confidence 0, pose frozen: failsafe hold, then land",
    ),
    "estimator_diverges": (
        Fault("estimator_diverges", (1,), for_s=2.5),
        "drone 1: innovation check trips, failsafe hold then land; the others hold",
    ),
    "px4_link_lost": (
        Fault("px4_link_lost", (2,)),
        "drone 2: failsafe; PX4 offboard-loss failsafe lands it; the others hold",
    ),
    "daemon_killed": (
        Fault("daemon_killed", (3,)),
        "drone 3: PX4 offboard-loss failsafe lands it; the others hold once it is silent",
    ),
    "clock_jump": (
        Fault("clock_jump", (1,), magnitude=10.0),
        "drone 1's messages refused as future until its session resyncs; formation holds or keeps",
    ),
    "never_initializes": (
        Fault("never_initializes", (2,)),
        "nobody sees drone 2: initialization fails, every take-off is refused, nothing flies",
    ),
    "operator_command_lost": (
        Fault("operator_loss", (0,), at_s=-1e9, magnitude=0.6),
        "commands re-sent until acked; each runs once; the mission completes",
    ),
}

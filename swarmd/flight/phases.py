"""The flight phase state machine: pure, explicit, every transition logged with its reason.

::

    idle --start_init--> initializing --init_done--> ready --takeoff--> taking_off
    taking_off --airborne--> hold <--formation_stop / formation_done-- formation
                             (formation_stop in hold: accepted, "already holding")
    hold --formation_start--> formation
    formation --neighbour_fault--> hold   (a neighbour in failsafe, landing or silent)
    {taking_off, hold, formation, failsafe} --autopilot_took_over--> landing
                                          (PX4 left OFFBOARD on its own: its failsafe; we land)
    {taking_off, hold, formation} --land--> landing --landed--> landed --takeoff--> taking_off
    {taking_off, hold, formation} --hold--> hold
    {taking_off, hold, formation} --fault--> failsafe --(hold_before_land_s)--> landing
    failsafe --failsafe_land--> landing   (PX4 never flew our setpoints: not in OFFBOARD)
    {taking_off, hold, formation, failsafe} --daemon_stop--> landing   (land before exiting)
    failsafe --landed--> landed           (failsafe before arming: nothing to land)
    initializing --init_failed--> idle

Operator commands (:meth:`PhaseMachine.command`) are accepted or refused with a reason; internal
events (:meth:`PhaseMachine.event`) come from the flight, estimator and watchdog tasks.
``failsafe`` holds position (zero velocity) and then lands, or only holds, or lands at once, per
``SafetyConfig.failsafe_action``. Nothing here performs I/O: the flight task acts on the phase.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Literal


class Phase(enum.Enum):
    IDLE = "idle"
    INITIALIZING = "initializing"
    READY = "ready"
    TAKING_OFF = "taking_off"
    HOLD = "hold"
    FORMATION = "formation"
    LANDING = "landing"
    LANDED = "landed"
    FAILSAFE = "failsafe"

    @property
    def airborne(self) -> bool:
        return self in AIRBORNE


AIRBORNE = frozenset({Phase.TAKING_OFF, Phase.HOLD, Phase.FORMATION, Phase.FAILSAFE, Phase.LANDING})
#: Phases in which swarmd streams offboard setpoints (landing is PX4's AUTO.LAND).
OFFBOARD = frozenset({Phase.TAKING_OFF, Phase.HOLD, Phase.FORMATION, Phase.FAILSAFE})


class Command(enum.Enum):
    TAKEOFF = "takeoff"
    FORMATION_START = "formation_start"
    FORMATION_STOP = "formation_stop"
    LAND = "land"
    HOLD = "hold"


class Event(enum.Enum):
    START_INIT = "start_init"
    INIT_DONE = "init_done"
    INIT_FAILED = "init_failed"
    AIRBORNE = "airborne"
    FORMATION_DONE = "formation_done"
    NEIGHBOUR_FAULT = "neighbour_fault"
    AUTOPILOT_TOOK_OVER = "autopilot_took_over"
    FAILSAFE_LAND = "failsafe_land"
    DAEMON_STOP = "daemon_stop"
    LANDED = "landed"
    FAULT = "fault"


FailsafeAction = Literal["hold_then_land", "land", "hold"]


@dataclass(frozen=True, slots=True)
class Transition:
    t: float
    old: Phase
    new: Phase
    reason: str


@dataclass(frozen=True, slots=True)
class Verdict:
    """Answer to an operator command."""

    accepted: bool
    reason: str
    phase: Phase


_COMMAND_RULES: dict[Command, tuple[frozenset[Phase], Phase]] = {
    Command.TAKEOFF: (frozenset({Phase.READY, Phase.LANDED}), Phase.TAKING_OFF),
    Command.FORMATION_START: (frozenset({Phase.HOLD}), Phase.FORMATION),
    Command.FORMATION_STOP: (frozenset({Phase.FORMATION, Phase.HOLD}), Phase.HOLD),
    Command.LAND: (
        frozenset({Phase.TAKING_OFF, Phase.HOLD, Phase.FORMATION, Phase.FAILSAFE}),
        Phase.LANDING,
    ),
    Command.HOLD: (frozenset({Phase.TAKING_OFF, Phase.HOLD, Phase.FORMATION}), Phase.HOLD),
}

_EVENT_RULES: dict[Event, tuple[frozenset[Phase], Phase]] = {
    Event.START_INIT: (frozenset({Phase.IDLE}), Phase.INITIALIZING),
    Event.INIT_DONE: (frozenset({Phase.INITIALIZING}), Phase.READY),
    Event.INIT_FAILED: (frozenset({Phase.INITIALIZING}), Phase.IDLE),
    Event.AIRBORNE: (frozenset({Phase.TAKING_OFF}), Phase.HOLD),
    Event.FORMATION_DONE: (frozenset({Phase.FORMATION}), Phase.HOLD),
    Event.NEIGHBOUR_FAULT: (frozenset({Phase.FORMATION}), Phase.HOLD),
    Event.AUTOPILOT_TOOK_OVER: (
        frozenset({Phase.TAKING_OFF, Phase.HOLD, Phase.FORMATION, Phase.FAILSAFE}),
        Phase.LANDING,
    ),
    Event.FAILSAFE_LAND: (frozenset({Phase.FAILSAFE}), Phase.LANDING),
    Event.DAEMON_STOP: (
        frozenset({Phase.TAKING_OFF, Phase.HOLD, Phase.FORMATION, Phase.FAILSAFE}),
        Phase.LANDING,
    ),
    Event.LANDED: (frozenset({Phase.LANDING, Phase.TAKING_OFF, Phase.FAILSAFE}), Phase.LANDED),
}


@dataclass
class PhaseMachine:
    """Current phase, the transition history, and the failsafe timer."""

    failsafe_action: FailsafeAction = "hold_then_land"
    hold_before_land_s: float = 5.0
    phase: Phase = Phase.IDLE
    since: float = 0.0
    history: list[Transition] = field(default_factory=list)
    failsafe_reason: str = ""

    def _go(self, t: float, new: Phase, reason: str) -> None:
        self.history.append(Transition(t, self.phase, new, reason))
        self.phase, self.since = new, t

    def refusal(self, cmd: Command) -> Verdict | None:
        """Why ``cmd`` would be refused in the current phase, or ``None`` if it is allowed."""
        allowed, _ = _COMMAND_RULES[cmd]
        if self.phase == Phase.FAILSAFE and cmd != Command.LAND:
            return Verdict(
                False, f"in failsafe ({self.failsafe_reason}): only land is accepted", self.phase
            )
        if self.phase not in allowed:
            names = ", ".join(sorted(p.value for p in allowed))
            return Verdict(
                False,
                f"{cmd.value} is not allowed in {self.phase.value} (only in {names})",
                self.phase,
            )
        return None

    def command(self, cmd: Command, t: float) -> Verdict:
        """Apply an operator command, or refuse it with the reason."""
        refused = self.refusal(cmd)
        if refused is not None:
            return refused
        if cmd in (Command.HOLD, Command.FORMATION_STOP) and self.phase == Phase.HOLD:
            return Verdict(True, "already holding", self.phase)  # what was asked for is true
        self._go(t, _COMMAND_RULES[cmd][1], f"operator {cmd.value}")
        return Verdict(True, "ok", self.phase)

    def event(self, ev: Event, t: float, reason: str = "") -> bool:
        """Apply an internal event; returns whether the phase changed."""
        why = reason or ev.value
        if ev == Event.FAULT:
            if self.phase in (Phase.TAKING_OFF, Phase.HOLD, Phase.FORMATION):
                self.failsafe_reason = why
                if self.failsafe_action == "land":
                    self._go(t, Phase.LANDING, f"failsafe land: {why}")
                else:
                    self._go(t, Phase.FAILSAFE, f"failsafe: {why}")
                return True
            if self.phase in (Phase.READY, Phase.INITIALIZING):
                self._go(t, Phase.IDLE, f"fault on the ground: {why}")
                return True
            return False
        allowed, target = _EVENT_RULES[ev]
        if self.phase not in allowed:
            return False
        self._go(t, target, why)
        return True

    def tick(self, t: float) -> bool:
        """Advance timers: a hold-then-land failsafe lands after ``hold_before_land_s``."""
        if (
            self.phase == Phase.FAILSAFE
            and self.failsafe_action == "hold_then_land"
            and t - self.since >= self.hold_before_land_s
        ):
            self._go(t, Phase.LANDING, f"failsafe: held {self.hold_before_land_s:.1f} s, landing")
            return True
        return False

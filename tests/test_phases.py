"""The phase machine: legal paths, refusals with reasons, failsafe timing per policy."""

from __future__ import annotations

import pytest

from swarmd.flight.phases import Command, Event, Phase, PhaseMachine


def _airborne_holding() -> PhaseMachine:
    m = PhaseMachine(hold_before_land_s=5.0)
    assert m.event(Event.START_INIT, 0.0)
    assert m.event(Event.INIT_DONE, 2.0)
    assert m.command(Command.TAKEOFF, 3.0).accepted
    assert m.event(Event.AIRBORNE, 6.0)
    assert m.phase == Phase.HOLD
    return m


def test_nominal_flight_and_history() -> None:
    m = _airborne_holding()
    assert m.command(Command.FORMATION_START, 7.0).accepted
    assert m.phase == Phase.FORMATION
    assert m.event(Event.FORMATION_DONE, 40.0)
    assert m.command(Command.LAND, 41.0).accepted
    assert m.event(Event.LANDED, 45.0)
    assert m.phase == Phase.LANDED
    assert [h.new for h in m.history] == [
        Phase.INITIALIZING,
        Phase.READY,
        Phase.TAKING_OFF,
        Phase.HOLD,
        Phase.FORMATION,
        Phase.HOLD,
        Phase.LANDING,
        Phase.LANDED,
    ]
    assert m.history[2].reason == "operator takeoff"


def test_refusals_carry_the_reason() -> None:
    m = PhaseMachine()
    v = m.command(Command.TAKEOFF, 0.0)
    assert not v.accepted
    assert v.reason == "takeoff is not allowed in idle (only in landed, ready)"
    m = _airborne_holding()
    v = m.command(Command.TAKEOFF, 7.0)
    assert not v.accepted and "not allowed in hold" in v.reason
    # stopping a formation that is not flying: the drones already hold, which is what was asked
    v = m.command(Command.FORMATION_STOP, 7.0)
    assert (v.accepted, v.reason, m.phase) == (True, "already holding", Phase.HOLD)


@pytest.mark.parametrize(
    ("action", "after_fault", "after_timer"),
    [
        ("hold_then_land", Phase.FAILSAFE, Phase.LANDING),
        ("hold", Phase.FAILSAFE, Phase.FAILSAFE),
        ("land", Phase.LANDING, Phase.LANDING),
    ],
)
def test_failsafe_policies(action: str, after_fault: Phase, after_timer: Phase) -> None:
    m = _airborne_holding()
    m.failsafe_action = action  # type: ignore[assignment]
    m.command(Command.FORMATION_START, 7.0)
    assert m.event(Event.FAULT, 10.0, "estimate stale 0.8 s")
    assert m.phase == after_fault
    m.tick(14.9)
    assert m.phase == after_fault
    m.tick(15.0)
    assert m.phase == after_timer


def test_failsafe_accepts_only_land() -> None:
    m = _airborne_holding()
    m.event(Event.FAULT, 10.0, "own VIO lost")
    v = m.command(Command.FORMATION_START, 11.0)
    assert not v.accepted and "own VIO lost" in v.reason
    assert m.command(Command.LAND, 11.5).accepted
    assert m.phase == Phase.LANDING


def test_fault_on_ground_returns_to_idle_and_landed_ignores_faults() -> None:
    m = PhaseMachine()
    m.event(Event.START_INIT, 0.0)
    assert m.event(Event.FAULT, 1.0, "camera lost")
    assert m.phase == Phase.IDLE
    m = _airborne_holding()
    m.command(Command.LAND, 8.0)
    m.event(Event.LANDED, 10.0)
    assert not m.event(Event.FAULT, 11.0)
    assert m.phase == Phase.LANDED

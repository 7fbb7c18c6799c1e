"""The planner task: drones with different tick phases hold the same plan at the same time in
formation (the slot grid ``t0 + k T``), and a formation start re-plans at once."""

from __future__ import annotations

import asyncio

import pytest

from swarmd.config import SwarmConfig, load_config
from swarmd.control.formation import reference_from_config
from swarmd.daemon.planner_task import PlannerTask
from swarmd.daemon.state import DroneState, FormationOrder, PhaseDatum
from swarmd.runtime.clock import VirtualClock
from swarmd.runtime.supervisor import TaskContext

from .conftest import REPO


@pytest.fixture
def grid16() -> SwarmConfig:
    return load_config(REPO / "configs" / "grid16.toml")


async def test_drones_ticking_at_different_phases_hold_the_same_plan(grid16: SwarmConfig) -> None:
    """The 16-drone grid re-plans every 0.1-0.3 s while it assembles: before, a drone planned
    from the reference at its own tick time, so drones disagreed for up to a period."""
    clock = VirtualClock()
    order = FormationOrder(1.0, reference_from_config(grid16), grid16.formation.speed_mps)
    states = [DroneState(i, grid16.n_drones) for i in (0, 5)]
    tasks = []
    for k, state in enumerate(states):
        planner = PlannerTask(grid16, state)
        ctx = TaskContext(f"planner{k}", clock, asyncio.Event())
        await clock.advance(0.17 * k + 0.03)  # the daemons started at different moments
        tasks.append(asyncio.create_task(planner.run(ctx)))
    for state in states:
        state.phase.publish(PhaseDatum(clock.now(), "test", "formation", "go", order), clock.now())
    disagree = changes = 0
    last = None
    for _ in range(2000):  # 20 s of formation, sampled every 10 ms
        await clock.advance(0.01)
        plans = [s.plan.value() for s in states]
        assert all(p is not None for p in plans)
        targets = [p.targets for p in plans if p is not None]
        disagree += targets[0] != targets[1]
        changes += targets[0] != last
        last = targets[0]
    assert changes > 3  # the plan does change while the grid assembles
    assert disagree == 0
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


async def test_a_formation_start_replans_at_once(grid16: SwarmConfig) -> None:
    clock = VirtualClock()
    state = DroneState(0, grid16.n_drones)
    planner = PlannerTask(grid16, state)
    task = asyncio.create_task(planner.run(TaskContext("planner", clock, asyncio.Event())))
    await clock.advance(0.2)
    hold_plan = state.plan.value()
    assert hold_plan is not None
    order = FormationOrder(clock.now(), reference_from_config(grid16), 1.0)
    state.phase.publish(PhaseDatum(clock.now(), "test", "formation", "go", order), clock.now())
    await clock.advance(0.0)  # the same instant: no waiting for the next 0.5 s tick
    plan = state.plan.value()
    assert plan is not None and plan.t == clock.now() > hold_plan.t
    pos, vel = planner.positions_velocities(clock.now())
    ref = order.reference.at(0.0)
    assert (pos == ref.pos_ned).all() and (vel == ref.vel_ned).all()
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)

"""The fault matrix (issue 11): every row flies the 4-drone circle in the simulator with one
fault injected, and asserts the documented outcome -- plus, always, no separation violation
and no exception escaping a daemon task."""

from __future__ import annotations

import asyncio
import copy

import pytest

from swarmd.config import SwarmConfig, load_config
from swarmd.servo.task import ServoHealth
from swarmd.sim.faults import MATRIX
from swarmd.sim.runner import SimOptions, SimReport, Simulation

from .conftest import REPO


def _cfg() -> SwarmConfig:
    data = load_config(REPO / "configs" / "circle4.toml").model_dump()
    data["estimator"]["init_timeout_s"] = 8.0
    return SwarmConfig.model_validate(data)


def fly(name: str, *, hold_s: float = 8.0, max_sim_s: float = 90.0) -> tuple[SimReport, Simulation]:
    fault, _ = MATRIX[name]
    sim = Simulation(
        _cfg(),
        SimOptions(hold_s=hold_s, seed=11, faults=(copy.deepcopy(fault),), max_sim_s=max_sim_s),
    )
    report = asyncio.run(sim.run())
    assert report.faults == [], report.faults  # no exception escaped any task
    sep = report.metrics["min_separation_m"]
    assert sep is None or sep > sim.cfg.safety.min_separation_m, sep
    return report, sim


def reasons(report: SimReport, i: int) -> list[str]:
    return [f"{phase}: {why}" for _, phase, why in report.phases[i]]


def kept_formation(report: SimReport, drones: range | list[int] = range(4)) -> None:
    for i in drones:
        assert "hold: formation reference finished" in reasons(report, i), reasons(report, i)


@pytest.mark.parametrize(
    "name",
    ["camera_blackout_3s", "uwb_outlier_burst", "uwb_silent_pair", "uwb_silent_all", "radio_loss_50",
     "neighbour_vio_jump"],
)  # fmt: skip
def test_degraded_but_formation_kept(name: str) -> None:
    report, _ = fly(name)
    assert report.completed, report.phases
    kept_formation(report)
    assert report.metrics["rmse_x"] < 0.15
    assert report.metrics["rmse_y"] < 0.15
    assert report.metrics["angle_error_deg_mean"] < 5.0


def test_camera_blackout_30s_keeps_formation_on_uwb_and_vio() -> None:
    report, _ = fly("camera_blackout_30s", hold_s=36.0)
    assert report.completed
    kept_formation(report)
    # 30 s on UWB + VIO: the documented bound is 0.1 m (measured ~0.04 m). It was ~0.2 m while
    # blind cameras kept broadcasting their last detections, which the others fused as current.
    assert report.metrics["rmse_x"] < 0.1
    assert report.metrics["rmse_y"] < 0.1


def test_servo_unresponsive_and_hardware_error_are_reported() -> None:
    report, sim = fly("servo_unresponsive")
    assert report.completed
    kept_formation(report)
    assert sim.drones[1].runtime.servo is not None
    assert sim.drones[1].runtime.servo.health == ServoHealth.UNRESPONSIVE
    report, sim = fly("servo_hardware_error")
    assert report.completed
    kept_formation(report)
    assert sim.drones[2].runtime.servo is not None
    assert sim.drones[2].runtime.servo.health == ServoHealth.HARDWARE_FAULT


def test_radio_loss_100_stops_the_formation() -> None:
    report, _ = fly("radio_loss_100")
    others = [r for i in (0, 2, 3) for r in reasons(report, i)]
    assert any(r.startswith("hold: drone 1 silent") for r in others), others


@pytest.mark.parametrize(
    ("name", "drone", "why"),
    [
        ("own_vio_lost", 3, "own VIO stale"),
        ("own_vio_tracking_lost", 3, "own VIO lost"),
        ("estimator_diverges", 1, "estimate diverged"),
        ("px4_link_lost", 2, "PX4 link lost"),
    ],
)
def test_failsafe_then_land_and_the_others_hold(name: str, drone: int, why: str) -> None:
    report, sim = fly(name)
    mine = reasons(report, drone)
    assert any(r.startswith("failsafe:") and why in r for r in mine), mine
    others = [r for i in range(4) if i != drone for r in reasons(report, i)]
    assert any(r.startswith(f"hold: drone {drone} is ") for r in others), others
    assert sim.world.vehicles[drone].state.landed  # it came down
    if name == "px4_link_lost":  # swarmd could not command PX4: PX4's own failsafe landed it
        assert sim.drones[drone].autopilot.failsafes


def test_daemon_killed_mid_formation() -> None:
    report, sim = fly("daemon_killed")
    assert sim.drones[3].autopilot.failsafes  # PX4 offboard-loss failsafe
    assert sim.world.vehicles[3].state.landed
    others = [r for i in (0, 1, 2) for r in reasons(report, i)]
    assert any(r.startswith("hold: drone 3 silent") for r in others), others


def test_clock_jump_is_contained() -> None:
    report, sim = fly("clock_jump")
    refused = sum(sim.drones[i].runtime.codec.rejections["future"] for i in (0, 2, 3))
    assert refused > 0  # drone 1's messages stamped 10 s ahead were refused, then resynced
    for i in (0, 2, 3):
        assert any(r.startswith("formation:") for r in reasons(report, i))


def test_a_drone_that_never_initializes_keeps_everyone_on_the_ground() -> None:
    report, sim = fly("never_initializes", max_sim_s=40.0)
    assert not report.completed
    assert not any(v.state.armed for v in sim.world.vehicles)
    assert all(v.state.landed for v in sim.world.vehicles)
    for i in (0, 1, 3):
        assert any("no camera detection reaches drones [2]" in r for r in reasons(report, i)), (
            reasons(report, i)
        )


def test_operator_command_loss_is_retried_once_executed() -> None:
    report, _ = fly("operator_command_lost")
    assert report.completed
    for i in range(4):
        assert reasons(report, i).count("taking_off: operator takeoff") == 1
        assert reasons(report, i).count("landing: operator land") == 1


def test_matrix_rows_have_outcomes() -> None:
    assert len(MATRIX) >= 17
    assert all(outcome for _, outcome in MATRIX.values())

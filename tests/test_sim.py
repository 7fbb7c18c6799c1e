"""The simulator end to end: a short mission of the paper's swarm, seed reproducibility, and a
flight log through replay. Every drone runs its real daemon; metrics come from the truth."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest

from swarmd.cli import sim as sim_cli
from swarmd.config import load_config
from swarmd.sim.replay import replay
from swarmd.sim.runner import SimOptions, SimReport, Simulation, run_simulation

from .conftest import REPO


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[SimReport, Path]:
    log = tmp_path_factory.mktemp("sim") / "flight.mcap"
    cfg = load_config(REPO / "configs" / "circle4.toml")
    return run_simulation(cfg, SimOptions(hold_s=4.0, seed=3, log_path=log)), log


def test_short_mission_meets_the_bounds(logged_run: tuple[SimReport, Path]) -> None:
    report, _ = logged_run
    m = report.metrics
    assert report.completed, report.phases
    assert report.faults == []
    assert m["rmse_x"] < 0.05
    assert m["rmse_y"] < 0.05
    assert m["angle_error_deg_mean"] < 2.0
    assert m["min_separation_m"] > 0.5  # safety.min_separation_m of circle4
    assert 0.2 < m["detection_fraction"] <= 1.0
    # every drone went through the whole mission, in order
    for history in report.phases:
        assert [p for _, p, _ in history] == [
            "initializing",
            "ready",
            "taking_off",
            "hold",
            "formation",
            "hold",
            "landing",
            "landed",
        ]


def test_every_daemon_task_is_metered(logged_run: tuple[SimReport, Path]) -> None:
    report, _ = logged_run
    cpu = report.task_cpu_s
    flight_tasks = {"camera", "servo", "vio", "ranging", "estimator", "controller", "flight"}
    assert flight_tasks <= set(cpu)
    # each ran at its rate for the whole flight: at least 0.1 ms of CPU per drone per second
    assert all(cpu[k] > 1e-4 * 4 * report.sim_seconds for k in flight_tasks), cpu
    assert 0.0 < report.camera_model_cpu_s < cpu["camera"]
    assert sum(cpu.values()) < report.wall_seconds  # one thread: no more CPU than time passed


def test_same_seed_same_result(logged_run: tuple[SimReport, Path]) -> None:
    first, _ = logged_run
    cfg = load_config(REPO / "configs" / "circle4.toml")
    again = run_simulation(cfg, SimOptions(hold_s=4.0, seed=3))
    a, b = first.as_json(), again.as_json()
    a.pop("wall_seconds")
    b.pop("wall_seconds")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_replay_reproduces_the_estimates(logged_run: tuple[SimReport, Path]) -> None:
    report, log = logged_run
    out = replay(log)
    assert out["drones"] == 4
    assert out["error_samples"] > 1000
    # both score each estimate against the truth at its own time; the replay scores every
    # estimator frame, the live run the latest estimate every 50 ms
    assert out["rmse_x"] == pytest.approx(report.metrics["rmse_x"], abs=0.004)
    assert out["rmse_y"] == pytest.approx(report.metrics["rmse_y"], abs=0.004)


def test_a_broken_simulator_fails_loudly_instead_of_reporting_a_frozen_world() -> None:
    cfg = load_config(REPO / "configs" / "circle4.toml")
    sim = Simulation(cfg, SimOptions(hold_s=1.0))

    def broken_hook(now: float) -> None:
        if now > 3.0:
            raise ValueError("fault hook broke")

    sim.hooks.append(broken_hook)
    with pytest.raises(RuntimeError, match="world loop failed: ValueError"):
        asyncio.run(sim.run())


def test_replay_cli_rejects_a_non_log(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    out = subprocess.run(
        [sys.executable, "-m", "swarmd", "replay", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert "not a readable MCAP log" in out.stderr


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (["--speed", "3.0"], "formation.speed_mps 3.0 exceeds safety.max_speed_mps 2.5"),
        (["--duration", "-5"], "formation.hold_s: Input should be greater than or equal to 0"),
        (["--log", "/nonexistent/dir/f.mcap"], "--log /nonexistent/dir/f.mcap: no such directory"),
    ],
)
def test_sim_options_that_cannot_run_are_one_line_each(args: list[str], line: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "swarmd", "sim", str(REPO / "configs" / "circle4.toml"), *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert line in out.stderr


def test_a_mission_that_did_not_complete_says_where_each_drone_ended() -> None:
    cfg = load_config(REPO / "configs" / "circle4.toml")
    report = asyncio.run(Simulation(cfg, SimOptions(hold_s=1.0, max_sim_s=3.0)).run())
    assert not report.completed
    doc = json.loads(json.dumps(report.as_json(), allow_nan=False))  # strict JSON: no NaN
    assert doc["rmse_x"] is None
    text = sim_cli._summary(report)
    assert "final phases:" in text and "drone 3: " in text

"""Larger swarms in the simulator: the 10-drone circle and the 16-drone grid fly their whole
mission without a separation violation. Some of their pairs never see each other at the start
positions (beyond camera range or occluded), so they initialize through relayed detections."""

from __future__ import annotations

import pytest

from swarmd.config import load_config
from swarmd.sim.runner import SimOptions, run_simulation

from .conftest import REPO


@pytest.mark.slow
@pytest.mark.parametrize("name", ["circle10", "grid16"])
def test_large_swarm_flies_the_mission_with_separation_kept(name: str) -> None:
    cfg = load_config(REPO / "configs" / f"{name}.toml")
    report = run_simulation(cfg, SimOptions(hold_s=2.0, seed=1))
    m = report.metrics
    assert report.completed, report.phases
    assert report.faults == []
    assert m["min_separation_m"] > cfg.safety.min_separation_m
    assert m["rmse_x"] < 0.05 and m["rmse_y"] < 0.05
    for history in report.phases:
        phases = [p for _, p, _ in history]
        assert phases[:2] == ["initializing", "ready"], history  # initialized, no init_failed
        assert "formation" in phases and phases[-1] == "landed"

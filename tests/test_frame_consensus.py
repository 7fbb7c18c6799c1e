"""The common-frame consensus: drones whose VIO drifts apart keep their formation's shape.

Each drone holds its slot in its own VIO-anchored frame (the paper's law); without the consensus
the frames drift apart and the formation bends, although every relative estimate stays good.
The simulator's VIO drift is raised tenfold so that a short flight shows what a long one would.
"""

from __future__ import annotations

import pytest

from swarmd.config import SwarmConfig, load_config
from swarmd.sim.runner import SimOptions, SimReport, run_simulation

from .conftest import REPO


def _fly(tau_s: float) -> SimReport:
    data = load_config(REPO / "configs" / "circle4.toml").model_dump()
    data["sim"]["vio_drift_per_m"] = 0.05
    data["estimator"]["frame_consensus_tau_s"] = tau_s
    return run_simulation(SwarmConfig.model_validate(data), SimOptions(hold_s=40.0, seed=2))


@pytest.mark.slow
def test_consensus_keeps_the_shape_when_vio_drifts() -> None:
    without, with_consensus = _fly(0.0), _fly(3.0)
    for r in (without, with_consensus):
        assert r.completed and r.faults == []
    a_without = without.metrics["angle_error_deg_mean"]
    a_with = with_consensus.metrics["angle_error_deg_mean"]
    print(f"angle error mean: without {a_without:.2f} deg, with {a_with:.2f} deg")
    assert a_with < 0.5 * a_without
    assert a_with < 3.0
    # the relative estimates are good either way: the consensus fixes the frames, not them
    assert with_consensus.metrics["rmse_x"] < 0.06 and without.metrics["rmse_x"] < 0.06

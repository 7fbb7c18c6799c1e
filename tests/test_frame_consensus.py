"""The common-frame consensus: drones whose VIO drifts apart keep their formation's shape.

Each drone holds its slot in its own VIO-anchored frame (the paper's law); without the consensus
the frames drift apart and the formation bends, although every relative estimate stays good.
The first test raises the simulator's VIO drift tenfold so that a short flight shows what a long
one would; the second checks the frames themselves against the truth.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest

from swarmd.bench.soak import frame_spread_drift_m
from swarmd.config import SwarmConfig, load_config
from swarmd.sim.faults import Fault, formation_t0
from swarmd.sim.runner import SimOptions, SimReport, Simulation, run_simulation

from .conftest import REPO


def _fly(consensus: bool) -> SimReport:
    data = load_config(REPO / "configs" / "circle4.toml").model_dump()
    data["sim"]["vio_drift_per_m"] = 0.05
    if not consensus:
        data["estimator"]["frame_consensus_tau_s"] = 0.0
    return run_simulation(SwarmConfig.model_validate(data), SimOptions(hold_s=40.0, seed=2))


@pytest.mark.slow
def test_consensus_keeps_the_shape_when_vio_drifts() -> None:
    without, with_consensus = _fly(False), _fly(True)
    for r in (without, with_consensus):
        assert r.completed and r.faults == []
    a_without = without.metrics["angle_error_deg_mean"]
    a_with = with_consensus.metrics["angle_error_deg_mean"]
    print(f"angle error mean: without {a_without:.2f} deg, with {a_with:.2f} deg")
    assert a_with < 0.5 * a_without
    assert a_with < 3.0
    # the relative estimates are good either way: the consensus fixes the frames, not them
    assert with_consensus.metrics["rmse_x"] < 0.06 and without.metrics["rmse_x"] < 0.06


class SpreadProbe:
    """Samples :func:`frame_spread_drift_m` (truth-based) once a second
    during the formation, and every drone's frame-offset source."""

    def __init__(self) -> None:
        self.samples: list[tuple[float, float]] = []  # (s since formation start, spread m)
        self.drift_m: list[float] = []
        self.sources: list[set[str]] = []

    def prepare(self, sim: Simulation) -> None:
        return None

    def hook(self, sim: Simulation) -> Callable[[float], None]:
        def step(now: float) -> None:
            t0 = formation_t0(sim)
            if t0 is None or (self.samples and now - t0 - self.samples[-1][0] < 1.0):
                return
            frames = frame_spread_drift_m(sim)
            if frames is not None:
                spread, drift = frames
                self.samples.append((now - t0, spread))
                self.drift_m.append(drift)
            if not self.sources:
                self.sources = [set() for _ in sim.drones]
            for seen, d in zip(self.sources, sim.drones, strict=True):
                frame = d.runtime.state.frame.value()
                if frame is not None:
                    seen.add(frame.source)

        return step


@pytest.mark.slow
def test_the_frames_agree_as_well_as_the_estimates_through_vio_jumps() -> None:
    """Each drone's frame comes from its own initialization and absorbs its own VIO resets: the
    small errors of both stay in the frame unless the consensus compares the frames themselves.
    Four 0.5 m VIO jumps (one per drone) during a 60 s hold: the frames stay within a few cm
    of one translate of the world, the relative-estimate accuracy, and the shape holds."""
    cfg = load_config(REPO / "configs" / "circle4.toml")
    probe = SpreadProbe()
    jumps = tuple(
        Fault("vio_jump", (k,), at_s=10.0 + 12.0 * k, for_s=1.0, magnitude=0.5) for k in range(4)
    )
    sim = Simulation(cfg, SimOptions(hold_s=60.0, seed=3, faults=(*jumps, probe)))
    report = asyncio.run(sim.run())
    assert report.completed and report.faults == []
    late = [s for t, s in probe.samples if t >= 30.0]
    angle = report.metrics["angle_error_deg_mean"]
    print(
        f"frame spread after 30 s: max {max(late):.3f} m ({len(late)} samples); angle {angle:.2f}"
    )
    assert len(late) >= 20
    assert max(late) < 0.04  # (comparing drift estimates instead of the frames: 0.12 m)
    assert angle < 0.6


@pytest.mark.slow
def test_the_lowest_drone_holds_the_swarm_frame_on_the_world() -> None:
    """With perfect VIO nothing may move the frames off the world. The consensus alone lets the
    swarm's mean frame integrate the estimates' small asymmetries (x_ij + x_ji != 0) and walk
    away, geofence and all (here 0.53 m in these 3 minutes, steadily): drone 0 holds its frame,
    the others converge on it."""
    data = load_config(REPO / "configs" / "circle4.toml").model_dump()
    data["sim"]["vio_drift_per_m"] = 0.0
    cfg = SwarmConfig.model_validate(data)
    probe = SpreadProbe()
    report = asyncio.run(Simulation(cfg, SimOptions(hold_s=180.0, seed=1, faults=(probe,))).run())
    assert report.completed and report.faults == []
    print(f"frame drift from the world: max {max(probe.drift_m):.3f} m")
    assert "consensus" not in probe.sources[0]  # the anchor never moves its frame
    assert all("consensus" in seen for seen in probe.sources[1:])
    assert max(probe.drift_m) < 0.05
    assert max(s for _, s in probe.samples) < 0.05

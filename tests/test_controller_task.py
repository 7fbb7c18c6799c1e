"""The controller task flies on usable own VIO only (fresh, not LOST, finite)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from swarmd.config import SwarmConfig, load_config
from swarmd.daemon.controller_task import ControllerTask
from swarmd.daemon.flight_task import InternalEvent
from swarmd.daemon.state import DroneState, FrameOffset, PhaseDatum
from swarmd.runtime.datums import VioSample, VioStatus
from swarmd.runtime.state import Topic, usable_vio, vio_problem

from .conftest import REPO


@pytest.fixture
def cfg() -> SwarmConfig:
    return load_config(REPO / "configs" / "circle4.toml")


def _sample(t: float, status: VioStatus = VioStatus.OK, nan: bool = False) -> VioSample:
    p = np.full(3, np.nan) if nan else np.array([0.5, -0.2, -1.0])
    return VioSample(t, "t265", p, np.zeros(3), status=status)


def test_usable_vio_is_fresh_not_lost_and_finite() -> None:
    topic: Topic[VioSample] = Topic("vio")
    assert usable_vio(topic, 0.0, 0.3) is None
    assert vio_problem(None, 0.0, 0.3) == "stale (inf s)"
    for status in (VioStatus.OK, VioStatus.DEGRADED, VioStatus.RESET):
        topic.publish(_sample(1.0, status), 1.0)
        assert usable_vio(topic, 1.25, 0.3) is topic.value()
    assert usable_vio(topic, 1.35, 0.3) is None
    assert vio_problem(topic.value(), 1.5, 0.3) == "stale (0.50 s)"
    topic.publish(_sample(2.0, VioStatus.LOST), 2.0)
    assert topic.fresh(2.0, 0.3) is not None  # fresh ...
    assert usable_vio(topic, 2.0, 0.3) is None  # ... but not usable
    assert vio_problem(topic.value(), 2.0, 0.3) == "lost (tracking failed)"
    topic.publish(_sample(3.0, VioStatus.OK, nan=True), 3.0)  # not marked, still not finite
    assert usable_vio(topic, 3.0, 0.3) is None
    assert vio_problem(topic.value(), 3.0, 0.3) == "not finite"


@pytest.mark.parametrize(
    ("status", "nan", "publishes"),
    [
        (VioStatus.OK, False, True),
        (VioStatus.LOST, False, False),  # frozen pose of a tracker that lost tracking
        (VioStatus.LOST, True, False),
        (VioStatus.OK, True, False),  # old code: ControlError out of the task
    ],
)
def test_controller_publishes_only_on_usable_vio(
    cfg: SwarmConfig, status: VioStatus, nan: bool, publishes: bool
) -> None:
    state = DroneState(0, cfg.n_drones)
    ctl = ControllerTask(cfg, state, asyncio.Queue[InternalEvent]())
    state.frame.publish(FrameOffset(0.0, "test", np.zeros(3)), 0.0)
    state.phase.publish(PhaseDatum(0.0, "flight", "hold", "test", None), 0.0)
    state.vio.publish(_sample(1.0, status, nan), 1.0)
    ctl.step(1.02)
    assert (state.setpoint.seq == 1) is publishes
    if publishes:
        sp = state.setpoint.value()
        assert sp is not None and np.isfinite(sp.vel_ned).all()
        assert np.linalg.norm(sp.vel_ned) < 1e-9  # holds where it is

"""SITL, the way swarmd is flown: four ``swarmd run`` processes, each on its own PX4-behaving
MAVLink vehicle through the real MAVSDK core, sensors from the emulation service, the radio on
loopback UDP, and the operator CLI commanding them. Assertions use the vehicles' true states."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from swarmd.control.metrics import angle_errors_deg, min_pairwise_distance
from swarmd.sitl.harness import SitlSwarm

from .conftest import CALL_FAILED, REPO

pytestmark = pytest.mark.sitl
CONFIG = REPO / "configs" / "sitl4.toml"


def _phases(swarm: SitlSwarm) -> list[str]:
    out = swarm.cli("status")
    rows = out.stdout.strip().splitlines()[2:]
    return [r.split()[1] for r in rows]


def _wait_phase(
    swarm: SitlSwarm, phase: str, timeout_s: float, drones: list[int] | None = None
) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        phases = _phases(swarm)
        if len(phases) == 4 and all(phases[i] == phase for i in (drones or range(4))):
            return
        time.sleep(0.5)
    raise AssertionError(f"not all {phase} within {timeout_s} s: {_phases(swarm)}")


def _airborne(swarm: SitlSwarm) -> None:
    _wait_phase(swarm, "ready", 40.0)
    swarm.cli("takeoff", check=True)
    _wait_phase(swarm, "hold", 30.0)
    swarm.cli("formation", "start", check=True)


@pytest.fixture
def swarm(request: pytest.FixtureRequest) -> Iterator[SitlSwarm]:
    """The running swarm; after a failed test its run directory is kept and the daemons' last
    log lines are printed (pytest shows them with the failure)."""
    s = SitlSwarm(CONFIG, n=4).start()
    try:
        yield s
    finally:
        failed = request.node.stash.get(CALL_FAILED, True)
        if failed:
            for p in s.daemons:
                print(f"--- {p.log_path} (last 60 lines)\n{p.log_tail(60)}")
        s.close(keep_logs=failed)


def test_four_drones_take_off_fly_the_circle_and_land(swarm: SitlSwarm) -> None:
    _airborne(swarm)
    time.sleep(9.0)  # assemble on the circle and spin up to 1 m/s
    rows = swarm.record(20.0, period_s=0.2)
    pos = np.array([[s["pos_ned"] for s in states] for _, states in rows])
    first = pos[0] - pos[0].mean(axis=0)
    order = np.argsort(np.arctan2(first[:, 1], first[:, 0]))  # drones around the circle
    err = np.abs(angle_errors_deg(pos, order))
    radius = np.linalg.norm((pos - pos.mean(axis=1, keepdims=True))[:, :, :2], axis=2)
    speed = np.array([[np.linalg.norm(s["vel_ned"][:2]) for s in states] for _, states in rows])
    assert err.mean() < 5.0, err.mean()
    assert radius.mean() == pytest.approx(1.0, abs=0.15)
    assert speed.mean() > 0.5  # the circle turns
    assert min_pairwise_distance(pos).distance_m > 0.5
    swarm.cli("land", check=True)
    # landed, then disarmed by PX4 itself after COM_DISARM_LAND (2 s)
    swarm.wait_until(lambda s: all(x["landed"] and not x["armed"] for x in s), 25.0)
    # the harness reads the watchdog pings as systemd does: none was refused in a minute of flight
    assert not [p.name for p in swarm.daemons if "notify.send_failed" in p.log_path.read_text()]


def test_stalled_daemon_killed_daemon_and_lost_vehicle_during_formation(swarm: SitlSwarm) -> None:
    _airborne(swarm)
    time.sleep(6.0)
    # a stalled daemon (estimator, controller, everything: SIGSTOP): MAVSDK's re-sending stops
    # with it, PX4's offboard-loss failsafe takes over and lands; the others stop the formation
    os.kill(swarm.pids["daemon-2"], signal.SIGSTOP)
    try:
        states = swarm.wait_until(lambda s: s[2]["failsafe"] is not None, 10.0)
    finally:
        os.kill(swarm.pids["daemon-2"], signal.SIGCONT)
    assert states[2]["mode"] != "OFFBOARD"
    swarm.wait_until(lambda s: s[2]["landed"], 20.0)
    phases = _phases(swarm)
    assert [phases[i] for i in (0, 1, 3)] == ["hold", "hold", "hold"], phases
    swarm.kill_daemon(3)  # a crashed daemon: its vehicle, without setpoints, fails safe
    states = swarm.wait_until(lambda s: s[3]["failsafe"] is not None, 10.0)
    assert states[3]["mode"] != "OFFBOARD"
    swarm.wait_until(lambda s: s[3]["landed"], 20.0)
    swarm.kill_vehicle(1)  # daemon 1 loses its MAVLink link: failsafe
    deadline = time.monotonic() + 15.0
    seen = _phases(swarm)[1]
    while seen not in ("failsafe", "landing", "landed") and time.monotonic() < deadline:
        time.sleep(0.3)
        seen = _phases(swarm)[1]  # '?' while its daemon re-adds the lost connection
    assert seen in ("failsafe", "landing", "landed")
    # daemon 0 stopped while airborne (systemctl stop): it lands first, still feeding PX4's
    # estimator its odometry down to touch-down, and only then exits, cleanly
    swarm.stop_daemon(0)
    daemon = swarm.daemons[0]
    descent: list[tuple[bool, dict[str, Any]]] = []
    until = time.monotonic() + 30.0
    while not (state := swarm.truth(drones=[0])[0])["landed"]:
        descent.append((daemon.running, state))
        assert time.monotonic() < until, "no touch-down after the stop"
        time.sleep(0.2)
    assert len(descent) >= 3, "landed before the stop was seen"
    assert all(running for running, _ in descent), "the daemon exited before touch-down"
    assert all(s["position_valid"] and s["mode"] == "LAND" for _, s in descent[2:]), descent
    ev = [int(s["ev_count"]) for _, s in descent]
    assert ev[-1] - ev[0] >= 20 * 0.2 * (len(ev) - 1), ev  # odometry kept flowing (>= 20 Hz)
    assert daemon.wait(15.0) and daemon.returncode == 0
    assert "flight.landed_before_stop" in daemon.log_path.read_text()
    swarm.wait_until(lambda s: s[0]["landed"], 20.0, drones=[0, 2, 3])

"""``swarmd run``: one drone's flight daemon on real (or SITL) drivers."""

from __future__ import annotations

import asyncio

import cv2
import structlog

from swarmd.config import SwarmConfig
from swarmd.daemon.app import Daemon
from swarmd.daemon.build import build_drone, prepare_kernels
from swarmd.daemon.drivers import PortOpenError, open_ports
from swarmd.daemon.flight_task import InternalEvent
from swarmd.flight.phases import Event
from swarmd.runtime.clock import Clock, MonotonicClock
from swarmd.runtime.supervisor import Fault

log = structlog.get_logger(__name__)

#: Tasks the formation cannot fly without: their crash sends the flight into failsafe.
#: (The camera, servo, ranging and links only degrade the estimate; the estimator copes.)
CRITICAL_TASKS = frozenset({"vio", "estimator", "controller", "planner"})


async def run_daemon(cfg: SwarmConfig, index: int, key: bytes, clock: Clock | None = None) -> int:
    """Open the drivers, build the tasks, run until signalled; returns the exit code."""
    clock = clock or MonotonicClock()
    cv2.setNumThreads(cfg.vision.opencv_threads)
    await asyncio.to_thread(prepare_kernels, cfg.n_drones)
    try:
        opened = await open_ports(cfg, index, clock)
    except PortOpenError as exc:
        log.error("daemon.open_failed", error=str(exc))
        return 1  # systemd restarts us: an interface that is not up yet at boot comes up
    runtime = build_drone(cfg, index, opened.ports, clock, key=key)

    def on_fault(fault: Fault) -> None:
        if fault.task in CRITICAL_TASKS:
            try:
                runtime.events.put_nowait(
                    InternalEvent(Event.FAULT, f"task {fault.task}: {fault.message}")
                )
            except Exception:  # a full queue already holds a fault
                log.error("daemon.fault_not_queued", task=fault.task)

    daemon = Daemon(
        cfg,
        index,
        clock=clock,
        extra_tasks=lambda _d: [*opened.tasks, *runtime.specs],
        on_fault=on_fault,
    )
    try:
        return await daemon.run()
    finally:
        await opened.close()

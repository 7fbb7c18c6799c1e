"""The per-drone daemon: builds the task set for one drone and runs it under the supervisor."""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Callable

import structlog

from swarmd.config import SwarmConfig
from swarmd.runtime.clock import Clock, MonotonicClock, ticks
from swarmd.runtime.notify import SdNotifier
from swarmd.runtime.supervisor import Fault, Supervisor, TaskContext, TaskSpec

log = structlog.get_logger(__name__)

CPU_REPORT_PERIOD_S = 60.0


class Daemon:
    """One drone's daemon: tasks, supervisor, signals and systemd integration.

    ``extra_tasks`` lets callers (the flight wiring, the simulator, tests) add task specs; the
    health task is always present: it pings the systemd watchdog only while no task declared
    ``watchdog`` (itself, the flight task) is stalled (a failed or stuck task is restarted by the
    supervisor; a stuck flight path is what systemd restarts us for),
    and every ``CPU_REPORT_PERIOD_S`` logs ``daemon.cpu``: each task's share of one core over
    that period, in percent.
    """

    def __init__(
        self,
        config: SwarmConfig,
        drone_index: int,
        *,
        clock: Clock | None = None,
        notifier: SdNotifier | None = None,
        extra_tasks: Callable[[Daemon], list[TaskSpec]] | None = None,
        on_fault: Callable[[Fault], None] | None = None,
        shutdown_grace_s: float = 1.0,
    ) -> None:
        self.config = config
        self.drone = config.drone(drone_index)
        self.clock: Clock = clock or MonotonicClock()
        self.notifier = notifier or SdNotifier()
        self._on_fault_cb = on_fault
        self.supervisor = Supervisor(
            self.clock, on_fault=self._on_fault, graceful_s=shutdown_grace_s
        )
        self.supervisor.add(
            TaskSpec(
                "health", self._health, stall_timeout_s=2.0, cancel_on_stop=True, watchdog=True
            )
        )
        for spec in extra_tasks(self) if extra_tasks else []:
            self.supervisor.add(spec)

    def _on_fault(self, fault: Fault) -> None:
        self.notifier.status(f"fault in {fault.task}: {fault.message}"[:200])
        if self._on_fault_cb is not None:
            self._on_fault_cb(fault)

    async def _health(self, ctx: TaskContext) -> None:
        period = min(1.0, self.notifier.watchdog_period_s or 1.0)
        await self.supervisor.wait_started()
        self.notifier.ready(f"drone {self.drone.index} ({self.drone.name}) running")
        report_t, report_cpu = ctx.clock.now(), self.supervisor.cpu_seconds()
        async for now in ticks(ctx.clock, period):
            if ctx.stopping.is_set():
                return
            ctx.beat()
            if self.supervisor.watchdog_ok:
                self.notifier.watchdog()
            if now - report_t >= CPU_REPORT_PERIOD_S:
                cpu = self.supervisor.cpu_seconds()
                span = now - report_t
                pct = {
                    k: round(100 * (v - report_cpu.get(k, 0.0)) / span, 2) for k, v in cpu.items()
                }
                log.info("daemon.cpu", total_pct=round(sum(pct.values()), 2), tasks_pct=pct)
                report_t, report_cpu = now, cpu

    async def run(self, *, install_signals: bool = True) -> int:
        """Run until SIGTERM/SIGINT (or :meth:`stop`); returns the exit code. The first signal
        lands an airborne drone before stopping, a second one stops at once."""
        loop = asyncio.get_running_loop()
        if install_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self._signalled, sig)
        structlog.contextvars.bind_contextvars(drone=self.drone.index)
        log.info("daemon.start", swarm=self.config.swarm.name, drone=self.drone.name)
        try:
            code = await self.supervisor.run()
        finally:
            self.notifier.stopping()
            self.notifier.close()
            if install_signals:
                for sig in (signal.SIGTERM, signal.SIGINT):
                    loop.remove_signal_handler(sig)
        log.info("daemon.exit", code=code, faults=len(self.supervisor.faults))
        return code

    def _signalled(self, sig: signal.Signals) -> None:
        log.info("daemon.signal", signal=sig.name, again=self.supervisor.stopping)
        self.stop()

    def stop(self, *, force: bool = False) -> None:
        """Stop: an airborne drone lands first (the flight task's drain), then the tasks stop.
        A second call, or ``force``, stops without waiting for the landing."""
        if not self.supervisor.stopping and not force:
            self.notifier.status("stopping: landing first if airborne")
        self.supervisor.request_stop(force=force)

"""Supervisor: dependency order, faults (exception, stall) reach the hook, restart, shutdown,
per-task CPU metering and the daemon's CPU report."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest
from structlog.testing import capture_logs

from swarmd.config import load_config
from swarmd.daemon.app import CPU_REPORT_PERIOD_S, Daemon
from swarmd.runtime.clock import MonotonicClock, VirtualClock
from swarmd.runtime.supervisor import (
    Fault,
    Supervisor,
    TaskContext,
    TaskFactory,
    TaskSpec,
    TaskState,
)


async def _drive(clock: VirtualClock, sup: Supervisor, until: float) -> int:
    runner = asyncio.create_task(sup.run())
    await clock.run_until(until)
    sup.request_stop()
    await clock.advance(0.1)
    return await runner


async def test_crashing_task_triggers_fault_hook_and_restart() -> None:
    clock = VirtualClock()
    faults: list[Fault] = []
    runs = 0
    steady_beats = 0

    async def flaky(ctx: TaskContext) -> None:
        nonlocal runs
        runs += 1
        await ctx.clock.sleep(0.3)
        raise RuntimeError("estimator blew up")

    async def steady(ctx: TaskContext) -> None:
        nonlocal steady_beats
        while not ctx.stopping.is_set():
            steady_beats += 1
            await ctx.clock.sleep(0.1)

    sup = Supervisor(clock, on_fault=faults.append, restart_backoff_s=(0.5, 0.5))
    sup.add(TaskSpec("steady", steady))
    sup.add(TaskSpec("flaky", flaky, after=("steady",)))
    code = await _drive(clock, sup, 2.0)
    assert code == 0  # a requested stop is a clean exit; the fault is on record
    assert faults and faults[0].task == "flaky" and faults[0].kind == "exception"
    assert "RuntimeError: estimator blew up" in faults[0].message
    assert faults[0].t == pytest.approx(0.3, abs=0.06)
    assert runs >= 2  # restarted after the backoff
    assert steady_beats >= 19  # the other task kept running throughout


async def test_stalled_task_is_a_fault_and_blocks_health() -> None:
    clock = VirtualClock()
    faults: list[Fault] = []

    async def stuck(ctx: TaskContext) -> None:
        ctx.beat()
        await ctx.stopping.wait()  # never beats again

    sup = Supervisor(clock, on_fault=faults.append)
    sup.add(TaskSpec("stuck", stuck, stall_timeout_s=0.5))
    runner = asyncio.create_task(sup.run())
    await clock.run_until(0.3)
    assert sup.healthy
    await clock.run_until(1.0)
    assert not sup.healthy
    assert sup.state("stuck") == TaskState.STALLED
    assert [f.kind for f in faults] == ["stall"]
    sup.request_stop()
    await clock.advance(0.1)
    assert await runner == 0


async def test_a_stuck_task_is_cancelled_and_restarted_and_only_watchdog_tasks_hold_the_ping() -> (
    None
):
    clock = VirtualClock()
    faults: list[Fault] = []
    runs = {"stuck": 0, "flight": 0}

    def stuck_once(name: str) -> TaskFactory:
        async def run(ctx: TaskContext) -> None:
            runs[name] += 1
            ctx.beat()
            if runs[name] == 1:
                await asyncio.Event().wait()  # hung on an await, forever
            while not ctx.stopping.is_set():
                ctx.beat()
                await ctx.clock.sleep(0.1)

        return run

    sup = Supervisor(clock, on_fault=faults.append, restart_backoff_s=(0.2, 0.2))
    sup.add(TaskSpec("stuck", stuck_once("stuck"), stall_timeout_s=0.5))
    sup.add(TaskSpec("flight", stuck_once("flight"), stall_timeout_s=0.5, watchdog=True))
    runner = asyncio.create_task(sup.run())
    await clock.run_until(0.8)
    assert sup.state("stuck") == sup.state("flight") == TaskState.STALLED
    assert not sup.watchdog_ok  # the flight path is stuck: systemd may restart us
    await clock.run_until(2.0)  # cancelled past twice the limit, restarted after the backoff
    assert runs == {"stuck": 2, "flight": 2}
    assert sup.state("stuck") == sup.state("flight") == TaskState.RUNNING
    assert sup.watchdog_ok and sup.healthy
    msgs = [(f.task, f.kind, f.message) for f in faults]
    assert ("stuck", "exception", "task was cancelled after stalling") in msgs
    sup.request_stop()
    await clock.advance(0.1)
    assert await runner == 0


async def test_a_stall_of_a_task_not_declared_watchdog_keeps_the_ping() -> None:
    clock = VirtualClock()
    sup = Supervisor(clock)

    async def stuck(ctx: TaskContext) -> None:
        ctx.beat()
        await ctx.stopping.wait()

    sup.add(TaskSpec("estimator", stuck, stall_timeout_s=0.5))
    runner = asyncio.create_task(sup.run())
    await clock.run_until(0.8)
    assert sup.stalled and not sup.healthy
    assert sup.watchdog_ok  # the flight layer's failsafe handles it, not a kill in the air
    sup.request_stop()
    await clock.advance(0.1)
    assert await runner == 0


async def test_a_task_cancelled_from_elsewhere_is_restarted_and_the_backoff_starts_over() -> None:
    from swarmd.runtime.supervisor import RESET_BACKOFF_AFTER_S

    clock = VirtualClock()
    faults: list[Fault] = []
    victim: list[asyncio.Task[None]] = []
    runs = 0

    async def worker(ctx: TaskContext) -> None:
        nonlocal runs
        runs += 1
        task = asyncio.current_task()
        assert task is not None
        victim.append(task)
        while not ctx.stopping.is_set():
            await ctx.clock.sleep(0.1)

    sup = Supervisor(clock, on_fault=faults.append, restart_backoff_s=(1.0, 30.0))
    sup.add(TaskSpec("worker", worker))
    runner = asyncio.create_task(sup.run())
    await clock.run_until(0.5)
    victim[-1].cancel()  # e.g. a future it awaited, cancelled by another task
    await clock.run_until(1.0)
    assert sup.state("worker") == TaskState.FAILED
    assert faults[-1].message == "task was cancelled unexpectedly"
    await clock.run_until(2.0)  # restarted after the first backoff (1 s)
    assert runs == 2 and sup.state("worker") == TaskState.RUNNING
    victim[-1].cancel()
    await clock.run_until(5.0)  # second fault: backoff doubled to 2 s
    assert runs == 3
    await clock.run_until(5.0 + RESET_BACKOFF_AFTER_S + 1.0)  # a healthy run resets the backoff
    victim[-1].cancel()
    await clock.advance(1.5)  # back to the first backoff (1 s), not 4 s
    assert runs == 4
    sup.request_stop()
    await clock.advance(0.1)
    assert await runner == 0


async def test_async_fault_hook_errors_do_not_kill_supervisor() -> None:
    clock = VirtualClock()

    async def hook(fault: Fault) -> None:
        raise ValueError("hook broken")

    async def dies(ctx: TaskContext) -> None:
        raise KeyError("x")

    sup = Supervisor(clock, on_fault=hook)
    sup.add(TaskSpec("dies", dies, restart=False))
    assert await _drive(clock, sup, 0.5) == 0
    assert sup.state("dies") == TaskState.FAILED
    assert [f.task for f in sup.faults] == ["dies"]


async def test_graceful_then_forced_shutdown() -> None:
    clock = VirtualClock()
    closed: list[str] = []

    async def polite(ctx: TaskContext) -> None:
        await ctx.stopping.wait()
        closed.append("polite")

    async def stubborn(ctx: TaskContext) -> None:
        try:
            await asyncio.get_running_loop().create_future()  # ignores the stop event
        finally:
            closed.append("stubborn")

    sup = Supervisor(clock, graceful_s=0.05, shutdown_s=0.5)
    sup.add(TaskSpec("polite", polite))
    sup.add(TaskSpec("stubborn", stubborn))
    assert await _drive(clock, sup, 0.2) == 0
    assert closed == ["polite", "stubborn"]


async def test_readers_declared_cancel_on_stop_do_not_wait_for_the_grace() -> None:
    clock = VirtualClock()
    ended: list[tuple[str, float]] = []

    async def reader(ctx: TaskContext) -> None:
        try:
            await asyncio.get_running_loop().create_future()  # waits for input, never the stop
        finally:
            ended.append(("reader", clock.now()))

    async def finisher(ctx: TaskContext) -> None:
        await ctx.stopping.wait()
        await ctx.clock.sleep(0.01)  # e.g. one last setpoint
        ended.append(("finisher", clock.now()))

    sup = Supervisor(clock, graceful_s=1.0, shutdown_s=2.0)
    sup.add(TaskSpec("reader", reader, cancel_on_stop=True))
    sup.add(TaskSpec("finisher", finisher))
    runner = asyncio.create_task(sup.run())
    await clock.run_until(0.5)
    sup.request_stop()
    await clock.run_until(3.0)
    assert await runner == 0
    # the stop is seen at the next supervisor check (<= 0.05 s); nobody waited out the 1 s grace
    assert sorted(name for name, _ in ended) == ["finisher", "reader"]
    assert all(0.5 <= t <= 0.5 + 0.05 + 1e-9 for _, t in ended), ended


def test_declaration_errors() -> None:
    sup = Supervisor(VirtualClock())

    async def noop(ctx: TaskContext) -> None:
        return None

    sup.add(TaskSpec("a", noop))
    with pytest.raises(ValueError, match="twice"):
        sup.add(TaskSpec("a", noop))
    with pytest.raises(ValueError, match="undeclared"):
        sup.add(TaskSpec("b", noop, after=("zzz",)))


async def test_each_step_of_a_task_is_metered_on_the_cpu_clock() -> None:
    clock = VirtualClock()
    cpu = 0.0
    cost = {"busy": 0.004, "idle": 0.0}

    def cpu_clock() -> float:
        return cpu

    def burner(name: str) -> TaskFactory:
        async def run(ctx: TaskContext) -> None:
            nonlocal cpu
            while not ctx.stopping.is_set():
                cpu += cost[name]  # what this step "computes"
                await ctx.clock.sleep(0.1)

        return run

    sup = Supervisor(clock, cpu_clock=cpu_clock)
    sup.add(TaskSpec("busy", burner("busy")))
    sup.add(TaskSpec("idle", burner("idle")))
    await _drive(clock, sup, 1.0)
    spent = sup.cpu_seconds()
    assert list(spent) == ["busy", "idle"]
    # steps at t = 0, 0.1, ..., 1.0, plus the one that sees the stop and returns (no cost)
    assert spent["busy"] == pytest.approx(11 * 0.004)
    assert spent["idle"] == 0.0


async def test_a_tasks_worker_threads_count_as_its_cpu() -> None:
    clock = VirtualClock()

    async def threaded(ctx: TaskContext) -> None:
        ctx.worker_cpu = lambda: 0.25  # what its threads report
        await ctx.stopping.wait()

    sup = Supervisor(clock, cpu_clock=lambda: 0.0)
    sup.add(TaskSpec("threaded", threaded))
    await _drive(clock, sup, 0.5)
    assert sup.cpu_seconds() == {"threaded": 0.25}


async def test_metering_passes_cancellation_into_the_task_and_counts_real_cpu() -> None:
    clock = MonotonicClock()
    cleaned_up: list[str] = []

    async def spinner(ctx: TaskContext) -> None:
        end = time.thread_time() + 0.03
        while time.thread_time() < end:  # 30 ms of CPU in one step
            pass
        try:
            await asyncio.Event().wait()  # ignores the stop: only a cancellation ends it
        except asyncio.CancelledError:
            cleaned_up.append("spinner")
            raise

    async def sleeper(ctx: TaskContext) -> None:
        await ctx.stopping.wait()

    sup = Supervisor(clock, graceful_s=0.05, shutdown_s=0.5)
    sup.add(TaskSpec("spinner", spinner))
    sup.add(TaskSpec("sleeper", sleeper))
    runner = asyncio.create_task(sup.run())
    await asyncio.sleep(0.1)
    sup.request_stop()
    assert await runner == 0
    assert cleaned_up == ["spinner"]
    assert sup.state("spinner") == TaskState.RUNNING and sup.faults == []
    spent = sup.cpu_seconds()
    assert 0.03 <= spent["spinner"] < 0.2
    assert spent["sleeper"] < 0.005


async def test_daemon_logs_each_tasks_cpu_share_every_period(circle4_path: Path) -> None:
    clock = VirtualClock()

    async def spin(ctx: TaskContext) -> None:
        while not ctx.stopping.is_set():
            end = time.thread_time() + 0.005
            while time.thread_time() < end:  # 5 ms of CPU per simulated second: 0.5 %
                pass
            await ctx.clock.sleep(1.0)

    daemon = Daemon(
        load_config(circle4_path), 0, clock=clock, extra_tasks=lambda d: [TaskSpec("spin", spin)]
    )
    with capture_logs() as logs:
        runner = asyncio.create_task(daemon.run(install_signals=False))
        await clock.run_until(2 * CPU_REPORT_PERIOD_S + 1.0)
        daemon.stop()
        await clock.advance(1.0)
        assert await runner == 0
    reports = [e for e in logs if e["event"] == "daemon.cpu"]
    assert len(reports) == 2
    for r in reports:
        assert set(r["tasks_pct"]) == {"health", "spin"}
        assert 0.5 <= r["tasks_pct"]["spin"] < 1.5
        assert r["total_pct"] == pytest.approx(sum(r["tasks_pct"].values()), abs=0.02)


# -- the drain: a stop lets declared tasks finish their job (land) while everything still runs --


def _draining_supervisor(
    clock: VirtualClock, landing_s: float, timeout_s: float
) -> tuple[Supervisor, list[tuple[str, float]]]:
    """A "flight" task whose drain takes ``landing_s`` and a "vio" task it depends on, which
    records every sample it streams (name, time) until it is stopped."""
    seen: list[tuple[str, float]] = []

    async def vio(ctx: TaskContext) -> None:
        while not ctx.stopping.is_set():
            seen.append(("vio", ctx.clock.now()))
            await ctx.clock.sleep(0.1)

    async def flight(ctx: TaskContext) -> None:
        await ctx.stopping.wait()
        seen.append(("flight.stopped", ctx.clock.now()))

    async def land() -> None:
        seen.append(("land", clock.now()))
        await clock.sleep(landing_s)
        seen.append(("landed", clock.now()))

    sup = Supervisor(clock, graceful_s=1.0, shutdown_s=2.0)
    sup.add(TaskSpec("vio", vio, cancel_on_stop=True))
    sup.add(TaskSpec("flight", flight, drain=land, drain_timeout_s=timeout_s))
    return sup, seen


async def test_a_stop_drains_first_with_every_task_still_running() -> None:
    clock = VirtualClock()
    sup, seen = _draining_supervisor(clock, landing_s=3.0, timeout_s=10.0)
    runner = asyncio.create_task(sup.run())
    await clock.run_until(1.0)
    sup.request_stop()
    assert sup.stopping
    await clock.run_until(2.5)
    assert not runner.done()
    await clock.run_until(6.0)
    assert await runner == 0
    times = dict((k, t) for k, t in seen if k != "vio")
    assert times["land"] == pytest.approx(1.0, abs=0.06)  # at the next supervisor check
    assert times["landed"] == pytest.approx(4.0, abs=0.06)
    assert times["landed"] <= times["flight.stopped"] <= times["landed"] + 0.06
    vio = [t for k, t in seen if k == "vio"]
    # the sensor kept streaming through the whole landing (no gap over one period)
    during = [t for t in vio if times["land"] <= t <= times["landed"]]
    assert len(during) >= 29 and max(np.diff(during)) <= 0.1001


async def test_a_second_stop_request_skips_the_drain() -> None:
    clock = VirtualClock()
    sup, seen = _draining_supervisor(clock, landing_s=30.0, timeout_s=60.0)
    runner = asyncio.create_task(sup.run())
    await clock.run_until(1.0)
    with capture_logs() as logs:
        sup.request_stop()
        await clock.run_until(2.0)
        sup.request_stop()  # e.g. a second Ctrl-C
        await clock.run_until(2.2)
    assert runner.done() and runner.result() == 0
    assert "landed" not in dict(seen)
    assert any(e["event"] == "supervisor.drain_skipped" for e in logs)


async def test_a_drain_past_its_timeout_or_failing_does_not_keep_the_daemon_up() -> None:
    clock = VirtualClock()
    sup, seen = _draining_supervisor(clock, landing_s=30.0, timeout_s=5.0)

    async def broken() -> None:
        raise RuntimeError("drain bug")

    async def idle(ctx: TaskContext) -> None:
        await ctx.stopping.wait()

    sup.add(TaskSpec("other", idle, drain=broken, drain_timeout_s=5.0))
    runner = asyncio.create_task(sup.run())
    await clock.run_until(1.0)
    with capture_logs() as logs:
        sup.request_stop()
        await clock.run_until(7.0)
    assert runner.done() and runner.result() == 0
    stopped = dict(seen)["flight.stopped"]
    assert stopped == pytest.approx(6.0, abs=0.11)  # the 5 s timeout, then the shutdown
    events = {e["event"] for e in logs}
    assert {"supervisor.drain_timeout", "supervisor.drain_failed"} <= events

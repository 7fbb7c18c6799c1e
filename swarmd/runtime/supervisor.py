"""The task supervisor: runs the daemon's tasks on one event loop and owns their lifecycle.

* Tasks are declared as :class:`TaskSpec` with dependencies; they start in dependency order and
  are stopped in reverse order.
* A task that raises is a *fault*: it is logged with its context, the ``on_fault`` hook is told
  (the flight layer switches to its failsafe), and the task is restarted with capped exponential
  backoff if its spec allows. The other tasks keep running -- the setpoint stream that carries
  the failsafe must outlive a crashed estimator.
* A task with ``stall_timeout_s`` must call :meth:`TaskContext.beat` at least that often; a task
  that stops beating is a fault too. Still stalled after twice its timeout, it is cancelled and
  restarted like a failed task. While a task declared ``watchdog`` (the setpoint path) is
  stalled the systemd watchdog is *not* pinged (:attr:`Supervisor.watchdog_ok`), so systemd
  restarts a daemon whose flight path is stuck; any other stall is left to the flight layer's
  failsafe and to the restart, not to a kill in the air.
* A task that ends cancelled while the daemon runs (a cancellation from elsewhere) is a fault and
  restarts. The backoff (``restart_backoff_s``, doubling) starts over once a restarted task has
  run ``RESET_BACKOFF_AFTER_S`` without a fault.
* A stop request first *drains*: every task keeps running and supervised while the specs'
  ``drain`` coroutines run (the flight task lands the drone), each bounded by its
  ``drain_timeout_s``. A second request, or ``request_stop(force=True)``, skips or ends the drain.
* Shutdown is graceful, then forced: every task sees :attr:`TaskContext.stopping` set and gets
  ``graceful_s`` to return; whatever is left is cancelled and awaited for the rest of
  ``shutdown_s``. Tasks declared ``cancel_on_stop`` (readers and senders with nothing to finish)
  are cancelled at once instead, so a stop takes no longer than the tasks that need the grace.
* Every step of a task (each resumption until it suspends again) is metered on a CPU clock
  (``time.thread_time``: CPU seconds of the event-loop thread), so :meth:`Supervisor.cpu_seconds`
  says what each task costs; a task that runs worker threads reports theirs through
  :attr:`TaskContext.worker_cpu`. Work handed to other tasks or executors is not counted.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import time
from collections.abc import Awaitable, Callable, Generator
from dataclasses import dataclass, field
from typing import Any

import structlog

from swarmd.runtime.clock import Clock, ticks, wait_for

log = structlog.get_logger(__name__)

RESET_BACKOFF_AFTER_S = 60.0
"""A restarted task that has run this long without a fault gets its restart backoff reset."""


class TaskState(enum.Enum):
    PENDING = "pending"
    RUNNING = "running"
    FINISHED = "finished"
    FAILED = "failed"
    STALLED = "stalled"
    CANCELLED = "cancelled"


@dataclass(frozen=True, slots=True)
class Fault:
    """An unexpected task failure (exception or stall)."""

    task: str
    t: float
    kind: str  # "exception" | "stall"
    message: str


@dataclass
class TaskContext:
    """What a supervised task receives: its name, the clock, a heartbeat and the stop signal."""

    name: str
    clock: Clock
    stopping: asyncio.Event
    last_beat: float = 0.0
    log: structlog.typing.FilteringBoundLogger = field(default_factory=lambda: log)
    cpu_s: float = 0.0  # CPU seconds of the task's steps so far, over all its runs
    #: at shutdown, cancel at once instead of granting the grace period; starts as the spec's
    #: ``cancel_on_stop``, a task may set it while it has nothing to finish (e.g. connecting)
    cancel_on_stop: bool = False
    #: set by a task that runs worker threads: their CPU seconds so far, counted as the task's
    worker_cpu: Callable[[], float] | None = None

    def beat(self) -> None:
        """Record progress (tasks with a stall timeout must call this regularly)."""
        self.last_beat = self.clock.now()


TaskFactory = Callable[[TaskContext], Awaitable[None]]
FaultHook = Callable[[Fault], Awaitable[None] | None]
CpuClock = Callable[[], float]


class _Metered:
    """Awaits ``aw``, adding the ``cpu_clock`` time of each of its steps to ``ctx.cpu_s``.

    It drives ``aw``'s iterator as the task would: what ``aw`` yields (the future it waits on)
    goes up to the task, and what the task sends or throws in (a result, a cancellation) goes
    down to ``aw``.
    """

    __slots__ = ("_aw", "_cpu_clock", "_ctx")

    def __init__(self, aw: Awaitable[None], ctx: TaskContext, cpu_clock: CpuClock) -> None:
        self._aw, self._ctx, self._cpu_clock = aw, ctx, cpu_clock

    def __await__(self) -> Generator[Any, Any, None]:
        it = self._aw.__await__()
        ctx, cpu = self._ctx, self._cpu_clock
        value: Any = None
        error: BaseException | None = None
        while True:
            t0 = cpu()
            try:
                yielded = it.send(value) if error is None else it.throw(error)
            except StopIteration:
                return
            finally:
                ctx.cpu_s += cpu() - t0
            value, error = None, None
            try:
                value = yield yielded
            except BaseException as exc:  # cancellation, GeneratorExit: the awaited code decides
                error = exc


@dataclass(frozen=True, slots=True)
class TaskSpec:
    """A task to supervise."""

    name: str
    run: TaskFactory
    after: tuple[str, ...] = ()
    restart: bool = True
    stall_timeout_s: float | None = None
    #: A task that returns on its own is fine (e.g. a one-shot), unless ``must_run`` is set.
    must_run: bool = True
    #: Its cancellation is its clean stop (it only waits for input or sends): no grace period.
    cancel_on_stop: bool = False
    #: While it is stalled the systemd watchdog is not pinged (the daemon is restarted).
    watchdog: bool = False
    #: Awaited on a stop request before anything stops (e.g. land first), for at most
    #: ``drain_timeout_s``; it must return once there is nothing left to do.
    drain: Callable[[], Awaitable[None]] | None = None
    drain_timeout_s: float = 0.0


@dataclass
class _Entry:
    spec: TaskSpec
    ctx: TaskContext
    task: asyncio.Task[None] | None = None
    state: TaskState = TaskState.PENDING
    restarts: int = 0
    next_start: float = 0.0
    last_fault: str = ""
    started_at: float = 0.0
    stall_cancelled: bool = False  # the supervisor cancelled it for stalling


class Supervisor:
    """Runs :class:`TaskSpec` s until :meth:`request_stop`, then shuts them down in reverse order."""

    def __init__(
        self,
        clock: Clock,
        *,
        on_fault: FaultHook | None = None,
        graceful_s: float = 1.0,
        shutdown_s: float = 2.0,
        restart_backoff_s: tuple[float, float] = (0.2, 5.0),
        check_period_s: float = 0.05,
        cpu_clock: CpuClock = time.thread_time,
    ) -> None:
        self.clock = clock
        self.cpu_clock = cpu_clock
        self.on_fault = on_fault
        self.graceful_s = graceful_s
        self.shutdown_s = shutdown_s
        self.backoff_min_s, self.backoff_max_s = restart_backoff_s
        self.check_period_s = check_period_s
        self.faults: list[Fault] = []
        self._entries: dict[str, _Entry] = {}
        self._order: list[str] = []
        self._stop = asyncio.Event()
        self._drain_requested = False
        self._started = asyncio.Event()

    # -- declaration -------------------------------------------------------------------------
    def add(self, spec: TaskSpec) -> None:
        """Declare a task; its ``after`` dependencies must already be declared."""
        if spec.name in self._entries:
            raise ValueError(f"task {spec.name!r} declared twice")
        missing = [d for d in spec.after if d not in self._entries]
        if missing:
            raise ValueError(f"task {spec.name!r} depends on undeclared {missing}")
        ctx = TaskContext(spec.name, self.clock, self._stop, log=log.bind(task=spec.name))
        self._entries[spec.name] = _Entry(spec, ctx)
        self._order.append(spec.name)

    # -- introspection -----------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return list(self._order)

    def state(self, name: str) -> TaskState:
        return self._entries[name].state

    def cpu_seconds(self) -> dict[str, float]:
        """CPU seconds each task has taken so far, its worker threads included (declaration order)."""
        out = {}
        for name in self._order:
            ctx = self._entries[name].ctx
            out[name] = ctx.cpu_s + (ctx.worker_cpu() if ctx.worker_cpu is not None else 0.0)
        return out

    @property
    def healthy(self) -> bool:
        """True while no task is failed or stalled."""
        return all(
            e.state not in (TaskState.FAILED, TaskState.STALLED) for e in self._entries.values()
        )

    @property
    def stalled(self) -> bool:
        """True while some task has stopped making progress."""
        return any(e.state == TaskState.STALLED for e in self._entries.values())

    @property
    def watchdog_ok(self) -> bool:
        """False while a task declared ``watchdog`` is stalled: withhold the systemd ping."""
        return not any(
            e.state == TaskState.STALLED and e.spec.watchdog for e in self._entries.values()
        )

    @property
    def stopping(self) -> bool:
        """True once a stop was requested (draining or shutting down)."""
        return self._drain_requested or self._stop.is_set()

    async def wait_started(self) -> None:
        """Wait until every task has been started once."""
        await self._started.wait()

    def request_stop(self, *, force: bool = False) -> None:
        """Begin the drain, then the graceful shutdown; a second request (or ``force``) skips the
        drain (safe to call from a signal handler via ``call_soon``)."""
        drains = any(e.spec.drain is not None for e in self._entries.values())
        if force or self._drain_requested or not drains:
            if self._drain_requested and not self._stop.is_set():
                log.warning("supervisor.drain_skipped", forced=force)
            self._stop.set()
        else:
            self._drain_requested = True

    # -- running -----------------------------------------------------------------------------
    async def run(self) -> int:
        """Run until stopped (faults are logged and in :attr:`faults`); returns 0."""
        for name in self._order:
            self._start(self._entries[name])
        self._started.set()
        log.info("supervisor.started", tasks=self._order)
        drain: asyncio.Task[None] | None = None
        try:
            last = self.clock.now()
            async for _ in ticks(self.clock, self.check_period_s):
                if self._stop.is_set() or (drain is not None and drain.done()):
                    break
                if self._drain_requested and drain is None:
                    drain = asyncio.create_task(self._drain(), name="supervisor.drain")
                now = self.clock.now()
                if now - last > max(1.0, 20 * self.check_period_s):
                    self._clock_jumped(now - last)
                last = now
                await self._check()
        finally:
            if drain is not None and not drain.done():
                drain.cancel()
                await asyncio.gather(drain, return_exceptions=True)
            await self._shutdown()
        return 0

    async def _drain(self) -> None:
        """Run every spec's ``drain`` at once, each under its own deadline; failures are logged."""
        specs = [e.spec for e in self._entries.values() if e.spec.drain is not None]
        t0 = self.clock.now()
        log.info("supervisor.draining", tasks=[s.name for s in specs])

        async def one(spec: TaskSpec) -> None:
            assert spec.drain is not None
            try:
                await wait_for(self.clock, spec.drain(), spec.drain_timeout_s)
            except TimeoutError:
                log.error("supervisor.drain_timeout", task=spec.name, after_s=spec.drain_timeout_s)
            except Exception as exc:  # a broken drain must not keep the daemon from stopping
                log.exception("supervisor.drain_failed", task=spec.name, error=repr(exc))

        await asyncio.gather(*(one(s) for s in specs))
        log.info("supervisor.drained", seconds=round(self.clock.now() - t0, 3))

    def _clock_jumped(self, gap_s: float) -> None:
        """The clock leapt (a suspended machine, an adjusted clock): that is no task's stall."""
        log.warning("supervisor.clock_jump", gap_s=round(gap_s, 3))
        now = self.clock.now()
        for entry in self._entries.values():
            entry.ctx.last_beat = max(entry.ctx.last_beat, now)

    def _start(self, entry: _Entry) -> None:
        entry.ctx.last_beat = entry.started_at = self.clock.now()
        entry.stall_cancelled = False
        entry.ctx.cancel_on_stop = entry.spec.cancel_on_stop
        entry.state = TaskState.RUNNING
        entry.task = asyncio.create_task(self._wrap(entry), name=entry.spec.name)

    async def _wrap(self, entry: _Entry) -> None:
        structlog.contextvars.bind_contextvars(task=entry.spec.name)
        await _Metered(entry.spec.run(entry.ctx), entry.ctx, self.cpu_clock)

    async def _check(self) -> None:
        now = self.clock.now()
        for entry in self._entries.values():
            task = entry.task
            if (
                entry.restarts
                and entry.state == TaskState.RUNNING
                and now - entry.started_at >= RESET_BACKOFF_AFTER_S
            ):
                entry.restarts = 0  # a healthy run: the next fault starts the backoff over
            if entry.state == TaskState.RUNNING and task is not None and task.done():
                await self._reap(entry, task, now)
            elif entry.state == TaskState.RUNNING and entry.spec.stall_timeout_s is not None:
                if now - entry.ctx.last_beat > entry.spec.stall_timeout_s:
                    entry.state = TaskState.STALLED
                    await self._fault(
                        entry, now, "stall", f"no progress for {now - entry.ctx.last_beat:.2f} s"
                    )
            elif entry.state == TaskState.STALLED:
                limit = entry.spec.stall_timeout_s or 0.0
                if task is not None and task.done():
                    await self._reap(entry, task, now)
                elif now - entry.ctx.last_beat <= limit:
                    entry.state = TaskState.RUNNING
                    log.warning("supervisor.task_recovered", task=entry.spec.name)
                elif (
                    task is not None
                    and not entry.stall_cancelled
                    and (now - entry.ctx.last_beat > 2.0 * limit)
                ):
                    entry.stall_cancelled = True  # stuck on an await: cancel it, then restart
                    task.cancel()
            elif entry.state == TaskState.FAILED and entry.spec.restart and now >= entry.next_start:
                entry.restarts += 1
                log.warning(
                    "supervisor.task_restart", task=entry.spec.name, restarts=entry.restarts
                )
                self._start(entry)

    async def _reap(self, entry: _Entry, task: asyncio.Task[None], now: float) -> None:
        if task.cancelled():  # not by a stop (then the supervisor no longer checks): restart it
            entry.state = TaskState.FAILED
            why = "cancelled after stalling" if entry.stall_cancelled else "cancelled unexpectedly"
            await self._fault(entry, now, "exception", f"task was {why}")
            return
        exc = task.exception()
        if exc is None:
            if entry.spec.must_run:
                entry.state = TaskState.FAILED
                await self._fault(entry, now, "exception", "task returned while the daemon runs")
            else:
                entry.state = TaskState.FINISHED
            return
        entry.state = TaskState.FAILED
        await self._fault(entry, now, "exception", f"{type(exc).__name__}: {exc}", exc)

    async def _fault(
        self, entry: _Entry, now: float, kind: str, message: str, exc: BaseException | None = None
    ) -> None:
        fault = Fault(entry.spec.name, now, kind, message)
        repeated = entry.last_fault == message
        entry.last_fault = message
        self.faults.append(fault)
        backoff = min(self.backoff_max_s, self.backoff_min_s * 2 ** min(entry.restarts, 10))
        entry.next_start = now + backoff
        log.error(
            "supervisor.task_fault",
            task=entry.spec.name,
            kind=kind,
            error=message,
            restart_in_s=backoff if entry.spec.restart else None,
            repeats=entry.restarts if repeated else 0,
            exc_info=None if repeated else exc,  # the traceback once, not on every retry
        )
        if self.on_fault is not None:
            try:
                result = self.on_fault(fault)
                if result is not None:
                    await result
            except Exception:  # the fault hook must never take the supervisor down
                log.exception("supervisor.fault_hook_failed", task=entry.spec.name)

    async def _shutdown(self) -> None:
        self._stop.set()
        t0 = self.clock.now()
        alive = [e for e in self._entries.values() if e.task is not None and not e.task.done()]
        log.info("supervisor.stopping", tasks=[e.spec.name for e in alive])
        for name in reversed(self._order):
            entry = self._entries[name]
            if entry.ctx.cancel_on_stop and entry.task is not None:
                entry.task.cancel()
        await _wait_all([e.task for e in alive if e.task is not None], self.graceful_s)
        for name in reversed(self._order):
            task = self._entries[name].task
            if task is not None and not task.done():
                if self.graceful_s > 0:  # zero grace: an immediate stop was asked for
                    log.info("supervisor.cancel", task=name)
                task.cancel()
        remaining = max(0.05, self.shutdown_s - (self.clock.now() - t0))
        pending = [e.task for e in self._entries.values() if e.task is not None]
        await _wait_all(pending, remaining)
        for entry in self._entries.values():
            if entry.task is not None and entry.task.done() and not entry.task.cancelled():
                exc = entry.task.exception()
                if exc is not None and entry.state == TaskState.RUNNING:
                    log.error("supervisor.error_on_stop", task=entry.spec.name, error=repr(exc))
        log.info("supervisor.stopped", seconds=round(self.clock.now() - t0, 3))


async def _wait_all(tasks: list[asyncio.Task[None]], timeout_s: float) -> None:
    live = [t for t in tasks if not t.done()]
    if not live:
        return
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(timeout_s):
            await asyncio.wait(live)

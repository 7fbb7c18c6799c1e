"""Injected time for everything that runs on the daemon's event loop.

Flight logic never reads wall time or calls ``asyncio.sleep`` directly: it is handed a :class:`Clock`.
:class:`MonotonicClock` is the real one; :class:`VirtualClock` lets the simulator and the tests run
many times faster than real time, deterministically: virtual time only moves when the driver calls
:meth:`VirtualClock.run_until`, and only once every task woken so far has run until it blocks again.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Protocol, TypeVar, runtime_checkable

T = TypeVar("T")


@runtime_checkable
class Clock(Protocol):
    """Monotonic seconds and sleeping on them."""

    def now(self) -> float:
        """Seconds on this clock's monotonic time line (the origin is arbitrary)."""
        ...

    async def sleep(self, seconds: float) -> None:
        """Suspend the calling task for ``seconds`` of this clock's time (<= 0 just yields)."""
        ...

    async def sleep_until(self, deadline: float) -> None:
        """Suspend the calling task until ``now() >= deadline``."""
        ...

    def call_at(self, deadline: float, callback: Callable[[], object]) -> Timer:
        """Run ``callback`` on the event loop once ``now() >= deadline`` (unless cancelled)."""
        ...


class Timer(Protocol):
    """A pending :meth:`Clock.call_at` callback."""

    def cancel(self) -> None:
        """Do not run the callback (no effect once it has run)."""
        ...


class MonotonicClock:
    """The real clock: ``time.monotonic`` and the event loop's timers."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))

    async def sleep_until(self, deadline: float) -> None:
        await asyncio.sleep(max(0.0, deadline - self.now()))

    def call_at(self, deadline: float, callback: Callable[[], object]) -> Timer:
        return asyncio.get_running_loop().call_later(max(0.0, deadline - self.now()), callback)


class _VirtualTimer:
    """A callback in :class:`VirtualClock`'s heap, woken like a sleeper's future: it runs from
    the loop's queue, after the sleepers woken before it (arrival order, as for sleepers)."""

    __slots__ = ("_callback", "_cancelled", "_done")

    def __init__(self, callback: Callable[[], object]) -> None:
        self._callback = callback
        self._done = False
        self._cancelled = False

    def done(self) -> bool:
        return self._done

    def cancel(self) -> None:
        self._done = self._cancelled = True

    def set_result(self, _: None) -> None:
        self._done = True
        asyncio.get_running_loop().call_soon(self._run)

    def _run(self) -> None:
        if not self._cancelled:
            self._callback()


class VirtualClock:
    """Virtual time driven explicitly by a simulator or test.

    Sleepers are kept in a heap ordered by (wake time, arrival order), so the wake-up order -- and
    with it everything the tasks do -- is reproducible. :meth:`run_until` repeatedly lets the loop
    settle (every runnable task runs until it blocks), then jumps to the earliest wake time.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._heap: list[tuple[float, int, asyncio.Future[None] | _VirtualTimer]] = []
        self._seq = itertools.count()

    def now(self) -> float:
        return self._now

    async def sleep(self, seconds: float) -> None:
        await self.sleep_until(self._now + max(0.0, seconds))

    async def sleep_until(self, deadline: float) -> None:
        if deadline <= self._now:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._heap, (deadline, next(self._seq), fut))
        await fut

    def call_at(self, deadline: float, callback: Callable[[], object]) -> Timer:
        """Run ``callback`` when virtual time reaches ``deadline``, in order with the sleepers."""
        timer = _VirtualTimer(callback)
        heapq.heappush(self._heap, (max(deadline, self._now), next(self._seq), timer))
        return timer

    @property
    def pending(self) -> int:
        """Number of tasks asleep and timers pending on this clock."""
        return sum(1 for _, _, f in self._heap if not f.done())

    async def settle(self) -> None:
        """Yield until no task on the loop is runnable (all are blocked on something)."""
        loop = asyncio.get_running_loop()
        ready = getattr(loop, "_ready", None)  # CPython's run queue; no public API exposes it
        for _ in range(10_000):
            await asyncio.sleep(0)
            if ready is not None and not ready:
                return
        if ready is not None:
            raise RuntimeError("event loop never settled: a task is busy-looping without sleeping")

    async def run_until(self, deadline: float) -> None:
        """Advance virtual time to ``deadline``, waking every sleeper due on the way, in order."""
        while True:
            await self.settle()
            while self._heap and self._heap[0][2].done():  # cancelled sleepers
                heapq.heappop(self._heap)
            if not self._heap or self._heap[0][0] > deadline:
                self._now = max(self._now, deadline)
                return
            wake = self._heap[0][0]
            self._now = max(self._now, wake)
            while self._heap and self._heap[0][0] <= wake:
                _, _, fut = heapq.heappop(self._heap)
                if not fut.done():
                    fut.set_result(None)

    async def advance(self, seconds: float) -> None:
        """Advance virtual time by ``seconds`` (see :meth:`run_until`)."""
        await self.run_until(self._now + seconds)


async def wait_for(clock: Clock, aw: Awaitable[T], timeout_s: float) -> T:
    """Await ``aw`` in the calling task, giving up after ``timeout_s`` of ``clock`` time.

    Like ``asyncio.timeout`` (a timer cancels the task; that cancellation becomes
    ``TimeoutError``), but the deadline runs on the injected clock, so I/O timeouts behave the
    same in flight and in virtual time. A cancellation from elsewhere stays a cancellation.
    """
    task = asyncio.current_task()
    if task is None:
        raise RuntimeError("wait_for needs a running task")
    expired = False

    def expire() -> None:
        nonlocal expired
        expired = True
        task.cancel()

    timer = clock.call_at(clock.now() + timeout_s, expire)
    try:
        result = await aw
    except asyncio.CancelledError:
        if expired and task.uncancel() == 0:
            raise TimeoutError(f"no result within {timeout_s:.3f} s") from None
        raise
    finally:
        timer.cancel()
    if expired:  # ``aw`` swallowed the timer's cancellation and returned
        task.uncancel()
    return result


async def ticks(
    clock: Clock, period_s: float, *, start: float | None = None
) -> AsyncIterator[float]:
    """Yield the tick times of a fixed-rate loop: ``start, start + T, start + 2T, ...``.

    The schedule is absolute (no drift from the loop body's run time). When the body overruns,
    missed ticks are skipped rather than replayed in a burst; the yielded value is the scheduled
    tick time, so ``clock.now() - tick`` is the loop's lateness.
    """
    if period_s <= 0.0:
        raise ValueError(f"tick period must be > 0 s, got {period_s}")
    tick = clock.now() if start is None else start
    while True:
        await clock.sleep_until(tick)
        yield tick
        tick += period_s
        now = clock.now()
        if now > tick:
            tick += period_s * ((now - tick) // period_s + 1)

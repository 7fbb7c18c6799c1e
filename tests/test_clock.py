"""The virtual clock orders wake-ups deterministically, ticks() keeps an absolute schedule and
wait_for() times out on the injected clock."""

from __future__ import annotations

import asyncio

import pytest

from swarmd.runtime.clock import MonotonicClock, VirtualClock, ticks, wait_for


async def test_virtual_sleep_wakes_in_time_order() -> None:
    clock = VirtualClock()
    order: list[tuple[str, float]] = []

    async def sleeper(name: str, dt: float) -> None:
        await clock.sleep(dt)
        order.append((name, clock.now()))

    tasks = [asyncio.create_task(sleeper(n, dt)) for n, dt in [("c", 3.0), ("a", 1.0), ("b", 2.0)]]
    await clock.run_until(2.5)
    assert order == [("a", 1.0), ("b", 2.0)]
    assert clock.now() == 2.5
    await clock.run_until(10.0)
    assert order[-1] == ("c", 3.0)
    await asyncio.gather(*tasks)


async def test_equal_deadlines_wake_in_arrival_order() -> None:
    clock = VirtualClock()
    order: list[int] = []

    async def sleeper(k: int) -> None:
        await clock.sleep(1.0)
        order.append(k)

    tasks = [asyncio.create_task(sleeper(k)) for k in range(5)]
    await clock.run_until(1.0)
    assert order == [0, 1, 2, 3, 4]
    await asyncio.gather(*tasks)


async def test_chained_sleeps_run_within_one_advance() -> None:
    clock = VirtualClock()
    stamps: list[float] = []

    async def loop() -> None:
        for _ in range(4):
            await clock.sleep(0.25)
            stamps.append(clock.now())

    task = asyncio.create_task(loop())
    await clock.run_until(1.0)
    assert stamps == [0.25, 0.5, 0.75, 1.0]
    await task


async def test_ticks_skip_missed_periods_instead_of_bursting() -> None:
    clock = VirtualClock()
    seen: list[float] = []

    async def body() -> None:
        async for tick in ticks(clock, 0.1):
            seen.append(round(tick, 9))
            if len(seen) == 2:
                await clock.sleep(0.35)  # overrun by three and a half periods
            if len(seen) == 4:
                return

    task = asyncio.create_task(body())
    await clock.run_until(2.0)
    await task
    assert seen == [0.0, 0.1, 0.5, 0.6]


async def test_cancelled_sleeper_does_not_block_time() -> None:
    clock = VirtualClock()
    task = asyncio.create_task(clock.sleep(5.0))
    await clock.settle()
    task.cancel()
    await clock.run_until(6.0)
    assert clock.now() == 6.0
    assert clock.pending == 0


async def test_ticks_reject_bad_period() -> None:
    with pytest.raises(ValueError, match="period"):
        async for _ in ticks(VirtualClock(), 0.0):
            pass


async def test_monotonic_clock_sleeps_for_real() -> None:
    clock = MonotonicClock()
    t0 = clock.now()
    await clock.sleep(0.02)
    assert clock.now() - t0 >= 0.02


async def test_call_at_runs_in_order_with_sleepers_and_cancelled_timers_never_run() -> None:
    clock = VirtualClock()
    order: list[tuple[str, float]] = []

    async def sleeper() -> None:
        await clock.sleep(1.0)
        order.append(("sleeper", clock.now()))

    task = asyncio.create_task(sleeper())
    await clock.settle()
    clock.call_at(0.5, lambda: order.append(("early", clock.now())))
    clock.call_at(1.0, lambda: order.append(("late", clock.now())))
    clock.call_at(0.7, lambda: order.append(("cancelled", clock.now()))).cancel()
    await clock.run_until(2.0)
    await task
    assert order == [("early", 0.5), ("sleeper", 1.0), ("late", 1.0)]
    assert clock.pending == 0


async def _answer_after(clock: VirtualClock, delay_s: float) -> str:
    await clock.sleep(delay_s)
    return "answer"


async def test_wait_for_returns_in_time_and_times_out_at_the_virtual_deadline() -> None:
    clock = VirtualClock()
    outcome: list[tuple[str, float]] = []

    async def caller(delay_s: float) -> None:
        try:
            outcome.append((await wait_for(clock, _answer_after(clock, delay_s), 0.05), delay_s))
        except TimeoutError:
            outcome.append(("timeout", clock.now()))
        await clock.sleep(1.0)  # the task is not left cancelled: it sleeps on normally
        outcome.append(("slept", clock.now()))

    tasks = [asyncio.create_task(caller(d)) for d in (0.02, 0.08)]
    await clock.run_until(5.0)
    await asyncio.gather(*tasks)
    assert outcome == [("answer", 0.02), ("timeout", 0.05), ("slept", 1.02), ("slept", 1.05)]
    assert clock.pending == 0


async def test_wait_for_passes_an_outside_cancellation_through() -> None:
    clock = VirtualClock()
    task = asyncio.create_task(wait_for(clock, _answer_after(clock, 1.0), 0.5))
    await clock.run_until(0.2)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    await clock.run_until(1.0)
    assert clock.pending == 0


async def test_wait_for_times_out_on_the_monotonic_clock() -> None:
    clock = MonotonicClock()
    t0 = clock.now()
    with pytest.raises(TimeoutError, match=r"0\.020 s"):
        await wait_for(clock, asyncio.sleep(5.0), 0.02)
    assert 0.02 <= clock.now() - t0 < 1.0
    assert await wait_for(clock, asyncio.sleep(0.0, "done"), 1.0) == "done"

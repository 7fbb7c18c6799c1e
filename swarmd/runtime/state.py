"""Typed shared state between the daemon's tasks: one :class:`Topic` per datum kind.

A topic holds the latest stamped value, its arrival time on the daemon clock, and an update
counter that tasks can wait on. Values are immutable (frozen dataclasses from
:mod:`swarmd.runtime.datums`), so a reader never sees a half-written datum. A topic has exactly
one writer task; the owner of every topic is documented where the topics are grouped
(:class:`swarmd.daemon.state.DroneState`).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

import numpy as np

from swarmd.runtime.datums import VioSample, VioStatus


class StampedDatum(Protocol):
    """Anything a topic carries: stamped with the daemon-clock time it refers to, and its source."""

    @property
    def t(self) -> float: ...

    @property
    def source(self) -> str: ...


T = TypeVar("T", bound=StampedDatum)


@dataclass(frozen=True, slots=True)
class Snapshot(Generic[T]):
    """A topic's value as read at one instant."""

    value: T
    received_at: float
    seq: int

    def age(self, now: float) -> float:
        """Seconds since the datum's own time stamp (sensor time, not arrival time)."""
        return now - self.value.t


class Topic(Generic[T]):
    """Latest value of one datum kind, with its age and a way to wait for the next one."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._snap: Snapshot[T] | None = None
        self._seq = 0
        self._waiters: list[asyncio.Future[None]] = []
        self._subscribers: list[Callable[[T], None]] = []

    def publish(self, value: T, received_at: float) -> None:
        """Store ``value`` as the latest (``received_at``: daemon-clock time of arrival)."""
        if not math.isfinite(value.t):
            raise ValueError(f"topic {self.name}: datum time stamp is not finite ({value.t})")
        self._seq += 1
        self._snap = Snapshot(value, received_at, self._seq)
        for callback in self._subscribers:
            callback(value)
        waiters, self._waiters = self._waiters, []
        for fut in waiters:
            if not fut.done():
                fut.set_result(None)

    def subscribe(self, callback: Callable[[T], None]) -> None:
        """Call ``callback(value)`` synchronously on every publish (cheap fan-out, no task)."""
        self._subscribers.append(callback)

    @property
    def latest(self) -> Snapshot[T] | None:
        """The last published value, or ``None`` before the first."""
        return self._snap

    @property
    def seq(self) -> int:
        """Number of values published so far."""
        return self._seq

    def value(self) -> T | None:
        """The last published datum, or ``None``."""
        return None if self._snap is None else self._snap.value

    def fresh(self, now: float, max_age_s: float) -> T | None:
        """The last datum if it is at most ``max_age_s`` old at ``now``, else ``None``."""
        snap = self._snap
        if snap is None or snap.age(now) > max_age_s:
            return None
        return snap.value

    def age(self, now: float) -> float:
        """Age of the last datum at ``now`` (``inf`` before the first)."""
        return math.inf if self._snap is None else self._snap.age(now)

    async def wait_newer(self, seq: int) -> Snapshot[T]:
        """Wait until a value newer than ``seq`` is published and return it."""
        while self._seq <= seq or self._snap is None:
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._waiters.append(fut)
            await fut
        return self._snap


def vio_problem(sample: VioSample | None, now: float, max_age_s: float) -> str | None:
    """Why ``sample`` is not usable own VIO at ``now``, or ``None`` if it is.

    Usable means: at most ``max_age_s`` old, status not ``LOST`` (the monitor still publishes
    unusable readings, marked ``LOST``), and finite position, velocity and attitude. Anything
    that flies on own VIO (the flight watchdog, the controller) must go through this, never
    through a bare :meth:`Topic.fresh`: a tracker that keeps streaming after losing tracking
    is fresh but not usable.
    """
    if sample is None:
        return "stale (inf s)"
    age = now - sample.t
    if age > max_age_s:
        return f"stale ({age:.2f} s)"
    if sample.status is VioStatus.LOST:
        return "lost (tracking failed)"
    if not (
        np.isfinite(np.asarray(sample.pos_ned, dtype=np.float64)).all()
        and np.isfinite(np.asarray(sample.vel_ned, dtype=np.float64)).all()
        and math.isfinite(sample.roll_rad + sample.pitch_rad + sample.yaw_rad)
    ):
        return "not finite"
    return None


def usable_vio(topic: Topic[VioSample], now: float, max_age_s: float) -> VioSample | None:
    """The latest own VIO sample if it is usable at ``now`` (see :func:`vio_problem`), else ``None``."""
    sample = topic.value()
    return sample if vio_problem(sample, now, max_age_s) is None else None

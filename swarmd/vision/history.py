"""Short time histories of the servo angle and the attitude, read at image time stamps.

An image is exposed at ``t_img``; the encoder and the attitude arrive as separate streams at
other instants. :class:`TimeHistory` keeps the recent samples of a vector signal and returns
the value at ``t_img`` by linear interpolation between the bracketing samples,

    x(t) = x_k + (t - t_k) / (t_{k+1} - t_k) * (x_{k+1} - x_k),

with angle columns interpolated along the shorter arc (the difference wrapped to [-pi, pi)).
Slightly past the newest sample it extrapolates linearly from the last two samples (up to
``max_extrapolation_s``); before the oldest sample, across a gap longer than ``max_gap_s``, or
further into the future it raises :class:`HistoryError` -- the caller drops and counts the frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from swarmd.frames import wrap_pi
from swarmd.vision.chain import Attitude

Array = NDArray[np.float64]
_add = np.add.reduce  # ndarray.sum / .all / .any without their Python wrappers (same reduction)
_all = np.logical_and.reduce
_any = np.logical_or.reduce


_TWO_PI = 2 * math.pi


def _all_floats(values: tuple[object, ...]) -> bool:
    """Every item is a Python ``float`` (a plain loop: cheaper than ``all()`` over a generator)."""
    for v in values:  # noqa: SIM110
        if type(v) is not float:
            return False
    return True


class HistoryError(LookupError):
    """The requested time is not covered by the history."""


class TimeHistory:
    """Time-ordered samples of a ``width``-vector; pure, single-threaded."""

    def __init__(
        self,
        width: int,
        capacity: int = 512,
        *,
        angle_columns: Sequence[int] = (),
        max_gap_s: float = 0.1,
        max_extrapolation_s: float = 0.05,
    ) -> None:
        if width < 1 or capacity < 2:
            raise ValueError("history needs width >= 1 and capacity >= 2")
        self.width = width
        self.capacity = capacity
        self.max_gap_s = max_gap_s
        self.max_extrapolation_s = max_extrapolation_s
        self._angle = np.zeros(width, dtype=bool)
        self._angle[list(angle_columns)] = True
        self._angle_flags: tuple[bool, ...] = tuple(self._angle.tolist())  # per column, for _blend
        self._t = np.empty(2 * capacity)
        self._x = np.empty((2 * capacity, width))
        self._start = 0
        self._end = 0
        self._last_t = -math.inf  # newest sample time (python float: cheap to compare)
        self.rejected = 0

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def t_first(self) -> float:
        return float(self._t[self._start]) if len(self) else math.nan

    @property
    def t_last(self) -> float:
        return float(self._t[self._end - 1]) if len(self) else math.nan

    def push(self, t: float, values: Sequence[float] | Array) -> bool:
        """Append a sample; ``False`` (and counted in :attr:`rejected`) if it is not finite or
        not newer than the last one."""
        if type(values) is tuple and len(values) == self.width and _all_floats(values):
            # the common case (push_attitude): checked on the floats, stored row as given
            x: Sequence[float] | Array = values
            finite = all(map(math.isfinite, values))
        else:
            x = np.asarray(values, dtype=np.float64).reshape(-1)
            finite = x.shape == (self.width,) and bool(_all(np.isfinite(x), axis=None))
        if not finite or not math.isfinite(t):
            self.rejected += 1
            return False
        if self._end > self._start and t <= self._last_t:
            self.rejected += 1
            return False
        if self._end == len(self._t):
            keep = self.capacity - 1
            self._t[:keep] = self._t[self._end - keep : self._end]
            self._x[:keep] = self._x[self._end - keep : self._end]
            self._start, self._end = 0, keep
        elif len(self) == self.capacity:
            self._start += 1
        self._t[self._end] = t
        self._x[self._end] = x
        self._end += 1
        self._last_t = float(t)
        return True

    def _blend(self, a: Array, b: Array, w: float) -> Array:
        """``a + w (b - a)`` per column; angle columns along the shorter arc, wrapped to [-pi, pi).

        Computed on Python floats, column by column: the same IEEE operations as the array form
        (``%`` is the floor modulo of ``np.remainder``), so the result is identical.
        """
        out = []
        for ak, bk, angle in zip(a.tolist(), b.tolist(), self._angle_flags, strict=True):
            d = bk - ak
            if angle:
                d = (d + math.pi) % _TWO_PI - math.pi
                out.append(wrap_pi(ak + w * d))
            else:
                out.append(ak + w * d)
        return np.array(out)

    def at(self, t: float) -> Array:
        """The signal at time ``t`` (see the module docstring); raises :class:`HistoryError`."""
        n = len(self)
        if n == 0:
            raise HistoryError("history is empty")
        ts = self._t[self._start : self._end]
        xs = self._x[self._start : self._end]
        first = float(ts[0])
        if not math.isfinite(t) or t < first:
            raise HistoryError(f"t={t:.3f} s precedes the history (starts {first:.3f} s)")
        last = self._last_t  # = ts[-1]
        if t > last:
            ahead = t - last
            if ahead > self.max_extrapolation_s:
                raise HistoryError(
                    f"t={t:.3f} s is {ahead * 1e3:.0f} ms past the newest sample "
                    f"(limit {self.max_extrapolation_s * 1e3:.0f} ms)"
                )
            if n == 1:
                return np.array(xs[-1], dtype=np.float64)
            before = float(ts[-2])
            if last - before > self.max_gap_s:
                return np.array(xs[-1], dtype=np.float64)
            return self._blend(xs[-2], xs[-1], (t - before) / (last - before))
        k = int(np.searchsorted(ts, t, side="right")) - 1
        tk = float(ts[k])
        if k == n - 1 or tk == t:
            return np.array(xs[k], dtype=np.float64)
        gap = float(ts[k + 1]) - tk
        if gap > self.max_gap_s:
            raise HistoryError(f"t={t:.3f} s falls in a {gap * 1e3:.0f} ms gap of the history")
        return self._blend(xs[k], xs[k + 1], (t - tk) / gap)


class ServoHistory(TimeHistory):
    """Encoder angle (rad, 0 = mount angle) over time."""

    def __init__(
        self, capacity: int = 256, *, max_gap_s: float = 0.1, max_extrapolation_s: float = 0.05
    ) -> None:
        super().__init__(
            1,
            capacity,
            angle_columns=(0,),
            max_gap_s=max_gap_s,
            max_extrapolation_s=max_extrapolation_s,
        )

    def angle_at(self, t: float) -> float:
        return float(self.at(t)[0])


class AttitudeHistory(TimeHistory):
    """Roll, pitch, yaw (rad) over time; each angle interpolated along the shorter arc."""

    def __init__(
        self, capacity: int = 512, *, max_gap_s: float = 0.1, max_extrapolation_s: float = 0.05
    ) -> None:
        super().__init__(
            3,
            capacity,
            angle_columns=(0, 1, 2),
            max_gap_s=max_gap_s,
            max_extrapolation_s=max_extrapolation_s,
        )

    def push_attitude(self, t: float, attitude: Attitude) -> bool:
        return self.push(t, (attitude.roll_rad, attitude.pitch_rad, attitude.yaw_rad))

    def attitude_at(self, t: float) -> Attitude:
        r, p, y = self.at(t)
        return Attitude(float(r), float(p), float(y))

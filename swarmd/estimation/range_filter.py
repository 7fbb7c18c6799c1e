"""Causal Savitzky-Golay filter for one pair's UWB range, with an outlier gate in front.

Savitzky-Golay smoothing fits a polynomial of order ``p`` by least squares to the last ``W``
samples and takes its value at the newest sample (the causal end point: no future samples). On
a regular grid that is a fixed dot product, the coefficients of
``scipy.signal.savgol_coeffs(W, p, pos=W-1, use="dot")``; when the accepted samples are irregular
(dropped frames, rejected outliers) the same fit is done in time, ``d(t) = sum_k c_k (t - t_new)^k``
by least squares, and the value is ``c_0``.

Outliers (NLOS, multipath: always long, sometimes by metres) never enter the window. Each raw
sample is first compared with a reference:

* tracking (the window holds at least ``p + 2`` samples): the window's polynomial extrapolated to
  the sample's time; gate half-width ``max(min_gate_m, mad_gate * 1.4826 * MAD)`` of the recent
  prediction residuals;
* acquiring (window nearly empty, at start, after a gap or a reacquisition): the median of the
  last raw samples, gate half-width from their MAD.

After ``reacquire_after`` consecutive rejections the window is dropped and the filter reacquires
from the raw history, so a genuine jump (the other drone really moved, a module re-locked) is
followed after a few samples rather than rejected forever.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.estimation.config import RangeFilterConfig

_log = structlog.get_logger(__name__)

_MAD_TO_SIGMA = 1.4826
_MIN_ACQUIRE = 3
_UNIFORM_TOLERANCE = 1e-3  # deviation from a regular grid (in spacings) still treated as one


@dataclass(frozen=True, slots=True)
class RangeFilterOutput:
    """Result of one pushed sample.

    ``filtered_m`` is None while the window fills or when the sample was rejected; ``outlier`` is
    True when the gate (or the validity check) rejected the sample.
    """

    filtered_m: float | None
    outlier: bool


_PENDING = RangeFilterOutput(None, False)  # the value-less outputs (frozen: shared)
_REJECTED = RangeFilterOutput(None, True)


@lru_cache(maxsize=64)
def _grid_fit_matrix(n: int, polyorder: int) -> NDArray[np.float64]:
    """``pinv(V)`` for ``n`` samples at positions 0..n-1: polynomial coefficients = ``P @ d``."""
    order = min(polyorder, n - 1)
    vander = np.vander(np.arange(n, dtype=np.float64), order + 1, increasing=True)
    mat = np.linalg.pinv(vander).astype(np.float64)
    mat.setflags(write=False)
    return mat


@lru_cache(maxsize=64)
def _endpoint_coeffs(window: int, polyorder: int) -> NDArray[np.float64]:
    """Savitzky-Golay coefficients for the newest sample of a regular window (causal end point):
    the grid fit's polynomial evaluated at position ``W - 1`` -- what
    ``scipy.signal.savgol_coeffs(W, p, pos=W-1, use="dot")`` gives, without importing
    ``scipy.signal`` (most of a second of the daemon's start-up)."""
    fit = _grid_fit_matrix(window, polyorder)
    coeffs: NDArray[np.float64] = float(window - 1) ** np.arange(fit.shape[0]) @ fit
    coeffs.setflags(write=False)
    return coeffs


def polyfit_value_at(
    times_s: NDArray[np.float64], values: NDArray[np.float64], t_eval_s: float, polyorder: int
) -> float:
    """Least-squares polynomial of order ``polyorder`` through ``(times, values)``, at ``t_eval``.

    Times are centred on ``t_eval`` and scaled by the window span for conditioning.
    """
    return _polyfit_value_at(times_s.tolist(), values.tolist(), t_eval_s, polyorder)


def _polyfit_value_at(
    times_s: list[float], values: list[float], t_eval_s: float, polyorder: int
) -> float:
    """:func:`polyfit_value_at` on lists of floats (the filter keeps its window in deques)."""
    order = min(polyorder, len(times_s) - 1)
    span = float(times_s[-1] - times_s[0]) or 1.0
    if order == 1:  # the default: the 2x2 normal equations in closed form
        s0 = s1 = s2 = b0 = b1 = 0.0
        for t, v in zip(times_s, values, strict=True):
            u = (t - t_eval_s) / span
            s0 += 1.0
            s1 += u
            s2 += u * u
            b0 += v
            b1 += u * v
        det = s0 * s2 - s1 * s1
        if det > 0.0:
            return (s2 * b0 - s1 * b1) / det
    tau = (np.array(times_s, dtype=np.float64) - t_eval_s) / span
    vander = np.vander(tau, order + 1, increasing=True)
    coef = np.linalg.solve(vander.T @ vander, vander.T @ np.array(values, dtype=np.float64))
    return float(coef[0])


def _polyval(u: float, coef: list[float]) -> float:
    """``sum_k coef[k] u^k`` by Horner's rule, the operations of
    ``numpy.polynomial.polynomial.polyval`` on a float."""
    value = coef[-1] + u * 0.0
    for c in reversed(coef[:-1]):
        value = c + value * u
    return value


def _regular_grid(times: list[float]) -> tuple[float, float] | None:
    """``(t0, dt)``: the window's first time and sample spacing, or None if the window is not a
    regular grid (within ``_UNIFORM_TOLERANCE`` of a spacing). A time ``t`` is ``(t - t0) / dt``
    spacings from the first sample."""
    n = len(times)
    t0 = times[0]
    dt = (times[-1] - t0) / (n - 1)
    if dt <= 0.0:
        return None
    tol = _UNIFORM_TOLERANCE * dt
    for k in range(1, n - 1):
        err = times[k] - (t0 + k * dt)
        if err > tol or err < -tol:  # abs(err) > tol, without the call
            return None
    return t0, dt


class RangeFilter:
    """Causal SG filter with an outlier gate for one (i, j) pair. Pure: feed it samples in order."""

    def __init__(self, config: RangeFilterConfig | None = None, *, max_range_m: float = 30.0):
        self._cfg = config if config is not None else RangeFilterConfig()
        self._max_range_m = max_range_m
        n = self._cfg.window
        self._t: deque[float] = deque(maxlen=n)  # accepted samples: times, s
        self._d: deque[float] = deque(maxlen=n)  # accepted samples: ranges, m
        self._raw: deque[float] = deque(maxlen=n)
        self._residuals: deque[float] = deque(maxlen=n)
        self._last_t: float | None = None
        self._consecutive_rejects = 0
        # _regular_grid of the accepted window, while _grid_known: the window a sample is gated
        # against is the one the previous accepted sample was smoothed over
        self._grid: tuple[float, float] | None = None
        self._grid_known = False
        self.accepted = 0
        self.rejected = 0
        self.last_filtered_m: float | None = None

    def reset(self) -> None:
        """Forget everything (a new link, a re-initialization)."""
        self._t.clear()
        self._d.clear()
        self._raw.clear()
        self._residuals.clear()
        self._last_t = None
        self._consecutive_rejects = 0
        self._grid_known = False
        self.last_filtered_m = None

    @property
    def ready(self) -> bool:
        """True once the window is full and the filter emits values."""
        return len(self._d) >= self._cfg.window

    def push(self, t_s: float, raw_m: float) -> RangeFilterOutput:
        """Feed one raw range ``raw_m`` (metres) measured at ``t_s`` (seconds, increasing)."""
        cfg = self._cfg
        if not (math.isfinite(t_s) and math.isfinite(raw_m)) or not (
            0.0 <= raw_m <= self._max_range_m
        ):
            return self._reject("invalid", t_s, raw_m)
        if self._last_t is not None and t_s <= self._last_t:
            return self._reject("not_monotonic", t_s, raw_m)
        if self._last_t is not None and t_s - self._last_t > cfg.max_gap_s:
            self.reset()
        self._last_t = t_s
        self._raw.append(raw_m)

        tracking = len(self._d) >= cfg.polyorder + 2
        if tracking:
            reference = self._fit_value(list(self._t), t_s)
            spread = _mad(self._residuals) if len(self._residuals) >= _MIN_ACQUIRE else 0.0
        else:
            if len(self._raw) < _MIN_ACQUIRE:
                return _PENDING
            reference = _median(self._raw)
            spread = _mad(self._raw)
        gate = max(cfg.min_gate_m, cfg.mad_gate * _MAD_TO_SIGMA * spread)
        if abs(raw_m - reference) > gate:
            self._consecutive_rejects += 1
            if self._consecutive_rejects >= cfg.reacquire_after:
                self._reacquire()
            return self._reject("outlier", t_s, raw_m, reference=reference, gate=gate)

        self._consecutive_rejects = 0
        if tracking:
            self._residuals.append(raw_m - reference)
        self._t.append(t_s)
        self._d.append(raw_m)
        self._grid_known = False
        self.accepted += 1
        if len(self._d) < cfg.window:  # not self.ready
            return _PENDING
        value = self._smoothed()
        self.last_filtered_m = value
        return RangeFilterOutput(value, False)

    def _window_grid(self, times: list[float]) -> tuple[float, float] | None:
        """:func:`_regular_grid` of the accepted window ``times`` (``list(self._t)``), cached."""
        if not self._grid_known:
            self._grid = _regular_grid(times)
            self._grid_known = True
        return self._grid

    def _smoothed(self) -> float:
        """SG end-point value of the (full) window: scipy's coefficients on a regular grid."""
        times = list(self._t)
        if self._window_grid(times) is not None:
            coeffs = _endpoint_coeffs(self._cfg.window, self._cfg.polyorder)
            return float(coeffs.dot(np.fromiter(self._d, np.float64, len(self._d))))  # == @
        return _polyfit_value_at(times, list(self._d), times[-1], self._cfg.polyorder)

    def _fit_value(self, times: list[float], t_s: float) -> float:
        """The window's least-squares polynomial evaluated at ``t_s`` (inside or just after it);
        ``times`` is ``list(self._t)``."""
        grid = self._window_grid(times)
        if grid is None:
            return _polyfit_value_at(times, list(self._d), t_s, self._cfg.polyorder)
        t0, dt = grid
        values = np.fromiter(self._d, np.float64, len(self._d))
        coef = _grid_fit_matrix(len(times), self._cfg.polyorder).dot(values)  # == @, cheaper
        return _polyval((t_s - t0) / dt, coef.tolist())

    def _reacquire(self) -> None:
        self._t.clear()
        self._d.clear()
        self._residuals.clear()
        self._grid_known = False
        self._consecutive_rejects = 0
        _log.info("uwb_filter_reacquire", raw_median_m=_median(self._raw))

    def _reject(self, why: str, t_s: float, raw_m: float, **extra: float) -> RangeFilterOutput:
        self.rejected += 1
        _log.debug("uwb_sample_rejected", why=why, t_s=t_s, raw_m=raw_m, **extra)
        return _REJECTED


def _median(values: deque[float] | list[float]) -> float:
    """Median of a short sequence (plain Python: far cheaper than numpy for ~10 values)."""
    ordered = sorted(values)
    n = len(ordered)
    mid = n // 2
    return ordered[mid] if n % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])


def _mad(values: deque[float]) -> float:
    """Median absolute deviation from the median."""
    med = _median(values)
    return _median([abs(v - med) for v in values])

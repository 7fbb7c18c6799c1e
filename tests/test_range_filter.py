"""The causal Savitzky-Golay UWB range filter with its outlier gate."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from swarmd.estimation import RangeFilter, RangeFilterConfig
from swarmd.estimation.range_filter import _endpoint_coeffs

DT = 0.04  # 25 Hz, the LinkTrack broadcast rate


def run(filt: RangeFilter, times: np.ndarray, values: np.ndarray) -> list[float | None]:
    return [filt.push(float(t), float(d)).filtered_m for t, d in zip(times, values, strict=True)]


def endpoint_fit(times: np.ndarray, values: np.ndarray, order: int) -> float:
    """The definition: least-squares polynomial through the window, evaluated at its last time."""
    coef = np.polyfit(times - times[-1], values, order)
    return float(coef[-1])


def test_regular_samples_match_scipy_savgol_end_point() -> None:
    cfg = RangeFilterConfig(window=9, polyorder=2)
    rng = np.random.default_rng(1)
    t = np.arange(80) * DT
    d = 2.0 + 0.3 * np.sin(1.5 * t) + rng.normal(0.0, 0.02, t.size)
    out = run(RangeFilter(cfg), t, d)
    coeffs = scipy.signal.savgol_coeffs(9, 2, pos=8, use="dot")
    # the first two samples only seed the gate; the window is full 9 accepted samples later
    first = 2 + 9 - 1
    assert all(v is None for v in out[:first])
    for k in range(first, t.size):
        expected = float(coeffs @ d[k - 8 : k + 1])
        assert out[k] == pytest.approx(expected, abs=1e-12)
        assert out[k] == pytest.approx(
            endpoint_fit(t[k - 8 : k + 1], d[k - 8 : k + 1], 2), abs=1e-9
        )


def test_one_10m_spike_does_not_bend_the_curve() -> None:
    cfg = RangeFilterConfig()
    rng = np.random.default_rng(2)
    t = np.arange(120) * DT
    truth = 1.8 + 0.4 * np.sin(0.8 * t)
    d = truth + rng.normal(0.0, 0.05, t.size)
    spiky = d.copy()
    spiky[60] += 10.0
    filt = RangeFilter(cfg)
    out = [filt.push(float(tk), float(dk)) for tk, dk in zip(t, spiky, strict=True)]
    assert out[60].outlier
    assert out[60].filtered_m is None
    assert filt.rejected == 1
    # identical to a filter that never saw the spike sample at all
    ref = RangeFilter(cfg)
    ref_out = {k: ref.push(float(t[k]), float(d[k])).filtered_m for k in range(t.size) if k != 60}
    for k in range(61, t.size):
        assert out[k].filtered_m == pytest.approx(ref_out[k], abs=1e-12)
        assert abs(out[k].filtered_m - truth[k]) < 0.1


def test_causal_future_samples_never_change_past_outputs() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(60) * DT
    d = 3.0 + rng.normal(0.0, 0.1, t.size)
    base = run(RangeFilter(), t, d)
    changed = d.copy()
    changed[40:] += rng.uniform(-2.0, 8.0, 20)
    other = run(RangeFilter(), t, changed)
    assert base[:40] == other[:40]
    assert base[40:] != other[40:]


def test_uwb_noise_with_5_percent_outliers_is_smoothed_and_outliers_rejected() -> None:
    rng = np.random.default_rng(4)
    t = np.arange(1000) * DT
    truth = 2.0 + 0.5 * np.sin(0.5 * t)
    d = truth + rng.normal(0.0, 0.1, t.size)
    bad = rng.random(t.size) < 0.05
    d[bad] += rng.uniform(1.0, 10.0, int(bad.sum()))
    filt = RangeFilter()
    out = [filt.push(float(tk), float(dk)) for tk, dk in zip(t, d, strict=True)]
    flagged = np.array([o.outlier for o in out])
    assert flagged[bad].all()  # every outlier of >= 1 m was caught
    assert flagged[~bad].mean() < 0.01  # and hardly any good sample
    est = np.array([math.nan if o.filtered_m is None else o.filtered_m for o in out])
    ok = np.isfinite(est)
    rmse = float(np.sqrt(np.mean((est[ok] - truth[ok]) ** 2)))
    assert rmse < 0.075  # smoother than the raw 0.1 m sigma
    assert ok.mean() > 0.9


def test_linear_ramp_is_followed_without_lag_or_rejections() -> None:
    t = np.arange(100) * DT
    truth = 13.0 - 3.0 * t  # closing at 3 m/s
    filt = RangeFilter(RangeFilterConfig(polyorder=1))
    out = [filt.push(float(tk), float(dk)) for tk, dk in zip(t, truth, strict=True)]
    assert not any(o.outlier for o in out)
    for k in range(20, t.size):
        assert out[k].filtered_m == pytest.approx(truth[k], abs=1e-9)


def test_sustained_jump_is_reacquired() -> None:
    cfg = RangeFilterConfig()
    t = np.arange(80) * DT
    d = np.where(t < 1.6, 2.0, 3.5)  # the module really re-locked one and a half metres away
    out = run(RangeFilter(cfg), t, d)
    k_jump = int(np.argmax(t >= 1.6))
    assert out[k_jump] is None  # first samples of the new level look like outliers
    settled = k_jump + cfg.reacquire_after + cfg.window
    assert all(v == pytest.approx(3.5, abs=1e-9) for v in out[settled:])


def test_gap_restarts_the_window() -> None:
    cfg = RangeFilterConfig(window=5, max_gap_s=0.5)
    filt = RangeFilter(cfg)
    for k in range(20):
        filt.push(k * DT, 2.0)
    assert filt.ready
    out = filt.push(20 * DT + 1.0, 2.1)
    assert out.filtered_m is None
    assert not filt.ready


def test_irregular_times_fit_in_time() -> None:
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.02, 0.08, 60))
    d = 1.0 + 0.5 * t + 0.2 * t**2
    cfg = RangeFilterConfig(window=7, polyorder=2)
    out = run(RangeFilter(cfg), t, d)
    for k in range(20, 60):
        expected = endpoint_fit(t[k - 6 : k + 1], d[k - 6 : k + 1], 2)
        assert out[k] == pytest.approx(expected, abs=1e-9)
        assert out[k] == pytest.approx(d[k], abs=1e-9)


@pytest.mark.parametrize("raw", [math.nan, math.inf, -0.5, 31.0])
def test_invalid_samples_are_rejected_without_touching_state(raw: float) -> None:
    filt = RangeFilter(max_range_m=30.0)
    for k in range(20):
        filt.push(k * DT, 2.0)
    before = filt.last_filtered_m
    out = filt.push(20 * DT, raw)
    assert out.outlier
    assert out.filtered_m is None
    assert filt.rejected == 1
    assert filt.push(21 * DT, 2.0).filtered_m == pytest.approx(before)


def test_time_must_increase() -> None:
    filt = RangeFilter()
    filt.push(1.0, 2.0)
    assert filt.push(1.0, 2.0).outlier
    assert filt.push(0.5, 2.0).outlier


def test_config_rejects_order_that_does_not_fit_window() -> None:
    with pytest.raises(ValidationError):
        RangeFilterConfig(window=3, polyorder=2)


@settings(max_examples=40, deadline=None)
@given(
    level=st.floats(0.2, 25.0),
    spikes=st.lists(st.tuples(st.integers(3, 59), st.floats(0.5, 10.0)), max_size=6),
)
def test_isolated_spikes_never_move_a_constant_range(
    level: float, spikes: list[tuple[int, float]]
) -> None:
    d = np.full(60, level)
    positions = sorted({k for k, _ in spikes})
    for k, size in spikes:
        if all(abs(k - other) > 1 for other in positions if other != k):
            d[k] = min(level + size, 29.0) if level + 0.5 <= 29.0 else level - size
    t = np.arange(60) * DT
    filt = RangeFilter()
    for tk, dk in zip(t, d, strict=True):
        out = filt.push(float(tk), float(dk))
        if out.filtered_m is not None:
            assert out.filtered_m == pytest.approx(level, abs=1e-9)
        if dk != level:
            assert out.outlier


@pytest.mark.parametrize(
    ("window", "polyorder"),
    [(w, p) for w in (3, 5, 9, 15, 31) for p in (0, 1, 2, 3) if p < w],
)
def test_end_point_coefficients_are_scipys(window: int, polyorder: int) -> None:
    ours = _endpoint_coeffs(window, polyorder)
    theirs = scipy.signal.savgol_coeffs(window, polyorder, pos=window - 1, use="dot")
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-10)  # two lstsq roundings

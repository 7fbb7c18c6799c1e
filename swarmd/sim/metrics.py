"""What a simulated flight is judged by: relative-localization error, formation angle error,
separation and detection coverage, all from the world's truth (common NED frame).

* relative error: for every ordered pair (i, j) and every sample in which drone i is in the
  formation phase and has an estimate of j, ``x_ij_hat(t) - (p_j(t) - p_i(t))`` with the truth
  interpolated at the estimate's own time ``t`` (as a motion-capture comparison would do it, and
  as ``swarmd replay`` scores); RMSE and standard deviation per horizontal axis (the paper's
  Table II);
* formation angle error: :class:`swarmd.control.metrics.FormationMetrics` over the reference's
  hold phase (circle formations);
* detection fraction: share of formation-phase samples in which drone i's camera saw j within
  the last ``fresh_s`` seconds, averaged over the ordered pairs;
* minimum separation over the whole airborne flight.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmd.control.formation import FormationReference
from swarmd.control.formation import Phase as RefPhase
from swarmd.control.metrics import FormationMetrics


def interpolate_truth(
    ts: list[float], pos: list[NDArray[np.float64]], t: float
) -> NDArray[np.float64] | None:
    """True positions ``(N, 3)`` at ``t``, linear between the samples ``ts`` (ascending); None
    outside them."""
    k = bisect.bisect_left(ts, t)
    if k >= len(ts) or (k == 0 and ts[0] != t):
        return None
    if ts[k] == t:
        return pos[k]
    t0, t1 = ts[k - 1], ts[k]
    w = (t - t0) / (t1 - t0)
    return pos[k - 1] + w * (pos[k] - pos[k - 1])


class TruthHistory:
    """The last ``horizon_s`` seconds of true positions, for scoring estimates at their time."""

    def __init__(self, horizon_s: float = 1.0) -> None:
        self.horizon_s = horizon_s
        self.t: list[float] = []
        self.pos: list[NDArray[np.float64]] = []

    def push(self, t: float, pos_ned: NDArray[np.float64]) -> None:
        self.t.append(t)
        self.pos.append(pos_ned)
        if t - self.t[0] > 2.0 * self.horizon_s:  # trim in batches: O(1) amortised
            keep = bisect.bisect_left(self.t, t - self.horizon_s)
            del self.t[:keep], self.pos[:keep]

    def at(self, t: float) -> NDArray[np.float64] | None:
        return interpolate_truth(self.t, self.pos, t)


@dataclass
class RelativeErrors:
    """Running sums of relative-position errors (metres) per axis: O(1) memory for any flight.

    ``rmse = sqrt(E[e^2])`` and ``std = sqrt(E[e^2] - E[e]^2)`` per horizontal axis.
    """

    n: int = 0
    sum_ne: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))
    sum_sq_ne: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))

    def add(self, err_ned: NDArray[np.float64]) -> None:
        e = err_ned[:2]
        self.n += 1
        self.sum_ne += e
        self.sum_sq_ne += e * e

    def stats(self) -> dict[str, float]:
        if self.n == 0:
            return {"rmse_x": math.nan, "rmse_y": math.nan, "std_x": math.nan, "std_y": math.nan}
        mean = self.sum_ne / self.n
        msq = self.sum_sq_ne / self.n
        rmse = np.sqrt(msq)
        std = np.sqrt(np.maximum(msq - mean * mean, 0.0))
        return {
            "rmse_x": float(rmse[0]),
            "rmse_y": float(rmse[1]),
            "std_x": float(std[0]),
            "std_y": float(std[1]),
        }


class FlightMetrics:
    """Streaming metrics of one simulated flight; call :meth:`sample` at a fixed rate."""

    def __init__(self, n: int, *, fresh_s: float = 0.15) -> None:
        self.n = n
        self.fresh_s = fresh_s
        self.errors = RelativeErrors()
        self.pair_samples = np.zeros((n, n))
        self.pair_detected = np.zeros((n, n))
        self.min_separation_m = math.inf
        self.formation: FormationMetrics | None = None
        self._reference: FormationReference | None = None
        self.samples = 0

    def set_reference(self, reference: FormationReference) -> None:
        if reference is not self._reference:
            self._reference = reference
            self.formation = FormationMetrics(
                reference.drone_in_slot, circle=reference.formation.shape == "circle"
            )

    def sample(
        self,
        t: float,
        pos_ned: NDArray[np.float64],
        airborne: bool,
        in_formation: list[bool],
        estimates: list[tuple[NDArray[np.float64], NDArray[np.float64]] | None],
        last_seen: NDArray[np.float64],
        ref_t: float | None,
    ) -> None:
        """One sample: true positions (N, 3) now, per-drone formation flags, per-drone estimates
        as ``(x_hat (N, 3), true positions (N, 3) at the estimate's time)``, ``last_seen[i, j]`` =
        time drone i last detected j, ``ref_t`` = reference time."""
        self.samples += 1
        n = self.n
        if airborne:
            d = np.linalg.norm(pos_ned[:, None, :] - pos_ned[None, :, :], axis=2)
            d[np.eye(n, dtype=bool)] = np.inf
            self.min_separation_m = min(self.min_separation_m, float(d.min()))
        for i in range(n):
            if not in_formation[i]:
                continue
            est = estimates[i]
            for j in range(n):
                if j == i:
                    continue
                self.pair_samples[i, j] += 1
                if t - last_seen[i, j] <= self.fresh_s:
                    self.pair_detected[i, j] += 1
                if est is not None and np.isfinite(est[0][j]).all():
                    true = est[1]
                    self.errors.add(est[0][j] - (true[j] - true[i]))
        if (
            self._reference is not None
            and self.formation is not None
            and ref_t is not None
            and any(in_formation)
        ):
            ref = self._reference.at(ref_t)
            self.formation.add(pos_ned, ref.pos_ned, in_hold=ref.phase == RefPhase.HOLD)

    def summary(self) -> dict[str, float | int | None]:
        out: dict[str, float | int | None] = dict(self.errors.stats())
        angle = self.formation.angle_stats() if self.formation is not None else None
        out["angle_error_deg_mean"] = None if angle is None else angle.mean_deg
        out["angle_error_deg_max"] = None if angle is None else angle.max_deg
        out["angle_error_deg_std"] = None if angle is None else angle.std_deg
        out["tracking_rms_m"] = (
            None if self.formation is None else self.formation.tracking_rms_m(hold_only=True)
        )
        out["min_separation_m"] = (
            None if math.isinf(self.min_separation_m) else self.min_separation_m
        )
        mask = self.pair_samples > 0
        out["detection_fraction"] = (
            float(np.mean(self.pair_detected[mask] / self.pair_samples[mask]))
            if mask.any()
            else None
        )
        out["error_samples"] = self.errors.n
        return out

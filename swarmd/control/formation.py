"""Formation reference trajectories: per-drone ``r*(t)``, ``v*(t)``, ``a*(t)`` in the common NED frame.

Everything here is a pure function of the :class:`~swarmd.control.config.FormationConfig`, the
number of drones and their airborne start positions, so every drone that is given the same inputs
computes bit-identical references (no randomness, no clocks).

Phases (times from the reference origin ``t = 0``, when the drones hover at their start positions
after take-off; the flight layer flies the take-off itself):

1. ``assemble`` -- every drone flies a straight line from its start ``p0_i`` to its slot ``g_i``
   with a common quintic time scaling ``p_i = p0_i + sigma(t/T_a) (g_i - p0_i)``,
   ``sigma(x) = 10x^3 - 15x^4 + 6x^5`` (zero velocity and acceleration at both ends). ``T_a`` is the
   smallest duration for which the longest leg ``L`` respects the assemble speed, the acceleration
   and the jerk limits: ``1.875 L/T_a <= v_as``, ``5.7735 L/T_a^2 <= a_max``, ``60 L/T_a^3 <= j_max``.
   Slots are assigned by minimum total *squared* travel (``scipy.optimize.linear_sum_assignment``),
   which keeps the synchronised legs apart (the CAPT argument of Turpin et al., 2014): optimality
   against swapping drones ``i, j`` gives ``(p0_i - p0_j) . (g_i - g_j) >= 0``, so their distance
   ``|(1 - s) a + s b|`` (``a``, ``b`` the start and goal offsets) never drops below
   ``min(|a|, |b|) / sqrt 2`` -- legs may cross on the ground track, never at the same time. For a
   circle the rotation of the slot pattern is also chosen for minimum travel unless ``phase_deg``
   is set.
2. ``settle`` -- hover at the slots for ``settle_s`` while the controller converges.
3. ``ramp_up`` -- the path speed ``s(t)`` rises from 0 to ``V`` as ``s = V sigma(t/T_r)``. For the
   circle of radius ``R`` the acceleration is ``a = s' e_theta - (s^2/R) e_r``, so the ramp time
   ``T_r`` is the smallest for which ``sqrt(s'^2 + s^4/R^2) <= a_max`` over the whole ramp (found by
   bisection on a dense grid; the total acceleration, centripetal part included, never exceeds
   ``a_max``: the paper's 2 m/s on R = 1 m reaches exactly 4 m/s^2 at full speed) and the ramp's
   tangential jerk ``|s''| <= j_max``.
4. ``hold`` -- full speed: the circle rotates at ``V`` for ``hold_s``; a translating formation
   cruises until ``path_length_m`` is covered (a too-short path lowers the peak speed instead);
   a formation without motion (``V = 0`` or ``path_length_m = 0`` off the circle) hovers ``hold_s``.
5. ``ramp_down`` -- the mirror image of ``ramp_up``.
6. ``stopped`` -- hover at the final slots forever (the flight layer lands).

Frames: all positions, velocities and accelerations are common-frame NED (metres, m/s, m/s^2);
the formation flies at ``z = -altitude_m``. Slot angles are measured like yaw, from North towards
East (``atan2(e, n)``), so ``circle_direction = "cw"`` (seen from above) increases them.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from swarmd.control.config import FormationConfig

if TYPE_CHECKING:
    from swarmd.config.schema import SwarmConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

# Extremes of the quintic smoothstep's derivatives on [0, 1].
SIGMA_D1_MAX = 1.875  # at x = 1/2
SIGMA_D2_MAX = 10.0 / math.sqrt(3.0)  # at x = (3 -+ sqrt 3)/6
SIGMA_D3_MAX = 60.0  # at x = 0 and 1
_PHASE_CANDIDATES = 120  # rotations of the circle's slot pattern tried per 2 pi / N
_RAMP_GRID = np.linspace(0.0, 1.0, 4097)


class FormationError(ValueError):
    """The formation cannot be flown as configured (bad inputs or infeasible limits)."""


class Phase(enum.StrEnum):
    """Phase of the formation reference."""

    ASSEMBLE = "assemble"
    SETTLE = "settle"
    RAMP_UP = "ramp_up"
    HOLD = "hold"
    RAMP_DOWN = "ramp_down"
    STOPPED = "stopped"


PHASE_ORDER: tuple[Phase, ...] = tuple(Phase)


@dataclass(frozen=True, slots=True)
class PhaseSpan:
    """One phase's interval ``[t_start_s, t_end_s)`` on the reference time line (``stopped`` ends at inf)."""

    phase: Phase
    t_start_s: float
    t_end_s: float

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s

    def contains(self, t: float) -> bool:
        return self.t_start_s <= t < self.t_end_s


@dataclass(frozen=True, slots=True)
class ReferenceSample:
    """The reference of every drone at time ``t``: row ``i`` is drone ``i`` (common NED)."""

    t: float
    phase: Phase
    pos_ned: FloatArray  # (N, 3) r*
    vel_ned: FloatArray  # (N, 3) v*
    acc_ned: FloatArray  # (N, 3) a*


def smoothstep5(x: FloatArray | float) -> FloatArray:
    """Quintic smoothstep ``sigma(x) = 10x^3 - 15x^4 + 6x^5`` on ``[0, 1]`` (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return np.asarray(x**3 * (10.0 + x * (-15.0 + 6.0 * x)), dtype=np.float64)


def _sigma_d1(x: FloatArray | float) -> FloatArray:
    x = np.clip(x, 0.0, 1.0)
    return np.asarray(30.0 * x**2 * (1.0 - x) ** 2, dtype=np.float64)


def _sigma_d2(x: FloatArray | float) -> FloatArray:
    x = np.clip(x, 0.0, 1.0)
    return np.asarray(60.0 * x * (1.0 - x) * (1.0 - 2.0 * x), dtype=np.float64)


def _sigma_int(x: float) -> float:
    """``int_0^x sigma = 2.5x^4 - 3x^5 + x^6`` (= 1/2 at x = 1)."""
    x = min(max(x, 0.0), 1.0)
    return x**4 * (2.5 + x * (-3.0 + x))


# The same three polynomials on one float (the per-tick queries; numpy scalars cost more).
def _sigma_f(x: float) -> float:
    """:func:`smoothstep5` of a float."""
    x = min(max(x, 0.0), 1.0)
    return x**3 * (10.0 + x * (-15.0 + 6.0 * x))


def _sigma_d1_f(x: float) -> float:
    """:func:`_sigma_d1` of a float: ``30 x^2 (1 - x)^2``."""
    x = min(max(x, 0.0), 1.0)
    return 30.0 * x**2 * (1.0 - x) ** 2


def _sigma_d2_f(x: float) -> float:
    """:func:`_sigma_d2` of a float: ``60 x (1 - x) (1 - 2x)``."""
    x = min(max(x, 0.0), 1.0)
    return 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)


def slot_offsets_ned(formation: FormationConfig, n: int) -> FloatArray:
    """Slot offsets about ``center_ned`` at phase zero, ``(n, 3)``; z is relative to the altitude.

    Circle: ``R (cos th_k, sin th_k, 0)`` with ``th_k = th_0 + 2 pi k / n`` and ``th_0 = 0`` here
    (the reference rotates the pattern). Line: spaced ``size_m`` along North, centred. Grid:
    ``columns`` along North, rows along East, centred. Offsets: ``offsets_ned`` as given.
    """
    if n < 1:
        raise FormationError(f"a formation needs at least one drone, got {n}")
    f = formation
    if f.shape == "circle":
        th = 2.0 * math.pi * np.arange(n) / n
        return np.stack([f.size_m * np.cos(th), f.size_m * np.sin(th), np.zeros(n)], axis=1)
    if f.shape == "line":
        k = np.arange(n, dtype=np.float64)
        return np.stack([(k - (n - 1) / 2.0) * f.size_m, np.zeros(n), np.zeros(n)], axis=1)
    if f.shape == "grid":
        rows = math.ceil(n / f.columns)
        kg = np.arange(n)
        north = (kg % f.columns - (f.columns - 1) / 2.0) * f.size_m
        east = (kg // f.columns - (rows - 1) / 2.0) * f.size_m
        return np.stack([north, east, np.zeros(n)], axis=1).astype(np.float64)
    if len(f.offsets_ned) != n:
        raise FormationError(f"offsets_ned has {len(f.offsets_ned)} slots for {n} drones")
    return np.asarray(f.offsets_ned, dtype=np.float64).reshape(n, 3)


def assign_slots(starts_ned: ArrayLike, slots_ned: ArrayLike) -> IntArray:
    """``slot_of[i]``: the slot drone ``i`` flies to, minimising ``sum_i |g_slot(i) - p0_i|^2``."""
    p0 = np.asarray(starts_ned, dtype=np.float64)
    g = np.asarray(slots_ned, dtype=np.float64)
    cost = ((p0[:, None, :] - g[None, :, :]) ** 2).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    slot_of = np.empty(len(p0), dtype=np.intp)
    slot_of[rows] = cols
    return slot_of


def _quintic_duration(length_m: float, speed: float, accel: float, jerk: float) -> float:
    """Shortest quintic move over ``length_m`` within the speed, acceleration and jerk limits."""
    if length_m <= 1e-12:
        return 0.0
    return max(
        SIGMA_D1_MAX * length_m / speed,
        math.sqrt(SIGMA_D2_MAX * length_m / accel),
        math.cbrt(SIGMA_D3_MAX * length_m / jerk),
    )


def ramp_duration(speed: float, accel: float, jerk: float, radius_m: float | None) -> float:
    """Shortest ramp ``s = V sigma(t/T)`` from 0 to ``speed`` within the limits.

    ``radius_m`` set: circular path, the centripetal ``s^2/R`` counts against ``accel``. Raises
    :class:`FormationError` if ``V^2/R > accel`` (no ramp can reach that speed on the circle).
    """
    if speed <= 0.0:
        return 0.0
    t_lo = max(SIGMA_D1_MAX * speed / accel, math.sqrt(SIGMA_D2_MAX * speed / jerk))
    if radius_m is None:
        return t_lo
    centripetal = speed**2 / radius_m
    if centripetal > accel * (1.0 + 1e-12):
        raise FormationError(
            f"circle at {speed} m/s on R {radius_m} m needs {centripetal:.3f} m/s^2 centripetal, "
            f"above the {accel} m/s^2 limit"
        )
    x = _RAMP_GRID
    d1 = _sigma_d1(x)
    cent2 = (speed**2 * smoothstep5(x) ** 2 / radius_m) ** 2
    limit = accel * (1.0 + 1e-9)

    def peak(t_ramp: float) -> float:
        return float(np.sqrt((speed * d1 / t_ramp) ** 2 + cent2).max())

    lo, hi = t_lo, t_lo
    while peak(hi) > limit:
        lo, hi = hi, hi * 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if peak(mid) > limit:
            lo = mid
        else:
            hi = mid
    return hi


@dataclass(frozen=True, slots=True)
class _SpeedProfile:
    """Path speed: quintic ramp up over ``t_ramp``, cruise for ``t_cruise``, mirrored ramp down."""

    speed: float
    t_ramp: float
    t_cruise: float

    @property
    def duration(self) -> float:
        return 2.0 * self.t_ramp + self.t_cruise

    @property
    def length(self) -> float:
        return self.speed * (self.t_ramp + self.t_cruise)

    def at(self, t: float) -> tuple[float, float, float]:
        """``(distance, speed, tangential acceleration)`` at ``t`` from the ramp start."""
        v, tr, tc = self.speed, self.t_ramp, self.t_cruise
        if v == 0.0 or t <= 0.0:
            return 0.0, 0.0, 0.0
        if t < tr:
            x = t / tr
            return v * tr * _sigma_int(x), v * _sigma_f(x), v * _sigma_d1_f(x) / tr
        if t < tr + tc:
            return v * tr / 2.0 + v * (t - tr), v, 0.0
        if t < 2.0 * tr + tc:
            x = (t - tr - tc) / tr
            dist = v * tr / 2.0 + v * tc + v * tr * (x - _sigma_int(x))
            return dist, v * (1.0 - _sigma_f(x)), -v * _sigma_d1_f(x) / tr
        return self.length, 0.0, 0.0


class FormationReference:
    """The formation's reference for every drone as a pure function of time.

    ``starts_ned`` are the drones' airborne start positions in the common NED frame (row ``i`` is
    drone ``i``); :func:`airborne_starts_ned` derives them from a :class:`SwarmConfig`.
    """

    def __init__(self, formation: FormationConfig, starts_ned: ArrayLike) -> None:
        p0 = np.array(starts_ned, dtype=np.float64)
        if p0.ndim != 2 or p0.shape[1] != 3 or len(p0) < 1:
            raise FormationError(f"start positions must be (N, 3), got shape {p0.shape}")
        if not np.isfinite(p0).all():
            raise FormationError("start positions contain NaN or inf")
        f = formation
        n = len(p0)
        self.formation = f
        self.n = n
        self.starts_ned = p0
        self.starts_ned.setflags(write=False)
        self._dir = 1.0 if f.circle_direction == "cw" else -1.0
        self.center_ned = np.array([f.center_ned[0], f.center_ned[1], -f.altitude_m])
        base = slot_offsets_ned(f, n)
        self.phase0_rad = 0.0
        if f.shape == "circle":
            self.phase0_rad, self.slot_of = self._circle_phase_and_assignment(p0)
        else:
            self.slot_of = assign_slots(p0, self.center_ned + base)
        self.slot_of.setflags(write=False)
        # drone_in_slot[k]: the drone flying slot k (the formation's order around the circle).
        self.drone_in_slot = np.argsort(self.slot_of).astype(np.intp)
        self.drone_in_slot.setflags(write=False)
        if f.shape == "circle":
            th = self.phase0_rad + 2.0 * math.pi * self.slot_of / n
            self._slot_angle_rad = th
            offsets = np.stack([f.size_m * np.cos(th), f.size_m * np.sin(th), np.zeros(n)], axis=1)
        else:
            self._slot_angle_rad = np.zeros(n)
            offsets = base[self.slot_of]
        self._offsets = offsets  # per drone, about center_ned
        self.goals_ned = self.center_ned + offsets
        self.goals_ned.setflags(write=False)

        legs = self.goals_ned - p0
        self._legs = legs  # g_i - p0_i
        self.assemble_length_m = np.linalg.norm(legs, axis=1)
        # the translation's unit direction (cos h, sin h, 0), one row per drone (for at())
        h = math.radians(f.heading_deg)
        self._heading_rows = np.tile(np.array([math.cos(h), math.sin(h), 0.0]), (n, 1))
        t_as = _quintic_duration(
            float(self.assemble_length_m.max()),
            f.assemble_speed_mps,
            f.accel_max_mps2,
            f.jerk_max_mps3,
        )
        self._profile = self._speed_profile()
        spans: list[PhaseSpan] = []
        t = 0.0
        durations = {
            Phase.ASSEMBLE: t_as,
            Phase.SETTLE: f.settle_s,
            Phase.RAMP_UP: self._profile.t_ramp,
            Phase.HOLD: self._profile.t_cruise if self._moving else f.hold_s,
            Phase.RAMP_DOWN: self._profile.t_ramp,
        }
        for phase, dur in durations.items():
            spans.append(PhaseSpan(phase, t, t + dur))
            t += dur
        spans.append(PhaseSpan(Phase.STOPPED, t, math.inf))
        self.phases: tuple[PhaseSpan, ...] = tuple(spans)
        self._t_assemble = t_as
        self._t_motion = durations[Phase.ASSEMBLE] + durations[Phase.SETTLE]

    # -- construction helpers -------------------------------------------------------------------

    @property
    def _moving(self) -> bool:
        return self._profile.speed > 0.0

    def _circle_phase_and_assignment(self, p0: FloatArray) -> tuple[float, IntArray]:
        f = self.formation
        n = self.n
        if f.phase_deg is not None:
            phase = math.radians(f.phase_deg)
            th = phase + 2.0 * math.pi * np.arange(n) / n
            slots = self.center_ned + f.size_m * np.stack(
                [np.cos(th), np.sin(th), np.zeros(n)], axis=1
            )
            return phase, assign_slots(p0, slots)
        best: tuple[float, float, IntArray] | None = None
        for c in range(_PHASE_CANDIDATES):
            phase = 2.0 * math.pi * c / (_PHASE_CANDIDATES * n)
            th = phase + 2.0 * math.pi * np.arange(n) / n
            slots = self.center_ned + f.size_m * np.stack(
                [np.cos(th), np.sin(th), np.zeros(n)], axis=1
            )
            slot_of = assign_slots(p0, slots)
            cost = float(((slots[slot_of] - p0) ** 2).sum())
            if best is None or cost < best[0] - 1e-9:
                best = (cost, phase, slot_of)
        assert best is not None
        return best[1], best[2]

    def _speed_profile(self) -> _SpeedProfile:
        f = self.formation
        v = f.speed_mps
        if v <= 0.0:
            return _SpeedProfile(0.0, 0.0, 0.0)
        if f.shape == "circle":
            t_r = ramp_duration(v, f.accel_max_mps2, f.jerk_max_mps3, f.size_m)
            return _SpeedProfile(v, t_r, f.hold_s)
        length = f.path_length_m
        if length <= 0.0:
            return _SpeedProfile(0.0, 0.0, 0.0)
        t_r = ramp_duration(v, f.accel_max_mps2, f.jerk_max_mps3, None)
        if v * t_r <= length:
            return _SpeedProfile(v, t_r, length / v - t_r)
        # Too short to reach V: the peak speed V' solves V' T(V') = length (monotone in V').
        lo, hi = 0.0, v
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if mid * ramp_duration(mid, f.accel_max_mps2, f.jerk_max_mps3, None) > length:
                hi = mid
            else:
                lo = mid
        t_r = ramp_duration(lo, f.accel_max_mps2, f.jerk_max_mps3, None)
        return _SpeedProfile(lo, t_r, max(length / lo - t_r, 0.0))

    # -- queries --------------------------------------------------------------------------------

    @property
    def t_end_s(self) -> float:
        """Time at which the reference stops for good (start of ``stopped``)."""
        return self.phases[-1].t_start_s

    @property
    def peak_speed_mps(self) -> float:
        """Path speed at full speed (may be below ``speed_mps`` for a short translation)."""
        return self._profile.speed

    def span(self, phase: Phase) -> PhaseSpan:
        """The interval of ``phase`` (zero-length when the phase does not occur)."""
        return self.phases[PHASE_ORDER.index(phase)]

    def phase_at(self, t: float) -> Phase:
        """Phase at time ``t`` (before 0: ``assemble``)."""
        for span in self.phases:
            if t < span.t_end_s:
                return span.phase
        return Phase.STOPPED

    def at(self, t: float) -> ReferenceSample:
        """``r*``, ``v*``, ``a*`` of every drone at time ``t`` (common NED)."""
        if not math.isfinite(t):
            raise FormationError(f"reference time must be finite, got {t}")
        phase = self.phase_at(t)
        n = self.n
        if t < self._t_assemble:
            if t <= 0.0:
                zeros = np.zeros((n, 3))
                return ReferenceSample(t, phase, self.starts_ned.copy(), zeros, zeros.copy())
            x = t / self._t_assemble
            legs = self._legs
            pos = self.starts_ned + _sigma_f(x) * legs
            vel = _sigma_d1_f(x) / self._t_assemble * legs
            acc = _sigma_d2_f(x) / self._t_assemble**2 * legs
            return ReferenceSample(t, phase, pos, vel, acc)
        dist, speed, tang = self._profile.at(t - self._t_motion)
        f = self.formation
        if f.shape == "circle":
            r = f.size_m
            th = self._slot_angle_rad + self._dir * dist / r
            c, s = np.cos(th), np.sin(th)
            e_r = np.zeros((n, 3))
            e_r[:, 0] = c
            e_r[:, 1] = s
            e_th = np.zeros((n, 3))
            e_th[:, 0] = -s
            e_th[:, 1] = c
            e_th *= self._dir
            pos = self.center_ned + r * e_r
            vel = speed * e_th
            acc = tang * e_th - (speed**2 / r) * e_r
            return ReferenceSample(t, phase, pos, vel, acc)
        u = self._heading_rows  # (cos h, sin h, 0) per drone, h = heading_deg
        pos = self.goals_ned + dist * u
        vel = speed * u
        acc = tang * u
        return ReferenceSample(t, phase, pos, vel, acc)

    def sample(
        self, times: Sequence[float] | FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Stacked ``(pos, vel, acc)`` of shape ``(len(times), N, 3)`` (previews, metrics)."""
        samples = [self.at(float(t)) for t in times]
        return (
            np.stack([s.pos_ned for s in samples]),
            np.stack([s.vel_ned for s in samples]),
            np.stack([s.acc_ned for s in samples]),
        )


def airborne_starts_ned(cfg: SwarmConfig) -> FloatArray:
    """The drones' positions after take-off: ``start_ned`` raised by ``flight.takeoff_altitude_m``.

    Raises :class:`FormationError` naming the drones without a ``start_ned``.
    """
    missing = [d.name for d in cfg.drones if d.start_ned is None]
    if missing:
        raise FormationError(f"drones without start_ned: {', '.join(missing)}")
    starts = np.array([d.start_ned for d in cfg.drones], dtype=np.float64)
    starts[:, 2] -= cfg.flight.takeoff_altitude_m
    return starts


def reference_from_config(
    cfg: SwarmConfig, starts_ned: ArrayLike | None = None
) -> FormationReference:
    """The swarm's :class:`FormationReference` (starts default to :func:`airborne_starts_ned`)."""
    starts = airborne_starts_ned(cfg) if starts_ned is None else starts_ned
    return FormationReference(cfg.formation, starts)

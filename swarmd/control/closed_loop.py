"""A minimal closed-loop swarm: the formation law flying ideal outer-loop vehicle models.

Used by the tests and ``swarmd bench formation`` to check the law end to end without the full
simulator. Deterministic for a given seed. Per controller tick (period ``1/control.rate_hz``):

1. the reference of every drone at ``t``, and at the measurements' times (the law carries delayed
   measurements to ``t`` along the plan);
2. measurements: own position/velocity ``own_delay_s`` old (position offset by ``own_bias_ned``,
   a drifted VIO), relative positions
   ``x^_ij = X_j - X_i`` ``rel_delay_s`` old plus AR(1) noise (per ordered pair and axis, standard
   deviation ``rel_noise_m``, correlation time ``rel_noise_tau_s``), a stand-in for the estimator;
3. :meth:`FormationController.command` for every drone;
4. the vehicles, inputs held over the tick and integrated exactly:

   * ``"di"`` -- the paper's double integrator driven by ``u = a_ff + Kv (v_sp - v_meas)``
     (the controller is told ``vehicle_tau_s = 1/Kv``, which is exactly this vehicle);
   * ``"velocity"`` -- PX4's velocity loop, ``v' = a_ff + (v_sp - v) / tau``;

5. optionally, once, a kick: one drone's true position jumps (a gust, a VIO reset).

Frames: common NED throughout.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmd.control.config import ControlConfig, FormationConfig, SafetyConfig
from swarmd.control.formation import FormationReference, Phase
from swarmd.control.law import FormationController, observation_weights
from swarmd.control.metrics import FormationMetrics
from swarmd.control.stability import delay_steps

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class LoopSettings:
    """Vehicle model and measurement imperfections of one closed-loop run."""

    model: Literal["di", "velocity"] = "di"
    tau_s: float = 0.15
    own_delay_s: float = 0.0
    rel_delay_s: float = 0.05
    rel_noise_m: float = 0.0
    rel_noise_tau_s: float = 0.5
    settle_after_s: float = 2.0  # keep flying after the reference stops
    own_bias_ned: tuple[tuple[float, float, float], ...] = ()  # VIO drift per drone (or none)
    kick_s: float | None = None  # at this time drone ``kick_drone`` is displaced by ``kick_ned``
    kick_drone: int = 0
    kick_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0


@dataclass(slots=True)
class LoopResult:
    """Outcome of a run: the metrics accumulator and the last true state."""

    metrics: FormationMetrics
    final_pos_ned: FloatArray
    final_vel_ned: FloatArray
    ticks: int
    separation_ticks: int = 0
    geofence_ticks: int = 0
    accel_limited_ticks: int = 0
    trace_t: list[float] = field(default_factory=list)
    trace_pos_ned: list[FloatArray] = field(default_factory=list)
    trace_err_m: list[float] = field(default_factory=list)  # worst |X_i - r*_i| per tick


def ring_targets(reference: FormationReference) -> tuple[int, ...]:
    """Each drone observes the next drone ahead around the slot cycle (on a circle: in the
    direction of flight, the paper's GAP optimum)."""
    order = reference.drone_in_slot
    n = reference.n
    f = reference.formation
    step = -1 if f.shape == "circle" and f.circle_direction == "ccw" else 1
    targets = [0] * n
    for k in range(n):
        targets[int(order[k])] = int(order[(k + step) % n])
    return tuple(targets)


def fly(
    formation: FormationConfig,
    control: ControlConfig,
    safety: SafetyConfig,
    starts_ned: ArrayLike,
    settings: LoopSettings = LoopSettings(),
    *,
    targets: tuple[int, ...] | None = None,
    keep_trace: bool = False,
) -> LoopResult:
    """Fly the whole reference (plus ``settle_after_s``) and return the metrics."""
    if settings.model == "di":
        control = control.model_copy(update={"vehicle_tau_s": 1.0 / control.kv})
    ref = FormationReference(formation, starts_ned)
    n = ref.n
    ctrl = FormationController(control, safety)
    if control.neighbours == "gap":
        weights = observation_weights(n, targets or ring_targets(ref), "gap")
    else:
        weights = observation_weights(n, None, "all")
    dt = 1.0 / control.rate_hz
    m_own = delay_steps(control.rate_hz, settings.own_delay_s)
    m_rel = delay_steps(control.rate_hz, settings.rel_delay_s)
    rng = np.random.default_rng(settings.seed)
    phi = math.exp(-dt / settings.rel_noise_tau_s) if settings.rel_noise_tau_s > 0 else 0.0
    noise = settings.rel_noise_m * rng.standard_normal((n, n, 3))

    bias = np.zeros((n, 3))
    if settings.own_bias_ned:
        bias[:] = np.asarray(settings.own_bias_ned, dtype=np.float64).reshape(n, 3)
    pos = ref.starts_ned.copy()
    vel = np.zeros((n, 3))
    history: deque[tuple[FloatArray, FloatArray]] = deque(maxlen=max(m_own, m_rel) + 1)
    metrics = FormationMetrics(ref.drone_in_slot, circle=formation.shape == "circle")
    result = LoopResult(metrics, pos, vel, 0)
    steps = math.ceil((ref.t_end_s + settings.settle_after_s) / dt)
    kick_tick = None if settings.kick_s is None else round(settings.kick_s / dt)
    for k in range(steps + 1):
        t = k * dt
        if k == kick_tick:
            pos = pos.copy()
            pos[settings.kick_drone] += settings.kick_ned
        history.append((pos.copy(), vel.copy()))
        own_p, own_v = history[max(len(history) - 1 - m_own, 0)]
        rel_p, _ = history[max(len(history) - 1 - m_rel, 0)]
        sample = ref.at(t)
        sample_rel = ref.at(max(t - m_rel * dt, 0.0))
        sample_own = ref.at(max(t - m_own * dt, 0.0))
        noise = phi * noise + math.sqrt(1.0 - phi**2) * settings.rel_noise_m * rng.standard_normal(
            (n, n, 3)
        )
        rel = rel_p[None, :, :] - rel_p[:, None, :] + noise
        outs = [
            ctrl.command(
                i,
                own_p[i] + bias[i],
                own_v[i],
                sample,
                rel[i],
                weights,
                ref_rel=sample_rel,
                ref_own=sample_own,
            )
            for i in range(n)
        ]
        result.separation_ticks += int(any(o.separation_active for o in outs))
        result.geofence_ticks += int(any(o.geofence_active for o in outs))
        result.accel_limited_ticks += int(any(o.accel_limited for o in outs))
        v_sp = np.array([o.vel_ned for o in outs])
        a_ff = np.array([o.acc_ned for o in outs])
        u_cmd = np.array([o.u_cmd_ned for o in outs])
        if settings.model == "di":
            acc = u_cmd  # = a_ff + Kv (v_sp - v_meas), v_meas carried to now
            new_pos = pos + vel * dt + 0.5 * acc * dt**2
            new_vel = vel + acc * dt
        else:
            tau = settings.tau_s
            acc = a_ff + (v_sp - vel) / tau  # peak over the tick: at its start
            v_inf = v_sp + tau * a_ff
            decay = math.exp(-dt / tau)
            new_pos = pos + v_inf * dt + (vel - v_inf) * tau * (1.0 - decay)
            new_vel = v_inf + (vel - v_inf) * decay
        metrics.add(
            pos, sample.pos_ned, in_hold=sample.phase is Phase.HOLD, vel_ned=vel, acc_ned=acc
        )
        if keep_trace:
            result.trace_t.append(t)
            result.trace_pos_ned.append(pos.copy())
            result.trace_err_m.append(float(np.linalg.norm(pos - sample.pos_ned, axis=1).max()))
        pos, vel = new_pos, new_vel
        result.ticks += 1
    result.final_pos_ned = pos
    result.final_vel_ned = vel
    return result

"""The consensus formation control law and its safety shaping (common NED frame).

Law (paper, "Formation Control"), per drone ``i`` on the double-integrator outer loop
``x_i' = v_i``, ``v_i' = u_i``::

    u_i = a*_i + Kp (r*_i - X_i) + Kv (v*_i - v_i) + Kf sum_j w_ij (x^_ij - (r*_j - r*_i))

``X_i``, ``v_i``: own VIO position/velocity in the common frame; ``x^_ij``: the estimator's
``X_j - X_i`` (NaN rows unknown: skipped); ``w_ij``: :func:`observation_weights`.

**Output to PX4.** PX4 offboard tracks a velocity setpoint with an acceleration feed-forward,
``v' = a_ff + K_veh (v_sp - v)``. The law is encoded as ``a_ff = a*_i`` and
``v_sp = v_i + (u_i - a_ff) / Kv``, i.e. ``u_i = a_ff + Kv (v_sp - v_i)`` exactly. Unsaturated this
is ``v_sp = v*_i + (Kp (r*_i - X_i) + Kf sum ...) / Kv``: the measured ``v_i`` cancels, so the
vehicle damps with its own, fresher velocity estimate. With ``K_veh = Kv`` the vehicle flies the
paper's law exactly; with ``K_veh = 1/tau`` (PX4, tau ~ 0.15 s) it flies the same structure with
gains ``Kp / (Kv tau)``, ``1/tau``, ``Kf / (Kv tau)`` -- stable as well (below).

**Delayed measurements.** Given the reference at a measurement's time, the measurement is
carried to now along the plan before use: ``x^_ij + d*_ij(now) - d*_ij(then)`` with
``d*_ij = r*_j - r*_i`` (``ref_rel``, the estimate's time), and ``X_i + r*_i(now) - r*_i(then)``,
``v_i + v*_i(now) - v*_i(then)`` (``ref_own``, the VIO sample's time). Only the deviation from
the plan is then delayed; without this, the acceleration limit would compare the setpoint with
a velocity 50 ms old, which on the 2 m/s circle is 0.2 m/s off in direction alone.

**Stability** (:mod:`swarmd.control.stability` gives the numbers). With ``e_i = X_i - r*_i`` the
feed-forward cancels the reference and, because ``x^_ij - (r*_j - r*_i) = e_j - e_i`` for exact
estimates, the swarm's error obeys ``e'' = -Kv e' - (Kp I + Kf L) e`` with
``L = I - W`` the random-walk Laplacian of the weight matrix. ``L`` is similar to the symmetric
normalised Laplacian, so it is diagonalisable with real eigenvalues ``lambda in [0, 2]``; each mode
is a scalar loop ``s^2 + Kv s + (Kp + Kf lambda) = 0`` (Hurwitz for any positive gains), or
``tau s^2 + s + (Kp + Kf lambda)/Kv = 0`` through the first-order vehicle. The reference, hence the
formation speed, drops out of the linear error dynamics, so the paper's 0.5-2.0 m/s only enter
through saturation and through a delayed ``x^_ij`` on a rotating formation (a bounded common-mode
forcing, no stability issue). With the controller sampled at ``rate_hz`` (zero-order hold) and a
measurement delay ``d`` (rounded up to whole samples), the discretised, delay-augmented mode
matrices have spectral radius below 1 for every ``lambda in [0, 2]``. Default gains (Kp 1.5,
Kv 2, Kf 0.8) at 50 Hz with 50 ms (3 samples): double integrator rho = 0.980 (slowest error decays
as e^{-1.03 t}, worst mode lambda = 2), PX4-like vehicle (tau 0.15 s) rho = 0.982 (e^{-0.93 t});
the loops stay stable up to 0.40 s and 0.88 s of delay respectively.

**Safety shaping**, in priority order (last wins):

1. separation, against every neighbour with a finite estimate (GAP neighbour or not, stale or
   not), ``n`` the estimated direction to it at distance ``d``, ``d_min = min_separation_m``,
   ``a_b = brake_fraction * max_accel_mps2``, ``tau = vehicle_tau_s``:

   * the approach speed ``(v_sp - v*_i) . n + (v*_i - v*_j) . n*`` (deviation from the own
     reference, plus the planned closing rate along the reference chord ``n*``, or along ``n``
     where the estimate contradicts the reference geometry) is capped at the speed ``v`` that
     stops within half the gap despite the velocity loop's lag,
     ``v tau + v^2 / (2 a_b) = (d - d_min) / 2`` (zero below ``d_min``);
   * while the drone's measured approach speed is above that cap, ``v_sp`` along ``n`` is set
     ``a_b tau`` below its velocity, so the vehicle brakes at ``a_b``;
   * below ``d_min`` a repulsive velocity ``separation_gain (d_min - d)`` away is added.

   On a rigid (e.g. rotating) formation the planned closing rate is 0, so a formation flown as
   planned is left alone. ``a_ff`` is never touched here: on a rotating formation the reference's
   relative acceleration points inward along every chord at constant distance, and removing it
   would throw drones off the circle on every noisy estimate;
2. speed: ``|v_sp| <= max_speed_mps`` (a drone already faster than that is slowed down at the
   acceleration limit of step 3, not at once);
3. acceleration: the vehicle flies ``a_ff + (v_sp - v) / tau`` (``tau = vehicle_tau_s``; the
   double integrator under ``u = a_ff + Kv (v_sp - v)`` is exactly this with ``tau = 1/Kv``).
   ``|a_ff| <= max_accel_mps2`` (the reference already is), and the correction ``v_sp - v_i`` is
   shortened until ``|a_ff + (v_sp - v_i) / tau| <= max_accel_mps2``: the feed-forward keeps
   priority, and ``v_sp`` stays between ``v_i`` and the speed-limited setpoint;
4. geofence, per axis of the box: the outward velocity is capped at the braking speed
   ``sqrt(2 a_b (dist - margin))`` with ``a_b = brake_fraction * max_accel_mps2`` (so
   the drone can always stop ``geofence_margin_m`` inside), a braking feed-forward ``-a_b`` is
   commanded while on that curve, outward feed-forward is removed inside the braking zone, and a
   drone outside the box is sent back in at ``geofence_return_gain`` per metre (at most
   ``max_speed_mps``). Speed and feed-forward are clipped once more after this; the implied
   acceleration may exceed the limit only while the geofence brakes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmd.control.config import ControlConfig, SafetyConfig
from swarmd.control.formation import ReferenceSample
from swarmd.runtime.datums import Setpoint

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class ControlError(ValueError):
    """Inputs the controller cannot act on (non-finite own state, mismatched shapes)."""


def observation_weights(
    n: int, targets: Sequence[int] | None = None, mode: str = "gap"
) -> FloatArray:
    """Row-normalised weights ``w_ij`` (``(n, n)``, zero diagonal, rows sum to 1 or 0).

    ``mode = "gap"``: ``j`` is a neighbour of ``i`` if ``targets[i] == j`` or ``targets[j] == i``
    (GAP edge in either direction; ``targets[i]`` is whom drone ``i`` observes, negative = none).
    ``mode = "all"``: every other drone. Each row is divided by the neighbour count, which keeps
    the Laplacian's spectrum in ``[0, 2]`` whatever the graph.
    """
    if n < 1:
        raise ControlError(f"need at least one drone, got {n}")
    if mode == "all":
        adj = np.ones((n, n)) - np.eye(n)
    elif mode == "gap":
        if targets is None or len(targets) != n:
            raise ControlError(f"GAP weights need {n} targets, got {targets!r}")
        adj = np.zeros((n, n))
        for i, j in enumerate(targets):
            if j < 0:
                continue
            if j >= n or j == i:
                raise ControlError(f"targets[{i}] = {j} is not another drone of 0..{n - 1}")
            adj[i, j] = adj[j, i] = 1.0
    else:
        raise ControlError(f"unknown neighbour mode {mode!r} (gap or all)")
    deg = adj.sum(axis=1, keepdims=True)
    weights: FloatArray = np.divide(adj, deg, out=np.zeros_like(adj), where=deg > 0)
    return weights


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One drone's command: ``vel_ned`` + ``acc_ned`` feed-forward, fixed yaw; and diagnostics.

    ``u_ned`` is the paper's law before any shaping; ``u_cmd_ned = acc_ned + (vel_ned - v_i) / tau``
    is the acceleration the shaped command asks of the vehicle (``tau = vehicle_tau_s``).
    """

    vel_ned: FloatArray
    acc_ned: FloatArray
    yaw_rad: float
    u_ned: FloatArray
    u_cmd_ned: FloatArray
    accel_limited: bool
    speed_limited: bool
    separation_active: bool
    geofence_active: bool
    neighbours_used: int  # neighbours whose estimate entered the formation term

    def setpoint(self, t: float, source: str) -> Setpoint:
        """The wire datum for the flight layer."""
        return Setpoint(
            t=t, source=source, vel_ned=self.vel_ned, acc_ned=self.acc_ned, yaw_rad=self.yaw_rad
        )


class FormationController:
    """The law of the module docstring with its safety shaping; stateless and deterministic."""

    def __init__(self, control: ControlConfig, safety: SafetyConfig) -> None:
        self.control = control
        self.safety = safety
        self.yaw_rad = math.radians(control.yaw_deg)
        self._fence_lo = tuple(float(x) for x in safety.geofence.min_ned)
        self._fence_hi = tuple(float(x) for x in safety.geofence.max_ned)
        self._brake = control.brake_fraction * safety.max_accel_mps2
        self._k_lim = 1.0 / control.vehicle_tau_s
        self._tau_sq = control.vehicle_tau_s**2
        self._brake_tau = self._brake * control.vehicle_tau_s
        self._accel_sq = safety.max_accel_mps2**2

    def command(
        self,
        i: int,
        pos_ned: ArrayLike,
        vel_ned: ArrayLike,
        ref: ReferenceSample,
        rel_pos_ned: ArrayLike,
        weights: ArrayLike,
        *,
        stale: Sequence[bool] | None = None,
        ref_rel: ReferenceSample | None = None,
        ref_own: ReferenceSample | None = None,
    ) -> ControlOutput:
        """Command for drone ``i``.

        ``pos_ned``/``vel_ned``: own state ``(3,)``; ``rel_pos_ned``: ``(N, 3)`` estimates
        ``x^_ij`` (NaN rows unknown); ``weights``: ``(N, N)`` from :func:`observation_weights`;
        ``stale[j]``: the estimate of ``j`` is prediction only (kept for separation, left out of
        the formation term); ``ref_rel``/``ref_own``: the reference at the time of the estimate /
        of the own VIO sample, to carry those measurements to now along the plan (default: no
        propagation).

        Computed per component on Python floats: on 3-vectors of a few drones numpy's per-call
        overhead would be most of the cost (``tests/test_hot_path_equivalence.py`` holds the
        steps to their array formulation). Per neighbour ``j`` the loop carries ``x^_ij`` to now,
        adds it to the formation term and keeps what separation needs; separation, speed,
        acceleration and geofence then act on ``v_sp`` in that order.
        """
        c, s = self.control, self.safety
        n = ref.pos_ned.shape[0]
        pos_a = np.asarray(pos_ned, dtype=np.float64)
        vel_a = np.asarray(vel_ned, dtype=np.float64)
        rel_a = np.asarray(rel_pos_ned, dtype=np.float64)
        w_all = np.asarray(weights, dtype=np.float64)
        if pos_a.size != 3 or vel_a.size != 3 or rel_a.shape != (n, 3):
            raise ControlError(
                f"shapes: pos {pos_a.shape}, vel {vel_a.shape}, rel {rel_a.shape} for {n} drones"
            )
        if w_all.shape != (n, n) or not np.isfinite(w_all).all():
            raise ControlError(f"weights must be a finite ({n}, {n}) matrix, got {w_all.shape}")
        if not 0 <= i < n:
            raise ControlError(f"drone index {i} outside 0..{n - 1}")
        px, py, pz = pos_a.reshape(3).tolist()
        vx, vy, vz = vel_a.reshape(3).tolist()
        if not all(map(math.isfinite, (px, py, pz, vx, vy, vz))):
            raise ControlError("own position or velocity is not finite")
        if stale is not None and len(stale) != n:
            raise ControlError(f"stale has {len(stale)} entries for {n} drones")
        ref_pos: list[list[float]] = ref.pos_ned.tolist()
        ref_vel: list[list[float]] = ref.vel_ned.tolist()
        rpx, rpy, rpz = ref_pos[i]
        rvx, rvy, rvz = ref_vel[i]
        rax, ray, raz = ref.acc_ned[i].tolist()
        # X_i + r*_i(now) - r*_i(then), v_i + v*_i(now) - v*_i(then)
        if ref_own is not None:
            opx, opy, opz = ref_own.pos_ned[i].tolist()
            ovx, ovy, ovz = ref_own.vel_ned[i].tolist()
            px, py, pz = px + (rpx - opx), py + (rpy - opy), pz + (rpz - opz)
            vx, vy, vz = vx + (rvx - ovx), vy + (rvy - ovy), vz + (rvz - ovz)
        then_pos: list[list[float]] | None = None
        if ref_rel is not None:
            then_pos = ref_rel.pos_ned.tolist()
            tix, tiy, tiz = then_pos[i]
        rel: list[list[float]] = rel_a.tolist()
        w_row: list[float] = w_all[i].tolist()

        # -- the paper's law; per neighbour also what separation needs --
        cx = cy = cz = 0.0
        used = 0
        # (j, x^_ij carried to now, desired offset d*_ij = r*_j - r*_i) of every other drone
        # with a finite estimate
        known: list[tuple[int, float, float, float, float, float, float]] = []
        for j in range(n):
            qx, qy, qz = ref_pos[j]
            dx, dy, dz = qx - rpx, qy - rpy, qz - rpz
            x, y, z = rel[j]
            if then_pos is not None:  # x^_ij + d*_ij(now) - d*_ij(then)
                hx, hy, hz = then_pos[j]
                x += dx - (hx - tix)
                y += dy - (hy - tiy)
                z += dz - (hz - tiz)
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                continue  # unknown: skipped
            if stale is None or not stale[j]:
                w = w_row[j]
                cx += w * (x - dx)
                cy += w * (y - dy)
                cz += w * (z - dz)
                used += w > 0.0
            if j != i:
                known.append((j, x, y, z, dx, dy, dz))
        ux = rax + c.kp * (rpx - px) + c.kv * (rvx - vx) + c.kf * cx
        uy = ray + c.kp * (rpy - py) + c.kv * (rvy - vy) + c.kf * cy
        uz = raz + c.kp * (rpz - pz) + c.kv * (rvz - vz) + c.kf * cz

        ax, ay, az = rax, ray, raz
        a_lim = s.max_accel_mps2
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        if norm > a_lim:
            k = a_lim / max(norm, 1e-300)
            ax, ay, az = ax * k, ay * k, az * k
        kv = c.kv
        sx, sy, sz = vx + (ux - ax) / kv, vy + (uy - ay) / kv, vz + (uz - az) / kv

        # -- 1. separation keeping --
        # Each drone owns half the gap g to a neighbour and must stop within it despite its
        # velocity loop's lag tau: v tau + v^2 / (2 a_b) <= g gives the approach-speed cap.
        # Approach speed = deviation from the own reference along the estimated direction t
        # plus the planned closing rate. Where the estimate agrees with the reference geometry
        # the planned rate is taken along the reference chord n (exact: 0 on a rigid formation,
        # where the noisy estimated direction would invent closing); where they disagree (the
        # drones are not where the plan has them), along t; blended in between.
        d_min = s.min_separation_m
        a_b = self._brake
        tau, tau_sq = c.vehicle_tau_s, self._tau_sq
        # the approach speed along each direction is judged on the setpoint before any shaping
        s0x, s0y, s0z = sx - rvx, sy - rvy, sz - rvz
        mx, my, mz = vx - rvx, vy - rvy, vz - rvz
        sep = False
        for j, x, y, z, dx, dy, dz in known:
            d = math.sqrt(x * x + y * y + z * z)
            if not math.isfinite(d):
                continue
            k = d if d > 1e-12 else 1e-12  # max(d, 1e-12)
            tx, ty, tz = x / k, y / k, z / k
            half_gap = 0.5 * max(d - d_min, 0.0)
            cap = a_b * (math.sqrt(tau_sq + 2.0 * half_gap / a_b) - tau)
            chord = math.sqrt(dx * dx + dy * dy + dz * dz)
            k = chord if chord > 1e-9 else 1e-9  # max(chord, 1e-9)
            nx, ny, nz = dx / k, dy / k, dz / k
            qx, qy, qz = ref_vel[j]
            ex, ey, ez = rvx - qx, rvy - qy, rvz - qz  # v*_i - v*_j
            agree = min(max((nx * tx + ny * ty + nz * tz - 0.8) / 0.15, 0.0), 1.0)
            planned = agree * (ex * nx + ey * ny + ez * nz) + (1.0 - agree) * (
                ex * tx + ey * ty + ez * tz
            )
            closing = s0x * tx + s0y * ty + s0z * tz + planned
            approach = mx * tx + my * ty + mz * tz + planned
            if not (closing > cap or approach > cap or d < d_min):
                continue
            sep = True
            if d < 1e-6:  # coincident estimate: push apart along the desired offset
                if chord > 1e-9:
                    tx, ty, tz = dx / chord, dy / chord, dz / chord
                else:
                    tx, ty, tz = (1.0 if j > i else -1.0), 0.0, 0.0
            excess = (sx - rvx) * tx + (sy - rvy) * ty + (sz - rvz) * tz + planned - cap
            if excess > 0.0:
                sx, sy, sz = sx - excess * tx, sy - excess * ty, sz - excess * tz
            if approach > cap:  # already too fast: brake at a_b through the loop
                excess = (sx - vx) * tx + (sy - vy) * ty + (sz - vz) * tz + self._brake_tau
                if excess > 0.0:
                    sx, sy, sz = sx - excess * tx, sy - excess * ty, sz - excess * tz
            if d < d_min:
                k = c.separation_gain * (d_min - d)
                sx, sy, sz = sx - k * tx, sy - k * ty, sz - k * tz

        # -- 2. speed limit --
        v_lim = s.max_speed_mps
        norm = math.sqrt(sx * sx + sy * sy + sz * sz)
        spd_lim = norm > v_lim
        if spd_lim:
            k = v_lim / max(norm, 1e-300)
            sx, sy, sz = sx * k, sy * k, sz * k

        # -- 3. acceleration limit on what the vehicle will fly, a_ff + k (v_sp - v), k = 1/tau:
        # the largest scale in [0, 1] with |a_ff + scale k (v_sp - v)| <= a_max --
        k_lim = self._k_lim
        gx, gy, gz = k_lim * (sx - vx), k_lim * (sy - vy), k_lim * (sz - vz)
        scale = 1.0
        hx, hy, hz = ax + gx, ay + gy, az + gz
        if hx * hx + hy * hy + hz * hz > self._accel_sq:
            aa = ax * ax + ay * ay + az * az
            ad = ax * gx + ay * gy + az * gz
            dd = gx * gx + gy * gy + gz * gz
            disc = math.sqrt(max(ad * ad - dd * (aa - self._accel_sq), 0.0))
            scale = min(max((-ad + disc) / max(dd, 1e-300), 0.0), 1.0)
        sx, sy, sz = vx + scale * (sx - vx), vy + scale * (sy - vy), vz + scale * (sz - vz)

        # -- 4. geofence; several walls at once may add up: clip the speed again --
        v_sp = [sx, sy, sz]
        a_ff = [ax, ay, az]
        fence = self._geofence((px, py, pz), (vx, vy, vz), v_sp, a_ff)
        sx, sy, sz = v_sp
        ax, ay, az = a_ff
        if fence:
            norm = math.sqrt(sx * sx + sy * sy + sz * sz)
            if norm > v_lim:
                k = v_lim / max(norm, 1e-300)
                sx, sy, sz = sx * k, sy * k, sz * k
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        if norm > a_lim:
            k = a_lim / max(norm, 1e-300)
            ax, ay, az = ax * k, ay * k, az * k

        return ControlOutput(
            vel_ned=np.array((sx, sy, sz)),
            acc_ned=np.array((ax, ay, az)),
            yaw_rad=self.yaw_rad,
            u_ned=np.array((ux, uy, uz)),
            u_cmd_ned=np.array(
                (ax + k_lim * (sx - vx), ay + k_lim * (sy - vy), az + k_lim * (sz - vz))
            ),
            accel_limited=scale < 1.0,
            speed_limited=spd_lim,
            separation_active=sep,
            geofence_active=fence,
            neighbours_used=used,
        )

    def _geofence(
        self,
        pos: tuple[float, float, float],
        vel: tuple[float, float, float],
        v_sp: list[float],
        a_ff: list[float],
    ) -> bool:
        """Shape ``v_sp``/``a_ff`` (lists, modified in place) so that the drone is not commanded
        out of the box; returns whether any wall bound. Per axis and wall: the outward setpoint
        is capped on the braking curve ``sqrt(2 a_b (dist - margin))`` (outside the box: a return
        speed ``k_ret dist``, at most ``v_max``), outward feed-forward is dropped near the wall,
        and a drone already too fast outward is braked at ``a_b``."""
        margin = self.safety.geofence_margin_m
        a_b = self._brake
        lo, hi = self._fence_lo, self._fence_hi
        sx, sy, sz = v_sp
        vx, vy, vz = vel
        speed = max(math.sqrt(sx * sx + sy * sy + sz * sz), math.sqrt(vx * vx + vy * vy + vz * vz))
        wall = min(min(h - p, p - q) for p, q, h in zip(pos, lo, hi, strict=True))
        if wall - margin > speed * speed / (2.0 * a_b) + 1e-9:
            return False
        k_ret = self.control.geofence_return_gain
        v_max = self.safety.max_speed_mps
        touched = False
        for sign in (1.0, -1.0):
            for k in range(3):
                # outward = +sign; dist = distance to that wall (negative: outside the box)
                dist = hi[k] - pos[k] if sign > 0.0 else pos[k] - lo[k]
                v_out = sign * v_sp[k]
                a_out = sign * a_ff[k]
                v_meas = sign * vel[k]
                room = 2.0 * a_b * max(dist - margin, 0.0)  # cap^2 of the braking curve
                cap = max(k_ret * dist, -v_max) if dist < 0.0 else math.sqrt(room)
                braking = dist >= 0.0 and v_meas > 0.0 and v_meas * v_meas >= room
                no_push = dist - margin <= 0.0 or braking
                touched |= v_out > cap or braking or (no_push and a_out > 0.0)
                if no_push:
                    a_out = min(a_out, 0.0)
                if braking:
                    a_out = min(a_out, -a_b)
                v_sp[k] = sign * min(v_out, cap)
                a_ff[k] = sign * a_out
        return touched

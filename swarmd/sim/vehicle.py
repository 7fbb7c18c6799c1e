"""A PX4-multicopter-like vehicle: velocity loop, tilt/acceleration limits, ground contact.

Pure and deterministic: :meth:`VehicleModel.step` advances the state by ``dt`` with no I/O and no
randomness. Both the simulator and the PX4-behaving SITL vehicle (:mod:`swarmd.sitl.vehicle`) fly
this model; the SITL program adds PX4's modes and MAVLink around it.

Control law (all vectors local NED, metres, m/s, m/s^2), following PX4's
``src/modules/mc_pos_control/PositionControl/PositionControl.cpp``:

* position loop, per axis with a finite position setpoint:
  ``v_ref = v_ff + Kp (p_sp - p)`` (``v_ff`` = 0 where NaN);
* velocity loop, per axis with a finite ``v_ref``: ``a = a_ff + (v_ref - v) / tau`` -- a first-order
  velocity response with time constant ``tau`` plus acceleration feed-forward (``a_ff`` = 0 where
  NaN); an axis without a velocity reference flies ``a_ff`` alone;
* limits: horizontal acceleration ``<= g tan(max_tilt)`` (the thrust vector's tilt limit), vertical
  acceleration within ``[-max_acc_up, max_acc_down]``, speeds within the horizontal/vertical limits.

Attitude follows from the acceleration: the thrust direction is ``-(a - g e_z)``; in the heading
frame (yaw removed) ``pitch = atan2(-a_fwd, g - a_z)`` and
``roll = atan2(a_right cos(pitch), g - a_z)``, so accelerating forward pitches the nose down and the
forward camera tilts with it. Yaw tracks its setpoint at a bounded rate.

Ground: the ground plane is ``z = ground_z_ned``. Below it the vehicle cannot move down; on the
ground and disarmed it is at rest. Touching down with a small descent speed for ``land_detect_s``
sets :attr:`VehicleState.landed` (PX4's land detector, ``src/modules/land_detector``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from swarmd.frames import wrap_pi
from swarmd.sim.config import SimConfig

Vec3 = NDArray[np.float64]
GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Vehicle model figures (defaults near PX4's multicopter defaults)."""

    tau_s: float = 0.15  # velocity loop time constant
    max_tilt_deg: float = 35.0  # MPC_TILTMAX_AIR
    max_acc_up_mps2: float = 4.0  # MPC_ACC_UP_MAX
    max_acc_down_mps2: float = 3.0  # MPC_ACC_DOWN_MAX
    max_speed_h_mps: float = 12.0  # MPC_XY_VEL_MAX
    max_speed_up_mps: float = 3.0  # MPC_Z_VEL_MAX_UP
    max_speed_down_mps: float = 1.5  # MPC_Z_VEL_MAX_DN
    pos_gain: float = 0.95  # MPC_XY_P / MPC_Z_P, 1/s
    max_yaw_rate_rad_s: float = math.radians(60.0)  # MPC_YAWRAUTO_MAX
    ground_z_ned: float = 0.0
    land_detect_s: float = 0.5
    land_speed_max_mps: float = 0.3  # descent speed below which touching down counts as landed

    @classmethod
    def from_sim_config(cls, sim: SimConfig) -> VehicleParams:
        """The figures ``[sim]`` configures (``vehicle_tau_s``, ``max_tilt_deg``), defaults else."""
        return cls(tau_s=sim.vehicle_tau_s, max_tilt_deg=sim.max_tilt_deg)

    def __post_init__(self) -> None:
        if not (self.tau_s > 0 and 0 < self.max_tilt_deg < 90):
            raise ValueError(f"vehicle: tau_s {self.tau_s} must be > 0, tilt in (0, 90) deg")


@dataclass(frozen=True, slots=True)
class VehicleState:
    """True state of the vehicle (local NED, body FRD Euler angles)."""

    t: float
    pos_ned: Vec3
    vel_ned: Vec3
    acc_ned: Vec3
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    armed: bool = False
    on_ground: bool = True
    landed: bool = True


@dataclass(slots=True)
class TrajectorySetpoint:
    """PX4's ``trajectory_setpoint``: NaN marks an axis component as not controlled."""

    pos_ned: Vec3 = field(default_factory=lambda: np.full(3, np.nan))
    vel_ned: Vec3 = field(default_factory=lambda: np.zeros(3))
    acc_ned: Vec3 = field(default_factory=lambda: np.full(3, np.nan))
    yaw_rad: float = math.nan

    def is_valid(self) -> bool:
        """PX4 ``PositionControl::_inputValid``: each axis needs some setpoint, x/y in pairs."""
        fin = [
            [math.isfinite(x) for x in np.asarray(vec, dtype=np.float64).tolist()]
            for vec in (self.pos_ned, self.vel_ned, self.acc_ned)
        ]
        some = all(fp or fv or fa for fp, fv, fa in zip(*fin, strict=True))
        return some and all(f[0] == f[1] for f in fin)


def hold_setpoint(pos_ned: Vec3, yaw_rad: float) -> TrajectorySetpoint:
    """Position hold at ``pos_ned`` with zero velocity feed-forward."""
    return TrajectorySetpoint(
        pos_ned=np.asarray(pos_ned, dtype=np.float64).copy(),
        vel_ned=np.zeros(3),
        acc_ned=np.full(3, np.nan),
        yaw_rad=yaw_rad,
    )


class VehicleModel:
    """The vehicle's dynamics; feed it a :class:`TrajectorySetpoint`, then :meth:`step`."""

    def __init__(
        self,
        params: VehicleParams | None = None,
        start_ned: Vec3 | tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        t: float = 0.0,
    ) -> None:
        self.params = params or VehicleParams()
        pos = np.asarray(start_ned, dtype=np.float64).copy()
        pos[2] = min(pos[2], self.params.ground_z_ned)
        on_ground = pos[2] >= self.params.ground_z_ned - 1e-6
        self._state = VehicleState(
            t=t,
            pos_ned=pos,
            vel_ned=np.zeros(3),
            acc_ned=np.zeros(3),
            yaw_rad=wrap_pi(yaw_rad),
            on_ground=on_ground,
            landed=on_ground,
        )
        self._sp = hold_setpoint(pos, yaw_rad)
        self._contact_s = 0.0

    @property
    def state(self) -> VehicleState:
        return self._state

    @property
    def setpoint(self) -> TrajectorySetpoint:
        return self._sp

    def set_armed(self, armed: bool) -> None:
        """Arm or disarm; arming clears ``landed`` only once the vehicle lifts off."""
        self._state = replace(self._state, armed=armed)
        if armed:
            self._contact_s = 0.0

    def command(self, sp: TrajectorySetpoint) -> None:
        """Track ``sp`` from the next step on (invalid setpoints are refused with ValueError)."""
        if not sp.is_valid():
            raise ValueError("trajectory setpoint invalid: an axis has no finite component")
        self._sp = sp

    def acceleration_command(self, state: VehicleState | None = None) -> Vec3:
        """The limited acceleration the controller demands in ``state`` (NED, m/s^2).

        Per axis ``k``: ``v_ref = v_sp + pos_gain (p_sp - p)`` (``v_sp`` taken as 0 when not
        controlled; ``v_sp`` alone when ``p_sp`` is not), limited horizontally to
        ``max_speed_h_mps`` and vertically to ``[-max_speed_up_mps, max_speed_down_mps]``; then
        ``a = a_ff + (v_ref - v) / tau_s`` (``a_ff`` 0 when not controlled; ``a_ff`` alone where
        ``v_ref`` is not finite), limited by :func:`_limit_acceleration`. Computed on the three
        components as floats (the same operations as the array form).
        """
        s = state or self._state
        p = self.params
        sp = self._sp
        sp_pos: list[float] = np.asarray(sp.pos_ned, dtype=np.float64).tolist()
        sp_vel: list[float] = np.asarray(sp.vel_ned, dtype=np.float64).tolist()
        sp_acc: list[float] = np.asarray(sp.acc_ned, dtype=np.float64).tolist()
        pos: list[float] = np.asarray(s.pos_ned, dtype=np.float64).tolist()
        vel: list[float] = np.asarray(s.vel_ned, dtype=np.float64).tolist()
        v_ref = [
            ((vs if math.isfinite(vs) else 0.0) + p.pos_gain * (ps - pk))
            if math.isfinite(ps)
            else vs
            for vs, ps, pk in zip(sp_vel, sp_pos, pos, strict=True)
        ]
        vx, vy, vz = v_ref
        h = math.hypot(vx, vy) if math.isfinite(vx) and math.isfinite(vy) else 0.0
        if h > p.max_speed_h_mps:
            scale = p.max_speed_h_mps / h
            vx, vy = vx * scale, vy * scale
        if math.isfinite(vz):
            vz = min(max(vz, -p.max_speed_up_mps), p.max_speed_down_mps)
        acc = []
        for vr, a, vk in zip((vx, vy, vz), sp_acc, vel, strict=True):
            a_ff = a if math.isfinite(a) else 0.0
            acc.append(a_ff + (vr - vk) / p.tau_s if math.isfinite(vr) else a_ff)
        return _limit_acceleration(np.array(acc), p)

    def step(self, dt: float) -> VehicleState:
        """Advance by ``dt`` seconds (semi-implicit Euler) and return the new state."""
        if not dt > 0.0:
            raise ValueError(f"step dt must be > 0, got {dt}")
        s = self._state
        p = self.params
        if not s.armed and s.on_ground:
            self._state = replace(
                s, t=s.t + dt, vel_ned=np.zeros(3), acc_ned=np.zeros(3), roll_rad=0.0, pitch_rad=0.0
            )
            return self._state
        acc = self.acceleration_command() if s.armed else np.array([0.0, 0.0, GRAVITY_MPS2])
        vel = s.vel_ned + acc * dt
        pos = s.pos_ned + vel * dt
        on_ground = pos[2] >= p.ground_z_ned
        if on_ground:
            descent = float(vel[2])
            pos[2] = p.ground_z_ned
            vel = np.zeros(3)  # ground contact: no sinking, no sliding
            acc = np.zeros(3)
            if descent <= p.land_speed_max_mps or self._contact_s > 0:
                self._contact_s += dt
        else:
            self._contact_s = 0.0
        landed = on_ground and (s.landed or self._contact_s >= p.land_detect_s or not s.armed)
        roll, pitch = attitude_from_acceleration(acc, s.yaw_rad) if not on_ground else (0.0, 0.0)
        yaw = s.yaw_rad
        if math.isfinite(self._sp.yaw_rad) and not (on_ground and not s.armed):
            err = wrap_pi(self._sp.yaw_rad - yaw)
            step = p.max_yaw_rate_rad_s * dt
            yaw = wrap_pi(yaw + max(-step, min(step, err)))
        self._state = VehicleState(
            t=s.t + dt,
            pos_ned=pos,
            vel_ned=vel,
            acc_ned=acc,
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=yaw,
            armed=s.armed,
            on_ground=on_ground,
            landed=landed,
        )
        return self._state


def attitude_from_acceleration(acc_ned: Vec3, yaw_rad: float) -> tuple[float, float]:
    """(roll, pitch) of a multicopter whose thrust produces ``acc_ned`` at heading ``yaw_rad``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    a_fwd = c * float(acc_ned[0]) + s * float(acc_ned[1])
    a_right = -s * float(acc_ned[0]) + c * float(acc_ned[1])
    up = GRAVITY_MPS2 - float(acc_ned[2])
    pitch = math.atan2(-a_fwd, up)
    roll = math.atan2(a_right * math.cos(pitch), up)
    return roll, pitch


def _limit_acceleration(a: Vec3, p: VehicleParams) -> Vec3:
    out = a.copy()
    out[2] = min(max(out[2], -p.max_acc_up_mps2), p.max_acc_down_mps2)
    max_h = (GRAVITY_MPS2 - out[2]) * math.tan(math.radians(p.max_tilt_deg))
    h = math.hypot(out[0], out[1])
    if h > max_h:
        out[:2] *= max_h / h
    return out

"""Pointing controller (pure): turn GAP's target into a rate-limited, reachable servo goal.

Each update takes the peer GAP wants observed, the drone's yaw and the relative positions of all
peers (``rel_ned[j] = x_ij``: the estimate, or the desired formation before initialisation; NaN
rows are unknown) and returns the servo goal (radians from the camera mount):

1. *Dwell*: a new peer is accepted only after the current one has been tracked for ``dwell_s``
   (the first peer immediately), so a plan that flips between two near-equal cycles does not make
   the camera oscillate.
2. *Direction*: ``camera_yaw_body(own_yaw, x_ij) - mount_yaw``, made reachable by
   :func:`swarmd.planning.pointing.servo_goal_rad` relative to the last command (never through the
   dead zone; dead-zone targets wait at a limit with ``DEAD_ZONE_HYSTERESIS_RAD``).
3. *Rate limit*: the command moves at most ``max_rate * dt`` per update along the servo's own axis
   (inside the range, so it cannot cross the dead zone either); this bounds the image's angular
   rate from the servo and with it the motion blur.

In ``"fixed"`` mode (the paper's baseline) the goal is the mount angle (servo 0) whatever the plan.
With no usable target the last command is held.

On the rate limit's default (``ServoConfig.max_rate_dps`` = 240 deg/s): while tracking, the servo
cancels the target's bearing rate, so the *target* stays still in the image and only slews (target
switches, dead-zone swings) blur it. Tracking itself needs the formation's rotation rate: on the
paper's 1 m circle at 2 m/s the neighbour's bearing turns at v / r = 115 deg/s, so the limit keeps
a 2x margin while bounding a slew's blur to ``rate * exposure`` (1.2 deg at 5 ms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from swarmd.planning.pointing import camera_yaw_body_rad, servo_goal_rad, servo_reachable

if TYPE_CHECKING:
    from swarmd.vision.config import CameraConfig, ServoConfig, VisionConfig

DEAD_ZONE_HYSTERESIS_RAD = math.radians(15.0)
MAX_STEP_DT_S = 0.1  # a stalled loop does not earn a larger jump than this many seconds allow


@dataclass(frozen=True, slots=True)
class PointingInput:
    """What the controller needs at one instant."""

    peer: int | None  # the drone GAP says to observe (None: no plan yet)
    own_yaw_rad: float
    rel_ned: NDArray[np.float64]  # (N, 3) x_ij per peer, NaN rows unknown


@dataclass(frozen=True, slots=True)
class PointingCommand:
    """The controller's output for one update."""

    t: float
    goal_rad: float  # rate-limited servo goal from the mount, within the range
    target_rad: float  # where the goal is heading (reachable equivalent, not rate-limited)
    peer: int | None  # the peer being tracked (after dwell)
    reachable: bool  # False: the peer is in the dead zone (goal waits at a limit) or unknown


def pointing_input(
    peer: int | None,
    own_yaw_rad: float,
    desired_rel_ned: NDArray[np.float64],
    estimate_rel_ned: NDArray[np.float64] | None = None,
) -> PointingInput:
    """Relative positions to aim with: the estimate's rows where known, else the desired formation.

    ``desired_rel_ned`` (N, 3) is the formation's ``x_ij`` (used before the estimator initialises
    and for peers it has no row for); ``estimate_rel_ned`` is ``RelativeEstimate.rel_pos_ned``.
    """
    rel = np.array(desired_rel_ned, dtype=np.float64, copy=True)
    if estimate_rel_ned is not None:
        est = np.asarray(estimate_rel_ned, dtype=np.float64)
        if est.shape != rel.shape:
            raise ValueError(f"estimate is {est.shape}, formation is {rel.shape}")
        known = np.isfinite(est).all(axis=1, keepdims=True)  # (N, 1): rows to take
        np.copyto(rel, est, where=known)
    return PointingInput(peer, own_yaw_rad, rel)


class PointingController:
    """Stateful goal generator; one per drone. See the module docstring for the rules."""

    def __init__(
        self,
        *,
        min_rad: float,
        max_rad: float,
        max_rate_rad_s: float,
        mount_yaw_rad: float = 0.0,
        dwell_s: float = 1.0,
        mode: Literal["active", "fixed"] = "active",
        hysteresis_rad: float = DEAD_ZONE_HYSTERESIS_RAD,
    ) -> None:
        if not (min_rad < max_rad and max_rate_rad_s > 0 and dwell_s >= 0):
            raise ValueError("pointing needs min_rad < max_rad, max_rate_rad_s > 0, dwell_s >= 0")
        self.min_rad = min_rad
        self.max_rad = max_rad
        self.max_rate_rad_s = max_rate_rad_s
        self.mount_yaw_rad = mount_yaw_rad
        self.dwell_s = dwell_s
        self.mode = mode
        self.hysteresis_rad = hysteresis_rad
        self._goal: float | None = None
        self._target: float | None = None
        self._t: float | None = None
        self._peer: int | None = None
        self._peer_since = -math.inf
        self.switches = 0
        self.deferred_updates = 0  # updates whose plan change the dwell held back

    @classmethod
    def from_config(
        cls, servo: ServoConfig, camera: CameraConfig, vision: VisionConfig
    ) -> PointingController:
        return cls(
            min_rad=math.radians(servo.min_deg),
            max_rad=math.radians(servo.max_deg),
            max_rate_rad_s=math.radians(servo.max_rate_dps),
            mount_yaw_rad=math.radians(camera.mount_yaw_deg),
            dwell_s=vision.dwell_s,
            mode=vision.mode,
        )

    @property
    def peer(self) -> int | None:
        return self._peer

    def reset(self) -> None:
        """Forget the command history (after the servo was re-initialised)."""
        self._goal = self._target = self._t = None

    def update(
        self, t: float, inp: PointingInput | None, current_rad: float | None = None
    ) -> PointingCommand:
        """Goal at time ``t`` (``current_rad``: encoder angle, seeds the first command)."""
        if not math.isfinite(t):
            raise ValueError("pointing update time must be finite")
        if self._goal is None:
            seed = 0.0 if current_rad is None or not math.isfinite(current_rad) else current_rad
            self._goal = min(max(seed, self.min_rad), self.max_rad)
        reference = self._goal
        reachable = True
        if self.mode == "fixed":
            target = min(max(0.0, self.min_rad), self.max_rad)
        else:
            peer = self._select_peer(t, inp)
            direction = self._direction(peer, inp)
            if direction is None:
                target = self._target if self._target is not None else reference
                reachable = False
            else:
                target = servo_goal_rad(
                    direction,
                    reference,
                    self.min_rad,
                    self.max_rad,
                    hysteresis_rad=self.hysteresis_rad,
                )
                reachable = servo_reachable(direction, self.min_rad, self.max_rad)
        dt = 0.0 if self._t is None else min(max(t - self._t, 0.0), MAX_STEP_DT_S)
        step = self.max_rate_rad_s * dt
        goal = reference + min(max(target - reference, -step), step)
        self._goal, self._target, self._t = goal, target, t
        return PointingCommand(
            t, goal, target, self._peer if self.mode == "active" else None, reachable
        )

    def _select_peer(self, t: float, inp: PointingInput | None) -> int | None:
        wanted = None if inp is None else inp.peer
        if wanted is not None and wanted != self._peer:
            if self._peer is None or t - self._peer_since >= self.dwell_s:
                self._peer, self._peer_since = wanted, t
                self.switches += 1
            else:
                self.deferred_updates += 1
        return self._peer

    def _direction(self, peer: int | None, inp: PointingInput | None) -> float | None:
        if peer is None or inp is None:
            return None
        rel = np.asarray(inp.rel_ned, dtype=np.float64)
        if not 0 <= peer < rel.shape[0] or not math.isfinite(inp.own_yaw_rad):
            return None
        row = rel[peer]
        if not np.isfinite(row).all() or math.hypot(row[0], row[1]) < 1e-6:
            return None
        return camera_yaw_body_rad(inp.own_yaw_rad, row) - self.mount_yaw_rad

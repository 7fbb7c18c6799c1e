"""PX4 link and offboard configuration."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from swarmd.config.base import Section


class FlightConfig(Section):
    """Offboard streaming, take-off, readiness and link supervision."""

    setpoint_rate_hz: float = Field(50.0, ge=30, le=250, description="offboard setpoint rate, Hz")
    odometry_rate_hz: float = Field(
        30.0, ge=10, le=250, description="VIO to PX4 (ODOMETRY) rate, Hz; EKF2 wants 30-50 Hz"
    )
    odometry_pos_sigma_m: float = Field(
        0.02, gt=0, description="1-sigma VIO position noise sent to EKF2 at full confidence, m"
    )
    odometry_vel_sigma_mps: float = Field(
        0.05, gt=0, description="1-sigma VIO velocity noise sent to EKF2 at full confidence, m/s"
    )
    takeoff_altitude_m: float = Field(1.0, gt=0, description="take-off height above home, m")
    takeoff_timeout_s: float = Field(
        20.0, gt=0, description="a take-off not at its height by then is a failsafe, s"
    )
    connect_timeout_s: float = Field(10.0, gt=0, description="wait for the autopilot, s")
    command_timeout_s: float = Field(3.0, gt=0, description="deadline of every MAVLink command, s")
    heartbeat_timeout_s: float = Field(
        1.5, gt=0, description="no telemetry this long: link lost, s"
    )
    reconnect_backoff_min_s: float = Field(1.0, gt=0, description="first reconnect delay, s")
    reconnect_backoff_max_s: float = Field(8.0, gt=0, description="reconnect delay cap, s")
    offboard_stream_before_s: float = Field(
        1.2, gt=1.0, description="stream setpoints this long before requesting OFFBOARD, s"
    )
    check_params: bool = Field(True, description="refuse take-off if safety parameters are off")
    set_params: bool = Field(
        False, description="write the required PX4 safety parameters instead of only checking"
    )
    offboard_loss_timeout_s: float = Field(
        0.5, gt=0, le=5.0, description="required PX4 COM_OF_LOSS_T (max allowed), s"
    )
    offboard_loss_action: Literal["land", "hold"] = Field(
        "land", description="required PX4 COM_OBL_RC_ACT: land (4) or hold (5)"
    )
    require_external_vision: bool = Field(
        True, description="require EKF2_EV_CTRL to fuse vision position+velocity (T265 on PX4)"
    )
    min_battery_pct: float = Field(30.0, ge=0, le=100, description="refuse take-off below, %")
    stop_land_timeout_s: float = Field(
        60.0,
        gt=0,
        description="a daemon stop while airborne lands first (odometry still streaming to PX4) "
        "and waits this long for touch-down before stopping anyway; keep the systemd unit's "
        "TimeoutStopSec above it, s",
    )
    deadman_s: float | None = Field(
        0.5,
        gt=0,
        description="wall-clock deadman: if the setpoint task makes no progress this long "
        "(event loop stalled), a thread stops MAVSDK's setpoint re-sending so PX4's "
        "offboard-loss failsafe engages; None disables it (virtual-clock runs)",
    )

    @model_validator(mode="after")
    def _backoff_ordered(self) -> FlightConfig:
        if self.reconnect_backoff_min_s > self.reconnect_backoff_max_s:
            raise ValueError("reconnect_backoff_min_s must not exceed reconnect_backoff_max_s")
        return self

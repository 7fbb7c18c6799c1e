"""Configuration of the relative-position estimator and the UWB range filter.

Every sigma is a 1-sigma figure that becomes the weight ``1 / sigma**2`` of its block in the
fusion cost J. Defaults model the paper's platform: ArUco detections through a 150 deg fisheye
(error ~2 % of the distance), a Nooploop LinkTrack (sigma ~0.1 m with NLOS outliers, 25 Hz) and
a RealSense T265 (drift ~1 % of the distance travelled).
"""

from __future__ import annotations

from pydantic import Field, model_validator

from swarmd.config.base import Section


class RangeFilterConfig(Section):
    """Causal Savitzky-Golay smoothing of each pair's UWB range with an outlier gate.

    A new sample is compared with the filter's prediction (the window's polynomial extrapolated to
    the sample time) and rejected when it is further than
    ``max(min_gate_m, mad_gate * 1.4826 * MAD(recent prediction residuals))``.
    """

    window: int = Field(11, ge=3, le=101, description="accepted samples in the sliding window")
    polyorder: int = Field(1, ge=0, le=4, description="polynomial order of the local fit")
    mad_gate: float = Field(4.0, gt=0, description="gate half-width in robust sigmas (MAD)")
    min_gate_m: float = Field(0.35, gt=0, description="the gate is never tighter than this, m")
    max_gap_s: float = Field(0.5, gt=0, description="a gap longer than this restarts the filter, s")
    reacquire_after: int = Field(
        6, ge=1, description="this many consecutive rejections restart the filter (a real jump)"
    )

    @model_validator(mode="after")
    def _order_fits_window(self) -> RangeFilterConfig:
        if self.polyorder + 2 > self.window:
            raise ValueError("range_filter.window must exceed polyorder + 1")
        return self


class EstimatorConfig(Section):
    """Noise figures (1-sigma) that weight the blocks of the fusion cost J, and ablation switches."""

    rate_hz: float = Field(50.0, gt=0, le=500, description="estimator update rate, Hz")
    detection_sigma_rel: float = Field(
        0.02, gt=0, description="detection sigma per axis per metre of distance, m/m"
    )
    detection_sigma_min_m: float = Field(0.01, gt=0, description="detection sigma floor, m")
    uwb_sigma_m: float = Field(0.1, gt=0, description="filtered UWB range sigma, m")
    vio_sigma_m: float = Field(
        0.05, gt=0, description="VIO relative-position sigma at anchoring, m"
    )
    vio_drift_rel: float = Field(
        0.01, ge=0, description="VIO sigma growth per metre travelled (both drones), m/m"
    )
    vio_degraded_sigma_scale: float = Field(
        3.0,
        ge=1.0,
        description="VIO block sigmas are multiplied by this while the own VIO is DEGRADED",
    )
    peer_accel_max_mps2: float = Field(
        4.0,
        ge=0,
        description=(
            "bound on a neighbour's acceleration (the paper's peak formation acceleration): a VIO "
            "report extrapolated over age a at constant velocity is off by at most "
            "0.5 * peer_accel_max_mps2 * a^2, which is added (in quadrature) to its sigma, m/s^2"
        ),
    )
    prior_sigma_mps: float = Field(
        0.6,
        gt=0,
        description="motion-prior sigma per second of dt (relative-velocity error), m/s",
    )
    hold_sigma_mps: float = Field(
        3.0, gt=0, description="motion-prior sigma per second when a velocity is unknown, m/s"
    )
    prior_sigma_min_m: float = Field(1e-3, gt=0, description="motion-prior sigma floor, m")
    peer_velocity_hold_s: float = Field(
        0.25, ge=0, description="reuse a neighbour's last velocity for the prior this long, s"
    )
    huber_k: float = Field(1.5, gt=0, description="Huber loss knee, in sigmas (detections, UWB)")
    max_iterations: int = Field(8, ge=1, le=100, description="Gauss-Newton iterations per solve")
    tolerance_m: float = Field(3e-4, gt=0, description="stop once every step is below this, m")
    max_range_m: float = Field(30.0, gt=0, description="ranges above this are rejected, m")
    max_detection_m: float = Field(8.0, gt=0, description="detections beyond this are rejected, m")
    min_detection_m: float = Field(
        0.1, ge=0, description="detections closer than this are rejected (drones cannot overlap), m"
    )
    max_detection_age_s: float = Field(
        0.5, gt=0, description="detections captured longer ago than this are rejected, s"
    )
    max_detection_lead_s: float = Field(
        0.05, ge=0, description="capture times this far ahead of the frame are tolerated, s"
    )
    max_vio_position_m: float = Field(
        1000.0, gt=0, description="VIO positions further than this are rejected, m"
    )
    max_vio_speed_mps: float = Field(
        20.0, gt=0, description="VIO velocities faster than this are rejected, m/s"
    )
    stale_after_s: float = Field(1.0, gt=0, description="neighbour flagged stale after, s")
    init_window_s: float = Field(2.0, gt=0, description="static initialization window, s")
    init_timeout_s: float = Field(
        30.0, gt=0, description="initialization gives up (and reports who was never seen) after, s"
    )
    frame_consensus_tau_s: float = Field(
        1.0,
        ge=0,
        description="time constant of the common-frame consensus against VIO drift (0: off), s",
    )
    frame_consensus_max_mps: float = Field(
        0.1,
        gt=0,
        description="the consensus moves this drone's common frame at most this fast, m/s",
    )
    use_uwb: bool = Field(True, description="ablation: fuse UWB ranges in flight")
    use_vision: bool = Field(
        True, description="ablation: fuse camera detections (own and peers') in flight"
    )
    range_filter: RangeFilterConfig = RangeFilterConfig()

    @model_validator(mode="after")
    def _detection_limits(self) -> EstimatorConfig:
        if self.min_detection_m >= self.max_detection_m:
            raise ValueError("estimator.min_detection_m must be below max_detection_m")
        return self

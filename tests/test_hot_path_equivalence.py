"""The simulator's hot-path shortcuts compute exactly what the general code paths compute."""

from __future__ import annotations

import asyncio
import copy
import math
from dataclasses import dataclass
from dataclasses import replace as _replace

import numpy as np
import pytest

import swarmd.estimation.range_filter as est_rf
from swarmd.config import load_config
from swarmd.control.config import (
    ControlConfig,
    FormationConfig,
    GeofenceConfig,
    SafetyConfig,
)
from swarmd.control.formation import (
    FormationReference,
    Phase,
    ReferenceSample,
    _sigma_d1,
    _sigma_d1_f,
    _sigma_d2,
    _sigma_d2_f,
    _sigma_f,
    smoothstep5,
)
from swarmd.control.law import FormationController, observation_weights
from swarmd.daemon.estimator_task import EstimatorTask
from swarmd.daemon.state import DroneState
from swarmd.estimation import EstimatorConfig, EstimatorInput, RelativeEstimator
from swarmd.estimation.config import RangeFilterConfig
from swarmd.estimation.inputs import InputChecker
from swarmd.estimation.range_filter import polyfit_value_at
from swarmd.estimation.residuals import BlockStack, _Evaluator
from swarmd.estimation.residuals import solve as est_solve
from swarmd.estimation.synthetic import CircleScenario, circle_flight
from swarmd.frames import r_ned_frd, rot_x, rot_y, rot_z, wrap_pi
from swarmd.runtime.clock import VirtualClock
from swarmd.runtime.datums import PeerReport, RangeSample, VioStatus
from swarmd.servo.bus import DynamixelBus
from swarmd.servo.control_table import servo_model
from swarmd.servo.driver import DynamixelServo
from swarmd.servo.link import SimulatedLink
from swarmd.servo.pointing import pointing_input
from swarmd.servo.protocol2 import _HEADER_CRC, HEADER, crc16
from swarmd.servo.simulated import SimulatedServo, codec_for
from swarmd.sim.vehicle import (
    TrajectorySetpoint,
    VehicleModel,
    VehicleParams,
    _limit_acceleration,
)
from swarmd.vio.monitor import OdometryReading, VioMonitor, _all_finite
from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import Attitude
from swarmd.vision.detect import _argmin, _nanmax, _nanmin
from swarmd.vision.geometric import _shortest_side_sq
from swarmd.vision.history import TimeHistory
from swarmd.vision.markers import NEXT_CORNER, NORMALS_FRD, R_FRD_MK, drone_marker_corners_frd
from swarmd.vision.scene import CameraPose, DronePose, VisibleMarker, facing_markers, occluded

from .conftest import REPO

# camera optical axis (z) along body forward, x right, y down
_R_FRD_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

FISHEYE = CameraModel(
    fx=285.0, fy=285.0, cx=400.0, cy=300.0, distortion=(-0.01, 0.04, -0.04, 0.008), model="fisheye"
)


def test_fisheye_projection_kernel_matches_the_array_formulation() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1.0, 1.0, size=(200, 3)) + np.array([0.0, 0.0, 0.5])
    pts[5] = (0.0, 0.0, 1.0)  # on the optical axis (rho = 0)
    pts[6] = (0.0, 0.0, -1.0)  # straight behind: invalid
    pts[7] = (np.nan, 0.0, 1.0)
    px, valid = FISHEYE.project(pts)
    rho = np.hypot(pts[:, 0], pts[:, 1])
    theta = np.arctan2(rho, pts[:, 2])
    expect_valid = theta < FISHEYE.max_angle_rad
    k1, k2, k3, k4 = FISHEYE.distortion
    t2 = theta * theta
    theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    scale = np.divide(theta_d, rho, out=np.ones_like(rho), where=rho > 1e-12)
    expect = pts[:, :2] * [FISHEYE.fx, FISHEYE.fy] * scale[:, None] + [FISHEYE.cx, FISHEYE.cy]
    assert np.array_equal(valid, expect_valid) and 20 < (~valid).sum() < 100
    assert np.isnan(px[~valid]).all()
    np.testing.assert_allclose(px[valid], expect[valid], rtol=0.0, atol=1e-9)
    assert px[5].tolist() == [FISHEYE.cx, FISHEYE.cy]


def test_camera_matrices_are_cached_read_only_copies_of_the_intrinsics() -> None:
    k = FISHEYE.K
    assert k is FISHEYE.K and not k.flags.writeable
    assert np.array_equal(k, [[285.0, 0.0, 400.0], [0.0, 285.0, 300.0], [0.0, 0.0, 1.0]])
    assert np.array_equal(FISHEYE.dist_coeffs, [-0.01, 0.04, -0.04, 0.008])
    pinhole = CameraModel(fx=500.0, fy=500.0, cx=320.0, cy=240.0)
    assert np.array_equal(pinhole.dist_coeffs, np.zeros(4))
    assert pinhole == CameraModel(fx=500.0, fy=500.0, cx=320.0, cy=240.0)


def test_short_list_reductions_follow_numpy_including_nan() -> None:
    for values in ([2.0, 1.0], [1.0, 1.0], [1.0, 2.0, 0.5], [math.nan, 1.0], [1.0, math.nan]):
        arr = np.array(values)
        assert _argmin(values) == int(np.argmin(arr))
        for ours, theirs in ((_nanmin(values), np.min(arr)), (_nanmax(values), np.max(arr))):
            assert (math.isnan(ours) and math.isnan(theirs)) or ours == theirs


@pytest.mark.parametrize("n", [2, 5, 11])
def test_order_one_polyfit_matches_the_normal_equations(n: int) -> None:
    rng = np.random.default_rng(n)
    times = np.cumsum(rng.uniform(0.02, 0.06, n))
    values = 3.0 + 0.4 * times + rng.normal(0.0, 0.05, n)
    t_eval = float(times[-1]) + 0.01
    span = float(times[-1] - times[0])
    vander = np.vander((times - t_eval) / span, 2, increasing=True)
    reference = np.linalg.solve(vander.T @ vander, vander.T @ values)[0]
    assert polyfit_value_at(times, values, t_eval, 1) == pytest.approx(reference, abs=1e-12)
    if n < 5:
        return
    # order 2 still goes through the general solve
    assert polyfit_value_at(times, values, t_eval, 2) == pytest.approx(
        np.polyval(np.polyfit(times - t_eval, values, 2), 0.0), abs=1e-9
    )


def test_unit_jacobian_evaluation_matches_the_general_one() -> None:
    rng = np.random.default_rng(7)
    m = 3
    kw = {
        "lin_offset": rng.normal(size=(m, 4, 3)),
        "lin_inv_var": np.abs(rng.normal(size=(m, 4))) * 50.0,
        "lin_robust": np.array([True, True, False, False]),
        "range_m": np.abs(rng.normal(size=(m, 1))) + 1.0,
        "range_inv_var": np.full((m, 1), 100.0),
    }
    x = rng.normal(size=(m, 3))
    fast = _Evaluator(BlockStack(lin_sign=np.array([-1.0, 1.0, -1.0, -1.0]), **kw), 1.5)
    assert fast.unit_jacobians
    general = _Evaluator(BlockStack(lin_sign=np.array([-1.0, 1.0, -1.0, -1.0]), **kw), 1.5)
    general.unit_jacobians = False
    general.jac_lin = np.array([-1.0, 1.0, -1.0, -1.0])[:, None, None] * np.eye(3)
    general.jtj_lin = np.tile(np.eye(3).reshape(1, 9), (4, 1))
    for a, b in zip(fast.evaluate(x), general.evaluate(x), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-14)


def _occluded_reference(marker: VisibleMarker, pose: CameraPose, drones: list[DronePose]) -> bool:
    """The occlusion test in numpy, as it was written before the float shortcut."""
    target = marker.centre_cam
    length = float(np.linalg.norm(target))
    u = target / max(length, 1e-9)
    for j, d in enumerate(drones):
        if j == marker.drone:
            continue
        c = pose.to_cam(d.pos_ned)
        along = float(c @ u)
        if 0.0 < along < length and float(np.linalg.norm(c - along * u)) < 0.1 * np.sqrt(2.0):
            return True
    return False


def test_float_occlusion_test_agrees_with_the_vector_one() -> None:
    rng = np.random.default_rng(11)
    pose = CameraPose(np.eye(3), np.zeros(3))
    hits = 0
    for _ in range(400):
        target = rng.uniform(-2.0, 2.0, 3)
        near_line = target * rng.uniform(-0.2, 1.2) + rng.normal(0.0, 0.15, 3)
        others = [target, near_line, *rng.uniform(-2.0, 2.0, (2, 3))]
        drones = [DronePose(k + 1, p, Attitude()) for k, p in enumerate(others)]
        marker = VisibleMarker(
            drone=0,
            marker_id=1,
            face=0,
            corners_cam=np.zeros((4, 3)),
            corners_px=np.zeros((4, 2)),
            r_cam_mk=np.eye(3),
            centre_cam=np.asarray(drones[0].pos_ned),
            cos_view=1.0,
        )
        ours = occluded(marker, pose, drones, 0.1)
        assert ours == _occluded_reference(marker, pose, drones)
        hits += ours
    assert 0 < hits < 400


def _facing_markers_reference(
    pose: CameraPose, camera: CameraModel, drones: list[DronePose], skip: int | None
) -> list[VisibleMarker]:
    """The facing test drone by drone, as it was written before it was batched."""
    corners_frd = drone_marker_corners_frd(0.12, 0.1)
    out = []
    for j, d in enumerate(drones):
        if d.marker_id == skip:
            continue
        r_ned_frd = d.attitude.r_ned_frd()
        normals_ned = NORMALS_FRD @ r_ned_frd.T
        centres_ned = d.pos_ned + 0.12 * normals_ned
        to_cam = pose.origin_ned - centres_ned
        cos_view = (normals_ned * to_cam).sum(axis=1) / np.linalg.norm(to_cam, axis=1)
        for k in np.flatnonzero(cos_view >= 0.05):
            c_cam = pose.to_cam(d.pos_ned + corners_frd[k] @ r_ned_frd.T)
            px, valid = camera.project(c_cam)
            if (valid & camera.contains(px, margin_px=1.0)).all():
                out.append(
                    VisibleMarker(
                        j, d.marker_id, int(k), c_cam, px,
                        pose.r_ned_cam.T @ r_ned_frd @ R_FRD_MK[k],
                        pose.to_cam(centres_ned[k]), float(cos_view[k]),
                    )
                )  # fmt: skip
    return out


def test_batched_facing_markers_match_the_drone_by_drone_test() -> None:
    rng = np.random.default_rng(5)
    found = 0
    for _ in range(60):
        drones = [
            DronePose(
                k + 1,
                rng.uniform(-4.0, 4.0, 3) * [1.0, 1.0, 0.2],
                Attitude(*rng.normal(0.0, 0.3, 2), rng.uniform(-math.pi, math.pi)),
            )
            for k in range(int(rng.integers(1, 12)))
        ]
        yaw = rng.uniform(-math.pi, math.pi)
        pose = CameraPose(Attitude(0.0, 0.0, yaw).r_ned_frd() @ _R_FRD_CAM, np.zeros(3))
        skip = int(rng.integers(0, 4))
        ours = facing_markers(pose, FISHEYE, drones, marker_size_m=0.1, body_radius_m=0.12,
                              skip_marker_id=skip)  # fmt: skip
        theirs = _facing_markers_reference(pose, FISHEYE, drones, skip)
        assert [(m.drone, m.face) for m in ours] == [(m.drone, m.face) for m in theirs]
        for a, b in zip(ours, theirs, strict=True):
            assert a.marker_id == b.marker_id
            for x, y in ((a.corners_cam, b.corners_cam), (a.corners_px, b.corners_px),
                         (a.r_cam_mk, b.r_cam_mk), (a.centre_cam, b.centre_cam)):  # fmt: skip
                np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
            assert a.cos_view == pytest.approx(b.cos_view, rel=1e-12)
        found += len(ours)
    assert found > 50  # the scenes do put markers in view


def _acceleration_reference(model: VehicleModel) -> np.ndarray:
    """The vehicle's acceleration command in arrays, as it was written before the float form."""
    s, p, sp = model.state, model.params, model.setpoint
    v_ref = np.where(np.isfinite(sp.vel_ned), sp.vel_ned, 0.0)
    pos_err = sp.pos_ned - s.pos_ned
    v_ref = np.where(np.isfinite(sp.pos_ned), v_ref + p.pos_gain * pos_err, sp.vel_ned)
    v_ref = v_ref.copy()
    h = math.hypot(v_ref[0], v_ref[1]) if np.isfinite(v_ref[:2]).all() else 0.0
    if h > p.max_speed_h_mps:
        v_ref[:2] *= p.max_speed_h_mps / h
    if np.isfinite(v_ref[2]):
        v_ref[2] = min(max(v_ref[2], -p.max_speed_up_mps), p.max_speed_down_mps)
    a_ff = np.where(np.isfinite(sp.acc_ned), sp.acc_ned, 0.0)
    acc = np.where(np.isfinite(v_ref), a_ff + (v_ref - s.vel_ned) / p.tau_s, a_ff)
    return np.asarray(_limit_acceleration(acc, p))


def test_vehicle_acceleration_command_in_floats_matches_the_array_form() -> None:
    rng = np.random.default_rng(17)
    model = VehicleModel(VehicleParams(max_speed_h_mps=3.0), start_ned=(0.0, 0.0, -2.0))
    model.set_armed(True)
    for _ in range(3000):
        masks = rng.uniform(size=(3, 3)) < 0.3
        masks[:, 1] = masks[:, 0]  # x and y are controlled in pairs
        pos, vel, acc = (np.where(m, np.nan, rng.normal(0.0, 4.0, 3)) for m in masks)
        if not (np.isfinite(pos) | np.isfinite(vel) | np.isfinite(acc)).all():
            vel = np.where(np.isfinite(pos) | np.isfinite(acc), vel, 0.0)
        model.command(TrajectorySetpoint(pos, vel, acc, 0.0))
        model.step(0.005)
        assert np.array_equal(model.acceleration_command(), _acceleration_reference(model))


def test_shortest_marker_side_in_floats_matches_the_array_form() -> None:
    rng = np.random.default_rng(23)
    for _ in range(2000):
        corners = rng.uniform(0.0, 800.0, (4, 2))
        corners[1] = corners[0] + rng.normal(0.0, rng.choice([1e-9, 1.0, 30.0]), 2)
        e = corners - corners[NEXT_CORNER]
        assert _shortest_side_sq(corners.tolist()) == float((e * e).sum(axis=1).min())


def test_setpoint_validity_on_floats_matches_the_array_form() -> None:
    rng = np.random.default_rng(29)
    for _ in range(3000):
        p, v, a = (np.where(rng.uniform(size=3) < 0.4, np.nan, 1.0) for _ in range(3))
        some = np.isfinite(p) | np.isfinite(v) | np.isfinite(a)
        expected = bool(
            some.all()
            and np.isfinite(p[0]) == np.isfinite(p[1])
            and np.isfinite(v[0]) == np.isfinite(v[1])
            and np.isfinite(a[0]) == np.isfinite(a[1])
        )
        assert TrajectorySetpoint(p, v, a).is_valid() == expected


def test_frame_crc_continues_from_the_constant_header_state() -> None:
    rng = np.random.default_rng(31)
    for n in range(40):
        rest = bytes(rng.integers(0, 256, n, dtype=np.uint8).tolist())
        assert crc16(rest, _HEADER_CRC) == crc16(HEADER + rest)


# -- the formation law and reference (swarmd.control) --


@dataclass(frozen=True)
class _LawCase:
    """One drone's inputs to the formation law (see :meth:`FormationController.command`)."""

    i: int
    pos: np.ndarray
    vel: np.ndarray
    ref: ReferenceSample
    rel: np.ndarray
    weights: np.ndarray
    stale: list[bool] | None
    ref_rel: ReferenceSample | None
    ref_own: ReferenceSample | None
    tau_s: float
    kf: float


def _shifted(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, dt: float) -> ReferenceSample:
    """The reference ``dt`` earlier (to first order)."""
    return ReferenceSample(1.0 - dt, Phase.HOLD, pos - dt * vel, vel - dt * acc, acc)


def _law_cases(seed: int, count: int) -> list[_LawCase]:
    """Random single-drone inputs to the formation law that drive every shaping step."""
    rng = np.random.default_rng(seed)
    cases = []
    for c in range(count):
        n = int(rng.integers(1, 9))
        i = int(rng.integers(0, n))
        ref_pos = rng.uniform(-3.0, 3.0, (n, 3)) * [1.0, 1.0, 0.3] + [0.0, 0.0, -1.5]
        ref_vel = rng.normal(0.0, 1.0, (n, 3))
        ref_acc = rng.normal(0.0, 3.0, (n, 3))  # above max_accel_mps2 at times
        kind = c % 8
        if kind == 0:  # zero reference velocity / acceleration, coinciding reference slots
            ref_vel[:] = 0.0
            ref_acc[:] = 0.0
            ref_pos[:] = ref_pos[0]
        scale = float(rng.choice([0.01, 0.3, 2.0]))
        true_pos = ref_pos + rng.normal(0.0, scale, (n, 3))
        if kind == 1 and n > 1:  # a neighbour inside the minimum separation
            true_pos[(i + 1) % n] = true_pos[i] + rng.normal(0.0, 0.2, 3)
        if kind == 3:  # near or beyond a wall of the (-4, 4) x (-4, 4) x (-3, 0.5) box
            axis = int(rng.integers(0, 3))
            true_pos[i, axis] = (
                rng.choice([-1.0, 1.0]) * rng.uniform(3.4, 4.6)
                if axis < 2
                else rng.uniform(-3.4, 0.9)
            )
        rel = true_pos - true_pos[i] + rng.normal(0.0, 0.03, (n, 3))
        rel[i] = 0.0
        if kind in (0, 2) and n > 1:  # coincident estimate (kind 0: on a coinciding slot too)
            rel[(i + 1) % n] = 0.0
        unknown = rng.uniform(size=n) < 0.2
        unknown[i] = False
        rel[unknown] = np.nan
        if kind == 4:
            rel[rng.uniform(size=n) < 0.5] = 0.0  # zero rows: estimates on top of the drone
        targets = tuple(int((k + 1 + rng.integers(0, max(n - 1, 1))) % n) for k in range(n))
        if n == 1 or kind == 6:
            weights = np.zeros((n, n))
        elif kind == 5:
            weights = observation_weights(n, None, "all")
        else:
            weights = observation_weights(n, targets, "gap")
        stale = (rng.uniform(size=n) < 0.25).tolist()
        cases.append(
            _LawCase(
                i=i,
                pos=true_pos[i] + rng.normal(0.0, 0.02, 3),
                vel=rng.normal(0.0, float(rng.choice([0.0, 0.5, 2.5])), 3),
                ref=_shifted(ref_pos, ref_vel, ref_acc, 0.0),
                rel=rel,
                weights=weights,
                stale=stale if rng.uniform() < 0.7 else None,
                ref_rel=_shifted(ref_pos, ref_vel, ref_acc, 0.04) if rng.uniform() < 0.7 else None,
                ref_own=_shifted(ref_pos, ref_vel, ref_acc, 0.02) if rng.uniform() < 0.7 else None,
                tau_s=float(rng.choice([0.15, 0.5])),
                kf=float(rng.choice([0.0, 0.8, 2.0])),
            )
        )
    return cases


def _rows_norm(v: np.ndarray, axis: int = -1, keepdims: bool = False) -> np.ndarray:
    return np.sqrt((v * v).sum(axis=axis, keepdims=keepdims))


def _clip_rows(v: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    norm = _rows_norm(v, keepdims=True)
    over = norm > limit
    return v * np.where(over, limit / np.maximum(norm, 1e-300), 1.0), over[..., 0]


def _law_reference(ctrl: FormationController, case: _LawCase) -> dict[str, object]:
    """The formation law for ``case``'s drone written with numpy arrays throughout: the module
    docstring of :mod:`swarmd.control.law` step by step (a swarm-wide array form, ``M = 1``)."""
    c, s = ctrl.control, ctrl.safety
    ref, idx, n = case.ref, np.array([case.i]), case.ref.pos_ned.shape[0]
    pos, vel = case.pos.reshape(1, 3), case.vel.reshape(1, 3)
    rel = case.rel[None]
    ref_pos, ref_vel, ref_acc = ref.pos_ned[idx], ref.vel_ned[idx], ref.acc_ned[idx]
    if case.ref_own is not None:
        pos = pos + (ref_pos - case.ref_own.pos_ned[idx])
        vel = vel + (ref_vel - case.ref_own.vel_ned[idx])
    desired = ref.pos_ned[None, :, :] - ref_pos[:, None, :]
    if case.ref_rel is not None:
        rel = rel + (desired - (case.ref_rel.pos_ned[None] - case.ref_rel.pos_ned[idx][:, None]))
    known = np.isfinite(rel).all(axis=2)
    use = known.copy()
    if case.stale is not None:
        use &= ~np.asarray(case.stale, dtype=bool).reshape(1, n)
    w = np.where(use, case.weights[idx], 0.0)
    diff = np.where(use[..., None], rel - desired, 0.0)
    u = (
        ref_acc
        + c.kp * (ref_pos - pos)
        + c.kv * (ref_vel - vel)
        + c.kf * (w[..., None] * diff).sum(1)
    )
    a_ff, _ = _clip_rows(ref_acc.copy(), s.max_accel_mps2)
    v_sp = vel + (u - a_ff) / c.kv

    # 1. separation keeping
    d_min, a_b, tau = s.min_separation_m, c.brake_fraction * s.max_accel_mps2, c.vehicle_tau_s
    dist = np.where(known, _rows_norm(np.where(known[..., None], rel, 0.0), axis=2), np.inf)
    dist[0, case.i] = np.inf
    close = np.isfinite(dist)
    toward = (
        np.where(close[..., None], rel, 0.0)
        / np.maximum(np.where(close, dist, 1.0), 1e-12)[..., None]
    )
    cap = a_b * (np.sqrt(tau**2 + 2.0 * (0.5 * np.clip(dist - d_min, 0.0, None)) / a_b) - tau)
    n_ref = desired / np.maximum(_rows_norm(desired, axis=2), 1e-9)[..., None]
    d_vel_ref = ref_vel[:, None, :] - ref.vel_ned[None, :, :]
    agree = np.clip((np.einsum("mjk,mjk->mj", n_ref, toward) - 0.8) / 0.15, 0.0, 1.0)
    planned = agree * np.einsum("mjk,mjk->mj", d_vel_ref, n_ref) + (1.0 - agree) * np.einsum(
        "mjk,mjk->mj", d_vel_ref, toward
    )
    closing = np.einsum("mk,mjk->mj", v_sp - ref_vel, toward) + planned
    approach = np.einsum("mk,mjk->mj", vel - ref_vel, toward) + planned
    touched = close & ((closing > cap) | (approach > cap) | (dist < d_min))
    for _, j in zip(*np.nonzero(touched), strict=True):
        d, n_ij = float(dist[0, j]), toward[0, j]
        if d < 1e-6:  # coincident estimate: along the desired offset
            off = ref.pos_ned[j] - ref.pos_ned[case.i]
            nrm = float(np.linalg.norm(off))
            n_ij = off / nrm if nrm > 1e-9 else np.array([1.0 if j > case.i else -1.0, 0, 0])
        excess = float((v_sp[0] - ref_vel[0]) @ n_ij) + float(planned[0, j]) - float(cap[0, j])
        if excess > 0.0:
            v_sp[0] -= excess * n_ij
        if approach[0, j] > cap[0, j]:
            excess = float((v_sp[0] - vel[0]) @ n_ij) + a_b * tau
            if excess > 0.0:
                v_sp[0] -= excess * n_ij
        if d < d_min:
            v_sp[0] -= c.separation_gain * (d_min - d) * n_ij

    # 2. speed limit
    v_sp, spd_lim = _clip_rows(v_sp, s.max_speed_mps)

    # 3. acceleration limit: the largest scale in [0, 1] with |a_ff + scale du| <= a_max
    k_lim, a_max = 1.0 / tau, s.max_accel_mps2
    du = k_lim * (v_sp - vel)
    aa, ad, dd = (a_ff * a_ff).sum(1), (a_ff * du).sum(1), (du * du).sum(1)
    root = (-ad + np.sqrt(np.maximum(ad**2 - dd * (aa - a_max**2), 0.0))) / np.maximum(dd, 1e-300)
    scale = np.where(((a_ff + du) ** 2).sum(1) <= a_max**2, 1.0, np.clip(root, 0.0, 1.0))
    v_sp = vel + scale[:, None] * (v_sp - vel)

    # 4. geofence
    lo, hi = np.asarray(s.geofence.min_ned), np.asarray(s.geofence.max_ned)
    margin, v_max = s.geofence_margin_m, s.max_speed_mps
    fence = np.zeros(1, dtype=bool)
    speed = np.maximum(_rows_norm(v_sp), _rows_norm(vel))
    if not (
        np.minimum(hi - pos, pos - lo).min(axis=1) - margin > speed**2 / (2.0 * a_b) + 1e-9
    ).all():
        for sign, wall in ((1.0, hi - pos), (-1.0, pos - lo)):
            v_out, a_out, v_meas = sign * v_sp, sign * a_ff, sign * vel
            room = 2.0 * a_b * np.clip(wall - margin, 0.0, None)
            cap_w = np.where(
                wall < 0.0, np.maximum(c.geofence_return_gain * wall, -v_max), np.sqrt(room)
            )
            braking = (wall >= 0.0) & (v_meas > 0.0) & (v_meas**2 >= room)
            no_push = (wall - margin <= 0.0) | braking
            a_out = np.where(no_push, np.minimum(a_out, 0.0), a_out)
            a_out = np.where(braking, np.minimum(a_out, -a_b), a_out)
            fence |= ((v_out > cap_w) | braking | (no_push & (sign * a_ff > 0.0))).any(axis=1)
            v_sp = sign * np.minimum(v_out, cap_w)
            a_ff = sign * a_out
    v_fenced, _ = _clip_rows(v_sp, v_max)
    v_sp = np.where(fence[:, None], v_fenced, v_sp)
    a_ff, _ = _clip_rows(a_ff, a_max)
    return {
        "vel_ned": v_sp[0],
        "acc_ned": a_ff[0],
        "u_ned": u[0],
        "u_cmd_ned": (a_ff + k_lim * (v_sp - vel))[0],
        "accel_limited": bool(scale[0] < 1.0),
        "speed_limited": bool(spd_lim[0]),
        "separation_active": bool(touched.any()),
        "geofence_active": bool(fence[0]),
        "neighbours_used": int(np.count_nonzero(w > 0.0)),
        "yaw_rad": ctrl.yaw_rad,
    }


def test_law_on_floats_matches_the_array_formulation() -> None:
    """``command`` (Python floats) against :func:`_law_reference` (numpy arrays)."""
    safety = SafetyConfig(
        max_speed_mps=2.5,
        max_accel_mps2=5.0,
        min_separation_m=0.5,
        geofence=GeofenceConfig(min_ned=(-4.0, -4.0, -3.0), max_ned=(4.0, 4.0, 0.5)),
    )
    flags = ("accel_limited", "speed_limited", "separation_active", "geofence_active")
    seen = dict.fromkeys(flags, 0)
    cases = _law_cases(37, 1500)
    for case in cases:
        ctrl = FormationController(ControlConfig(kf=case.kf, vehicle_tau_s=case.tau_s), safety)
        one = ctrl.command(
            case.i,
            case.pos,
            case.vel,
            case.ref,
            case.rel,
            case.weights,
            stale=case.stale,
            ref_rel=case.ref_rel,
            ref_own=case.ref_own,
        )
        batch = _law_reference(ctrl, case)
        for field in ("vel_ned", "acc_ned", "u_ned", "u_cmd_ned"):
            np.testing.assert_allclose(
                getattr(one, field), batch[field], rtol=0.0, atol=1e-12, err_msg=field
            )
        for field in (*flags, "neighbours_used", "yaw_rad"):
            assert getattr(one, field) == batch[field], field
        for field in flags:
            seen[field] += getattr(one, field)
    # every shaping step was exercised, and left alone often enough
    assert all(50 < k < len(cases) - 50 for k in seen.values()), seen


def test_reference_queries_match_the_array_formulation() -> None:
    """``FormationReference.at`` against the reference written with numpy arrays throughout."""
    for x in np.linspace(-0.5, 1.5, 401).tolist():
        assert _sigma_f(x) == float(smoothstep5(x))
        assert _sigma_d1_f(x) == float(_sigma_d1(x))
        assert _sigma_d2_f(x) == float(_sigma_d2(x))

    def expected(ref: FormationReference, t: float) -> tuple[np.ndarray, ...]:
        n = ref.n
        if t < ref._t_assemble:
            if t <= 0.0:
                return ref.starts_ned, np.zeros((n, 3)), np.zeros((n, 3))
            x = t / ref._t_assemble
            legs = ref.goals_ned - ref.starts_ned
            return (
                ref.starts_ned + float(smoothstep5(x)) * legs,
                float(_sigma_d1(x)) / ref._t_assemble * legs,
                float(_sigma_d2(x)) / ref._t_assemble**2 * legs,
            )
        dist, speed, tang = ref._profile.at(t - ref._t_motion)
        f = ref.formation
        if f.shape == "circle":
            th = ref._slot_angle_rad + ref._dir * dist / f.size_m
            c, s = np.cos(th), np.sin(th)
            e_r = np.stack([c, s, np.zeros(n)], axis=1)
            e_th = ref._dir * np.stack([-s, c, np.zeros(n)], axis=1)
            return (
                ref.center_ned + f.size_m * e_r,
                speed * e_th,
                tang * e_th - (speed**2 / f.size_m) * e_r,
            )
        h = math.radians(f.heading_deg)
        u = np.array([math.cos(h), math.sin(h), 0.0])
        return ref.goals_ned + dist * u, np.tile(speed * u, (n, 1)), np.tile(tang * u, (n, 1))

    rng = np.random.default_rng(41)
    for shape, direction, n in (("circle", "cw", 4), ("circle", "ccw", 7), ("line", "cw", 5)):
        f = FormationConfig(
            shape=shape,
            circle_direction=direction,
            speed_mps=1.5,
            hold_s=3.0,
            path_length_m=4.0,
            heading_deg=30.0,
        )
        ref = FormationReference(f, rng.uniform(-2.0, 2.0, (n, 3)) * [1.0, 1.0, 0.0] - [0, 0, 1])
        for t in [-1.0, 0.0, *rng.uniform(0.0, ref.t_end_s + 1.0, 300).tolist()]:
            got = ref.at(t)
            for ours, theirs in zip(
                (got.pos_ned, got.vel_ned, got.acc_ned), expected(ref, t), strict=True
            ):
                assert ours.shape == (n, 3)
                np.testing.assert_allclose(ours, theirs, rtol=0.0, atol=1e-12)


# -- the estimator's per-frame code (swarmd.estimation, swarmd.daemon.estimator_task) --


def _edge_vectors(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Random 3-vectors at every scale, with NaN, +-inf, zeros and overflowing squares."""
    special = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e200, -1e-300, 5e-324]
    out = []
    for _ in range(count):
        v = rng.normal(0.0, 1.0, 3) * 10.0 ** rng.uniform(-4.0, 4.0)
        if rng.random() < 0.3:
            v[rng.integers(0, 3)] = special[rng.integers(0, len(special))]
        out.append(v)
    return out


def test_estimator_input_vector_checks_follow_the_array_reductions() -> None:
    """Finiteness by ``math.isfinite`` on the floats == ``np.isfinite(v).all()``; ``|v|`` by
    ``sqrt(v.dot(v))`` == ``np.linalg.norm(v)`` (bit for bit), so every gate decides alike."""
    cfg = EstimatorConfig()
    checker = InputChecker(0, 3, cfg)
    rng = np.random.default_rng(61)
    vectors = _edge_vectors(rng, 3000)
    # on the detection and VIO limits, and one ulp either side
    for limit in (cfg.min_detection_m, cfg.max_detection_m, cfg.max_vio_speed_mps):
        for value in (np.nextafter(limit, 0.0), limit, np.nextafter(limit, math.inf)):
            vectors += [np.array([value, 0.0, 0.0]), np.array([0.0, -value, 0.0])]
    for v in vectors:
        finite = bool(np.isfinite(v).all())
        assert (checker._vec(v, "x", None) is not None) == finite
        if not finite:
            continue
        with np.errstate(over="ignore"):  # squares beyond the float range: |v| = inf
            _vector_gates_agree(checker, cfg, v)


def _vector_gates_agree(checker: InputChecker, cfg: EstimatorConfig, v: np.ndarray) -> None:
    """The VIO and detection gates of ``checker`` on ``v`` decide with ``np.linalg.norm``."""
    norm = float(np.linalg.norm(v))
    assert math.sqrt(v.dot(v)) == norm == math.sqrt(float(v @ v))
    pos, vel = checker._pos_vel((v, v), "peer_vio", 1)
    assert (pos is not None) == (norm <= cfg.max_vio_position_m)
    assert (vel is not None) == (norm <= cfg.max_vio_speed_mps)
    det = checker._detection(v, 1, {}, {}, 0.0, "detection")
    if cfg.min_detection_m <= norm <= cfg.max_detection_m:
        assert det is not None and det[0] is v
        assert det[1] == max(cfg.detection_sigma_min_m, cfg.detection_sigma_rel * norm)
    else:
        assert det is None


def _estimator_state(est: RelativeEstimator) -> dict[str, np.ndarray]:
    """The per-neighbour state an update carries to the next frame, as arrays."""
    return {
        "path": np.array(est._path_m),
        "peer_vel": np.array(est._peer_vel),
        "peer_vel_t": np.array(est._peer_vel_t),
        "prev_rel": np.array(est._prev_rel_vel),
        "vio_offset": np.array(est._vio_offset),
        "at_anchor": np.array(est._path_at_anchor_m),
        "pending": np.array(est._anchor_pending),
        "last_meas_t": np.array(est._last_meas_t),
    }


def _reference_update(
    est: RelativeEstimator, inp: EstimatorInput
) -> tuple[np.ndarray, np.ndarray, list[frozenset[str]], dict[str, np.ndarray]]:
    """One eq. J frame assembled with array expressions (the formulation the estimator's float
    code replaced), on ``est``'s state (a copy: its range filters are pushed). Every row must
    already be initialised. Returns x, cov, the block sets and the state after the frame."""
    frame = est._checker.check(inp)
    assert frame is not None and est._t_prev is not None and frame.t >= est._t_prev
    cfg, i = est.config, est.self_index
    dt = frame.t - est._t_prev
    x_prev = est._x.copy()
    state = _estimator_state(est)
    path, peer_vel, peer_vel_t = state["path"], state["peer_vel"], state["peer_vel_t"]
    prev_rel, vio_offset, at_anchor = state["prev_rel"], state["vio_offset"], state["at_anchor"]
    pending = state["pending"]
    own_vel = frame.own_vel
    if own_vel is not None:
        path[i] += float(np.linalg.norm(own_vel)) * dt
    rows, offsets, inv_vars, ranges, range_ivs = [], [], [], [], []
    blocks = [frozenset[str]()] * est.n_drones
    for j in est._neighbours:
        assert np.isfinite(x_prev[j]).all()
        vio_age = frame.peer_vio_age.get(j, 0.0)  # the report age of j's VIO (0: fresh)
        if j in frame.peer_vel:
            peer_vel[j], peer_vel_t[j] = frame.peer_vel[j], frame.t - vio_age
        rel_vel = None
        if frame.t - peer_vel_t[j] <= cfg.peer_velocity_hold_s:
            path[j] += float(np.linalg.norm(peer_vel[j])) * dt
            rel_vel = peer_vel[j] - own_vel if own_vel is not None else None
        prev = prev_rel[j].copy()
        prev_rel[j] = rel_vel if rel_vel is not None else np.nan
        offset, iv, names = np.zeros((4, 3)), np.zeros(4), set()
        rng_m = rng_iv = 0.0
        for slot, name, source, sign in (
            (0, "detection", frame.detections, 1.0),
            (1, "peer_detection", frame.peer_detections, -1.0),
        ):
            if cfg.use_vision and j in source:
                p, sigma, age = source[j]
                offset[slot] = p if rel_vel is None or age == 0.0 else p + sign * rel_vel * age
                iv[slot] = 1.0 / (sigma * sigma)
                names.add(name)
        if cfg.use_uwb and j in frame.ranges:
            out = est._filters[j].push(frame.t, frame.ranges[j])
            if out.filtered_m is not None:
                rng_m, rng_iv = out.filtered_m, 1.0 / cfg.uwb_sigma_m**2
                names.add("range")
        if rel_vel is None:
            target = x_prev[j].copy()
            s_prior = max(cfg.hold_sigma_mps * dt, cfg.prior_sigma_min_m)
        else:
            mean_vel = 0.5 * (rel_vel + prev) if np.isfinite(prev[0]) else rel_vel
            target = x_prev[j] + mean_vel * dt
            s_prior = max(cfg.prior_sigma_mps * dt, cfg.prior_sigma_min_m)
        offset[3], iv[3] = target, 1.0 / (s_prior * s_prior)
        names.add("prior")
        extrapolation_m = 0.5 * cfg.peer_accel_max_mps2 * vio_age * vio_age  # its error bound
        if frame.own_pos is not None and j in frame.peer_pos:
            vio_rel = frame.peer_pos[j] - frame.own_pos
            if pending[j]:
                if extrapolation_m <= cfg.vio_sigma_m:
                    vio_offset[j], pending[j], at_anchor[j] = (
                        target - vio_rel,
                        False,
                        (path[i], path[j]),
                    )
            elif np.isfinite(vio_offset[j, 0]):
                drift = (path[i] - at_anchor[j, 0]) + (path[j] - at_anchor[j, 1])
                s_vio = math.hypot(cfg.vio_sigma_m, cfg.vio_drift_rel * drift)
                if frame.own_vio_degraded:
                    s_vio *= cfg.vio_degraded_sigma_scale
                if vio_age != 0.0:
                    s_vio = math.hypot(s_vio, extrapolation_m)
                offset[2], iv[2] = vio_rel + vio_offset[j], 1.0 / (s_vio * s_vio)
                names.add("vio")
        rows.append(j)
        offsets.append(offset)
        inv_vars.append(iv)
        ranges.append(rng_m)
        range_ivs.append(rng_iv)
        blocks[j] = frozenset(names)
        if names & {"detection", "peer_detection", "range"}:
            state["last_meas_t"][j] = frame.t
        elif "vio" in names:  # measured at its report time
            state["last_meas_t"][j] = max(state["last_meas_t"][j], frame.t - vio_age)
    stack = BlockStack(
        lin_sign=np.array([-1.0, 1.0, -1.0, -1.0]),
        lin_offset=np.array(offsets),
        lin_inv_var=np.array(inv_vars),
        lin_robust=np.array([True, True, False, False]),
        range_m=np.array(ranges)[:, None],
        range_inv_var=np.array(range_ivs)[:, None],
    )
    sol = est_solve(
        x_prev[rows],
        stack,
        huber_k=cfg.huber_k,
        max_iterations=cfg.max_iterations,
        tolerance_m=cfg.tolerance_m,
    )
    x, cov = x_prev.copy(), est._cov.copy()
    x[rows], cov[rows] = sol.x, sol.cov
    return x, cov, blocks, state


@pytest.mark.parametrize("use_uwb", [True, False])
def test_estimator_update_matches_the_array_formulation(use_uwb: bool) -> None:
    """The float-per-component frame assembly == the array expressions, bit for bit, through
    late detections, held and missing velocities, dropped VIO and VIO re-anchoring, aged
    (extrapolated) peer VIO, own VIO LOST or DEGRADED."""
    sc = CircleScenario(
        n_drones=5,
        radius_m=1.2,
        camera="omni",
        camera_latency_s=0.04,
        radio_latency_s=0.04,
        detection_prob=0.7,
        uwb_outlier_prob=0.1,
        flight_s=4.0,
        seed=9,
    )
    flight = circle_flight(sc)
    inputs = flight.inputs[2]
    est = RelativeEstimator(2, 5, EstimatorConfig(use_uwb=use_uwb))
    est.initialize(inputs[: flight.n_static])
    rng = np.random.default_rng(3)
    anchored = aged_vio = 0
    for k, inp in enumerate(inputs[flight.n_static :]):
        peer_vio = dict(inp.peer_vio)
        own_vio = inp.own_vio
        if rng.random() < 0.2:  # a neighbour's VIO missing (its velocity held, then lost)
            peer_vio.pop(int(rng.choice([0, 1, 3, 4])), None)
        if 40 <= k < 60:  # one neighbour silent for longer than the velocity hold
            peer_vio.pop(4, None)
        if rng.random() < 0.05:  # own velocity rejected (non-finite)
            own_vio = (own_vio[0], np.array([math.nan, 0.0, 0.0]))
        if rng.random() < 0.05:  # own VIO position rejected
            own_vio = (np.array([math.inf, 0.0, 0.0]), own_vio[1])
        # report times: fresh, radio-late, long extrapolated (past the velocity hold), absent
        ages = [0.0, 0.03, 0.12, 0.2, 0.4, 1.3]
        vio_times = {j: inp.t - float(rng.choice(ages)) for j in peer_vio if rng.random() < 0.8}
        status = VioStatus.OK
        if 150 <= k < 170:
            status = VioStatus.DEGRADED
        elif rng.random() < 0.03:
            status = VioStatus.LOST
        inp = _replace(
            inp,
            peer_vio=peer_vio,
            own_vio=own_vio,
            peer_vio_times=vio_times,
            own_vio_status=status,
        )
        if k in (30, 90):
            est.reset_vio_offset(int(rng.choice([0, 1, 3, 4])))
        if k == 120:
            est.reset_vio_offset(2)  # own VIO reset: every neighbour re-anchors
        x_ref, cov_ref, blocks_ref, state_ref = _reference_update(copy.deepcopy(est), inp)
        x = est.update(inp)
        np.testing.assert_array_equal(x, x_ref)
        np.testing.assert_array_equal(est._cov, cov_ref)
        assert [est.quality(j).blocks_used for j in est._neighbours] == [
            blocks_ref[j] for j in est._neighbours
        ]
        for key, value in _estimator_state(est).items():
            np.testing.assert_array_equal(value, state_ref[key], err_msg=key)
        anchored += sum(est.quality(j).vio_anchored for j in est._neighbours)
        aged_vio += sum(
            "vio" in blocks_ref[j] and inp.t - vio_times.get(j, inp.t) > 0.25
            for j in est._neighbours
        )
    assert anchored > 0 and aged_vio > 0


def _grid_position_reference(times: list[float], t_s: float) -> float | None:
    n = len(times)
    t0 = times[0]
    dt = (times[-1] - t0) / (n - 1)
    if dt <= 0.0:
        return None
    tol = 1e-3 * dt
    for k in range(1, n - 1):
        if abs(times[k] - (t0 + k * dt)) > tol:
            return None
    return (t_s - t0) / dt


def _polyfit_reference(times: np.ndarray, values: np.ndarray, t_eval: float, order: int) -> float:
    """The array form of :func:`polyfit_value_at` (closed form for order 1, else the solve)."""
    order = min(order, len(times) - 1)
    span = float(times[-1] - times[0]) or 1.0
    if order == 1:
        s0 = s1 = s2 = b0 = b1 = 0.0
        for t, v in zip(times.tolist(), values.tolist(), strict=True):
            u = (t - t_eval) / span
            s0, s1, s2, b0, b1 = s0 + 1.0, s1 + u, s2 + u * u, b0 + v, b1 + u * v
        if s0 * s2 - s1 * s1 > 0.0:
            return (s2 * b0 - s1 * b1) / (s0 * s2 - s1 * s1)
    vander = np.vander((times - t_eval) / span, order + 1, increasing=True)
    return float(np.linalg.solve(vander.T @ vander, vander.T @ values)[0])


def test_range_filter_float_paths_match_numpy() -> None:
    """Horner on floats == ``polyval``; ``.dot`` == ``@``; the grid test without ``abs``; the
    list form of the polynomial fit == the array one."""
    rng = np.random.default_rng(17)
    for order in range(5):
        for _ in range(200):
            coef = rng.normal(0.0, 10.0, order + 1)
            u = float(rng.normal(0.0, 10.0))
            assert est_rf._polyval(u, coef.tolist()) == np.polynomial.polynomial.polyval(u, coef)
        for n in range(order + 1, order + 12):
            mat = est_rf._grid_fit_matrix(n, order)
            values = rng.normal(3.0, 1.0, n)
            assert np.array_equal(mat.dot(values), mat @ values)
            if n >= order + 2:
                c = est_rf._endpoint_coeffs(n, order)
                assert float(c.dot(values)) == float(c @ values)
    for _ in range(2000):
        n = int(rng.integers(2, 14))
        times = np.cumsum(rng.choice([0.02, 0.02, 0.0200001, 0.021, 0.04, 0.0, -0.01], n)).tolist()
        if rng.random() < 0.05:
            times[int(rng.integers(0, n))] = math.nan
        t_s = times[-1] + 0.02
        grid = est_rf._regular_grid(times)
        expected = _grid_position_reference(times, t_s)
        assert (grid is None) == (expected is None)
        if grid is not None:
            u = (t_s - grid[0]) / grid[1]
            assert expected is not None
            assert u == expected or (math.isnan(u) and math.isnan(expected))
        values = rng.normal(2.0, 0.1, n)
        if bool((np.diff(times) > 0.0).all()):  # increasing (and finite)
            for order in range(4):
                expected_value = _polyfit_reference(np.array(times), values, t_s, order)
                got = est_rf._polyfit_value_at(times, values.tolist(), t_s, order)
                assert (
                    got
                    == expected_value
                    == est_rf.polyfit_value_at(np.array(times), values, t_s, order)
                )


def test_range_filter_window_grid_cache_changes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """The grid test of a window is cached until the window changes: the outputs equal those
    of a filter that tests every time, through gaps, outliers, reacquisitions and bad samples."""
    rng = np.random.default_rng(23)
    sequences = []
    for kind in range(5):
        t, d, seq = 0.0, 2.0, []
        for k in range(800):
            t += 0.02 if kind == 0 else float(rng.choice([0.02, 0.02, 0.04, 0.021, 0.0199]))
            d += 0.01 * math.sin(0.02 * k)
            v = d + float(rng.normal(0.0, 0.05))
            if kind >= 1 and rng.random() < 0.1:
                v += float(rng.uniform(0.3, 3.0))  # NLOS
            if kind >= 2 and rng.random() < 0.02:
                t += 0.7  # a gap: restart
            if kind >= 3 and rng.random() < 0.04:
                v = float(rng.choice([math.nan, math.inf, -1.0, 50.0]))
            if kind >= 3 and rng.random() < 0.03:
                seq.append((t - 0.05, v))  # not monotonic
            if kind == 4 and k % 200 == 100:
                d += 2.0  # a real jump: reacquire
            seq.append((t, v))
        sequences.append(seq)
    configs = [
        RangeFilterConfig(),
        RangeFilterConfig(window=7, polyorder=2),
        RangeFilterConfig(window=5, polyorder=0),
    ]

    def run() -> list[list[tuple[float | None, bool]]]:
        out = []
        for cfg in configs:
            for seq in sequences:
                f = est_rf.RangeFilter(cfg)
                out.append([(o.filtered_m, o.outlier) for o in (f.push(a, b) for a, b in seq)])
        return out

    cached = run()
    uncached_grid = est_rf.RangeFilter._window_grid

    def always_test(self: est_rf.RangeFilter, times: list[float]) -> tuple[float, float] | None:
        self._grid_known = False
        return uncached_grid(self, times)

    monkeypatch.setattr(est_rf.RangeFilter, "_window_grid", always_test)
    assert cached == run()
    assert any(v is not None for seq in cached for v, _ in seq)


def test_solve_row_check_follows_the_array_reduction() -> None:
    """``solve`` rejects a stack exactly when ``(lin_inv_var.sum(axis=1) > 0).all()`` fails."""
    rng = np.random.default_rng(5)
    sign = np.array([-1.0, 1.0])
    for _ in range(300):
        m = int(rng.integers(0, 4))
        inv_var = rng.choice([0.0, 0.0, 1.0, 25.0, -0.5, -30.0, math.nan], (m, 2))
        stack = BlockStack(
            lin_sign=sign,
            lin_offset=rng.normal(size=(m, 2, 3)),
            lin_inv_var=inv_var,
            lin_robust=np.array([False, False]),  # H = sum(inv_var) I: solvable when positive
            range_m=np.ones((m, 1)),
            range_inv_var=np.zeros((m, 1)),
        )
        ok = bool((inv_var.sum(axis=1) > 0.0).all())
        try:
            est_solve(np.zeros((m, 3)), stack, huber_k=1.5, max_iterations=3, tolerance_m=1e-6)
        except ValueError:
            assert not ok
        else:
            assert ok


class _FixedEstimate:
    """Stands in for the task's estimator: a given estimate, always initialised."""

    initialized = True

    def __init__(self, x: np.ndarray) -> None:
        self.x = x

    def estimate(self) -> np.ndarray:
        return self.x.copy()


def test_frame_consensus_and_innovation_match_the_array_formulation() -> None:
    """The task's consensus step and UWB innovation check in floats == their array forms."""
    cfg = load_config(REPO / "configs" / "circle4.toml")
    est_cfg = cfg.estimator
    assert est_cfg.frame_consensus_tau_s > 0.0 and est_cfg.use_uwb
    rng = np.random.default_rng(31)
    n, i, peers = 4, 2, (0, 1, 3)
    gate = max(0.5, 5.0 * est_cfg.uwb_sigma_m)
    for case in range(300):
        state = DroneState(self_index=i, n_drones=n)
        task = EstimatorTask(cfg, state, asyncio.Queue())
        now, dt = 10.0 + case, 0.02
        x = rng.normal(0.0, 2.0, (n, 3))
        x[i] = 0.0
        if rng.random() < 0.3:
            x[int(rng.choice(peers)), int(rng.integers(0, 3))] = math.nan
        task.estimator = _FixedEstimate(x)  # type: ignore[assignment]
        base, corr = rng.normal(0.0, 1.0, 3), rng.normal(0.0, 0.05, 3)
        task._frame_base, task._frame_corr = base, corr
        offsets, vio, filtered = {}, {}, {}
        for j in peers:
            offsets[j] = rng.normal(0.0, 1.0, 3) if rng.random() < 0.9 else None
            vio[j] = rng.normal(0.0, 10.0 ** rng.uniform(-3.0, 1.0), 3)  # around the rate limit
            rep = PeerReport(
                now, "radio", j, case, vio[j], np.zeros(3), 0.0, frame_offset_ned=offsets[j]
            )
            state.peers[j].publish(rep, now)
            task._vision_t[j] = now - float(rng.choice([0.1, 2.0]))
            task._peer_reset_t[j] = now - float(rng.choice([0.5, 5.0]))
            filtered[j] = float(np.linalg.norm(x[j])) + float(rng.choice([0.0, 0.3, 2.0]))
            state.ranges[j].publish(RangeSample(now, "uwb", j, filtered[j], filtered[j]), now)
        own_vio = rng.normal(0.0, 1.0, 3)
        inp = EstimatorInput(
            t=now,
            own_vio=(own_vio, np.zeros(3)),
            peer_vio={j: (vio[j], np.zeros(3)) for j in peers},
        )
        blocks = tuple(frozenset(rng.choice(["detection", "range"], 1).tolist()) for _ in range(n))

        # the array formulation
        seen = {j: now if "detection" in blocks[j] else task._vision_t[j] for j in peers}
        anchor = offsets[0] is None and offsets[1] is None  # no lower drone with a frame
        own = own_vio + base + corr
        errors = [
            vio[j] + offset_j - own - x[j]
            for j in peers
            if (offset_j := offsets[j]) is not None
            and now - seen[j] <= 1.0
            and now - task._peer_reset_t[j] > 1.0
            and np.isfinite(x[j]).all()
        ]
        expected = corr.copy()
        if errors and not anchor:
            step = np.sum(errors, axis=0) * (
                dt / ((len(errors) + 1) * est_cfg.frame_consensus_tau_s)
            )
            limit = est_cfg.frame_consensus_max_mps * dt
            norm = float(np.linalg.norm(step))
            if norm > limit:
                step *= limit / norm
            expected = expected + step
        known = [j for j in peers if np.isfinite(x[j]).all()]
        bad = [j for j in known if abs(float(np.linalg.norm(x[j])) - filtered[j]) > gate]

        task._frame_consensus(inp, dt, blocks)
        assert np.array_equal(task._frame_corr, expected)
        published = state.frame.value()
        assert (published is not None) == bool(errors and not anchor)
        if published is not None:
            assert np.array_equal(published.offset_ned, base + expected)
        task._check_innovation(now, x)
        assert (task._inconsistent_since is not None) == (bool(known) and bad == known)


def test_consensus_sum_in_order_is_numpys_sum_over_rows() -> None:
    """``np.sum(rows, axis=0)`` adds the rows in order (no pairwise blocks across rows)."""
    rng = np.random.default_rng(2)
    for m in range(1, 65):
        rows = rng.normal(0.0, 1.0, (m, 3)) * 10.0 ** rng.uniform(-3.0, 3.0, (m, 1))
        total = rows[0].tolist()
        for r in rows[1:].tolist():
            total = [a + b for a, b in zip(total, r, strict=True)]
        assert np.sum(list(rows), axis=0).tolist() == total


# -- servo bus and VIO path shortcuts -------------------------------------------------------------


def test_rotations_from_one_flat_tuple_match_the_nested_definitions() -> None:
    rng = np.random.default_rng(41)
    angles = [*rng.uniform(-7.0, 7.0, 300).tolist(), 0.0, -0.0, math.pi, math.nan]
    for a in angles:
        c, s = math.cos(a), math.sin(a)
        for ours, nested in (
            (rot_x(a), [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]),
            (rot_y(a), [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]),
            (rot_z(a), [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
        ):
            assert ours.shape == (3, 3) and ours.dtype == np.float64 and ours.flags.writeable
            assert np.array_equal(ours, np.array(nested), equal_nan=True)


def test_multiplied_out_r_ned_frd_is_the_product_of_the_elementary_rotations() -> None:
    rng = np.random.default_rng(43)
    triples = [tuple(v) for v in rng.uniform(-7.0, 7.0, (2000, 3)).tolist()]
    triples += [
        (r, p, y) for r in (0.0, math.nan) for p in (0.3, math.nan) for y in (-1.0, math.nan)
    ]
    for roll, pitch, yaw in triples:
        product = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
        ours = r_ned_frd(roll, pitch, yaw)
        assert np.array_equal(np.isnan(ours), np.isnan(product))
        assert np.allclose(ours, product, rtol=0.0, atol=1e-15, equal_nan=True)


class _WaitingLink:
    """:class:`SimulatedLink` without ``receive_nowait``: every reply goes through the timed wait."""

    def __init__(self, link: SimulatedLink) -> None:
        self._link = link

    async def send(self, data: bytes) -> None:
        await self._link.send(data)

    async def receive(self) -> bytes:
        return await self._link.receive()

    async def close(self) -> None:
        await self._link.close()


@pytest.mark.parametrize(("family", "protocol"), [("x", 2), ("ax", 1)])
async def test_bus_reply_taken_without_waiting_equals_the_timed_wait(
    family: str, protocol: int
) -> None:
    """Same wire bytes, results, errors and counters with and without ``receive_nowait``."""

    async def run(nowait: bool) -> tuple[list[object], list[bytes], str]:
        clock = VirtualClock()
        sim = SimulatedServo(servo_model(family, protocol), max_speed_rad_s=math.radians(300))
        wire: list[bytes] = []
        handle = sim.handle

        def recording(data: bytes, t: float) -> bytes:
            reply = handle(data, t)
            wire.extend((data, reply))
            return reply

        sim.handle = recording  # type: ignore[method-assign]
        link = SimulatedLink(sim, clock)
        bus = DynamixelBus(
            link if nowait else _WaitingLink(link), codec_for(sim.model), clock, retries=1
        )
        servo = DynamixelServo(bus, sim.id, sim.model, ticks_ccw_from_above=True)
        out: list[object] = []
        runner = asyncio.create_task(clock.run_until(10.0))
        await servo.ping()
        await servo.set_torque(True)
        for k in range(60):
            if k == 20:
                sim.corrupt_replies = 3  # CRC errors: retried, then typed
            if k == 40:
                sim.inject_hardware_error(0x20)
            sim.muted = 50 <= k < 53  # timeouts: the timed wait runs out in both
            try:
                await servo.set_goal_rad(math.radians(3.0 * k - 60.0))
                out.append(await servo.read_state())
            except Exception as exc:  # the typed failures must be the same too
                out.append(f"{type(exc).__name__}: {exc}")
            await clock.sleep(0.02)
        runner.cancel()
        return out, wire, repr(bus.health)

    assert await run(True) == await run(False)


def test_history_blend_on_floats_matches_the_array_formulation() -> None:
    def blend(angle: np.ndarray, a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
        d = b - a
        d[angle] = (d[angle] + math.pi) % (2 * math.pi) - math.pi
        out = a + w * d
        out[angle] = [wrap_pi(float(v)) for v in out[angle]]
        return out

    rng = np.random.default_rng(53)
    for columns in ((), (0,), (1,), (0, 1, 2)):
        h = TimeHistory(3, angle_columns=columns)
        for _ in range(2000):
            a, b = rng.uniform(-10.0, 10.0, (2, 3)) * 10.0 ** rng.integers(-3, 2)
            w = float(rng.uniform(-0.2, 1.2))
            assert np.array_equal(h._blend(a, b, w), blend(h._angle, a.copy(), b.copy(), w))


def test_vio_monitor_float_checks_match_the_array_forms() -> None:
    rng = np.random.default_rng(59)
    for _ in range(2000):
        v = rng.normal(0.0, 1.0, 3) * 10.0 ** rng.integers(-3, 300)
        v[rng.uniform(size=3) < 0.1] = rng.choice([np.nan, np.inf, -np.inf])
        assert _all_finite(v) == bool(np.isfinite(v).all())
        with np.errstate(over="ignore"):
            v32 = v.astype(np.float32)
        assert _all_finite(v32) == bool(np.isfinite(v32).all())
    # the jump test: |p - (p_prev + v_prev dt)| > threshold, as np.linalg.norm decides it
    mon = VioMonitor(source="test", jump_threshold_m=0.05)
    prev = None
    for k in range(3000):
        r = OdometryReading(
            0.01 * k, rng.normal(0.0, 0.05, 3), rng.normal(0.0, 1.0, 3), confidence=1.0
        )
        if prev is not None:
            gap = r.pos_ned - (prev.pos_ned + prev.vel_ned * (r.t - prev.t))
            expected = float(np.linalg.norm(gap)) > 0.05
            assert mon._jumped(r) == expected
        mon._good = prev = r


def test_pointing_input_rows_copied_where_the_estimate_is_finite() -> None:
    rng = np.random.default_rng(61)
    for _ in range(200):
        desired = rng.normal(0.0, 3.0, (5, 3))
        est = rng.normal(0.0, 3.0, (5, 3))
        est[rng.uniform(size=(5, 3)) < 0.2] = np.nan
        expected = desired.copy()
        known = np.all(np.isfinite(est), axis=1)
        expected[known] = est[known]
        got = pointing_input(1, 0.0, desired, est).rel_ned
        assert np.array_equal(got, expected, equal_nan=True)

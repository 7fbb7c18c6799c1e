"""The simulator's hot-path shortcuts compute exactly what the general code paths compute."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmd.estimation.range_filter import polyfit_value_at
from swarmd.estimation.residuals import BlockStack, _Evaluator
from swarmd.servo.protocol2 import _HEADER_CRC, HEADER, crc16
from swarmd.sim.vehicle import (
    TrajectorySetpoint,
    VehicleModel,
    VehicleParams,
    _limit_acceleration,
)
from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import Attitude
from swarmd.vision.detect import _argmin, _nanmax, _nanmin
from swarmd.vision.geometric import _shortest_side_sq
from swarmd.vision.markers import NEXT_CORNER, NORMALS_FRD, R_FRD_MK, drone_marker_corners_frd
from swarmd.vision.scene import CameraPose, DronePose, VisibleMarker, facing_markers, occluded

# camera optical axis (z) along body forward, x right, y down
_R_FRD_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

FISHEYE = CameraModel(
    fx=285.0, fy=285.0, cx=400.0, cy=300.0, distortion=(-0.01, 0.04, -0.04, 0.008), model="fisheye"
)


def test_fisheye_projection_fast_path_matches_the_masked_path() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1.0, 1.0, size=(64, 3)) + np.array([0.0, 0.0, 1.5])
    pts[5] = (0.0, 0.0, 1.0)  # on the optical axis (rho = 0)
    fast, valid = FISHEYE.project(pts)
    assert valid.all()
    # one invalid point forces the masked path; the other rows must come out bit-identical
    slow, valid2 = FISHEYE.project(np.vstack([pts, [[0.0, 0.0, -1.0]]]))
    assert not valid2[-1] and np.isnan(slow[-1]).all()
    assert np.array_equal(fast, slow[:-1])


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

"""From markers to p_ij: drone-centre recovery, the full chain, rejection counters."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from swarmd.config import load_config
from swarmd.vision import (
    Attitude,
    CameraModel,
    CameraMount,
    DetectionBuilder,
    DronePose,
    GeometricCamera,
    MarkerDetection,
    MarkerQuality,
)

CAMERA = CameraModel(305.6, 305.6, 400.0, 300.0, distortion=(0.0,) * 4, model="fisheye")
R = 0.12
MARKER_IDS = {1: 0, 2: 1, 3: 2, 4: 3}


def _exact(mount: CameraMount) -> GeometricCamera:
    return GeometricCamera(
        CAMERA, mount, marker_size_m=0.1, body_radius_m=R, pixel_sigma_px=0.0, min_marker_px=-1e9
    )


def _builder(mount: CameraMount, **kw: float) -> DetectionBuilder:
    args: dict[str, float] = {"max_range_m": 6.0, **kw}
    return DetectionBuilder(
        self_index=0, marker_to_index=MARKER_IDS, mount=mount, body_radius_m=R, **args
    )


def _observe(
    observer: DronePose, target: DronePose, servo: float = 0.0, mount: CameraMount | None = None
) -> list[MarkerDetection]:
    return _exact(mount or CameraMount()).observe(observer, servo, [observer, target])


OBSERVER = DronePose(1, np.zeros(3))


def test_head_on_marker_gives_exact_centre() -> None:
    target = DronePose(2, np.array([2.0, 0.0, 0.0]), Attitude(yaw_rad=math.pi))
    markers = _observe(OBSERVER, target)
    assert len(markers) == 1
    (det,) = _builder(CameraMount()).build(5.0, markers, 0.0, OBSERVER.attitude)
    assert (det.t, det.peer, det.n_markers, det.source) == (5.0, 1, 1, "vision")
    np.testing.assert_allclose(det.rel_pos_ned, [2.0, 0.0, 0.0], atol=1e-3)


def test_two_markers_use_the_pair_geometry() -> None:
    target = DronePose(2, np.array([2.0, 0.5, 0.0]), Attitude(yaw_rad=math.pi + math.radians(50)))
    markers = _observe(OBSERVER, target)
    assert len(markers) == 2
    b = _builder(CameraMount())
    markers_ned = CameraMount().cam_to_ned(
        np.array([m.position_cam for m in markers]), 0.0, Attitude()
    )
    est = b.estimate_centre(markers, markers_ned, CameraMount().lens_ned(0.0, Attitude()))
    assert est is not None and est.method == "pair"
    np.testing.assert_allclose(est.centre_ned, [2.0, 0.5, 0.0], atol=2e-3)


def test_single_oblique_marker_ray_bias_and_yaw_hint() -> None:
    """A single marker seen 30 deg off its normal: the ray method is off by 2 R sin(15 deg);
    the neighbour's broadcast yaw removes the bias."""
    truth = np.array([2.0, 0.0, 0.0])
    target = DronePose(2, truth, Attitude(yaw_rad=math.pi + math.radians(30)))
    markers = _observe(OBSERVER, target)
    front = [max(markers, key=lambda m: m.quality.side_px)]
    b = _builder(CameraMount())
    (ray,) = b.build(0.0, front, 0.0, OBSERVER.attitude)
    err = float(np.linalg.norm(ray.rel_pos_ned - truth))
    assert err == pytest.approx(2 * R * math.sin(math.radians(15)), rel=0.1)
    (hinted,) = b.build(0.0, front, 0.0, OBSERVER.attitude, {1: target.attitude.yaw_rad})
    assert float(np.linalg.norm(hinted.rel_pos_ned - truth)) < 2e-3
    (both,) = b.build(0.0, markers, 0.0, OBSERVER.attitude, {1: target.attitude.yaw_rad})
    assert float(np.linalg.norm(both.rel_pos_ned - truth)) < 2e-3


def test_full_chain_with_servo_attitude_and_mount_offsets() -> None:
    """Observer yawed, rolled and pitched, camera turned by the servo: p_ij in level NED."""
    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "circle4.toml")
    mount = CameraMount.from_config(cfg.drone(0).camera)
    att = Attitude(math.radians(3.0), math.radians(-4.0), math.radians(100.0))
    observer = DronePose(1, np.array([1.0, -2.0, -1.5]), att)
    servo = math.radians(40.0)
    bearing = att.yaw_rad + servo  # the camera looks this way
    rel = 2.2 * np.array([math.cos(bearing + 0.2), math.sin(bearing + 0.2), 0.05])
    target = DronePose(3, observer.pos_ned + rel, Attitude(yaw_rad=bearing + math.pi))
    markers = _observe(observer, target, servo, mount)
    assert markers
    b = DetectionBuilder.from_config(cfg, 0)
    (det,) = b.build(1.0, markers, servo, att, {2: target.attitude.yaw_rad})
    assert det.peer == 2
    np.testing.assert_allclose(det.rel_pos_ned, rel, atol=3e-3)
    # the same frame interpreted with a wrong servo angle lands elsewhere
    (wrong,) = b.build(1.0, markers, servo + 0.1, att, {2: target.attitude.yaw_rad})
    assert float(np.linalg.norm(wrong.rel_pos_ned - rel)) > 0.15


def _fake(
    marker_id: int, pos_cam: tuple[float, float, float], reproj: float = 0.1
) -> MarkerDetection:
    p = np.array(pos_cam)
    q = MarkerQuality(float(np.linalg.norm(p)), 305.6 * 0.1 / p[2], reproj)
    return MarkerDetection(marker_id, np.zeros((4, 2)), p, np.eye(3), q)


def test_rejections_are_counted() -> None:
    b = _builder(CameraMount(), max_range_m=3.0)
    markers = [
        _fake(1, (0.0, 0.0, 2.0)),  # own id
        _fake(33, (0.0, 0.0, 2.0)),  # unknown
        _fake(2, (0.0, 0.0, 4.0)),  # beyond range
        _fake(3, (0.0, 0.0, 2.0), reproj=8.0),  # bad reprojection
        _fake(4, (0.0, 0.0, np.nan)),  # invalid
        _fake(4, (0.1, 0.0, 2.0)),  # fine
    ]
    dets = b.build(0.0, markers, 0.0, Attitude())
    assert [d.peer for d in dets] == [3]
    assert b.counters == {
        "own_id": 1,
        "unknown_id": 1,
        "beyond_range": 1,
        "reprojection": 1,
        "invalid": 1,
    }


def test_sigma_grows_with_distance_and_has_a_floor() -> None:
    b = _builder(CameraMount(), sigma_floor_m=0.05)
    near = b.build(0.0, [_fake(2, (0.0, 0.0, 0.5))], 0.0, Attitude())[0]
    far = b.build(0.0, [_fake(2, (0.0, 0.0, 5.0))], 0.0, Attitude())[0]
    assert far.sigma_m > near.sigma_m == 0.05
    # 3-D: depth z * sigma_c / L = 5 * 0.25 / 6.1 px = 0.20 m (+) ray direction 0.45 R; per axis
    expected = math.hypot(5 * 0.25 / (305.6 * 0.1 / 5), 0.45 * R) / math.sqrt(3)
    assert far.sigma_m == pytest.approx(expected, rel=1e-3)


def test_markers_of_one_id_too_far_apart_for_one_body_are_left_out() -> None:
    """A second 'id 2' metres from the real one (a false decode, another swarm's drone) was
    averaged into the drone's centre, with a smaller sigma; the drone is now left out, counted."""
    target = DronePose(2, np.array([2.0, 0.0, 0.0]), Attitude(yaw_rad=math.pi))
    real = _observe(OBSERVER, target)
    b = _builder(CameraMount())
    (alone,) = b.build(0.0, real, 0.0, OBSERVER.attitude)
    other = _fake(2, (1.5, 0.08, 4.5))
    assert b.build(0.0, [*real, other], 0.0, OBSERVER.attitude) == []
    assert b.counters["inconsistent"] == 1
    # two real faces of one drone (0.17 m apart) still fuse
    two = _observe(
        OBSERVER, DronePose(2, np.array([2.0, 0.5, 0.0]), Attitude(yaw_rad=math.pi + 0.9))
    )
    assert len(two) == 2 and len(b.build(0.0, two, 0.0, OBSERVER.attitude)) == 1
    assert b.counters["inconsistent"] == 1 and alone.n_markers == 1

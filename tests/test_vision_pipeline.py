"""ROI tracking pipeline: periodic full-frame passes, windows from tracks and predictions."""

from __future__ import annotations

import math

import numpy as np

from swarmd.vision import (
    Attitude,
    CameraModel,
    CameraMount,
    DetectionPipeline,
    DronePose,
    MarkerDetection,
    RenderedCamera,
    predicted_windows,
)
from swarmd.vision.pipeline import _merge

CAMERA = CameraModel(305.6, 305.6, 400.0, 300.0, distortion=(0.0,) * 4, model="fisheye")
MOUNT = CameraMount((0.0, 0.0, -0.08), 0.03)
OBSERVER = DronePose(1, np.zeros(3))
TARGET = DronePose(2, np.array([1.8, -0.5, -0.08]), Attitude(yaw_rad=math.pi - 0.3))


def _image() -> np.ndarray:
    rc = RenderedCamera(CAMERA, MOUNT, marker_size_m=0.1, body_radius_m=0.12, seed=9)
    return rc.render(OBSERVER, 0.0, [OBSERVER, TARGET])


def _ours(found: list[MarkerDetection]) -> list[MarkerDetection]:
    return [m for m in found if m.marker_id == 2]


def test_tracks_in_windows_with_a_periodic_full_frame_pass() -> None:
    img = _image()
    p = DetectionPipeline(CAMERA, 0.1, full_frame_every=5)
    results = [_ours(p.process(img)) for _ in range(11)]
    assert (p.full_passes, p.roi_passes) == (3, 8)  # frames 0, 5, 10 are full-frame
    first = results[0][0].corners_px
    for r in results:
        assert len(r) == 1
        np.testing.assert_allclose(r[0].corners_px, first, atol=0.05)


def test_prediction_hint_restricts_the_search() -> None:
    img = _image()
    (hint,) = predicted_windows(TARGET.pos_ned, CAMERA, MOUNT, 0.0, Attitude(), 0.12)
    assert hint is not None
    px, _ = CAMERA.project(MOUNT.frd_to_cam(TARGET.pos_ned, 0.0).reshape(1, 3))
    assert math.dist(hint[:2], px[0]) < 1e-9
    assert hint[2] == 2 * 0.12 * CAMERA.fx / np.linalg.norm(MOUNT.frd_to_cam(TARGET.pos_ned, 0.0))
    p = DetectionPipeline(CAMERA, 0.1, full_frame_every=100)
    assert len(_ours(p.process(img, [hint]))) == 1
    assert (p.full_passes, p.roi_passes) == (0, 1)
    elsewhere = DetectionPipeline(CAMERA, 0.1, full_frame_every=100)
    assert _ours(elsewhere.process(img, [(700.0, 100.0, hint[2])])) == []
    (behind,) = predicted_windows(-TARGET.pos_ned * 3, CAMERA, MOUNT, 0.0, Attitude(), 0.12)
    assert behind is None


def test_windows_of_many_drones_at_once_match_one_at_a_time() -> None:
    rng = np.random.default_rng(4)
    rows = rng.uniform(-4.0, 4.0, size=(40, 3))
    rows[:, 2] *= 0.2
    rows[3] = -TARGET.pos_ned * 3  # behind the camera
    servo, att = 0.7, Attitude(0.1, -0.2, 0.4)
    batch = predicted_windows(rows, CAMERA, MOUNT, servo, att, 0.12)
    one_by_one = [predicted_windows(r, CAMERA, MOUNT, servo, att, 0.12)[0] for r in rows]
    assert batch[3] is None
    assert 5 < sum(w is not None for w in batch) < 35  # some drones in view, some outside
    for b, o in zip(batch, one_by_one, strict=True):
        assert (b is None) == (o is None)
        if b is not None and o is not None:
            np.testing.assert_allclose(b, o, rtol=1e-12, atol=1e-9)
        if b is not None:  # the window is where the chain puts the drone
            p_cam = MOUNT.frd_to_cam(rows[batch.index(b)] @ att.r_ned_frd(), servo)
            px, _ = CAMERA.project(p_cam.reshape(1, 3))
            assert math.dist(b[:2], px[0]) < 1e-6


def test_overlapping_windows_are_merged() -> None:
    assert _merge([(0, 0, 10, 10), (5, 5, 20, 20), (30, 30, 40, 40)]) == [
        (0, 0, 20, 20),
        (30, 30, 40, 40),
    ]
    assert _merge([(0, 0, 10, 10), (10, 0, 20, 10)]) == [(0, 0, 10, 10), (10, 0, 20, 10)]

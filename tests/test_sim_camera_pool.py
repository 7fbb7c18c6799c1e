"""Camera frames from worker processes: the very frames the simulator's process makes."""

from __future__ import annotations

import functools
import math
from multiprocessing.shared_memory import SharedMemory

import numpy as np
import pytest

from swarmd.config import load_config
from swarmd.sim.camera_pool import (
    CameraPool,
    CameraPoolError,
    FrameFn,
    geometric_frames,
    rendered_frames,
)
from swarmd.sim.runner import SimOptions, run_simulation
from swarmd.vision import Attitude, CameraModel, CameraMount, DronePose
from tests.conftest import REPO

FISHEYE = CameraModel(305.6, 305.6, 400.0, 300.0, distortion=(0.0,) * 4, model="fisheye")


def _factory(seed: int) -> functools.partial[FrameFn]:
    return functools.partial(
        rendered_frames, FISHEYE, CameraMount(), marker_size_m=0.1, body_radius_m=0.12, seed=seed
    )


def _scene(k: int) -> tuple[DronePose, float, list[DronePose]]:
    me = DronePose(1, np.array([0.0, 0.0, -1.0]), Attitude(0.0, 0.0, 0.1 * k))
    other = DronePose(
        7, np.array([2.0, 0.2 * math.sin(k), -1.1]), Attitude(0.02 * k, 0.0, math.pi - 0.1 * k)
    )
    return me, 0.05 * k, [me, other]


def test_pool_frames_equal_in_process_frames() -> None:
    """Two drones on one worker, answers collected out of order: frame for frame (noise
    included) what each drone's own renderer gives in this process."""
    local = {3: _factory(11)(), 5: _factory(12)()}
    pool = CameraPool({3: _factory(11), 5: _factory(12)}, image_shape=(600, 800))
    try:
        for k in range(6):
            for i in (3, 5):
                pool.submit(i, *_scene(k + i))
            for i in (5, 3):
                image, cpu = pool.result(i)
                expected = local[i](*_scene(k + i))
                assert isinstance(image, np.ndarray) and image.shape == (600, 800)
                np.testing.assert_array_equal(image, expected)
                assert cpu > 0.0
    finally:
        pool.close()


def test_a_failed_render_is_a_typed_error_and_the_worker_goes_on() -> None:
    pool = CameraPool({0: _factory(1)}, image_shape=(600, 800))
    try:
        me, angle, drones = _scene(0)
        alien = DronePose(999, drones[1].pos_ned, drones[1].attitude)  # not in DICT_4X4_50
        pool.submit(0, me, angle, [me, alien])
        with pytest.raises(CameraPoolError, match=r"(?s)drone 0's frame failed.*cv2\.error"):
            pool.result(0)
        pool.submit(0, me, angle, drones)
        image, _ = pool.result(0)
        assert isinstance(image, np.ndarray) and image.std() > 5.0  # a real frame
    finally:
        pool.close()


def test_close_stops_the_workers_and_frees_the_frame_buffers() -> None:
    pool = CameraPool({0: _factory(1), 1: _factory(2)}, 2, image_shape=(600, 800))
    names = [shm.name for shm in pool._shm.values()]
    procs = list(pool._procs)
    assert len(procs) == 2
    pool.close()
    assert not any(p.is_alive() for p in procs)
    for name in names:
        with pytest.raises(FileNotFoundError):
            SharedMemory(name)


def test_dead_worker_is_reported() -> None:
    pool = CameraPool({0: _factory(1)}, image_shape=(600, 800))
    try:
        pool._procs[0].kill()
        pool._procs[0].join()

        def frame() -> None:  # refused at the request or at the answer
            pool.submit(0, *_scene(0))
            pool.result(0)

        with pytest.raises(CameraPoolError, match="died"):
            frame()
    finally:
        pool.close()


def test_geometric_frames_from_the_pool_equal_in_process_frames() -> None:
    def factory() -> functools.partial[FrameFn]:
        return functools.partial(
            geometric_frames, FISHEYE, CameraMount(), marker_size_m=0.1, body_radius_m=0.12,
            pixel_sigma_px=0.25, min_marker_px=7.0, seed=4,
        )  # fmt: skip

    local = factory()()
    pool = CameraPool({0: factory()})
    try:
        for k in range(8):
            pool.submit(0, *_scene(k))
            markers, _ = pool.result(0)
            expected = local(*_scene(k))
            assert isinstance(markers, list) and len(markers) == len(expected) > 0
            for got, want in zip(markers, expected, strict=True):
                assert got.marker_id == want.marker_id
                np.testing.assert_array_equal(got.corners_px, want.corners_px)
                np.testing.assert_array_equal(got.position_cam, want.position_cam)
    finally:
        pool.close()


@pytest.mark.parametrize("camera", ["geometric", "rendered"])
def test_simulation_is_the_same_with_and_without_the_pool(camera: str) -> None:
    """A short mission: making the frames in a worker changes the speed, not one number."""
    cfg = load_config(REPO / "configs" / "circle4.toml")
    runs = [
        run_simulation(
            cfg,
            SimOptions(hold_s=1.0, camera=camera, seed=2, camera_workers=w),  # type: ignore[arg-type]
        )
        for w in (0, 1)
    ]
    assert runs[0].completed and runs[1].completed
    a, b = (r.as_json() for r in runs)
    a.pop("wall_seconds"), b.pop("wall_seconds")
    assert a == b
    assert a["detection_fraction"] > 0.3
    assert a["rmse_x"] < 0.05 and a["rmse_y"] < 0.05
    # the CPU of the frames made in the pool is counted for the camera task that waits for them
    pooled = runs[1]
    assert pooled.task_cpu_s["camera"] >= pooled.camera_model_cpu_s > 0.0

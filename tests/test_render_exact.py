"""Rendered camera: the fast paths compute exactly what the plain expressions compute."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmd.vision import Attitude, CameraModel, CameraMount, DronePose, RenderedCamera
from swarmd.vision.camera import _invert_fisheye_kernel
from swarmd.vision.render import _GridRays, _subpixel_grid

FISHEYE = CameraModel(305.6, 305.6, 400.0, 300.0, distortion=(0.0,) * 4, model="fisheye")
FISHEYE_K = CameraModel(
    300.0, 302.0, 397.5, 301.0, distortion=(0.03, -0.01, 0.004, -0.001), model="fisheye"
)
MOUNT = CameraMount((0.0, 0.0, -0.08), 0.03)


def _numpy_rays(cam: CameraModel, px: np.ndarray) -> np.ndarray:
    """The fisheye back-projection written as numpy expressions (the reference)."""
    mx = (px[:, 0] - cam.cx) / cam.fx
    my = (px[:, 1] - cam.cy) / cam.fy
    theta_d = np.hypot(mx, my)
    theta = np.empty_like(theta_d)
    _invert_fisheye_kernel(theta_d, cam.dist_coeffs, theta)
    scale = np.divide(np.sin(theta), theta_d, out=np.ones_like(theta_d), where=theta_d > 1e-12)
    return np.column_stack([mx * scale, my * scale, np.cos(theta)])


@pytest.mark.parametrize("cam", [FISHEYE, FISHEYE_K], ids=["no distortion", "distorted"])
def test_fisheye_rays_equal_the_numpy_expression(cam: CameraModel) -> None:
    rng = np.random.default_rng(4)
    px = np.column_stack([rng.uniform(-40, 840, 20000), rng.uniform(-40, 640, 20000)])
    px[:5000] = np.round(px[:5000] * 8) / 8  # sub-pixel grid points
    px[0] = (cam.cx, cam.cy)  # on the axis: theta_d = 0
    np.testing.assert_array_equal(cam.rays(px), _numpy_rays(cam, px))
    np.testing.assert_array_equal(cam.rays(px[:1]), _numpy_rays(cam, px[:1]))


def test_kept_ray_windows_equal_fresh_rays() -> None:
    grid_rays = _GridRays(FISHEYE, windows=2, margin_px=4)
    boxes = [
        (300, 200, 340, 236, 2),  # computed (window 296..344 x 196..240)
        (302, 201, 343, 239, 2),  # inside it: sliced
        (302, 201, 343, 239, 4),  # other sampling: computed
        (0, 590, 12, 600, 4),  # at the image corner: window clipped to the image
        (1, 591, 14, 600, 4),  # sliced from the clipped window
        (303, 203, 341, 237, 2),  # the first window was dropped (2 kept): computed
    ]
    for x0, y0, x1, y1, ss in boxes:
        fresh = FISHEYE.rays(_subpixel_grid(x0, y0, x1, y1, ss))
        np.testing.assert_array_equal(grid_rays(x0, y0, x1, y1, ss), fresh)
    assert len(grid_rays._kept) == 2


def test_no_kept_windows_means_none_kept() -> None:
    grid_rays = _GridRays(FISHEYE, windows=0)
    for x in range(0, 200, 50):
        grid_rays(x, 100, x + 20, 120, 2)
    assert grid_rays._kept == []


def test_frames_do_not_depend_on_earlier_frames() -> None:
    """The ray windows kept between frames change nothing: a moving scene rendered by one
    camera equals each frame rendered by a fresh one."""
    observer = DronePose(1, np.zeros(3))

    def scene(k: int) -> list[DronePose]:
        return [
            observer,
            DronePose(2, np.array([1.6, 0.01 * k, -0.1]), Attitude(0.0, 0.0, math.pi + 0.02 * k)),
            DronePose(3, np.array([3.0, -0.8 + 0.02 * k, -0.1]), Attitude(0.0, 0.0, 2.6)),
        ]

    def camera() -> RenderedCamera:
        return RenderedCamera(
            FISHEYE, MOUNT, marker_size_m=0.1, body_radius_m=0.12, noise_sigma=0.0, seed=2
        )

    kept = camera()
    for k in range(6):
        np.testing.assert_array_equal(
            kept.render(observer, 0.0, scene(k)), camera().render(observer, 0.0, scene(k))
        )

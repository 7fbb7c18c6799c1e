"""The compiled corner refinement against its numpy formulation, on real rendered markers."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from swarmd.vision import Attitude, CameraModel, CameraMount, DronePose, RenderedCamera
from swarmd.vision.detect import _ACROSS, _ACROSS_MID, _ALONG, MarkerDetector, refine_corners
from swarmd.vision.markers import NEXT_CORNER as _NEXT
from swarmd.vision.markers import PREV_CORNER as _PREV

FISHEYE = CameraModel(305.6, 305.6, 400.0, 300.0, distortion=(0.0,) * 4, model="fisheye")


def _reference_pass(gray: np.ndarray, c: np.ndarray, cells: int) -> np.ndarray:
    """The numpy formulation of one edge-fit pass (what the kernels compute)."""
    ends = c[:, _NEXT]  # side i runs from corner i to corner i + 1
    vec = ends - c
    length = np.linalg.norm(vec, axis=2)  # (N, 4)
    cell = length.mean(axis=1) / cells  # (N,)
    usable = (cell >= 1.0) & (length.min(axis=1) > 1e-6)
    along = vec / np.maximum(length, 1e-9)[..., None]
    normal = np.stack([along[..., 1], -along[..., 0]], axis=-1)
    outward = np.sum(normal * (c - c.mean(axis=1, keepdims=True)), axis=2) < 0
    normal[outward] *= -1.0
    base = c[:, :, None, :] + _ALONG[None, None, :, None] * vec[:, :, None, :]  # (N, 4, K, 2)
    offs = _ACROSS[None, :] * cell[:, None]  # (N, M)
    pts = base[:, :, :, None, :] + offs[:, None, None, :, None] * normal[:, :, None, None, :]
    n_rows = pts.shape[0] * 4 * _ALONG.size
    prof = cv2.remap(
        gray,
        pts[..., 0].reshape(n_rows, -1).astype(np.float32),
        pts[..., 1].reshape(n_rows, -1).astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    ).astype(np.float64)
    grad = np.clip(np.diff(prof, axis=1), 0.0, None).reshape(*base.shape[:3], -1)
    weight = grad.sum(axis=3)  # (N, 4, K)
    ok = weight > 1e-6
    count = ok.sum(axis=2)  # (N, 4)
    usable &= count.min(axis=1) >= 3
    shift = np.sum(grad * _ACROSS_MID, axis=3) / np.maximum(weight, 1e-12) * cell[:, None, None]
    edge = base + shift[..., None] * normal[:, :, None, :]  # points on the four edges
    w = ok.astype(np.float64)[..., None]
    mean = np.sum(edge * w, axis=2) / np.maximum(count, 1)[..., None]  # (N, 4, 2)
    dev = (edge - mean[:, :, None, :]) * w
    sxx = np.sum(dev[..., 0] ** 2, axis=2)
    syy = np.sum(dev[..., 1] ** 2, axis=2)
    sxy = np.sum(dev[..., 0] * dev[..., 1], axis=2)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # principal direction of each side
    direction = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    # corner i = intersection of side i-1 (p1 + s d1) and side i (p2 + u d2), Cramer's rule
    p1, d1 = mean[:, _PREV], direction[:, _PREV]
    p2, d2 = mean, direction
    det = d2[..., 0] * d1[..., 1] - d1[..., 0] * d2[..., 1]
    rhs = p2 - p1
    s = (d2[..., 0] * rhs[..., 1] - d2[..., 1] * rhs[..., 0]) / np.where(
        np.abs(det) < 1e-6, 1.0, det
    )
    corner = p1 + s[..., None] * d1
    accept = (
        usable[:, None]
        & (np.abs(det) >= 1e-6)
        & (np.linalg.norm(corner - c, axis=2) <= 0.5 * cell[:, None])
    )
    out: np.ndarray = np.where(accept[..., None], corner, c)
    return out


def _reference(gray: np.ndarray, corners: np.ndarray, cells: int = 6) -> np.ndarray:
    c = corners.reshape(-1, 4, 2)
    for _ in range(2):
        c = _reference_pass(gray, c, cells)
    return c


def _scenes() -> list[tuple[np.ndarray, np.ndarray]]:
    """Rendered frames of a drone 0.7-4 m away at several headings, with cv2.aruco's corners."""
    rng = np.random.default_rng(3)
    rc = RenderedCamera(FISHEYE, CameraMount(), marker_size_m=0.1, body_radius_m=0.12, seed=5)
    detector = MarkerDetector(FISHEYE, 0.1, edge_refinement=False)
    observer = DronePose(1, np.zeros(3))
    out = []
    for _ in range(40):
        dist, bearing = rng.uniform(0.7, 4.0), rng.uniform(-1.2, 1.2)
        pos = dist * np.array([math.cos(bearing), math.sin(bearing), rng.uniform(-0.2, 0.2)])
        target = DronePose(7, pos, Attitude(0.0, 0.0, rng.uniform(-math.pi, math.pi)))
        img = rc.render(observer, 0.0, [observer, target])
        found = detector.detect(img)
        if found:
            out.append((img, np.array([d.corners_px for d in found])))
    return out


def test_kernel_matches_numpy_formulation_on_rendered_markers() -> None:
    scenes = _scenes()
    assert len(scenes) >= 25
    moved = 0
    for img, corners in scenes:
        got = refine_corners(img, corners)
        np.testing.assert_allclose(got, _reference(img, corners), rtol=0, atol=1e-9)
        moved += int(np.any(np.abs(got - corners) > 0.05))
        # perturbed starts exercise the half-cell acceptance limit
        start = corners + np.random.default_rng(len(scenes)).normal(0, 1.5, corners.shape)
        np.testing.assert_allclose(refine_corners(img, start), _reference(img, start), atol=1e-9)
    assert moved >= len(scenes) // 2  # the refinement does move corners


@pytest.mark.parametrize(
    "corners",
    [
        np.array([[40.0, 40.0], [43.0, 40.0], [43.0, 43.0], [40.0, 43.0]]),  # under a cell per px
        np.array([[40.0, 40.0], [40.0, 40.0], [60.0, 60.0], [40.0, 60.0]]),  # a zero-length side
        np.array([[-5.0, -5.0], [25.0, -5.0], [25.0, 25.0], [-5.0, 25.0]]),  # off the image
    ],
)
def test_kernel_matches_numpy_formulation_on_degenerate_quads(corners: np.ndarray) -> None:
    img = np.full((100, 100), 200, np.uint8)
    cv2.rectangle(img, (42, 42), (58, 58), 20, -1)
    np.testing.assert_allclose(refine_corners(img, corners)[None], _reference(img, corners))

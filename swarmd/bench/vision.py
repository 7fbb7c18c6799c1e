"""``swarmd bench vision``: detector speed and rendered-frame accuracy of the active-vision layer.

Scenes use the default camera (800x600 equidistant fisheye, 150 deg HFOV, fx = 305.6 px), 0.1 m
markers on drones of 0.12 m body radius, a cluttered background and sensor noise (sigma 2 DN).

* speed: detection + pose of frames with 1-3 drones (1-3 m), single OpenCV thread; full-frame
  search vs. the tracking pipeline (ROI windows around last frame's markers, full frame every
  ``--full-every`` frames);
* accuracy: one neighbour at 1-3 m, up to +-50 deg off the optical axis, random yaw (so the
  best-facing marker is seen up to 45 deg off its normal, its neighbour 45-90 deg); detection rate
  of the drone and the centre error of ``DetectionBuilder`` relative to the distance, with and
  without the neighbour's broadcast yaw;
* the geometric camera on the same scenes (no image): rate, error and time per frame and drone.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import cv2
import numpy as np

from swarmd.runtime.datums import Detection
from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import Attitude, CameraMount
from swarmd.vision.detect import MarkerDetector
from swarmd.vision.geometric import GeometricCamera
from swarmd.vision.measure import DetectionBuilder
from swarmd.vision.pipeline import DetectionPipeline, predicted_windows
from swarmd.vision.render import RenderedCamera
from swarmd.vision.scene import CameraPose, DronePose

NAME = "vision"
HELP = "ArUco detection speed (full frame / ROI) and rendered-frame detection accuracy"

MARKER_M = 0.1
RADIUS_M = 0.12
OBSERVER_ID = 1
SCENE_IDS = (2, 3, 4)  # the clutter holds marker-like squares decoding to other ids
SWARM_IDS = (1, 2, 3, 4)
T = TypeVar("T")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=200, help="frames per speed test")
    parser.add_argument("--scenes", type=int, default=400, help="scenes for the accuracy test")
    parser.add_argument("--full-every", type=int, default=10, help="ROI pipeline full-frame period")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument(
        "--save-frame", metavar="PNG", help="also write one rendered frame with detections drawn"
    )


@dataclass
class _Setup:
    camera: CameraModel
    mount: CameraMount
    renderer: RenderedCamera
    builder: DetectionBuilder


def _setup(seed: int) -> _Setup:
    camera = CameraModel(305.6, 305.6, 400.0, 300.0, distortion=(0.0,) * 4, model="fisheye")
    mount = CameraMount((0.0, 0.0, -0.08), 0.03)
    renderer = RenderedCamera(
        camera, mount, marker_size_m=MARKER_M, body_radius_m=RADIUS_M, seed=seed
    )
    builder = DetectionBuilder(
        self_index=0,
        marker_to_index={OBSERVER_ID: 0, 2: 1, 3: 2, 4: 3},
        mount=mount,
        body_radius_m=RADIUS_M,
        max_range_m=6.0,
    )
    return _Setup(camera, mount, renderer, builder)


def _target(rng: np.random.Generator, marker_id: int, bearing_max_deg: float) -> DronePose:
    dist = rng.uniform(1.0, 3.0)
    bearing = math.radians(rng.uniform(-bearing_max_deg, bearing_max_deg))
    elev = math.radians(rng.uniform(-10.0, 10.0))
    pos = dist * np.array(
        [math.cos(elev) * math.cos(bearing), math.cos(elev) * math.sin(bearing), -math.sin(elev)]
    )
    yaw = rng.uniform(-math.pi, math.pi)
    tilt = Attitude(rng.normal(0, 0.05), rng.normal(0, 0.05), yaw)
    return DronePose(marker_id, pos + np.array([0.0, 0.0, -0.08]), tilt)


def _percentiles(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90))}


def _timed(wall: list[float], cpu: list[float], fn: Callable[..., T], *args: object) -> T:
    w0, c0 = time.perf_counter(), time.thread_time()
    out = fn(*args)
    cpu.append((time.thread_time() - c0) * 1e3)
    wall.append((time.perf_counter() - w0) * 1e3)
    return out


def _speed(s: _Setup, rng: np.random.Generator, frames: int, full_every: int) -> dict[str, object]:
    """Three segments of a slowly drifting group of 1, 2 and 3 drones."""
    observer = DronePose(OBSERVER_ID, np.zeros(3))
    base = [_target(rng, 2 + j, 50.0) for j in range(3)]
    images = []
    for k in range(frames):
        n = 1 + (3 * k) // frames
        drones = [
            DronePose(
                b.marker_id,
                b.pos_ned + 0.003 * k * np.array([0.0, 1.0, 0.0]),
                Attitude(0.0, 0.0, b.attitude.yaw_rad + 0.004 * k),
            )
            for b in base[:n]
        ]
        images.append(s.renderer.render(observer, 0.0, [observer, *drones]))
    detector = MarkerDetector(s.camera, MARKER_M, wanted_ids=SWARM_IDS)
    pipeline = DetectionPipeline(
        s.camera, MARKER_M, full_frame_every=full_every, wanted_ids=SWARM_IDS
    )
    full_wall: list[float] = []
    full_cpu: list[float] = []
    pipe_wall: list[float] = []
    pipe_cpu: list[float] = []
    n_full = n_pipe = 0
    for img in images:
        n_full += sum(
            m.marker_id in SCENE_IDS for m in _timed(full_wall, full_cpu, detector.detect, img)
        )
        n_pipe += sum(
            m.marker_id in SCENE_IDS for m in _timed(pipe_wall, pipe_cpu, pipeline.process, img)
        )
    return {
        "frames": frames,
        "full_frame": {"wall": _percentiles(full_wall), "cpu": _percentiles(full_cpu)},
        "pipeline": {
            "wall": {**_percentiles(pipe_wall), "mean_ms": float(np.mean(pipe_wall))},
            "cpu": {**_percentiles(pipe_cpu), "mean_ms": float(np.mean(pipe_cpu))},
            "full_passes": pipeline.full_passes,
            "roi_passes": pipeline.roi_passes,
        },
        "markers_full": n_full,
        "markers_pipeline": n_pipe,
    }


def _error(
    dets: list[Detection], truth: np.ndarray, dist: float
) -> tuple[float, float | None, float | None]:
    """(distance, error / distance, per-axis rms error / sigma_m) of the neighbour's detection."""
    mine = [d for d in dets if d.peer == 1]
    if not mine:
        return dist, None, None
    err = float(np.linalg.norm(mine[0].rel_pos_ned - truth))
    return dist, err / dist, err / math.sqrt(3.0) / mine[0].sigma_m


def _accuracy(s: _Setup, rng: np.random.Generator, scenes: int) -> dict[str, object]:
    observer = DronePose(OBSERVER_ID, np.zeros(3))
    detector = MarkerDetector(s.camera, MARKER_M)
    geo = GeometricCamera(
        s.camera, s.mount, marker_size_m=MARKER_M, body_radius_m=RADIUS_M, pixel_sigma_px=0.25
    )
    rows: dict[str, list[tuple[float, float | None, float | None]]] = {
        k: [] for k in ("rendered", "rendered_yaw", "rendered_roi", "geometric")
    }
    geo_ms: list[float] = []
    render_ms: list[float] = []
    for _ in range(scenes):
        tgt = _target(rng, 2, 50.0)
        pose = CameraPose.of(observer, s.mount, 0.0)
        truth = np.asarray(tgt.pos_ned) - np.asarray(observer.pos_ned)
        dist = float(np.linalg.norm(pose.to_cam(tgt.pos_ned)))
        img = _timed([], render_ms, s.renderer.render, observer, 0.0, [observer, tgt])
        markers = detector.detect(img)
        for key, yaw in (("rendered", None), ("rendered_yaw", {1: tgt.attitude.yaw_rad})):
            rows[key].append(
                _error(s.builder.build(0.0, markers, 0.0, Attitude(), yaw), truth, dist)
            )
        # ROI pass around a prediction 0.1 m (1 sigma per axis) off the truth
        predicted = truth + rng.normal(0.0, 0.1, 3)
        (hint,) = predicted_windows(predicted, s.camera, s.mount, 0.0, Attitude(), RADIUS_M)
        pipeline = DetectionPipeline(s.camera, MARKER_M, full_frame_every=1_000_000)
        roi = pipeline.process(img, [hint] if hint else [])
        rows["rendered_roi"].append(_error(s.builder.build(0.0, roi, 0.0, Attitude()), truth, dist))
        gm = _timed([], geo_ms, geo.observe, observer, 0.0, [observer, tgt])
        rows["geometric"].append(_error(s.builder.build(0.0, gm, 0.0, Attitude()), truth, dist))
    out: dict[str, object] = {
        "scenes": scenes,
        "render_cpu": _percentiles(render_ms),
        "geometric_cpu_ms_per_drone": float(np.median(geo_ms)),
    }
    for key, r in rows.items():
        res: dict[str, object] = {}
        for lo, hi in ((1.0, 2.0), (2.0, 3.1), (0.0, 10.0)):
            sel = [e for d, e, _ in r if lo <= d < hi]
            errs = [e for e in sel if e is not None]
            ratios = [z for d, _, z in r if lo <= d < hi and z is not None]
            name = "all" if hi > 5 else f"{lo:.0f}-{min(hi, 3.0):.0f}m"
            res[name] = {
                "n": len(sel),
                "rate": len(errs) / max(1, len(sel)),
                "median_err_pct": 100 * float(np.median(errs)) if errs else math.nan,
                "p90_err_pct": 100 * float(np.percentile(errs, 90)) if errs else math.nan,
                "err_over_sigma": float(np.sqrt(np.mean(np.square(ratios))))
                if ratios
                else math.nan,
            }
        out[key] = res
    return out


def _save_frame(s: _Setup, rng: np.random.Generator, path: str) -> None:
    observer = DronePose(OBSERVER_ID, np.zeros(3))
    drones = [observer, *(_target(rng, 2 + j, 50.0) for j in range(3))]
    img = s.renderer.render(observer, 0.0, drones)
    found = MarkerDetector(s.camera, MARKER_M).detect(img)
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    for m in found:
        colour = (0, 200, 0) if m.marker_id in SCENE_IDS else (0, 0, 230)
        cv2.polylines(out, [np.round(m.corners_px).astype(np.int32)], True, colour, 1)
        u, v = m.corners_px.min(axis=0)
        label = f"id {m.marker_id} {m.quality.distance_m:.2f} m"
        cv2.putText(out, label, (int(u), int(v) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1)
    if not cv2.imwrite(path, out):
        raise OSError(f"cannot write {path}")


def run(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)
    rng = np.random.default_rng(args.seed)
    s = _setup(args.seed)
    if args.save_frame:
        _save_frame(s, np.random.default_rng(args.seed + 1), args.save_frame)
    speed = _speed(s, rng, args.frames, args.full_every)
    acc = _accuracy(s, rng, args.scenes)
    if args.json:
        print(json.dumps({"speed": speed, "accuracy": acc}, indent=2))
        return 0
    full, pipe = speed["full_frame"], speed["pipeline"]
    assert isinstance(full, dict) and isinstance(pipe, dict)
    print(
        f"detection + pose, 800x600, 1-3 drones at 1-3 m, cluttered, 1 thread ({args.frames} frames)"
    )
    print(f"  {'search':<34}{'median':>8}{'p90':>8}{'mean':>8}   (ms; cpu = thread CPU time)")
    for label, rec in (("full frame", full), (f"ROI, full frame every {args.full_every}", pipe)):
        for clock in ("cpu", "wall"):
            r = rec[clock]
            mean = f"{r['mean_ms']:>8.2f}" if "mean_ms" in r else f"{'':>8}"
            print(
                f"  {label + ' (' + clock + ')':<34}{r['median_ms']:>8.2f}{r['p90_ms']:>8.2f}{mean}"
            )
    print(
        f"  markers found: full {speed['markers_full']}, pipeline {speed['markers_pipeline']} "
        f"({pipe['full_passes']} full + {pipe['roi_passes']} ROI passes)"
    )
    print()
    print(f"accuracy: 1 neighbour, 1-3 m, <= 50 deg off-axis, random yaw ({args.scenes} scenes)")
    print(
        f"  {'camera':<16}{'range':<8}{'n':>5}{'det. rate':>11}{'median err':>12}{'p90 err':>9}"
        f"{'err/sigma':>11}"
    )
    for key in ("rendered", "rendered_yaw", "rendered_roi", "geometric"):
        res = acc[key]
        assert isinstance(res, dict)
        for rng_name, r in res.items():
            print(
                f"  {key:<16}{rng_name:<8}{r['n']:>5}{100 * r['rate']:>10.1f}%"
                f"{r['median_err_pct']:>11.2f}%{r['p90_err_pct']:>8.2f}%"
                f"{r['err_over_sigma']:>11.2f}"
            )
    render, geo_ms = acc["render_cpu"], acc["geometric_cpu_ms_per_drone"]
    assert isinstance(render, dict) and isinstance(geo_ms, float)
    print(
        f"  render: median {render['median_ms']:.1f} ms/frame; geometric: "
        f"{geo_ms * 1e3:.0f} us/frame (1 drone), CPU time"
    )
    print("  err = |centre estimate - truth| / distance. rendered: full-frame search;")
    print("  rendered_yaw: + the neighbour's broadcast yaw; rendered_roi: ROI pass only, around a")
    print("  prediction 0.1 m off (x2 upscaled for small markers); geometric: 0.25 px corner noise")
    print("  err/sigma: rms per-axis error / reported sigma_m (1 = calibrated, < 1 = conservative)")
    return 0

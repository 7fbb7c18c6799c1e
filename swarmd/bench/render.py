"""``swarmd bench render``: the simulator's rendered camera, its cost and its exact output.

To check that a change to the renderer leaves its frames unchanged, dump from both source trees
(``python -m`` imports the tree it is started in) and compare::

    cd <tree> && python -m swarmd bench render dump frames.npz
    swarmd bench render compare base.npz new.npz

* ``time``: median / p90 wall and thread-CPU time per ``render`` of a realistic scene: the
  default camera (800x600 fisheye, fx = 305.6 px) at 60 Hz, three other drones 1.5-4 m away
  flying small circles at 1 m/s and turning, some of their markers facing the camera, clutter
  background, noise on;
* ``dump``: renders a fixed set of scenes (observer attitudes, servo angles, near / far /
  oblique / off-axis / occluded markers, motion blur and noise on and off, plain and clutter
  backgrounds, fisheye with and without distortion, a distorted pinhole camera) and saves them;
* ``compare``: per scene, the number of differing pixels and the largest difference.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import Attitude, CameraMount
from swarmd.vision.render import RenderedCamera
from swarmd.vision.scene import DronePose

NAME = "render"
HELP = "rendered sim camera: time per frame, or dump / compare frames of fixed scenes"
MARKER_M = 0.1
RADIUS_M = 0.12
MOUNT = CameraMount((0.05, 0.0, -0.08), 0.03)
FISHEYE = CameraModel(305.6, 305.6, 400.0, 300.0, distortion=(0.0,) * 4, model="fisheye")
FISHEYE_K = CameraModel(
    300.0, 302.0, 397.5, 301.0, distortion=(0.03, -0.01, 0.004, -0.001), model="fisheye"
)
PINHOLE = CameraModel(420.0, 421.0, 401.0, 298.0, distortion=(-0.12, 0.03, 0.001, -0.0005, 0.0))


@dataclass(frozen=True)
class Scene:
    observer: DronePose
    servo_rad: float
    drones: tuple[DronePose, ...]
    rate_rad_s: float = 0.0


def _drone(marker_id: int, x: float, y: float, z: float, yaw_deg: float) -> DronePose:
    return DronePose(marker_id, np.array([x, y, z]), Attitude(0.02, -0.03, math.radians(yaw_deg)))


def _scenes() -> Iterator[Scene]:
    rng = np.random.default_rng(5)
    me = DronePose(1, np.zeros(3))
    tilted = DronePose(1, np.array([0.1, -0.2, -1.5]), Attitude(0.08, -0.12, 0.6))
    yield Scene(me, 0.0, ())  # background only
    yield Scene(me, 0.0, (_drone(2, 1.5, 0.0, -0.08, 180.0),))  # one marker square-on
    yield Scene(me, 0.0, (_drone(2, 1.5, 0.0, -0.08, 225.0),))  # two faces at 45 deg
    yield Scene(me, 0.0, (_drone(2, 0.45, 0.05, -0.05, 170.0),))  # very near: large marker
    yield Scene(me, 0.0, (_drone(2, 6.0, 0.5, -0.1, 180.0),))  # far: tiny marker, ss = 4
    yield Scene(me, 0.0, (_drone(2, 1.2, 0.9, -0.1, 265.0),))  # oblique face
    yield Scene(me, 0.2, (_drone(2, 0.6, 1.6, -0.1, 250.0),))  # far off-axis, fisheye edge
    yield Scene(me, 0.0, (_drone(2, 1.2, 0.0, -0.08, 180.0), _drone(3, 2.6, 0.1, -0.08, 175.0)))
    for rate in (0.0, 2.0, 4.0):  # motion blur off / 5 px / 10 px
        yield Scene(me, 0.0, (_drone(2, 1.8, 0.2, -0.08, 180.0),), rate)
    for _ in range(12):  # random: 3 drones 1-4 m, any servo angle and yaw, tilted observer
        obs = tilted if rng.random() < 0.5 else me
        servo = float(rng.uniform(-1.5, 1.5))
        drones = []
        for k in range(3):
            d, b = rng.uniform(1.0, 4.0), rng.uniform(-1.4, 1.4) + servo + obs.attitude.yaw_rad
            pos = obs.pos_ned + d * np.array([math.cos(b), math.sin(b), rng.uniform(-0.3, 0.3)])
            drones.append(
                DronePose(
                    2 + k,
                    pos,
                    Attitude(
                        rng.normal(0, 0.1), rng.normal(0, 0.1), rng.uniform(-math.pi, math.pi)
                    ),
                )
            )
        yield Scene(obs, servo, tuple(drones), float(rng.choice([0.0, 0.0, 3.0])))


def _renderers() -> Iterator[tuple[str, RenderedCamera]]:
    for cam_name, cam in (("fisheye", FISHEYE), ("fisheye_k", FISHEYE_K), ("pinhole", PINHOLE)):
        for bg in ("clutter", "plain"):
            for sigma in (2.0, 0.0):
                name = f"{cam_name}/{bg}/noise{sigma:g}"
                yield (
                    name,
                    RenderedCamera(
                        cam,
                        MOUNT,
                        marker_size_m=MARKER_M,
                        body_radius_m=RADIUS_M,
                        noise_sigma=sigma,
                        exposure_s=0.008,
                        background=bg,
                        seed=11,
                    ),
                )


def dump(path: str) -> None:
    frames: dict[str, NDArray[np.uint8]] = {}
    for name, rc in _renderers():
        for k, s in enumerate(_scenes()):
            frames[f"{name}/{k}"] = rc.render(
                s.observer, s.servo_rad, [s.observer, *s.drones], angular_rate_rad_s=s.rate_rad_s
            )
    np.savez_compressed(path, allow_pickle=False, **frames)
    print(f"{len(frames)} frames -> {path}")


def compare(path_a: str, path_b: str) -> int:
    a, b = np.load(path_a), np.load(path_b)
    if set(a.files) != set(b.files):
        print("different scene sets")
        return 2
    worst, n_diff = 0, 0
    for key in sorted(a.files):
        d = np.abs(a[key].astype(np.int16) - b[key].astype(np.int16))
        if d.any():
            n_diff += 1
            print(f"{key}: {int((d > 0).sum())} px differ, max {int(d.max())}")
        worst = max(worst, int(d.max()))
    print(f"{len(a.files)} frames, {n_diff} differ, max |diff| = {worst} grey levels")
    return 0 if worst == 0 else 1


def timing(frames: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rc = RenderedCamera(FISHEYE, MOUNT, marker_size_m=MARKER_M, body_radius_m=RADIUS_M, seed=seed)
    me = DronePose(1, np.zeros(3))
    base = []
    for k in range(3):  # spread over the view, each turned so one or two faces look back
        d, b = 1.5 + 1.2 * k, math.radians(-40.0 + 40.0 * k)
        pos = d * np.array([math.cos(b), math.sin(b), 0.0]) + (0.0, 0.0, -0.08)
        base.append((pos, b + math.pi + rng.uniform(-0.6, 0.6), rng.uniform(0, 2 * math.pi)))
    wall, cpu = [], []
    for n in range(frames):  # 60 Hz; each drone circles 0.3 m at 1 m/s and turns at 0.5 rad/s
        t = n / 60.0
        drones = [
            DronePose(
                2 + k,
                p + 0.3 * np.array([math.cos(t / 0.3 + ph), math.sin(t / 0.3 + ph), 0.0]),
                Attitude(0.0, 0.0, yaw + 0.5 * t),
            )
            for k, (p, yaw, ph) in enumerate(base)
        ]
        w0, c0 = time.perf_counter(), time.thread_time()
        rc.render(me, 0.0, [me, *drones])
        cpu.append((time.thread_time() - c0) * 1e3)
        wall.append((time.perf_counter() - w0) * 1e3)
    wall, cpu = wall[10:], cpu[10:]  # first frames: texture creation, JIT load
    p90 = float(np.percentile(wall, 90))
    print(
        f"render: median {statistics.median(wall):.3f} ms wall (p90 {p90:.3f}), "
        f"median {statistics.median(cpu):.3f} ms CPU, {len(wall)} frames"
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("time", help="median time per frame of a moving 3-drone scene")
    t.add_argument("--frames", type=int, default=400)
    t.add_argument("--seed", type=int, default=7)
    sub.add_parser("dump", help="render the fixed scenes into an .npz").add_argument("path")
    c = sub.add_parser("compare", help="pixel differences between two dumps (exit 1 if any)")
    c.add_argument("a")
    c.add_argument("b")


def run(args: argparse.Namespace) -> int:
    if args.cmd == "time":
        timing(args.frames, args.seed)
    elif args.cmd == "dump":
        dump(args.path)
    else:
        return compare(args.a, args.b)
    return 0

"""``swarmd bench formation``: controller/reference cost, stability margins, closed-loop accuracy."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any, Literal

import numpy as np

from swarmd.control.closed_loop import LoopSettings, fly
from swarmd.control.config import ControlConfig, FormationConfig, GeofenceConfig, SafetyConfig
from swarmd.control.formation import FormationReference, Phase
from swarmd.control.law import FormationController, observation_weights
from swarmd.control.stability import delay_margin_s, worst_mode

NAME = "formation"
HELP = "formation law: per-call cost, stability margins and closed-loop circle accuracy"

_SAFETY = SafetyConfig(
    max_speed_mps=2.5,
    max_accel_mps2=5.0,
    min_separation_m=0.5,
    geofence=GeofenceConfig(min_ned=(-4.0, -4.0, -3.0), max_ned=(4.0, 4.0, 0.5)),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON instead of tables")
    parser.add_argument("--quick", action="store_true", help="N=4 only, noisy estimates only")
    parser.add_argument("--hold-s", type=float, default=10.0, help="hold phase per flight, s")
    parser.add_argument("--noise-m", type=float, default=0.05, help="relative estimate sigma, m")


def _starts(n: int) -> np.ndarray:
    cols = int(np.ceil(np.sqrt(n)))
    return np.array(
        [
            [(k % cols - (cols - 1) / 2) * 1.2, (k // cols - (cols - 1) / 2) * 1.2, -1.0]
            for k in range(n)
        ]
    )


def _per_call_us(fn: Any, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat * 1e6


def _timings() -> list[dict[str, Any]]:
    rows = []
    for n in (4, 10):
        f = FormationConfig(speed_mps=2.0)
        t0 = time.perf_counter()
        ref = FormationReference(f, _starts(n))
        build_ms = (time.perf_counter() - t0) * 1e3
        t_hold = ref.span(Phase.HOLD).t_start_s + 1.0
        sample = ref.at(t_hold)
        ctrl = FormationController(ControlConfig(), _SAFETY)
        w = observation_weights(n, None, "all")
        rel = sample.pos_ned - sample.pos_ned[0]
        pos, vel = sample.pos_ned[0] + 0.01, sample.vel_ned[0]
        rows.append(
            {
                "n": n,
                "reference_build_ms": build_ms,
                "reference_at_us": _per_call_us(lambda ref=ref, t=t_hold: ref.at(t), 2000),
                "command_us": _per_call_us(
                    lambda c=ctrl, s=sample, r=rel, w=w, p=pos, v=vel: c.command(0, p, v, s, r, w),
                    2000,
                ),
            }
        )
    return rows


def _stability() -> list[dict[str, Any]]:
    c = ControlConfig()
    rows = []
    models: tuple[Literal["di", "velocity"], ...] = ("di", "velocity")
    for model in models:
        rep = worst_mode(c.kp, c.kv, c.kf, rate_hz=c.rate_hz, delay_s=0.05, model=model)
        rows.append(
            {
                "model": model,
                "rate_hz": c.rate_hz,
                "delay_s": 0.05,
                "rho": rep.rho,
                "decay_per_s": rep.decay_rate_per_s,
                "delay_margin_s": delay_margin_s(c.kp, c.kv, c.kf, rate_hz=c.rate_hz, model=model),
            }
        )
    return rows


def _flights(args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    sizes = (4,) if args.quick else (4, 10)
    noises = (args.noise_m,) if args.quick else (0.0, args.noise_m)
    models: tuple[Literal["di", "velocity"], ...] = ("di", "velocity")
    for n in sizes:
        for model in models:
            for noise in noises:
                for speed in (0.5, 1.0, 1.5, 2.0):
                    f = FormationConfig(speed_mps=speed, hold_s=args.hold_s)
                    settings = LoopSettings(model=model, rel_noise_m=noise, rel_delay_s=0.05)
                    result = fly(f, ControlConfig(), _SAFETY, _starts(n), settings)
                    s = result.metrics.summary()
                    rows.append({"n": n, "model": model, "noise_m": noise, "speed_mps": speed, **s})
    return rows


def run(args: argparse.Namespace) -> int:
    timings = _timings()
    stability = _stability()
    flights = _flights(args)
    if args.json:
        print(json.dumps({"timing": timings, "stability": stability, "flights": flights}, indent=2))
        return 0
    print("per-call cost (single thread; the machine may be loaded)")
    print(f"{'N':>3} {'build ms':>9} {'ref.at us':>10} {'command us':>11}")
    for r in timings:
        print(
            f"{r['n']:>3} {r['reference_build_ms']:>9.2f} {r['reference_at_us']:>10.1f} "
            f"{r['command_us']:>11.1f}"
        )
    print("\nlinear stability, default gains, every Laplacian mode lambda in [0, 2]")
    print(
        f"{'vehicle':<9} {'rate Hz':>7} {'delay s':>7} {'rho':>7} {'decay 1/s':>9} {'margin s':>8}"
    )
    for r in stability:
        print(
            f"{r['model']:<9} {r['rate_hz']:>7.0f} {r['delay_s']:>7.3f} {r['rho']:>7.4f} "
            f"{r['decay_per_s']:>9.2f} {r['delay_margin_s']:>8.2f}"
        )
    print(f"\nclosed-loop circle R 1 m, hold {args.hold_s} s, relative estimates 50 ms old")
    print(
        f"{'N':>3} {'vehicle':<9} {'noise m':>7} {'v m/s':>5} {'ang mean':>8} {'ang max':>7} "
        f"{'ang std':>7} {'track rms':>9} {'min dist':>8} {'peak v':>6} {'peak a':>6}"
    )
    for r in flights:
        print(
            f"{r['n']:>3} {r['model']:<9} {r['noise_m']:>7.2f} {r['speed_mps']:>5.1f} "
            f"{r['angle_err_mean_deg']:>8.3f} {r['angle_err_max_deg']:>7.3f} "
            f"{r['angle_err_std_deg']:>7.3f} {r['tracking_hold_rms_m']:>9.4f} "
            f"{r['min_distance_m']:>8.3f} {r['max_speed_mps']:>6.2f} {r['max_accel_mps2']:>6.2f}"
        )
    print("(angles in degrees; distances in m; peak a in m/s^2 of the simulated vehicle)")
    return 0

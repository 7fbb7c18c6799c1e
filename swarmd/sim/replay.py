"""Re-run the estimator on a recorded flight (``swarmd replay FILE``).

From a log written by ``swarmd sim --log``: each drone's recorded estimator inputs are fed to a
fresh :class:`RelativeEstimator` -- initialized on the inputs of the recorded initialization
window, then updated frame by frame -- and the estimates are scored against the recorded truth
over the formation phase, exactly as the simulator scores them. The config used is the one in
the log (``/meta``), optionally with estimator settings changed, so a recorded flight becomes a
test bench for estimator changes.
"""

from __future__ import annotations

import bisect
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from swarmd.config import SwarmConfig
from swarmd.estimation import EstimatorInput, RelativeEstimator
from swarmd.estimation.config import EstimatorConfig
from swarmd.runtime.datums import VioStatus
from swarmd.sim.metrics import RelativeErrors, interpolate_truth
from swarmd.sim.recording import LogFormatError, read_log


def _vec(v: Any) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,):
        raise LogFormatError(f"expected a 3-vector, got {v!r}")
    return a


def input_from_record(r: dict[str, Any]) -> EstimatorInput:
    """The :class:`EstimatorInput` a ``/estimator_input/<i>`` record holds."""
    try:
        return EstimatorInput(
            t=float(r["t"]),
            own_vio=(_vec(r["own_vio"][0]), _vec(r["own_vio"][1])),
            peer_vio={int(j): (_vec(p), _vec(v)) for j, (p, v) in r["peer_vio"].items()},
            detections={int(j): _vec(p) for j, p in r["detections"].items()},
            peer_detections={int(j): _vec(p) for j, p in r["peer_detections"].items()},
            ranges={int(j): float(d) for j, d in r["ranges"].items()},
            detection_sigmas={int(j): float(s) for j, s in r.get("detection_sigmas", {}).items()},
            detection_times={int(j): float(s) for j, s in r.get("detection_times", {}).items()},
            peer_detection_times={
                int(j): float(s) for j, s in r.get("peer_detection_times", {}).items()
            },
            peer_vio_times={int(j): float(s) for j, s in r.get("peer_vio_times", {}).items()},
            own_vio_status=VioStatus(r.get("own_vio_status", "ok")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise LogFormatError(f"bad estimator input record: {exc}") from None


def replay(path: Path | str, *, estimator: EstimatorConfig | None = None) -> dict[str, Any]:
    """Replay the log; returns the relative-error metrics of the replayed estimator (and the
    log's own figures for comparison)."""
    meta: dict[str, Any] | None = None
    inputs: dict[int, list[EstimatorInput]] = defaultdict(list)
    phases: dict[int, list[tuple[float, str]]] = defaultdict(list)
    truth_t: list[float] = []
    truth_pos: list[NDArray[np.float64]] = []
    for topic, _t, rec in read_log(path):
        parts = topic.strip("/").split("/")
        try:
            if parts[0] == "meta":
                meta = rec
            elif parts[0] == "estimator_input":
                inputs[int(parts[1])].append(input_from_record(rec))
            elif parts[0] == "phase":
                phases[int(parts[1])].append((float(rec["t"]), str(rec["phase"])))
            elif parts[0] == "truth":
                truth_t.append(float(rec["t"]))
                truth_pos.append(np.asarray(rec["pos_ned"], dtype=np.float64))
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise LogFormatError(f"{path}: bad {topic} record: {exc!r}") from None
    if meta is None or not truth_t:
        raise LogFormatError(f"{path}: no /meta or /truth records: not a swarmd flight log")
    try:
        cfg = SwarmConfig.model_validate(meta["config"])
    except (KeyError, TypeError, ValidationError) as exc:
        first = str(exc).splitlines()[:2]
        raise LogFormatError(
            f"{path}: /meta holds no valid swarm config: {' '.join(first)}"
        ) from None
    est_cfg = estimator or cfg.estimator
    errors = RelativeErrors()
    for i in range(cfg.n_drones):
        try:
            _replay_drone(i, cfg, est_cfg, inputs, phases, truth_t, truth_pos, errors)
        except (KeyError, IndexError, TypeError, ValueError) as exc:  # inputs of a corrupt log
            raise LogFormatError(
                f"{path}: drone {i}: recorded inputs cannot be replayed: {exc}"
            ) from None
    out: dict[str, Any] = dict(errors.stats())
    out["error_samples"] = errors.n
    out["drones"] = cfg.n_drones
    out["options"] = meta.get("options", {})
    return out


def _replay_drone(
    i: int,
    cfg: SwarmConfig,
    est_cfg: EstimatorConfig,
    inputs: dict[int, list[EstimatorInput]],
    phases: dict[int, list[tuple[float, str]]],
    truth_t: list[float],
    truth_pos: list[NDArray[np.float64]],
    errors: RelativeErrors,
) -> None:
    """Re-run drone ``i``'s estimator on its recorded inputs, adding its errors to ``errors``."""
    changes = sorted(phases.get(i, []))
    t_init = next((t for t, p in changes if p == "ready"), None)
    if t_init is None:
        return
    frames = sorted(inputs.get(i, []), key=lambda f: f.t)
    est = RelativeEstimator(i, cfg.n_drones, est_cfg)
    est.initialize([f for f in frames if t_init - 2 * est_cfg.init_window_s <= f.t <= t_init])
    for f in frames:
        if f.t <= t_init:
            continue
        x = est.update(f)
        if _phase_at(changes, f.t) != "formation":
            continue
        true = interpolate_truth(truth_t, truth_pos, f.t)
        if true is None:
            continue
        for j in range(cfg.n_drones):
            if j != i and np.isfinite(x[j]).all():
                errors.add(x[j] - (true[j] - true[i]))


def _phase_at(changes: list[tuple[float, str]], t: float) -> str:
    k = bisect.bisect_right([c[0] for c in changes], t) - 1
    return changes[k][1] if k >= 0 else "idle"

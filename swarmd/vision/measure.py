"""From detected markers to ``Detection`` datums: p_ij of each seen drone in the level frame.

Per frame, with the servo angle and the attitude interpolated to the image time stamp:

1. every marker centre goes through the chain camera -> body -> level NED
   (:class:`~swarmd.vision.chain.CameraMount`), giving ``m_k`` relative to the own body centre;
2. markers are mapped to drones by id (unknown ids, the own id: dropped and counted);
3. the drone centre ``c`` is recovered from marker *positions* only -- never from the ambiguous
   single-marker orientation. The markers are vertical and face outward along the target's
   body axes, ``m = c + R n`` with horizontal unit ``n`` and ``R = body_radius``:

   * target yaw known (the neighbour broadcasts it; compasses are aligned): ``n`` is the one of
     its four body axes facing the camera best, ``c = m - R n``;
   * two markers of one drone (adjacent faces, ``n1 _|_ n2``): ``n1 + n2`` is the horizontal
     perpendicular of ``w = m2 - m1`` pointing at the camera, with ``|n1 + n2| = sqrt 2``, so
     ``c = (m1 + m2)/2 - (R / sqrt 2) perp(w)`` (used when ``|w|`` matches ``R sqrt 2``);
   * otherwise ``c = m + R h`` with ``h`` the horizontal direction of the viewing ray (exact for
     a marker seen head-on, off by ``2 R sin(alpha/2)`` at viewing angle ``alpha``).

   Several estimates of one drone are fused by inverse-variance weighting.

Uncertainty of one marker: depth from the corner scale, ``sigma_z = z sigma_c / L`` (``L`` the
side in pixels, ``sigma_c = max(corner_sigma_px, reprojection error)``), combined with the
centre-direction error of the method used into a 3-D rms error ``sigma_3d``. The datum's
per-axis ``sigma_m = sigma_3d / sqrt 3``, floored at ``sigma_floor_m``. (On rendered frames the
defaults are conservative: rms per-axis error / sigma_m is about 0.7, see the bench.)
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from swarmd.runtime.datums import Detection
from swarmd.vision.chain import Attitude, CameraMount
from swarmd.vision.detect import MarkerDetection
from swarmd.vision.markers import MARKERS_PER_DRONE

if TYPE_CHECKING:
    from swarmd.config.schema import SwarmConfig

Array = NDArray[np.float64]

_RAY_DIRECTION_SIGMA = 0.45  # x body radius: rms of 2 sin(alpha/2), alpha uniform in +-45 deg
_YAW_DIRECTION_SIGMA = 0.1  # x body radius: target tilt and yaw error
_PAIR_TOLERANCE = 0.5  # |w| within (1 +- this) * R sqrt 2 to use the pair geometry


@dataclass(frozen=True, slots=True)
class CentreEstimate:
    """One estimate of a drone's centre relative to the own body centre (level NED)."""

    centre_ned: Array
    sigma_3d_m: float  # rms of the 3-D error
    method: str  # "yaw", "pair" or "ray"


def _horizontal_unit(v: Array) -> Array | None:
    n = math.hypot(float(v[0]), float(v[1]))
    if n < 1e-9:
        return None
    return np.array([v[0] / n, v[1] / n, 0.0])


class DetectionBuilder:
    """Turns one frame's marker detections into ``Detection`` datums, counting rejections.

    Counters (:attr:`counters`): ``unknown_id``, ``own_id``, ``beyond_range``,
    ``reprojection`` (marker reprojection error above the limit), ``invalid`` (non-finite),
    ``inconsistent`` (markers of one id further apart than one body allows: ``|m_a - m_b| >
    2 R + 3 hypot(sigma_a, sigma_b)`` with the depth sigmas -- a false decode, a reflection or
    another swarm's drone with that id; the drone is left out of the frame rather than averaged).
    """

    def __init__(
        self,
        *,
        self_index: int,
        marker_to_index: Mapping[int, int],
        mount: CameraMount,
        body_radius_m: float,
        max_range_m: float,
        corner_sigma_px: float = 0.25,
        max_reproj_err_px: float = 3.0,
        sigma_floor_m: float = 0.01,
        source: str = "vision",
    ) -> None:
        self.self_index = self_index
        self.marker_to_index = dict(marker_to_index)
        self.own_marker_ids = {m for m, i in self.marker_to_index.items() if i == self_index}
        self.mount = mount
        self.body_radius_m = body_radius_m
        self.max_range_m = max_range_m
        self.corner_sigma_px = corner_sigma_px
        self.max_reproj_err_px = max_reproj_err_px
        self.sigma_floor_m = sigma_floor_m
        self.source = source
        self.counters: Counter[str] = Counter()

    @classmethod
    def from_config(cls, cfg: SwarmConfig, self_index: int) -> DetectionBuilder:
        v = cfg.vision
        return cls(
            self_index=self_index,
            marker_to_index={d.marker_id: d.index for d in cfg.drones},
            mount=CameraMount.from_config(cfg.drone(self_index).camera),
            body_radius_m=v.body_radius_m,
            max_range_m=v.max_range_m,
            corner_sigma_px=v.corner_sigma_px,
            max_reproj_err_px=v.max_reproj_err_px,
            sigma_floor_m=v.sigma_floor_m,
        )

    def build(
        self,
        t: float,
        markers: Sequence[MarkerDetection],
        servo_angle_rad: float,
        attitude: Attitude,
        peer_yaw_rad: Mapping[int, float] | None = None,
    ) -> list[Detection]:
        """The ``Detection`` of every drone seen in one frame exposed at ``t``."""
        by_peer: dict[int, list[MarkerDetection]] = {}
        for m in markers:
            peer = self.marker_to_index.get(m.marker_id)
            if m.marker_id in self.own_marker_ids:
                self.counters["own_id"] += 1
            elif peer is None:
                self.counters["unknown_id"] += 1
            elif not np.isfinite(m.position_cam).all():
                self.counters["invalid"] += 1
            elif m.quality.reproj_err_px > self.max_reproj_err_px:
                self.counters["reprojection"] += 1
            else:
                by_peer.setdefault(peer, []).append(m)
        out: list[Detection] = []
        if not by_peer:
            return out
        # the chain's mount.lens_ned / mount.cam_to_ned, with the rotations built once per frame
        r_ned_frd = attitude.r_ned_frd()
        r_frd_cam = self.mount.r_frd_cam(servo_angle_rad)
        lens_frd = self.mount.lens_frd(servo_angle_rad)
        lens_ned = r_ned_frd @ lens_frd
        for peer, group in sorted(by_peer.items()):
            pts_cam = np.array([m.position_cam for m in group])
            markers_ned = (pts_cam @ r_frd_cam.T + lens_frd) @ r_ned_frd.T
            if len(group) > 1 and not self._one_body(group, markers_ned):
                self.counters["inconsistent"] += 1
                continue
            yaw = None if peer_yaw_rad is None else peer_yaw_rad.get(peer)
            est = self.estimate_centre(group, markers_ned, lens_ned, yaw)
            if est is None or not np.isfinite(est.centre_ned).all():
                self.counters["invalid"] += 1
                continue
            if math.sqrt(float(est.centre_ned @ est.centre_ned)) > self.max_range_m:
                self.counters["beyond_range"] += 1
                continue
            out.append(
                Detection(
                    t=t,
                    source=self.source,
                    peer=peer,
                    rel_pos_ned=est.centre_ned,
                    sigma_m=max(self.sigma_floor_m, est.sigma_3d_m / math.sqrt(3.0)),
                    n_markers=len(group),
                    reproj_err_px=max(m.quality.reproj_err_px for m in group),
                )
            )
        return out

    def _one_body(self, group: Sequence[MarkerDetection], markers_ned: Array) -> bool:
        """Whether every two markers of ``group`` can sit on one body (see the class doc)."""
        sig = [self._depth_sigma(m) for m in group]
        for a in range(len(group)):
            for b in range(a + 1, len(group)):
                d = markers_ned[a] - markers_ned[b]
                if math.sqrt(float(d @ d)) > 2.0 * self.body_radius_m + 3.0 * math.hypot(
                    sig[a], sig[b]
                ):
                    return False
        return True

    def _depth_sigma(self, m: MarkerDetection) -> float:
        q = m.quality
        sigma_c = max(self.corner_sigma_px, q.reproj_err_px)
        return q.distance_m * sigma_c / max(q.side_px, 1.0)

    def estimate_centre(
        self,
        group: Sequence[MarkerDetection],
        markers_ned: Array,
        lens_ned: Array,
        target_yaw_rad: float | None = None,
    ) -> CentreEstimate | None:
        """Fused centre of one drone from its markers' level-frame positions (see module doc)."""
        r = self.body_radius_m
        sig_depth = [self._depth_sigma(m) for m in group]
        estimates: list[CentreEstimate] = []
        if target_yaw_rad is not None and math.isfinite(target_yaw_rad):
            normals = [
                np.array([math.cos(a), math.sin(a), 0.0])
                for a in (target_yaw_rad + k * math.pi / 2 for k in range(MARKERS_PER_DRONE))
            ]
            to_lens = [lens_ned - m for m in markers_ned]
            facing = [[float(v @ d) for v in normals] for d in to_lens]  # n_k . (lens - marker)
            chosen = [normals[max(range(len(normals)), key=f.__getitem__)] for f in facing]
            if len(group) == 2:  # two faces: the assignment whose centres agree best
                centres0 = [markers_ned[0] - r * a for a in normals]
                centres1 = [markers_ned[1] - r * b for b in normals]
                pairs = []
                for ia, a in enumerate(normals):
                    if not facing[0][ia] > 0:
                        continue
                    for ib, b in enumerate(normals):
                        if ia != ib and facing[1][ib] > 0:
                            gap = centres0[ia] - centres1[ib]
                            pairs.append((math.sqrt(float(gap @ gap)), a, b))
                if pairs:
                    _, a, b = min(pairs, key=lambda p: p[0])
                    chosen = [a, b]
            for m_ned, s, n in zip(markers_ned, sig_depth, chosen, strict=True):
                sig = math.hypot(s, _YAW_DIRECTION_SIGMA * r)
                estimates.append(CentreEstimate(m_ned - r * n, sig, "yaw"))
        elif len(group) == 2:
            pair = self._pair_centre(markers_ned, lens_ned)
            if pair is not None:
                sig = math.sqrt((sig_depth[0] ** 2 + sig_depth[1] ** 2) / 2)
                estimates.append(CentreEstimate(pair, sig, "pair"))
        if not estimates:
            for m_ned, s in zip(markers_ned, sig_depth, strict=True):
                h = _horizontal_unit(m_ned - lens_ned)
                if h is None:
                    continue
                sig = math.hypot(s, _RAY_DIRECTION_SIGMA * r)
                estimates.append(CentreEstimate(m_ned + r * h, sig, "ray"))
        if not estimates:
            return None
        if len(estimates) == 1:
            return estimates[0]
        w = np.array([1.0 / e.sigma_3d_m**2 for e in estimates])
        centre = np.sum([wi * e.centre_ned for wi, e in zip(w, estimates, strict=True)], axis=0)
        return CentreEstimate(
            centre / w.sum(), float(1.0 / math.sqrt(w.sum())), estimates[0].method
        )

    def _pair_centre(self, markers_ned: Array, lens_ned: Array) -> Array | None:
        r = self.body_radius_m
        m1, m2 = markers_ned[0], markers_ned[1]
        w = m2 - m1
        sep = math.hypot(float(w[0]), float(w[1]))
        if r <= 0 or abs(sep - r * math.sqrt(2)) > _PAIR_TOLERANCE * r * math.sqrt(2):
            return None
        perp = np.array([-w[1] / sep, w[0] / sep, 0.0])
        mid = (m1 + m2) / 2
        if float(perp @ (lens_ned - mid)) < 0:
            perp = -perp
        return np.asarray(mid - (r / math.sqrt(2)) * perp, dtype=np.float64)

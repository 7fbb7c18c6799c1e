"""``SwarmConfig``: the one file, identical on every drone, that describes the swarm.

Each layer owns the schema of its section (``swarmd.<layer>.config``); this module composes them
and performs the cross-section checks (unique ids, formation inside the geofence, ...).
"""

from __future__ import annotations

import contextlib
import ipaddress
import math
import os
import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from swarmd.comms.codec import state_message_size
from swarmd.comms.config import CommsConfig
from swarmd.config.base import Section
from swarmd.control.config import ControlConfig, FormationConfig, SafetyConfig
from swarmd.estimation.config import EstimatorConfig
from swarmd.flight.config import FlightConfig
from swarmd.planning.config import GapConfig
from swarmd.servo.control_table import servo_model
from swarmd.sim.config import SimConfig
from swarmd.sitl.config import SitlConfig
from swarmd.uwb.config import UwbConfig
from swarmd.vio.config import VioConfig
from swarmd.vision.config import CameraConfig, ServoConfig, VisionConfig
from swarmd.vision.markers import aruco_dictionary


class SecretError(Exception):
    """The swarm key could not be read."""


class SwarmSection(Section):
    """Swarm identity and where its shared secret lives (never in the TOML itself)."""

    name: str = Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_.-]+$")
    id: int = Field(1, ge=0, le=65535, description="numeric swarm id carried in every message")
    secret_file: Path | None = Field(None, description="file holding the key (mode 0600)")
    secret_env: str | None = Field("SWARMD_KEY", description="environment variable with the key")

    def read_secret(self) -> bytes:
        """Return the swarm key: ``secret_file`` if set, else ``secret_env`` (>= 16 bytes).

        Under systemd, ``$CREDENTIALS_DIRECTORY/swarm.key`` is used when ``secret_file`` is a bare
        file name.
        """
        key: bytes | None = None
        if self.secret_file is not None:
            path = self.secret_file
            cred_dir = os.environ.get("CREDENTIALS_DIRECTORY")
            if not path.is_absolute() and cred_dir:
                path = Path(cred_dir) / path
            try:
                key = path.read_bytes().strip()
            except OSError as exc:
                raise SecretError(f"cannot read swarm key file {path}: {exc.strerror}") from exc
        elif self.secret_env:
            env = os.environ.get(self.secret_env)
            if env is None:
                raise SecretError(f"swarm key variable {self.secret_env} is not set")
            key = env.strip().encode()
        if not key:
            raise SecretError("no swarm key configured (set swarm.secret_file or swarm.secret_env)")
        if len(key) < 16:
            raise SecretError(f"swarm key is {len(key)} bytes; at least 16 are required")
        return key


class DroneConfig(Section):
    """One drone of the swarm."""

    index: int = Field(ge=0, description="0-based swarm index; drones are listed in index order")
    name: str = Field(min_length=1, max_length=32)
    marker_id: int = Field(ge=0, description="ArUco id of the drone's four markers")
    uwb_node_id: int = Field(ge=0, le=255, description="LinkTrack node id")
    mavlink_url: str = Field(description="MAVSDK connection URL, e.g. udpin://0.0.0.0:14540")
    start_ned: tuple[float, float, float] | None = Field(
        None, description="nominal start position in the common frame (simulator, previews), m"
    )
    camera: CameraConfig = CameraConfig()
    servo: ServoConfig = ServoConfig()


class SwarmConfig(Section):
    """The whole swarm: identity, drones, formation, and every layer's settings."""

    swarm: SwarmSection
    drones: list[DroneConfig] = Field(min_length=2)
    formation: FormationConfig = FormationConfig()
    gap: GapConfig = GapConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    control: ControlConfig = ControlConfig()
    safety: SafetyConfig = SafetyConfig()
    vision: VisionConfig = VisionConfig()
    comms: CommsConfig = CommsConfig()
    uwb: UwbConfig = UwbConfig()
    vio: VioConfig = VioConfig()
    flight: FlightConfig = FlightConfig()
    sim: SimConfig = SimConfig()
    sitl: SitlConfig = SitlConfig()

    @property
    def n_drones(self) -> int:
        return len(self.drones)

    @property
    def link_payload_bytes(self) -> int:
        """The largest swarm message: ``comms.max_payload_bytes``, capped by the LinkTrack's
        ``uwb.max_tx_bytes`` when the link runs over UWB."""
        if self.comms.transport == "uwb":
            return min(self.comms.max_payload_bytes, self.uwb.max_tx_bytes)
        return self.comms.max_payload_bytes

    def drone(self, index: int) -> DroneConfig:
        """The drone with swarm index ``index`` (raises ``KeyError`` naming the valid range)."""
        if not 0 <= index < len(self.drones):
            raise KeyError(f"drone {index} is not in this swarm (0..{len(self.drones) - 1})")
        return self.drones[index]

    @model_validator(mode="after")
    def _cross_checks(self) -> SwarmConfig:
        errors: list[str] = []
        indices = [d.index for d in self.drones]
        if indices != list(range(len(self.drones))):
            errors.append(
                f"drones: indices must be 0..{len(self.drones) - 1} in order, got {indices}"
            )
        for attr in ("name", "marker_id", "uwb_node_id", "mavlink_url"):
            values = [getattr(d, attr) for d in self.drones]
            dup = sorted({str(v) for v in values if values.count(v) > 1})
            if dup:
                errors.append(f"drones: duplicate {attr} {', '.join(dup)}")
        if self.vio.backend == "sitl" and self.comms.transport != "udp":
            errors.append("vio.backend 'sitl' needs comms.transport 'udp' (the radio on loopback)")
        full = state_message_size(len(self.drones) - 1)
        if full > self.link_payload_bytes:
            errors.append(
                f"drones: {len(self.drones)} drones need {full} B state messages (seeing every "
                f"neighbour), beyond the {self.link_payload_bytes} B link payload"
            )
        errors += _formation_errors(self)
        errors += _rate_errors(self)
        errors += _device_errors(self)
        top = self.comms.udp_port + len(self.drones)  # unicast: drone i on +i, the operator on +N
        if self.comms.transport == "udp" and self.comms.udp_mode == "unicast" and top > 65535:
            errors.append(
                f"comms.udp_port {self.comms.udp_port}: unicast uses ports up to udp_port + "
                f"{len(self.drones)} = {top}, above 65535"
            )
        if errors:
            raise ValueError("; ".join(errors))
        return self


#: MAVSDK's connection URL forms (``CliArg``): network ``udp(in|out)``/``tcp(in|out)`` with a
#: host and port (``udp``/``tcp`` are MAVSDK 1's names), or a serial device with an optional baud.
_MAVLINK_URL = re.compile(
    r"^(?:(?:udpin|udpout|udp|tcpin|tcpout|tcp)://[^:/\s]+:\d{1,5}"
    r"|serial(?:_flowcontrol)?:///?[^:\s]+(?::\d+)?)$"
)


def _device_errors(cfg: SwarmConfig) -> list[str]:
    """What would only fail on the drone, at run time: the marker dictionary and ids, the MAVSDK
    URLs, the servo model against the bus protocol, the UDP addresses, the take-off height."""
    errors: list[str] = []
    try:
        size = aruco_dictionary(cfg.vision.dictionary).bytesList.shape[0]
    except ValueError as exc:
        errors.append(f"vision.dictionary: {exc}")
    else:
        errors += [
            f"drones[{d.index}].marker_id {d.marker_id} is not in {cfg.vision.dictionary} "
            f"(ids 0..{size - 1})"
            for d in cfg.drones
            if d.marker_id >= size
        ]
    for d in cfg.drones:
        if not _MAVLINK_URL.match(d.mavlink_url):
            errors.append(
                f"drones[{d.index}].mavlink_url {d.mavlink_url!r} is not a MAVSDK URL "
                "(udpin://host:port, udpout://, tcpin://, tcpout://, serial:///dev/ttyX:baud)"
            )
        try:
            servo_model(d.servo.model, cfg.vision.servo_protocol)
        except ValueError as exc:
            errors.append(f"drones[{d.index}].servo.model {d.servo.model!r}: {exc}")
    c = cfg.comms
    if c.transport == "udp":
        for name, value in (("udp_group", c.udp_group), ("udp_interface", c.udp_interface)):
            try:
                ipaddress.ip_address(value)
            except ValueError:
                errors.append(f"comms.{name} {value!r} is not an IP address")
        with contextlib.suppress(ValueError):
            if c.udp_mode == "multicast" and not ipaddress.ip_address(c.udp_group).is_multicast:
                errors.append(f"comms.udp_group {c.udp_group} is not a multicast address")
    if cfg.comms.transport == "uwb" and cfg.uwb.port == cfg.vision.servo_port:
        errors.append(f"uwb.port and vision.servo_port are both {cfg.uwb.port}")
    errors += _start_errors(cfg)
    z = -cfg.flight.takeoff_altitude_m
    g = cfg.safety.geofence
    if not g.min_ned[2] + cfg.safety.geofence_margin_m <= z <= g.max_ned[2]:
        errors.append(
            f"flight.takeoff_altitude_m {cfg.flight.takeoff_altitude_m} m is outside the geofence "
            f"(down {g.min_ned[2]:.2f}..{g.max_ned[2]:.2f} m, {cfg.safety.geofence_margin_m} m "
            "margin): the take-off could never end"
        )
    return errors


def _start_errors(cfg: SwarmConfig) -> list[str]:
    """The drones start on the ground inside the geofence, apart, and in camera range of their
    formation neighbours."""
    errors: list[str] = []
    if [d.index for d in cfg.drones] != list(range(cfg.n_drones)):
        return errors  # reported already; the starts are indexed by drone index
    g = cfg.safety.geofence
    if g.max_ned[2] < 0.0:
        errors.append(
            f"safety.geofence: max_ned D {g.max_ned[2]} is above the ground (D 0), where the "
            "drones start"
        )
    starts = nominal_starts_ned(cfg)
    for i, p in enumerate(starts):
        if any(not g.min_ned[k] <= p[k] <= g.max_ned[k] for k in range(2)):
            errors.append(
                f"drones[{i}].start_ned N {p[0]:.2f} E {p[1]:.2f} m is outside the geofence"
            )
    sep = cfg.safety.min_separation_m
    for i in range(len(starts)):
        for j in range(i + 1, len(starts)):
            d = float(np.linalg.norm(starts[i, :2] - starts[j, :2]))
            if d < sep:
                errors.append(
                    f"drones[{i}] and drones[{j}] start {d:.2f} m apart, below "
                    f"safety.min_separation_m {sep:.2f} m"
                )
    spacing = _min_slot_spacing(cfg) if cfg.formation.shape != "offsets" else 0.0
    if cfg.vision.max_range_m < spacing:
        errors.append(
            f"vision.max_range_m {cfg.vision.max_range_m} is below the closest formation slots' "
            f"spacing {spacing:.2f} m: no camera would see a neighbour"
        )
    return errors


def _rate_errors(cfg: SwarmConfig) -> list[str]:
    """A loop must refresh its output at least twice within the timeout that calls it stale:
    slower, every take-off would end in the failsafe hold."""
    errors = []
    for rate, name, timeout, tname in (
        (cfg.control.rate_hz, "control.rate_hz", cfg.safety.setpoint_timeout_s, "setpoint"),
        (cfg.estimator.rate_hz, "estimator.rate_hz", cfg.safety.estimate_timeout_s, "estimate"),
    ):
        if 2.0 / rate > timeout:
            errors.append(
                f"{name} {rate:g} Hz is too slow for safety.{tname}_timeout_s {timeout:g} s "
                f"(needs >= {2.0 / timeout:g} Hz: two outputs per timeout)"
            )
    return errors


def nominal_starts_ned(cfg: SwarmConfig) -> NDArray[np.float64]:
    """Start positions (N, 3) on the ground, common NED: each drone's ``start_ned``, else a
    1.5 m spaced line along East (simulator, previews, pointing before the initialization)."""
    starts = np.zeros((cfg.n_drones, 3))
    for d in cfg.drones:
        starts[d.index] = d.start_ned if d.start_ned is not None else (0.0, 1.5 * d.index, 0.0)
    starts[:, 2] = 0.0
    return starts


def formation_extent_ned(cfg: SwarmConfig) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Axis-aligned box (min_ned, max_ned) that the formation's slots sweep during flight."""
    f = cfg.formation
    n = cfg.n_drones
    cx, cy, _ = f.center_ned
    z = -f.altitude_m
    if f.shape == "circle":
        pts = [(cx - f.size_m, cy - f.size_m), (cx + f.size_m, cy + f.size_m)]
    else:
        if f.shape == "line":
            offs = [((k - (n - 1) / 2) * f.size_m, 0.0) for k in range(n)]
        elif f.shape == "grid":
            rows = math.ceil(n / f.columns)
            offs = [
                (
                    (k % f.columns - (f.columns - 1) / 2) * f.size_m,
                    (k // f.columns - (rows - 1) / 2) * f.size_m,
                )
                for k in range(n)
            ]
        else:
            offs = [(o[0], o[1]) for o in f.offsets_ned]
        h = math.radians(f.heading_deg)
        dx, dy = f.path_length_m * math.cos(h), f.path_length_m * math.sin(h)
        pts = []
        for ox, oy in offs:
            pts.append((cx + ox, cy + oy))
            pts.append((cx + ox + dx, cy + oy + dy))
    xs = [p[0] for p in pts]
    ys = [p[1] for p in pts]
    return (min(xs), min(ys), z), (max(xs), max(ys), z)


def _formation_errors(cfg: SwarmConfig) -> list[str]:
    f = cfg.formation
    errors: list[str] = []
    if f.shape == "offsets" and len(f.offsets_ned) != cfg.n_drones:
        errors.append(
            f"formation.offsets_ned: {len(f.offsets_ned)} offsets for {cfg.n_drones} drones"
        )
        return errors
    lo, hi = formation_extent_ned(cfg)
    g = cfg.safety.geofence
    margin = cfg.safety.min_separation_m / 2
    outside = [
        k for k in range(3) if lo[k] - margin < g.min_ned[k] or hi[k] + margin > g.max_ned[k]
    ]
    if outside:
        spans = ", ".join(f"{'NED'[k]} {lo[k]:.2f}..{hi[k]:.2f} m" for k in outside)
        fence = ", ".join(f"{'NED'[k]} {g.min_ned[k]:.2f}..{g.max_ned[k]:.2f} m" for k in outside)
        errors.append(
            f"formation: spans {spans}, outside the geofence {fence} (with {margin:.2f} m margin)"
        )
    spacing = _min_slot_spacing(cfg)
    if spacing < cfg.safety.min_separation_m:
        errors.append(
            f"formation: slots {spacing:.2f} m apart, below safety.min_separation_m "
            f"{cfg.safety.min_separation_m:.2f} m"
        )
    if f.speed_mps > cfg.safety.max_speed_mps:
        errors.append(
            f"formation.speed_mps {f.speed_mps} exceeds safety.max_speed_mps {cfg.safety.max_speed_mps}"
        )
    if f.accel_max_mps2 > cfg.safety.max_accel_mps2:
        errors.append(
            f"formation.accel_max_mps2 {f.accel_max_mps2} exceeds safety.max_accel_mps2 "
            f"{cfg.safety.max_accel_mps2}"
        )
    if f.shape == "circle" and f.speed_mps > 0:
        centripetal = f.speed_mps**2 / f.size_m
        if centripetal > f.accel_max_mps2:
            errors.append(
                f"formation: circle at {f.speed_mps} m/s needs {centripetal:.2f} m/s^2 centripetal, "
                f"above accel_max_mps2 {f.accel_max_mps2}"
            )
    return errors


def _min_slot_spacing(cfg: SwarmConfig) -> float:
    f = cfg.formation
    n = cfg.n_drones
    if f.shape == "circle":
        return 2 * f.size_m * math.sin(math.pi / n)
    if f.shape in ("line", "grid"):
        return f.size_m
    pts = f.offsets_ned
    return min(
        math.dist(pts[a][:2], pts[b][:2]) for a in range(len(pts)) for b in range(a + 1, len(pts))
    )

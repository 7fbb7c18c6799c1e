"""Plausible config mistakes: each one gives exactly one clear line (TOML path: message).

Every row starts from ``configs/circle4.toml`` (valid), makes one mistake a user could really
write, and asserts the complete list of lines ``swarmd config check`` would print for it.
"""

from __future__ import annotations

import copy
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from swarmd.config import ConfigError, parse_config
from swarmd.config.schema import SecretError, SwarmSection

Doc = dict[str, Any]


def put(path: str, value: Any) -> Callable[[Doc], None]:
    """Set ``value`` at a dotted TOML path (``drones.1.servo``: list indices as numbers)."""

    def edit(doc: Doc) -> None:
        node: Any = doc
        keys: list[str | int] = [int(k) if k.isdigit() else k for k in path.split(".")]
        for k in keys[:-1]:
            node = node[k] if isinstance(k, int) else node.setdefault(k, {})
        node[keys[-1]] = value

    return edit


def formation(**values: Any) -> Callable[[Doc], None]:
    return lambda doc: doc["formation"].update(values)


def swap_indices(doc: Doc) -> None:
    doc["drones"][0]["index"], doc["drones"][1]["index"] = 1, 0


def drop(path: str) -> Callable[[Doc], None]:
    def edit(doc: Doc) -> None:
        node: Any = doc
        keys: list[str | int] = [int(k) if k.isdigit() else k for k in path.split(".")]
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]

    return edit


UDP_UNICAST = {"transport": "udp", "udp_mode": "unicast"}
MISTAKES: list[Any] = [
    # wrong types
    ("marker id with a fraction", put("drones.1.marker_id", 2.5),
     ["drones[1].marker_id: Input should be a valid integer, got a number with a fractional part"]),
    ("hold time with a unit", put("formation.hold_s", "30s"),
     ["formation.hold_s: Input should be a valid number, unable to parse string as a number"]),
    ("geofence as a list", put("safety.geofence", [-4.0, 4.0]),
     ["safety.geofence: Input should be a valid dictionary or instance of GeofenceConfig"]),
    ("offsets as one flat list", formation(shape="offsets", offsets_ned=[0.0, 1.0, 0.0]),
     ["formation.offsets_ned: expected a list of [north, east, down] offsets in m, "
      "but item(s) [0, 1, 2] are not 3 numbers"]),
    # out of range
    ("negative broadcast rate", put("comms.rate_hz", -25.0),
     ["comms.rate_hz: Input should be greater than 0"]),
    ("controller rate zero", put("control.rate_hz", 0),
     ["control.rate_hz: Input should be greater than 0"]),
    ("controller slower than its setpoint timeout", put("control.rate_hz", 2.0),
     ["control.rate_hz 2 Hz is too slow for safety.setpoint_timeout_s 0.3 s (needs >= 6.66667 Hz: "
      "two outputs per timeout)"]),
    ("estimator slower than its estimate timeout", put("estimator.rate_hz", 1.5),
     ["estimator.rate_hz 1.5 Hz is too slow for safety.estimate_timeout_s 0.5 s (needs >= 4 Hz: "
      "two outputs per timeout)"]),
    ("an infinite timeout", put("safety.vio_timeout_s", float("inf")),
     ["safety.vio_timeout_s: Input should be a finite number"]),
    ("nan in the formation centre", formation(center_ned=[float("nan"), 0.0, -1.0]),
     ["formation.center_ned[0]: Input should be a finite number"]),
    ("nan yaw", put("control.yaw_deg", float("nan")),
     ["control.yaw_deg: Input should be a finite number"]),
    ("negative separation", put("safety.min_separation_m", -0.5),
     ["safety.min_separation_m: Input should be greater than 0"]),
    ("swarm id above 16 bits", put("swarm.id", 70000),
     ["swarm.id: Input should be less than or equal to 65535"]),
    ("udp port above 65535", put("comms.udp_port", 70000),
     ["comms.udp_port: Input should be less than 65536"]),
    ("unicast ports past 65535", put("comms", {**UDP_UNICAST, "udp_port": 65534}),
     ["comms.udp_port 65534: unicast uses ports up to udp_port + 4 = 65538, above 65535"]),
    ("servo id 254 (broadcast)", put("drones.0.servo", {"id": 254}),
     ["drones[0].servo.id: Input should be less than or equal to 252"]),
    ("servo min above max", put("drones.1.servo", {"min_deg": 100.0, "max_deg": -100.0}),
     ["drones[1].servo: min_deg 100.0 must be below max_deg -100.0"]),
    ("geofence min above max",
     put("safety.geofence", {"min_ned": [4.0, -4.0, -3.0], "max_ned": [-4.0, 4.0, 0.5]}),
     ["safety.geofence: min_ned N 4.0 must be below max_ned N -4.0"]),
    ("principal point outside the image", put("drones.0.camera", {"cx_px": 900.0}),
     ["drones[0].camera: principal point (cx_px, cy_px) = (900.0, 300.0) must lie inside the "
      "800x600 image"]),
    ("fisheye with 2 coefficients", put("drones.0.camera", {"distortion": [0.1, 0.0]}),
     ["drones[0].camera: fisheye distortion needs exactly 4 coefficients (k1..k4)"]),
    # names and keys
    ("unknown shape", formation(shape="triangle"),
     ["formation.shape: Input should be 'circle', 'line', 'grid' or 'offsets'"]),
    ("failsafe action from another autopilot", put("safety.failsafe_action", "return_to_launch"),
     ["safety.failsafe_action: Input should be 'hold_then_land', 'land' or 'hold'"]),
    ("typo in a key", formation(speed_mp=1.0), ["formation.speed_mp: unknown key"]),
    ("the key itself in the TOML", put("swarm.key", "0123456789abcdef"),
     ["swarm.key: unknown key"]),
    ("swarm name with a space", put("swarm.name", "my swarm"),
     ["swarm.name: String should match pattern '^[A-Za-z0-9_.-]+$'"]),
    ("servo protocol 3", put("vision.servo_protocol", 3),
     ["vision.servo_protocol: Input should be 1 or 2"]),
    ("udp peer by host name", put("comms", {**UDP_UNICAST, "udp_peers": ["localhost:47100"]}),
     ["comms.udp_peers: udp peer 'localhost:47100': 'localhost' does not appear to be an IPv4 or "
      "IPv6 address (numeric addresses only: no DNS in flight)"]),
    ("udp peer without port", put("comms", {**UDP_UNICAST, "udp_peers": ["127.0.0.1"]}),
     ["comms.udp_peers: udp peer '127.0.0.1' is not \"host:port\""]),
    ("missing [swarm]", drop("swarm"), ["swarm: required key is missing"]),
    ("drone without mavlink_url", drop("drones.2.mavlink_url"),
     ["drones[2].mavlink_url: required key is missing"]),
    # the drones
    ("duplicate marker id", put("drones.3.marker_id", 1), ["drones: duplicate marker_id 1"]),
    ("duplicate uwb node id", put("drones.3.uwb_node_id", 0), ["drones: duplicate uwb_node_id 0"]),
    ("duplicate mavlink url", put("drones.3.mavlink_url", "udpin://0.0.0.0:14540"),
     ["drones: duplicate mavlink_url udpin://0.0.0.0:14540"]),
    ("indices out of order", swap_indices,
     ["drones: indices must be 0..3 in order, got [1, 0, 2, 3]"]),
    ("a swarm of one", lambda doc: doc.update(drones=doc["drones"][:1]),
     ["drones: List should have at least 2 items after validation, not 1"]),
    # cross-section
    ("circle too fast for its radius", formation(speed_mps=2.5),
     ["formation: circle at 2.5 m/s needs 6.25 m/s^2 centripetal, above accel_max_mps2 4.0"]),
    ("offsets count mismatch", formation(shape="offsets", offsets_ned=[[0, 0, 0], [1, 0, 0], [0, 1, 0]]),
     ["formation.offsets_ned: 3 offsets for 4 drones"]),
    ("formation faster than the safety limit", formation(shape="line", speed_mps=3.0),
     ["formation.speed_mps 3.0 exceeds safety.max_speed_mps 2.5"]),
    ("reference accel above the safety limit", formation(accel_max_mps2=6.0),
     ["formation.accel_max_mps2 6.0 exceeds safety.max_accel_mps2 5.0"]),
    ("line slots closer than the separation", formation(shape="line", size_m=0.3),
     ["formation: slots 0.30 m apart, below safety.min_separation_m 0.50 m"]),
    ("sitl backend over the uwb radio", put("vio.backend", "sitl"),
     ["vio.backend 'sitl' needs comms.transport 'udp' (the radio on loopback)"]),
    ("link payload too small for the swarm", put("comms.max_payload_bytes", 80),
     ["drones: 4 drones need 93 B state messages (seeing every neighbour), beyond the 80 B link "
      "payload"]),
    ("formation bigger than the geofence", formation(size_m=3.9),
     ["formation: spans N -3.90..3.90 m, E -3.90..3.90 m, outside the geofence N -4.00..4.00 m, "
      "E -4.00..4.00 m (with 0.25 m margin)"]),
    # what would only fail on the drone
    ("dictionary name with a typo", put("vision.dictionary", "DICT_4X4_5O"),
     ["vision.dictionary: unknown ArUco dictionary 'DICT_4X4_5O'"]),
    ("marker id beyond the dictionary", put("drones.3.marker_id", 77),
     ["drones[3].marker_id 77 is not in DICT_4X4_50 (ids 0..49)"]),
    ("mavlink url without a scheme", put("drones.0.mavlink_url", "localhost"),
     ["drones[0].mavlink_url 'localhost' is not a MAVSDK URL (udpin://host:port, udpout://, "
      "tcpin://, tcpout://, serial:///dev/ttyX:baud)"]),
    ("AX servo on the protocol 2.0 bus", put("drones.1.servo", {"model": "ax"}),
     ["drones[1].servo.model 'ax': AX-series servos speak protocol 1.0 only (set servo_protocol "
      "= 1)"]),
    ("unicast address as the multicast group", put("comms", {"transport": "udp", "udp_group": "10.0.0.1"}),
     ["comms.udp_group 10.0.0.1 is not a multicast address"]),
    ("interface by name", put("comms", {"transport": "udp", "udp_interface": "wlan0"}),
     ["comms.udp_interface 'wlan0' is not an IP address"]),
    ("take-off above the geofence", put("flight.takeoff_altitude_m", 10.0),
     ["flight.takeoff_altitude_m 10.0 m is outside the geofence (down -3.00..0.50 m, 0.2 m "
      "margin): the take-off could never end"]),
    ("geofence that ends above the ground",
     put("safety.geofence", {"min_ned": [-4.0, -4.0, -3.0], "max_ned": [4.0, 4.0, -0.5]}),
     ["safety.geofence: max_ned D -0.5 is above the ground (D 0), where the drones start"]),
    ("two drones on one start", put("drones.1.start_ned", [-1.5, -1.5, 0.0]),
     ["drones[0] and drones[1] start 0.00 m apart, below safety.min_separation_m 0.50 m"]),
    ("start outside the geofence", put("drones.2.start_ned", [9.0, 0.0, 0.0]),
     ["drones[2].start_ned N 9.00 E 0.00 m is outside the geofence"]),
    ("camera range below the slot spacing", put("vision.max_range_m", 0.5),
     ["vision.max_range_m 0.5 is below the closest formation slots' spacing 1.41 m: no camera "
      "would see a neighbour"]),
    ("UWB module on the servo's port", put("uwb.port", "/dev/ttyUSB1"),
     ["uwb.port and vision.servo_port are both /dev/ttyUSB1"]),
    ("start position with two numbers", put("drones.0.start_ned", [-1.5, -1.5]),
     ["drones[0].start_ned: expected 3 numbers [north, east, down], got 2"]),
    ("start position with one number", put("drones.1.start_ned", [0.5]),
     ["drones[1].start_ned: expected 3 numbers [north, east, down], got 1"]),
    ("start position with four numbers", put("drones.0.start_ned", [0.0, 0.0, 0.0, 1.0]),
     ["drones[0].start_ned: expected 3 numbers [north, east, down], got 4"]),
]  # fmt: skip


@pytest.mark.parametrize(
    ("mistake", "edit", "lines"),
    MISTAKES,
    ids=[m.values[0] if hasattr(m, "values") else m[0] for m in MISTAKES],
)
def test_each_plausible_mistake_gives_one_clear_line(
    circle4_data: Doc, mistake: str, edit: Callable[[Doc], None], lines: list[str]
) -> None:
    doc = copy.deepcopy(circle4_data)
    edit(doc)
    with pytest.raises(ConfigError) as info:
        parse_config(doc)
    assert [str(i) for i in info.value.issues] == lines, mistake


def test_the_mistakes_are_reported_by_config_check(tmp_path: Path, circle4_path: Path) -> None:
    """Three of the rows written as TOML and checked by the CLI: same lines, exit 2."""
    text = circle4_path.read_text()
    text = text.replace("speed_mps = 1.0", "speed_mps = 2.5")  # circle too fast
    text = text.replace("marker_id = 4", "marker_id = 1")  # duplicate marker
    text += '\n[vio]\nbackend = "sitl"\n'  # sitl over uwb
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    out = subprocess.run(
        [sys.executable, "-m", "swarmd", "config", "check", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.splitlines() == [
        f"{bad}: invalid swarm config (3 problem(s))",
        "  drones: duplicate marker_id 1",
        "  vio.backend 'sitl' needs comms.transport 'udp' (the radio on loopback)",
        "  formation: circle at 2.5 m/s needs 6.25 m/s^2 centripetal, above accel_max_mps2 4.0",
    ]


def test_secret_problems_are_one_line_each(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Reading the key (``swarmd run``): the secret in neither place, unreadable, too short."""
    monkeypatch.delenv("SWARMD_TEST_NO_SUCH_KEY", raising=False)
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    monkeypatch.setenv("SWARMD_TEST_SHORT_KEY", "hunter2")
    monkeypatch.chdir(tmp_path)  # a bare file name is relative to the working directory
    short = tmp_path / "short.key"
    short.write_text("0123456789\n")
    cases = [
        (SwarmSection(name="s", secret_env=None),
         "no swarm key configured (set swarm.secret_file or swarm.secret_env)"),
        (SwarmSection(name="s", secret_env="SWARMD_TEST_NO_SUCH_KEY"),
         "swarm key variable SWARMD_TEST_NO_SUCH_KEY is not set"),
        (SwarmSection(name="s", secret_file=tmp_path / "missing.key"),
         f"cannot read swarm key file {tmp_path / 'missing.key'}: No such file or directory"),
        (SwarmSection(name="s", secret_file=Path("swarm.key")),  # bare name, not under systemd
         "cannot read swarm key file swarm.key: No such file or directory"),
        (SwarmSection(name="s", secret_env="SWARMD_TEST_SHORT_KEY"),
         "swarm key is 7 bytes; at least 16 are required"),
        (SwarmSection(name="s", secret_file=short), "swarm key is 10 bytes; at least 16 are required"),
    ]  # fmt: skip
    for section, line in cases:
        with pytest.raises(SecretError) as info:
            section.read_secret()
        assert str(info.value) == line

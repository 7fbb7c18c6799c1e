"""Hostile and bad input: every decoder of swarmd fuzzed with hypothesis.

Decoders and the only outcomes each may have:

* NLink streams (``NLinkDecoder.feed``, ``decode_frame``): valid frames of the requested kinds, or
  counted drops / :class:`NLinkDecodeError`; the buffer stays below ``max_frame_bytes`` on endless
  garbage.
* Swarm messages (``SwarmCodec.decode``, ``SwarmLink.handle``): a valid message or exactly one
  counted :class:`MessageError`; per-sender state stays bounded whoever floods.
* Servo status packets (``Framer1``/``Framer2.next_status``): a packet that re-encodes to the same
  packet, ``None`` or :class:`FrameCorruptError`; no hang, bounded buffer.
* Config (``parse_config``/``load_config``, ``swarmd config check``): a ``SwarmConfig`` or a
  :class:`ConfigError` whose issues are single lines with a TOML path; never a traceback.
* MCAP flight logs (``read_log``, ``replay``): records / metrics or :class:`LogFormatError`.

Example counts come from the ``swarmd-fuzz-ci`` hypothesis profile; ``SWARMD_FUZZ=nightly``
selects ``swarmd-fuzz-nightly`` with 100x the examples (the profiles are registered here and
applied per test, so other test modules keep their own settings)::

    SWARMD_FUZZ=nightly .venv/bin/pytest tests/test_fuzz.py tests/test_flood.py
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import os
import random
import re
import struct
import subprocess
import sys
import tomllib
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from swarmd.comms import (
    OPERATOR,
    Ack,
    Command,
    CommandKind,
    MessageError,
    Reason,
    StateMessage,
    SwarmCodec,
    derive_sender_key,
)
from swarmd.comms.codec import HEADER_LEN, STATE_FIXED_LEN, TAG_LEN, VERSION
from swarmd.comms.link import SwarmLink
from swarmd.comms.messages import ALL_DRONES, PHASES
from swarmd.comms.udp import UdpTransport
from swarmd.config import ConfigError, SwarmConfig, load_config, parse_config
from swarmd.runtime.clock import MonotonicClock
from swarmd.servo.packets import MAX_ID, FrameCorruptError, StatusPacket
from swarmd.servo.protocol1 import Protocol1
from swarmd.servo.protocol2 import MAX_LENGTH, Framer2, Protocol2
from swarmd.sim.recording import FlightRecorder, LogFormatError, read_log
from swarmd.sim.replay import replay
from swarmd.uwb import (
    LINKTRACK_OUTPUT,
    TOFSENSE_OUTPUT,
    LinkTrackRole,
    LinkTrackUserFrame1,
    NLinkDecodeError,
    NLinkDecoder,
    TofSenseFrame0,
    decode_frame,
    encode_frame,
)

from .conftest import REPO, SHARED

# --- profiles -----------------------------------------------------------------------------------

FUZZ = os.environ.get("SWARMD_FUZZ", "ci")
if FUZZ not in ("ci", "nightly"):
    raise RuntimeError(f"SWARMD_FUZZ={FUZZ!r}: use 'ci' (default) or 'nightly'")
SCALE = 100 if FUZZ == "nightly" else 1
settings.register_profile(
    "swarmd-fuzz-ci",
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    print_blob=True,
)
settings.register_profile("swarmd-fuzz-nightly", settings.get_profile("swarmd-fuzz-ci"))
_F = TypeVar("_F", bound=Callable[..., Any])


def fuzz(examples: int) -> Callable[[_F], _F]:
    """``@settings`` of the selected profile with ``examples`` x the profile's scale."""
    return settings(settings.get_profile(f"swarmd-fuzz-{FUZZ}"), max_examples=examples * SCALE)


# --- NLink ----------------------------------------------------------------------------------------

_VECTORS = json.loads((SHARED / "reference" / "nlink_vectors.json").read_text())["vectors"]
LINKTRACK_FRAMES = NLinkDecoder().feed(
    b"".join(bytes.fromhex(v["hex"]) for v in _VECTORS if v["name"].startswith("linktrack"))
)
USER_FRAMES = [
    LinkTrackUserFrame1(LinkTrackRole.NODE, 0xFF, b"state"),
    LinkTrackUserFrame1(LinkTrackRole.NODE, 3, bytes(range(200))),
]
TOF_FRAMES = [TofSenseFrame0(1, 100, 0.64, 0, 8, 255), TofSenseFrame0(7, 2**31, 3.5, 1, 20, 3)]
DECODERS: dict[str, tuple[Callable[[], NLinkDecoder], list[Any]]] = {
    "linktrack": (NLinkDecoder, LINKTRACK_FRAMES),
    "linktrack-256B": (lambda: NLinkDecoder(max_frame_bytes=256), LINKTRACK_FRAMES),
    "host-user-data": (lambda: NLinkDecoder({LinkTrackUserFrame1}), USER_FRAMES),
    "tofsense": (lambda: NLinkDecoder(TOFSENSE_OUTPUT), TOF_FRAMES),
    "mixed": (
        lambda: NLinkDecoder(LINKTRACK_OUTPUT | TOFSENSE_OUTPUT),
        LINKTRACK_FRAMES + TOF_FRAMES,
    ),
}


def test_nlink_fixtures_are_real_frames() -> None:
    assert len(LINKTRACK_FRAMES) == 12
    for name, (make, frames) in DECODERS.items():
        wire = b"".join(encode_frame(f) for f in frames)
        assert make().feed(wire) == frames, name


edits = st.lists(st.tuples(st.integers(0, 1 << 16), st.integers(0, 255)), max_size=8)


def _apply_edits(data: bytearray, changes: list[tuple[int, int]]) -> None:
    for pos, value in changes:
        if data:
            data[pos % len(data)] = value


@fuzz(150)
@given(
    name=st.sampled_from(sorted(DECODERS)),
    picks=st.lists(st.integers(0, 100), min_size=1, max_size=6),
    junk=st.lists(st.binary(max_size=40), min_size=1, max_size=6),
    changes=edits,
    chunk=st.integers(1, 700),
)
def test_nlink_decoders_of_every_kind_survive_corrupted_streams(
    name: str, picks: list[int], junk: list[bytes], changes: list[tuple[int, int]], chunk: int
) -> None:
    make, frames = DECODERS[name]
    dec = make()
    kinds = tuple({type(f) for f in frames})
    data = bytearray()
    for k, j in itertools.zip_longest(picks, junk, fillvalue=b""):
        data += j if isinstance(j, bytes) else b""
        if isinstance(k, int):
            data += encode_frame(frames[k % len(frames)])
    _apply_edits(data, changes)
    framed = 0
    for a in range(0, len(data), chunk):
        for f in dec.feed(bytes(data[a : a + chunk])):
            assert isinstance(f, kinds)
            wire = encode_frame(f)
            assert decode_frame(wire) == f
            framed += len(wire)
        assert dec.buffered < dec.max_frame_bytes
    s = dec.stats
    assert s.bytes_in == len(data)
    assert s.bytes_discarded + framed + dec.buffered == s.bytes_in  # no byte lost or invented


@fuzz(300)
@given(
    data=st.one_of(
        st.binary(max_size=1200),
        st.sampled_from([encode_frame(f) for f in LINKTRACK_FRAMES + USER_FRAMES + TOF_FRAMES]).map(
            bytearray
        ),
    ),
    changes=edits,
    cut=st.integers(0, 1200),
)
def test_decode_frame_raises_only_nlink_decode_error(
    data: bytes | bytearray, changes: list[tuple[int, int]], cut: int
) -> None:
    raw = bytearray(data)
    _apply_edits(raw, changes)
    raw = raw[: max(cut, 2)] if cut < len(raw) else raw
    try:
        frame = decode_frame(bytes(raw))
    except NLinkDecodeError as exc:
        reason = exc.reason
    else:
        reason = None
    if reason is not None:
        return  # refused with its DropReason
    assert encode_frame(frame) == bytes(raw) or decode_frame(encode_frame(frame)) == frame


# Prefixes that make a decoder wait as long as possible: plausible headers of the longest frames.
WAITERS = [
    bytes.fromhex("5502ff0f000000000000010001ef0f"),  # Node_Frame0 claiming 4095 B
    bytes.fromhex("5500"),  # Anchor_Frame0: 896 B
    bytes.fromhex("5504ff0f"),
    bytes.fromhex("5506ff0f"),
    b"\x55",
]


@fuzz(25)
@given(
    pattern=st.lists(
        st.one_of(st.sampled_from(WAITERS), st.binary(min_size=1, max_size=64)), max_size=6
    ),
    chunk=st.integers(1, 4096),
)
def test_nlink_buffer_bounded_on_adversarial_garbage(pattern: list[bytes], chunk: int) -> None:
    """16 KB per example of garbage built from long-frame prefixes: buffer and heap bounded."""
    piece = b"".join(pattern) or b"\x55"
    stream = (piece * (1 + 2048 // len(piece)))[:2048]
    dec = NLinkDecoder()
    worst = 0
    tracemalloc.start()
    try:
        for k in range(8):
            a = (k * chunk) % len(stream)
            dec.feed(stream[a:] + stream[:a])
            worst = max(worst, dec.buffered)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert worst < dec.max_frame_bytes
    assert dec.stats.bytes_in == 8 * len(stream)
    assert peak < 64 * 1024, peak  # one chunk + its copy + one candidate, never the stream


@pytest.mark.parametrize("waiter", WAITERS, ids=lambda w: w[:4].hex())
def test_nlink_buffer_bounded_on_endless_waiting_candidates(waiter: bytes) -> None:
    """64 KB (6.4 MB nightly) of one long-frame prefix repeated, fed in 1000-byte reads.

    Each header byte is a candidate that must be waited for (up to 4095 B) and then refused;
    the buffer never holds more than one candidate and the heap does not grow with the stream.
    """
    stream = (waiter * (1 + 1000 // len(waiter)))[:1000]
    dec = NLinkDecoder()
    worst = 0
    tracemalloc.start()
    try:
        for _ in range(64 * SCALE):
            assert dec.feed(stream) == []
            worst = max(worst, dec.buffered)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert worst < dec.max_frame_bytes
    assert dec.stats.bytes_discarded + dec.buffered == dec.stats.bytes_in == 64_000 * SCALE
    assert dec.stats.dropped > 0
    assert peak < 64 * 1024, peak


# --- swarm messages ---------------------------------------------------------------------------

KEY = b"fuzzing swarm key, 32 bytes long"
SWARM_ID = 7
N = 8
_STATE_BODY = STATE_FIXED_LEN - HEADER_LEN - TAG_LEN  # the fixed part after the header


def codec(index: int, **kw: Any) -> SwarmCodec:
    return SwarmCodec(key=KEY, swarm_id=SWARM_ID, self_index=index, n_drones=N, **kw)


def _state(sender: int, n_det: int, t: float) -> StateMessage:
    peers = [k for k in range(N) if k != sender][:n_det]
    return StateMessage(
        t=t,
        pos_ned=np.array([1.5, -2.25, -1.0]),
        vel_ned=np.array([0.5, 0.25, -0.125]),
        yaw_rad=-3.0,
        vio_ok=bool(n_det % 2),
        vio_reset_count=n_det,
        detections={k: np.array([0.25 * k, -0.5, 0.125]) for k in peers},
        phase=PHASES[n_det % len(PHASES)],
        plan_version=n_det,
    )


def _genuine() -> list[bytes]:
    out = [codec(3).encode(_state(3, n, 10.0 + 0.04 * n)) for n in range(N)]
    op = codec(OPERATOR)
    starts = tuple((float(k), -float(k), -1.5) for k in range(N))
    for k in range(N + 1):
        out.append(
            op.encode(
                Command(
                    t=10.0,
                    command_id=k,
                    kind=CommandKind.FORMATION_START,
                    target=ALL_DRONES if k % 2 else k % N,
                    speed_mps=1.5,
                    start_positions_ned=starts[:k] or None,
                )
            )
        )
    out.append(
        codec(5).encode(
            Ack(
                t=10.0,
                command_id=4,
                kind=CommandKind.LAND,
                accepted=False,
                reason=Reason(1),
                phase="hold",
                battery_v=15.2,
                estimate_quality=0.5,
                link_quality=1.0,
                pos_ned=(1.0, 2.0, -1.5),
            )
        )
    )
    return out


GENUINE = _genuine()
mutation = st.one_of(
    st.tuples(st.just("set"), st.integers(0, 300), st.integers(0, 255)),
    st.tuples(st.just("xor"), st.integers(0, 300), st.integers(1, 255)),
    st.tuples(st.just("insert"), st.integers(0, 300), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("delete"), st.integers(0, 300), st.integers(1, 8)),
    st.tuples(st.just("cut"), st.integers(0, 300), st.integers(0, 0)),
    st.tuples(st.just("extend"), st.integers(0, 0), st.binary(min_size=1, max_size=40)),
)


def _mutate(data: bytes, ops: list[tuple[str, int, Any]]) -> bytes:
    b = bytearray(data)
    for op, pos, arg in ops:
        p = pos % (len(b) + 1)
        if op == "set" and b:
            b[p % len(b)] = arg
        elif op == "xor" and b:
            b[p % len(b)] ^= arg
        elif op == "insert":
            b[p:p] = arg
        elif op == "delete":
            del b[p : p + arg]
        elif op == "cut":
            del b[p:]
        elif op == "extend":
            b += arg
    return bytes(b)


def _check_decoded(m: Any) -> None:
    """Invariants of anything the codec lets through."""
    assert m.sender is not None and m.seq is not None and math.isfinite(m.t)
    if isinstance(m, StateMessage):
        assert 0 <= m.sender < N and np.isfinite(m.pos_ned).all() and m.phase in PHASES
        assert all(0 <= p < N and p != m.sender for p in m.detections)
    elif isinstance(m, Command):
        assert m.sender == OPERATOR and (m.target < N or m.target == ALL_DRONES)
        assert math.isfinite(m.speed_mps) and 0 <= m.speed_mps < 100
        assert len(m.start_positions_ned or ()) <= N
    else:
        assert isinstance(m, Ack) and 0 <= m.sender < N and m.phase in PHASES
        assert 0 <= m.estimate_quality <= 1 and 0 <= m.link_quality <= 1


def _decode_or_count(data: bytes, now: float) -> tuple[Any, Any]:
    """Drone 0's codec and what it decoded from ``data``: the message, or None after a refusal,
    which must be counted exactly once."""
    rx = codec(0)
    try:
        return rx, rx.decode(data, now=now)
    except MessageError as exc:
        kind = exc.kind
    assert rx.rejections == {kind: 1} and rx.accepted == 0  # refused and counted once
    return rx, None


@fuzz(400)
@given(index=st.integers(0, len(GENUINE) - 1), ops=st.lists(mutation, min_size=1, max_size=5))
def test_mutated_genuine_messages_are_refused_and_counted(
    index: int, ops: list[tuple[str, int, Any]]
) -> None:
    original = GENUINE[index]
    data = _mutate(original, ops)
    _, m = _decode_or_count(data, now=10.0)
    if m is None:
        return
    assert data == original  # only an unchanged message verifies
    _check_decoded(m)


structured_body = st.one_of(
    # state: 39 B fixed part (its last byte the detection count) + 7 B per detection
    st.integers(0, N).flatmap(
        lambda n: st.tuples(
            st.binary(min_size=_STATE_BODY - 1, max_size=_STATE_BODY - 1),
            st.binary(min_size=7 * n, max_size=7 * n),
        ).map(lambda p, n=n: (1, p[0] + bytes([n]) + p[1]))
    ),
    # command: 11 B fixed part (its last byte the start count) + 6 B per start position
    st.integers(0, N + 2).flatmap(
        lambda n: st.binary(min_size=10 + 6 * n, max_size=10 + 6 * n).map(
            lambda b, n=n: (2, b[:10] + bytes([n]) + b[10:])
        )
    ),
    st.binary(min_size=18, max_size=18).map(lambda b: (3, b)),  # ack
    st.tuples(st.integers(0, 255), st.binary(max_size=200)),  # anything
)


@fuzz(400)
@given(
    kind_body=structured_body,
    sender=st.one_of(st.integers(0, N - 1), st.just(OPERATOR), st.integers(0, 255)),
    seq=st.integers(0, 2**32 - 1),
    t_us=st.integers(-(2**63), 2**63 - 1),
)
def test_authentic_but_arbitrary_contents_only_raise_message_errors(
    kind_body: tuple[int, bytes], sender: int, seq: int, t_us: int
) -> None:
    """Bodies signed with the right key: the parser behind the tag sees arbitrary bytes."""
    kind, body = kind_body
    msg = struct.pack("<BBHBIq", VERSION, kind, SWARM_ID, sender, seq, t_us) + body
    data = msg + _tag(sender, msg)
    rx, m = _decode_or_count(data, now=1000.0)
    if m is None:
        return
    _check_decoded(m)
    assert rx.accepted == 1


def _tag(sender: int, msg: bytes) -> bytes:
    import hmac

    return hmac.digest(derive_sender_key(KEY, SWARM_ID, sender), msg, "sha256")[:TAG_LEN]


async def test_per_sender_state_stays_bounded_when_every_index_floods() -> None:
    """Messages from all 256 sender indices, forged and authentic, at every kind: the codec and
    the link keep state only for the swarm's senders, and the heap does not grow."""
    clock = MonotonicClock()
    transport = await UdpTransport.open(clock=clock, mode="unicast", port=0, interface="127.0.0.1")
    link = SwarmLink(codec(0), transport, clock, on_command=lambda c: None)
    wrong = SwarmCodec(key=b"not the swarm key at all", swarm_id=SWARM_ID, self_index=1, n_drones=N)
    forged = wrong.encode(_state(1, 3, 0.0))
    plain_body = wrong.encode(_state(1, 0, 0.0))[17:-TAG_LEN]
    t = 0.0

    def round_of_messages() -> Iterator[bytes]:
        nonlocal t
        for sender in range(256):
            t += 0.001
            for kind_byte in (1, 2, 3):
                body = bytearray(forged)
                body[1], body[4] = kind_byte, sender  # forged: tag fails (or header refused)
                yield bytes(body)
            # signed with the right key for any index: outsiders are refused by their index
            header = struct.pack(
                "<BBHBIq", VERSION, 1, SWARM_ID, sender, int(t * 1e3), int(t * 1e6)
            )
            yield header + plain_body + _tag(sender, header + plain_body)

    rounds = 1 + 20 * SCALE
    try:
        for data in round_of_messages():  # warm-up: the sessions of the 7 neighbours start
            link.handle(data, t)
        tracemalloc.start()
        try:
            before, _ = tracemalloc.get_traced_memory()
            for _ in range(rounds - 1):
                for data in round_of_messages():
                    link.handle(data, t)
            after, _ = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    finally:
        await transport.close()
    c = link.codec
    assert set(c.session_starts) == set(range(1, N))  # only the swarm's drones hold a session
    assert dict(c.session_starts) == dict.fromkeys(range(1, N), 1)
    assert set(link.peers) == set(range(1, N))
    # per round of 1024: own index 4; drones 1-7 and the operator forged as state 8 (tag), as
    # command/ack 16 (length); indices 8..254 4 x 247 plus the operator's "state" 1 (sender)
    assert dict(c.rejections) == {
        "own": 4 * rounds,
        "tag": 8 * rounds,
        "format": 16 * rounds,
        "sender": 989 * rounds,
    }
    assert c.accepted == 7 * rounds
    assert after - before < 64 * 1024, after - before  # no per-message or per-index growth


# --- servo status packets ------------------------------------------------------------------------

PROTOCOLS = {"1.0": Protocol1(), "2.0": Protocol2()}
status_packets = st.builds(
    StatusPacket,
    st.integers(0, MAX_ID),
    st.integers(0, 255),
    st.one_of(
        st.binary(max_size=24),
        st.lists(st.sampled_from([b"\xff", b"\xfd", b"\x00", b"\xff\xff\xfd"]), max_size=10).map(
            b"".join
        ),
    ),
)


@fuzz(200)
@given(
    version=st.sampled_from(sorted(PROTOCOLS)),
    packets=st.lists(status_packets, max_size=5),
    junk=st.lists(
        st.one_of(
            st.binary(max_size=30),
            st.sampled_from([b"\xff\xff", b"\xff\xff\xfd\x00", b"\xff\xff\xfd\x00\x01\xff\x03"]),
        ),
        max_size=5,
    ),
    changes=edits,
    chunk=st.integers(1, 64),
)
def test_servo_status_framers_yield_packets_or_frame_corrupt_errors(
    version: str,
    packets: list[StatusPacket],
    junk: list[bytes],
    changes: list[tuple[int, int]],
    chunk: int,
) -> None:
    proto = PROTOCOLS[version]
    data = bytearray()
    for p, j in itertools.zip_longest(packets, junk):
        data += j or b""
        if p is not None:
            data += proto.encode_status(p)
    _apply_edits(data, changes)
    framer = proto.framer()
    got: list[StatusPacket] = []
    corrupt = calls = 0
    for a in range(0, len(data), chunk):
        framer.feed(bytes(data[a : a + chunk]))
        while True:
            calls += 1
            assert calls <= 2 * len(data) + 2 * len(packets) + 10  # no hang: every call progresses
            try:
                p = framer.next_status()
            except FrameCorruptError:
                corrupt += 1
                continue
            if p is None:
                break
            got.append(p)
    for p in got:
        assert 0 <= p.id <= 0xFE and 0 <= p.error <= 255 and isinstance(p.params, bytes)
        if p.id <= MAX_ID:  # a valid reply re-encodes to itself
            again = proto.framer()
            again.feed(proto.encode_status(p))
            assert again.next_status() == p
    if not changes and not any(junk):
        assert got == packets and corrupt == 0
    if isinstance(framer, Framer2):
        assert framer.buffered <= 7 + MAX_LENGTH
    else:  # protocol 1.0: bytes fed = skipped + framed + held back (at most one 259 B frame)
        framed = sum(6 + len(p.params) for p in got)
        assert len(data) - framer.garbage_bytes - framed <= 4 + 255


# --- config ---------------------------------------------------------------------------------------

CIRCLE4 = REPO / "configs" / "circle4.toml"
CIRCLE4_DATA = tomllib.loads(CIRCLE4.read_text())


def _field_names(model: type[BaseModel], seen: set[str]) -> None:
    for name, info in model.model_fields.items():
        seen.add(name)
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            _field_names(ann, seen)
        for arg in getattr(ann, "__args__", ()):
            if isinstance(arg, type) and issubclass(arg, BaseModel):
                _field_names(arg, seen)


_VOCAB: set[str] = set()
_field_names(SwarmConfig, _VOCAB)
VOCAB = sorted(_VOCAB)
toml_scalars = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(),
    st.sampled_from([0, 1, -1, 0.5, 1e-300, 1e300, 255, 256, 65536]),
    st.text(max_size=12),
    st.sampled_from(["circle", "offsets", "udp", "sitl", "unicast", "x", "fisheye", "hold"]),
    st.dates(),
    st.datetimes(),
    st.times(),
)
# keys as a user could type them (TOML allows any quoted key, but nobody writes control chars)
toml_keys = st.one_of(
    st.sampled_from(VOCAB),
    st.text(st.characters(blacklist_categories=("Cc", "Cs")), min_size=1, max_size=8),
)
toml_values = st.recursive(
    toml_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(toml_keys, inner, max_size=5),
    max_leaves=8,
)


def _check_config_outcome(doc: dict[str, Any]) -> None:
    issues: list[Any] | None = None
    try:
        cfg = parse_config(doc)
    except ConfigError as exc:
        issues = exc.issues
    if issues is None:
        assert isinstance(cfg, SwarmConfig) and cfg.n_drones >= 2
        return
    assert issues  # at least one line, each naming where (a key of the document) and what
    for issue in issues:
        line = str(issue)
        assert "\n" not in line and issue.message, line
        assert "\n" not in issue.where


@fuzz(200)
@given(doc=st.dictionaries(toml_keys, toml_values, max_size=8))
def test_random_toml_documents_only_raise_config_error(doc: dict[str, Any]) -> None:
    _check_config_outcome(doc)


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    if prefix:
        yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for k, v in enumerate(node):
            yield from _paths(v, (*prefix, k))


CIRCLE4_PATHS = list(_paths(CIRCLE4_DATA))
SECTIONS = sorted(SwarmConfig.model_fields)
config_edit = st.one_of(
    st.tuples(st.just("replace"), st.sampled_from(CIRCLE4_PATHS), toml_values),
    st.tuples(st.just("delete"), st.sampled_from(CIRCLE4_PATHS), st.none()),
    st.tuples(st.just("add"), st.sampled_from(CIRCLE4_PATHS), st.tuples(toml_keys, toml_values)),
    st.tuples(
        st.just("section"),
        st.sampled_from(SECTIONS).map(lambda s: (s,)),
        st.dictionaries(toml_keys, toml_values, max_size=5),
    ),
    st.tuples(st.just("drones"), st.just(("drones",)), st.integers(0, 6)),
)


def _edit(doc: dict[str, Any], op: str, path: tuple[Any, ...], arg: Any) -> None:
    parent: Any = doc
    for k in path[:-1]:
        try:
            parent = parent[k]
        except (KeyError, IndexError, TypeError):
            return
    last = path[-1]
    if not isinstance(parent, dict | list):  # an earlier edit replaced the table by a value
        return
    if isinstance(parent, list) and not (isinstance(last, int) and last < len(parent)):
        return
    if isinstance(parent, dict) and op != "section" and last not in parent:
        return
    if op == "replace" or op == "section":
        parent[last] = arg
    elif op == "delete":
        del parent[last]
    elif op == "add" and isinstance(parent[last], dict):
        parent[last][arg[0]] = arg[1]
    elif op == "drones" and isinstance(parent.get("drones"), list):
        drones = parent["drones"]
        parent["drones"] = (drones * 2)[:arg]  # too few, duplicated ids, ...


@fuzz(250)
@given(ops=st.lists(config_edit, min_size=1, max_size=4))
def test_mutated_circle4_only_raises_config_error(ops: list[tuple[str, Any, Any]]) -> None:
    doc = copy.deepcopy(CIRCLE4_DATA)
    for op, path, arg in ops:
        _edit(doc, op, path, arg)
    _check_config_outcome(doc)


CIRCLE4_TEXT = CIRCLE4.read_bytes()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@fuzz(150)
@given(changes=edits, cut=st.integers(0, len(CIRCLE4_TEXT)))
def test_mutated_circle4_text_only_raises_config_error(
    scratch: Path, changes: list[tuple[int, int]], cut: int
) -> None:
    raw = bytearray(CIRCLE4_TEXT)
    _apply_edits(raw, changes)
    path = scratch / "mutated.toml"
    path.write_bytes(bytes(raw[: cut or len(raw)]))
    try:
        load_config(path)
    except ConfigError as exc:
        issues = exc.issues
    else:
        return
    assert issues and all("\n" not in str(i) for i in issues)


def _broken_files(root: Path) -> list[Path]:
    """A few generated bad config files: text bit flips, wrong types, broken sections, binary."""
    rng = random.Random(11)
    files = []
    raw = bytearray(CIRCLE4_TEXT)
    for _ in range(12):
        raw[rng.randrange(len(raw))] = rng.choice(b"=[]\"'0x.\n-")
    files.append(raw)
    doc = copy.deepcopy(CIRCLE4_DATA)
    text = CIRCLE4_TEXT.decode()
    text = text.replace("size_m = 1.0", 'size_m = "one metre"')
    text = text.replace("marker_id = 3", "marker_id = -3").replace("index = 1\n", "index = 7\n")
    text += '\n[comms]\ntransport = "carrier pigeon"\nrate_hz = 0\n\n[vio]\nbackend = "sitl"\n'
    files.append(bytearray(text.encode()))
    doc["formation"] = {"shape": "offsets", "offsets_ned": [[0.0, 0.0, 0.0]]}
    files.append(bytearray(json.dumps(doc).encode()))  # JSON is not TOML
    files.append(bytearray(rng.randbytes(300)))
    paths = []
    for k, content in enumerate(files):
        p = root / f"bad{k}.toml"
        p.write_bytes(bytes(content))
        paths.append(p)
    return paths


def test_swarmd_config_check_never_shows_a_traceback(tmp_path: Path) -> None:
    for path in _broken_files(tmp_path):
        out = subprocess.run(
            [sys.executable, "-m", "swarmd", "config", "check", str(path)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 2, (path.name, out.stdout, out.stderr)
        assert "Traceback" not in out.stderr
        lines = out.stderr.splitlines()
        head = re.fullmatch(r".*: invalid swarm config \((\d+) problem\(s\)\)", lines[0])
        assert head is not None, lines[0]
        assert len(lines) == 1 + int(head.group(1))
        assert all(line.startswith("  ") for line in lines[1:])
        if path.name == "bad1.toml":  # the hand-broken one: every mistake named on its line
            issues = [line.strip() for line in lines[1:]]
            assert any(
                i.startswith("formation.size_m: Input should be a valid number") for i in issues
            )
            assert any(i.startswith("drones[2].marker_id: Input should be greater") for i in issues)
            assert any(
                i.startswith("comms.transport: Input should be 'uwb' or 'udp'") for i in issues
            )
            assert any(
                i.startswith("comms.rate_hz: Input should be greater than 0") for i in issues
            )


# --- MCAP flight logs ---------------------------------------------------------------------------


def write_small_log(path: Path) -> None:
    """A real 1.2 s, 4-drone flight log as ``swarmd sim --log`` writes it (schemas, topics)."""
    cfg = parse_config(copy.deepcopy(CIRCLE4_DATA))
    n = cfg.n_drones
    base = np.array([[-1, -1, -1.5], [-1, 1, -1.5], [1, 1, -1.5], [1, -1, -1.5]], dtype=float)
    with FlightRecorder(path) as rec:
        rec.write("/meta", 0.0, {"config": cfg.model_dump(mode="json"), "options": {"seed": 1}})
        for i in range(n):
            for t, phase in ((0.0, "idle"), (0.5, "ready"), (0.6, "formation")):
                rec.write(f"/phase/{i}", t, {"t": t, "phase": phase, "reason": ""})
        for k in range(12):
            t = 0.1 * k
            pos = base + 0.05 * t
            rec.write(
                "/truth",
                t,
                {
                    "t": t,
                    "pos_ned": pos.tolist(),
                    "vel_ned": [[0.05] * 3] * n,
                    "rpy_rad": [[0.0] * 3] * n,
                },
            )
            for i in range(n):
                j = (i + 1) % n
                rec.write(
                    f"/estimator_input/{i}",
                    t,
                    {
                        "t": t,
                        "own_vio": [pos[i].tolist(), [0.05] * 3],
                        "peer_vio": {
                            str(m): [pos[m].tolist(), [0.05] * 3] for m in range(n) if m != i
                        },
                        "detections": {str(j): (pos[j] - pos[i]).tolist()},
                        "peer_detections": {},
                        "ranges": {
                            str(m): float(np.linalg.norm(pos[m] - pos[i]))
                            for m in range(n)
                            if m != i
                        },
                    },
                )
            rec.write(
                f"/setpoint/{k % n}",
                t,
                {"t": t, "vel_ned": [0, 0, 0], "acc_ned": [0, 0, 0], "yaw_rad": 0.0},
            )


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("mcap") / "flight.mcap"
    write_small_log(path)
    return path.read_bytes()


def test_the_small_log_replays(small_log: bytes, scratch: Path) -> None:
    path = scratch / "pristine.mcap"
    path.write_bytes(small_log)
    topics = {topic for topic, _, _ in read_log(path)}
    assert {"/meta", "/truth", "/phase/0", "/estimator_input/3", "/setpoint/1"} <= topics
    metrics = replay(path)
    assert metrics["drones"] == 4 and metrics["error_samples"] > 0


log_damage = st.tuples(
    st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 7)), max_size=4),  # bit flips
    st.one_of(st.none(), st.integers(0, 1 << 20)),  # truncation
)


def _damaged(log: bytes, damage: tuple[list[tuple[int, int]], int | None]) -> bytes:
    flips, cut = damage
    raw = bytearray(log)
    for pos, bit in flips:
        raw[pos % len(raw)] ^= 1 << bit
    return bytes(raw if cut is None else raw[: cut % len(raw)])


@fuzz(250)
@given(damage=log_damage)
def test_damaged_logs_read_or_raise_log_format_error(
    small_log: bytes, scratch: Path, damage: tuple[list[tuple[int, int]], int | None]
) -> None:
    path = scratch / "damaged-read.mcap"
    path.write_bytes(_damaged(small_log, damage))
    try:
        records = list(read_log(path))
    except LogFormatError:
        return
    assert all(isinstance(r, dict) and math.isfinite(t) for _, t, r in records)


@fuzz(120)
@given(damage=log_damage)
def test_damaged_logs_replay_or_raise_log_format_error(
    small_log: bytes, scratch: Path, damage: tuple[list[tuple[int, int]], int | None]
) -> None:
    path = scratch / "damaged-replay.mcap"
    path.write_bytes(_damaged(small_log, damage))
    try:
        metrics = replay(path)
    except LogFormatError:
        return
    assert metrics["drones"] >= 2


def test_not_a_log_at_all(scratch: Path) -> None:
    for content in (b"", b"\x89MCAP0\r\n", CIRCLE4_TEXT, bytes(4096)):
        path = scratch / "junk.mcap"
        path.write_bytes(content)
        with pytest.raises(LogFormatError):
            replay(path)
    with pytest.raises(LogFormatError, match="cannot read"):
        list(read_log(scratch / "missing.mcap"))

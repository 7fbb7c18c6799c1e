"""``SwarmCodec``: the authenticated, versioned binary wire format of swarm messages.

Wire layout (little-endian, ``struct``), version 3 (2 had no formation start time)::

    header   17 B   u8 version | u8 kind | u16 swarm_id | u8 sender | u32 seq | i64 t_us
    body      *     kind-specific, below
    tag      16 B   HMAC-SHA256(K_sender, header | body) truncated to 128 bits

    state    39 B + 7 B per detection
             3 x f32 pos_ned m | 3 x i16 vel_ned mm/s | i16 yaw 1e-4 rad | u8 phase
             | u8 flags (bit 0 vio_ok, bit 1 frame offset present, bits 4-7 vio_reset_count
             mod 16) | u32 plan_version | 3 x f32 frame_offset_ned m (zero when absent)
             | u8 n_det | n_det x (u8 peer | 3 x i16 p_ned mm)
    command  15 B + 6 B per start position
             u32 command_id | u8 target | u8 kind | f32 speed_mps
             | i32 start_dt_us (formation start: the reference's time zero minus t_us)
             | u8 n_starts | n_starts x 3 x i16 start_ned cm (formation start: every drone's
             position)
    ack      18 B   u32 command_id | u8 kind | u8 accepted | u8 reason | u8 phase
             | u16 battery mV (0xFFFF unknown) | u8 estimate_quality /255 | u8 link_quality /255
             | 3 x i16 pos_ned cm (all -32768: unknown)

Resolution and range: position float32 (< 8 um at 100 m); velocity 1 mm/s within +-32.767 m/s;
yaw 1e-4 rad (0.006 deg); detections ``p_ji`` 1 mm within +-32.767 m per axis (a camera sees
neighbours a few metres away; the 1 mm quantisation is far below the ~5 cm detection noise).
Values outside these ranges, or NaN, are refused on encode, never clipped.

Byte budget against the LinkTrack user-data limit (``max_payload``, default 224 B, the low end of
Nooploop's 224-250 B per frame): a state message is ``72 + 7 (N - 1)`` bytes when the sender sees
all ``N - 1`` neighbours: 4 drones 93 B, 8 drones 121 B, 16 drones 177 B; up to 22 drones fit
(219 B). A command is 48 B (a formation start with the positions of 16 drones 144 B), an ack
51 B.

Authentication: a key per sender, derived HKDF-style (RFC 5869, with ``hmac``) from the swarm key,
``PRK = HMAC(salt = "swarmd/link/v1" | swarm_id, swarm_key)``, ``K_s = HMAC(PRK, "sender" | s | 1)``,
and a different swarm id gives unrelated keys. A tag that verifies proves the message was made by a
holder of the swarm key, as the sender it names: without the key no one can pass a message off as
any sender's; but every key holder (every drone, every ground station) can derive every sender's
key, so a key holder can sign as any sender, the operator included. The tag is 16 bytes
(HMAC-SHA-256-128, as RFC 4868 specifies for IPsec): forging needs ~2^127 online guesses, each one a
frame on a 25 Hz radio; the budget above leaves room for it, so there is no reason to go shorter.
The operator (ground station) is sender ``OPERATOR`` (255) and needs the swarm key like every drone.

Replay protection. Each message is stamped ``(t_us, seq)``: ``t_us`` on the sender's clock (the
daemons' and the operator CLI's: ``time.monotonic``, which keeps increasing across process restarts
on one host and restarts only with the host), ``seq`` its codec's counter (restarts at 1 with the
process). Per sender and per message kind (state, command, ack: one stream each, as a drone's states
carry the VIO sample time and its acks the answer time, and they travel on different channels), a
message must be lexicographically newer than the newest accepted one, ``(t_us, seq) > (t_us',
seq')`` (else ``replay``): equal time stamps are ordered by sequence, and a restarted sender process
on the same host (an operator CLI run right after another, a restarted daemon) is newer at once. And
its time stamp must lie within ``replay_window_s`` of the receiver's clock once mapped with the
estimated clock offset (:class:`MinOffsetEstimator`): ``|t_recv - (t_send + offset)| <= window``
(else ``stale``/``future``). The first message from a sender, or the first after ``resync_after_s``
with nothing accepted from it, starts a new session: stamps and offset are taken from it (trust on
first use, logged; ``older_session_start`` when it is not newer than the replaced session's newest
message of its kind, i.e. a rebooted sender host or a replay). The replaced session is remembered: a
later message that the new session refuses but the old one would take (newer than anything either
accepted, fresh under the old offset, mapped by it to after the new session began) shows that the
sender never restarted its clock, so the new session was started by a replayed or long-delayed
message, and the old one is restored (``session_restores``, logged).

What a replay can and cannot do (an attacker with a radio, with or without the key):

* Within a session nothing already accepted, nor anything older than it of its kind, is accepted
  again; a message the receiver never got is accepted at most once, within ``replay_window_s`` of
  its sending time (a delayed message, not a replay).
* After ``resync_after_s`` without an accepted message from a sender, a recorded authentic message
  of it is accepted as a session start however old it is, and so are the recording's later
  messages replayed with their original spacing: the codec cannot tell this from the first messages
  of a rebooted sender host (its clock restarted; the wire carries no boot counter). The operator is
  quiet by nature (it sends only while a command is given), so a recorded operator command replayed
  any time after 3 s of operator silence is accepted -- no jamming needed. A drone is silent that
  long only when jammed; a replayed state then maps its old time stamp to now (a stale position
  taken as current) and sets a wrong offset. Either way the sender's next genuine message restores
  its session and ends the replay (the replayed messages were already delivered).
* A receiver keeps sessions in memory only: a restarted daemon (or a ``forget``) accepts a
  recording of every sender as a session start.
* Repeated commands are filtered above the codec, by command id, in the daemon's bounded in-memory
  cache of answered ids: a replayed command executes again once its id has left the cache or the
  daemon restarted. Closing this needs a receiver nonce or persistent state, not this wire format.
* A second operator host (another clock) is refused while the first one's session is live, as it
  was with sequence numbers alone; it is accepted after ``resync_after_s`` of silence.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import math
import struct
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from swarmd.comms.clock_offset import MinOffsetEstimator
from swarmd.comms.errors import (
    BadFormatError,
    BadTagError,
    ForeignSwarmError,
    FutureError,
    MessageError,
    OversizedError,
    OwnMessageError,
    ReplayError,
    StaleError,
    UnknownSenderError,
    UnsupportedVersionError,
)
from swarmd.comms.messages import (
    ALL_DRONES,
    OPERATOR,
    PHASE_CODES,
    PHASES,
    Ack,
    Command,
    CommandKind,
    Message,
    Reason,
    StateMessage,
    Vec3,
)
from swarmd.frames import wrap_pi

VERSION = 3
TAG_LEN = 16
DEFAULT_MAX_PAYLOAD = 224

KIND_STATE = 1
KIND_COMMAND = 2
KIND_ACK = 3

_HEADER = struct.Struct("<BBHBIq")
_STATE = struct.Struct("<BBHBIq3f3hhBBI3fB")  # header + fixed state body, packed in one call
_COMMAND = struct.Struct("<BBHBIqIBBfiB")
_ACK = struct.Struct("<BBHBIqIBBBBHBBhhh")
_START = struct.Struct("<hhh")

HEADER_LEN = _HEADER.size
STATE_FIXED_LEN = _STATE.size + TAG_LEN
DETECTION_LEN = 7  # u8 peer + 3 x i16
COMMAND_LEN = _COMMAND.size + TAG_LEN  # without start positions
START_LEN = _START.size
ACK_LEN = _ACK.size + TAG_LEN

_MM = 1000.0
MAX_DETECTION_M = 32.767
"""Largest detection component the wire carries (int16 millimetres), m."""
_YAW_SCALE = 10000.0
_I16 = 32767
_U32 = 0xFFFFFFFF
_I32 = 2.0**31
_FLAG_VIO_OK = 0x01
_FLAG_FRAME = 0x02
_FLAGS_KNOWN = 0xF3
_RESET_SHIFT = 4
_BATTERY_UNKNOWN = 0xFFFF
_CM = 100.0
_POS_UNKNOWN = -32768
_COMMAND_KINDS = frozenset(int(k) for k in CommandKind)
_REASONS = frozenset(int(r) for r in Reason)


def state_message_size(n_detections: int) -> int:
    """Wire size in bytes of a state message carrying ``n_detections`` detections."""
    return STATE_FIXED_LEN + DETECTION_LEN * n_detections


def split_messages(data: bytes) -> list[bytes]:
    """Cut a byte string holding back-to-back messages into messages, by their header lengths.

    A data channel may hand over several messages of one sender in one chunk (LinkTrack merges
    payloads written within one slot). Lengths come from the kind byte (and a state message's
    detection count); an unknown kind or a truncated tail ends the split and is returned as
    one last chunk, for the decoder to refuse. Pure framing: nothing is verified here.
    """
    out: list[bytes] = []
    i, n = 0, len(data)
    while i < n:
        size = 0
        if n - i > HEADER_LEN:
            kind = data[i + 1]
            if kind == KIND_STATE and n - i >= _STATE.size:
                size = state_message_size(data[i + _STATE.size - 1])
            elif kind == KIND_COMMAND and n - i >= _COMMAND.size:
                size = COMMAND_LEN + START_LEN * data[i + _COMMAND.size - 1]
            elif kind == KIND_ACK:
                size = ACK_LEN
        if size == 0 or i + size > n:
            out.append(data[i:])
            break
        out.append(data[i : i + size])
        i += size
    return out


def derive_sender_key(swarm_key: bytes, swarm_id: int, sender: int) -> bytes:
    """The 32-byte HMAC key of ``sender`` (HKDF extract + one expand block, RFC 5869)."""
    salt = b"swarmd/link/v1" + swarm_id.to_bytes(2, "little")
    prk = hmac.digest(salt, swarm_key, "sha256")
    return hmac.digest(prk, b"sender" + bytes([sender]) + b"\x01", "sha256")


class _Hmac:
    """HMAC-SHA256 (RFC 2104) with the key schedule done once.

    ``HMAC(K, m) = H((K ^ opad) | H((K ^ ipad) | m))``: the hash states after absorbing the
    64-byte padded keys are kept and copied per message, which halves the cost of
    ``hmac.digest`` (that redoes both key blocks every call). Equal to ``hmac.digest`` by test.
    """

    __slots__ = ("_inner", "_outer")

    def __init__(self, key: bytes) -> None:
        if len(key) > 64:
            key = hashlib.sha256(key).digest()
        key = key.ljust(64, b"\0")
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in key))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in key))

    def tag(self, data: bytes | memoryview) -> bytes:
        """The first ``TAG_LEN`` bytes of HMAC-SHA256 over ``data``."""
        inner = self._inner.copy()
        inner.update(data)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:TAG_LEN]


@dataclass(slots=True)
class _PeerSession:
    newest: dict[int, tuple[int, int]]  # per message kind: (t_us, seq) of the newest accepted
    started: float  # our clock when its first message was accepted
    last_accept: float
    offset: MinOffsetEstimator
    previous: _PeerSession | None = None  # the session this one replaced after a silence

    def admit(
        self, sender: int, kind: int, stamp: tuple[int, int], now: float, window: float
    ) -> None:
        """Accept a message stamped ``(t_us, seq)`` into this session, or raise why not.

        Not newer than the newest accepted message of its kind: ``replay``, except that one
        with a newer sequence number (a sender's mis-stamped message) outside the window is
        reported ``stale``/``future`` first."""
        newest = self.newest.get(kind)
        older = newest is not None and stamp <= newest
        if newest is not None and older and stamp[1] <= newest[1]:
            raise ReplayError(f"sender {sender}: (t_us, seq) {stamp} not after {newest}")
        t_send = stamp[0] * 1e-6
        offset = self.offset.offset
        assert offset is not None  # a session always holds its first observation
        lateness = now - t_send - offset
        if lateness > window:
            raise StaleError(f"sender {sender}: message {lateness:.3f} s late")
        if lateness < -window:
            raise FutureError(f"sender {sender}: message {-lateness:.3f} s early")
        if older:
            raise ReplayError(f"sender {sender}: (t_us, seq) {stamp} not after {newest}")
        self.offset.update(t_send, now)
        self.newest[kind] = stamp
        self.last_accept = now


class SwarmCodec:
    """Encode our messages and decode, authenticate and replay-check everyone else's.

    ``self_index`` is our drone index (``0..n_drones-1``) or ``OPERATOR``. Pure: no I/O and no
    clock of its own; :meth:`decode` is told the reception time ``now`` on our clock.
    """

    def __init__(
        self,
        *,
        key: bytes,
        swarm_id: int,
        self_index: int,
        n_drones: int,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
        replay_window_s: float = 2.0,
        resync_after_s: float = 3.0,
        offset_window_s: float = 10.0,
        seq_start: int = 0,
    ) -> None:
        if len(key) < 16:
            raise ValueError(f"swarm key is {len(key)} bytes; at least 16 are required")
        if not 0 <= swarm_id <= 0xFFFF:
            raise ValueError(f"swarm id {swarm_id} outside 0..65535")
        if not 1 <= n_drones < OPERATOR:
            raise ValueError(f"n_drones {n_drones} outside 1..{OPERATOR - 1}")
        if not (0 <= self_index < n_drones or self_index == OPERATOR):
            raise ValueError(
                f"self index {self_index} is neither a drone (0..{n_drones - 1}) nor the operator"
            )
        if max_payload < ACK_LEN:
            raise ValueError(f"max payload {max_payload} B cannot hold any message")
        if not (replay_window_s > 0 and resync_after_s > 0):
            raise ValueError("replay_window_s and resync_after_s must be > 0")
        self.swarm_id = swarm_id
        self.self_index = self_index
        self.n_drones = n_drones
        self.max_payload = max_payload
        self.replay_window_s = replay_window_s
        self.resync_after_s = resync_after_s
        self._offset_window_s = offset_window_s
        self._keys: dict[int, _Hmac] = {
            s: _Hmac(derive_sender_key(key, swarm_id, s)) for s in (*range(n_drones), OPERATOR)
        }
        self._own_key = self._keys[self_index]
        self._seq = seq_start & _U32
        self._sessions: dict[int, _PeerSession] = {}
        self.accepted = 0
        self.rejections: Counter[str] = Counter()
        self.session_starts: Counter[int] = Counter()  # per sender: first contact + resyncs
        self.new_session = False  # the last accepted message started a session (log it)
        self.session_restores: Counter[int] = Counter()  # per sender: bogus session starts undone
        self.restored_session = False  # the last accepted message undid a session start (log it)
        # the last accepted message started a session although it is not newer than the last
        # session's newest message of its kind: a rebooted sender (clock restarted) or a replay
        self.older_session_start = False
        self.older_session_starts: Counter[int] = Counter()

    @property
    def is_operator(self) -> bool:
        return self.self_index == OPERATOR

    # ------------------------------------------------------------------ encode

    def encode(self, message: Message) -> bytes:
        """Serialise and sign ``message`` with our index and the next sequence number.

        Raises :class:`BadFormatError` for out-of-range or non-finite values, a message kind we
        may not send, or a ``sender`` other than ours; :class:`OversizedError` above the payload.
        """
        if message.sender is not None and message.sender != self.self_index:
            raise BadFormatError(f"message sender {message.sender} is not us ({self.self_index})")
        t_us = _time_us(message.t)
        seq = (self._seq + 1) & _U32
        if isinstance(message, StateMessage):
            body = self._encode_state(message, seq, t_us)
        elif isinstance(message, Command):
            body = self._encode_command(message, seq, t_us)
        elif isinstance(message, Ack):
            body = self._encode_ack(message, seq, t_us)
        else:
            raise BadFormatError(f"not a swarm message: {type(message).__name__}")
        size = len(body) + TAG_LEN
        if size > self.max_payload:
            raise OversizedError(f"{size} B message exceeds the {self.max_payload} B payload limit")
        self._seq = seq
        return body + self._own_key.tag(body)

    def _encode_state(self, m: StateMessage, seq: int, t_us: int) -> bytes:
        if self.is_operator:
            raise BadFormatError("the operator does not broadcast state")
        px, py, pz = _finite3(m.pos_ned, "pos_ned")
        vx, vy, vz = _scaled3(m.vel_ned, _MM, "vel_ned (mm/s)")
        if not math.isfinite(m.yaw_rad):
            raise BadFormatError(f"yaw is not finite ({m.yaw_rad})")
        yaw = min(round(wrap_pi(m.yaw_rad) * _YAW_SCALE), _I16)  # within +-31416 anyway
        phase = _phase_code(m.phase)
        if not 0 <= m.plan_version <= _U32:
            raise BadFormatError(f"plan version {m.plan_version} outside 0..2^32-1")
        dets = m.detections
        n_det = len(dets)
        flags = (_FLAG_VIO_OK if m.vio_ok else 0) | (m.vio_reset_count & 0xF) << _RESET_SHIFT
        fx = fy = fz = 0.0
        if m.frame_offset_ned is not None:
            fx, fy, fz = _finite3(m.frame_offset_ned, "frame_offset_ned")
            flags |= _FLAG_FRAME
        if n_det >= self.n_drones:
            raise BadFormatError(f"{n_det} detections in a swarm of {self.n_drones}")
        head = _STATE.pack(
            VERSION, KIND_STATE, self.swarm_id, self.self_index, seq, t_us,
            px, py, pz, vx, vy, vz, yaw, phase, flags, m.plan_version, fx, fy, fz, n_det,
        )  # fmt: skip
        if not n_det:
            return head
        flat: list[int] = []
        n_drones, me = self.n_drones, self.self_index
        try:
            for peer, p_ned in dets.items():
                if not (0 <= peer < n_drones and peer != me):
                    raise BadFormatError(f"detection of drone {peer}: not a neighbour in the swarm")
                x, y, z = p_ned.tolist()
                flat += (peer, round(x * _MM), round(y * _MM), round(z * _MM))
            return head + _detections_struct(n_det).pack(*flat)
        except (ValueError, OverflowError, struct.error, AttributeError, TypeError) as exc:
            # round(NaN/inf), |p| > 32.767 m (int16 range), or not a float64 3-array
            raise BadFormatError(f"detections {dict(dets)} cannot be encoded: {exc}") from None

    def _encode_command(self, m: Command, seq: int, t_us: int) -> bytes:
        if not self.is_operator:
            raise BadFormatError("only the operator sends commands")
        _check_u32(m.command_id, "command id")
        if not (0 <= m.target < self.n_drones or m.target == ALL_DRONES):
            raise BadFormatError(f"command target {m.target} is not a drone of this swarm")
        if int(m.kind) not in _COMMAND_KINDS:
            raise BadFormatError(f"unknown command kind {m.kind}")
        if not (math.isfinite(m.speed_mps) and 0.0 <= m.speed_mps < 100.0):
            raise BadFormatError(f"command speed {m.speed_mps} m/s outside 0..100")
        starts = m.start_positions_ned or ()
        if len(starts) > self.n_drones:
            raise BadFormatError(f"{len(starts)} start positions for {self.n_drones} drones")
        start_dt_us = 0
        if m.start_t is not None:
            dt = (m.start_t - m.t) * 1e6
            if not (math.isfinite(dt) and -_I32 <= dt < _I32):
                raise BadFormatError(f"formation start {m.start_t} s too far from {m.t} s")
            start_dt_us = round(dt)
        head = _COMMAND.pack(
            VERSION, KIND_COMMAND, self.swarm_id, self.self_index, seq, t_us,
            m.command_id, m.target, int(m.kind), m.speed_mps, start_dt_us, len(starts),
        )  # fmt: skip
        return head + b"".join(
            _START.pack(*_scaled3(np.asarray(p, dtype=np.float64), _CM, "start position (cm)"))
            for p in starts
        )

    def _encode_ack(self, m: Ack, seq: int, t_us: int) -> bytes:
        if self.is_operator:
            raise BadFormatError("the operator does not send acks")
        _check_u32(m.command_id, "command id")
        if int(m.kind) not in _COMMAND_KINDS or int(m.reason) not in _REASONS:
            raise BadFormatError(f"unknown command kind {m.kind} or reason {m.reason}")
        if math.isnan(m.battery_v):
            battery = _BATTERY_UNKNOWN
        elif 0.0 <= m.battery_v < 65.5:
            battery = round(m.battery_v * 1000.0)
        else:
            raise BadFormatError(f"battery {m.battery_v} V outside 0..65.5")
        if m.pos_ned is None:
            pos = (_POS_UNKNOWN, _POS_UNKNOWN, _POS_UNKNOWN)
        else:
            pos = _scaled3(np.asarray(m.pos_ned, dtype=np.float64), _CM, "ack position (cm)")
        return _ACK.pack(
            VERSION, KIND_ACK, self.swarm_id, self.self_index, seq, t_us,
            m.command_id, int(m.kind), 1 if m.accepted else 0, int(m.reason), _phase_code(m.phase),
            battery, _unit_byte(m.estimate_quality, "estimate quality"),
            _unit_byte(m.link_quality, "link quality"), *pos,
        )  # fmt: skip

    # ------------------------------------------------------------------ decode

    def decode(self, data: bytes, *, now: float) -> Message:
        """Parse, authenticate and replay-check one received message (``now``: our clock, s).

        Raises a :class:`MessageError` subclass (and counts it in :attr:`rejections`) for every
        refused message; on success updates the sender's sequence and clock-offset state.
        """
        try:
            message = self._decode(data, now)
        except MessageError as exc:
            self.rejections[exc.kind] += 1
            raise
        self.accepted += 1
        return message

    def _decode(self, data: bytes, now: float) -> Message:
        n = len(data)
        if n > self.max_payload:
            raise OversizedError(f"{n} B message exceeds the {self.max_payload} B payload limit")
        if n < HEADER_LEN + TAG_LEN:
            raise BadFormatError(f"{n} B is shorter than any message")
        version, kind, swarm_id, sender, seq, t_us = _HEADER.unpack_from(data)
        if version != VERSION:
            raise UnsupportedVersionError(f"format version {version} (this codec speaks {VERSION})")
        if swarm_id != self.swarm_id:
            raise ForeignSwarmError(f"swarm id {swarm_id}, ours is {self.swarm_id}")
        if sender == self.self_index:
            raise OwnMessageError("our own message")
        key = self._keys.get(sender)
        if key is None:
            raise UnknownSenderError(f"sender {sender} is not in this swarm of {self.n_drones}")
        if kind == KIND_STATE:
            if n < STATE_FIXED_LEN or (n - STATE_FIXED_LEN) % DETECTION_LEN:
                raise BadFormatError(f"{n} B is not a valid state message length")
        elif kind == KIND_COMMAND:
            if n < COMMAND_LEN or n != COMMAND_LEN + START_LEN * data[_COMMAND.size - 1]:
                raise BadFormatError(f"command message of {n} B does not match its start count")
        elif kind == KIND_ACK:
            if n != ACK_LEN:
                raise BadFormatError(f"ack message of {n} B, expected {ACK_LEN}")
        else:
            raise BadFormatError(f"unknown message kind {kind}")
        body = memoryview(data)[: n - TAG_LEN]
        if not hmac.compare_digest(key.tag(body), data[n - TAG_LEN :]):
            raise BadTagError(f"tag of a {n} B message from sender {sender} does not verify")
        t_send = t_us * 1e-6
        message: Message
        if kind == KIND_STATE:
            message = self._parse_state(data, n, sender, seq, t_send)
        elif kind == KIND_COMMAND:
            message = self._parse_command(data, sender, seq, t_send)
        else:
            message = self._parse_ack(data, sender, seq, t_send)
        self._check_fresh(sender, kind, seq, t_us, now)
        return message

    def _parse_state(self, data: bytes, n: int, sender: int, seq: int, t: float) -> StateMessage:
        if sender == OPERATOR:
            raise UnknownSenderError("state message from the operator")
        f = _STATE.unpack_from(data)
        phase, flags, plan_version, n_det = f[13], f[14], f[15], f[19]
        if n != state_message_size(n_det):
            raise BadFormatError(f"{n} B state message declares {n_det} detections")
        if phase >= len(PHASES) or flags & ~_FLAGS_KNOWN:
            raise BadFormatError(f"state message with phase code {phase}, flags {flags:#x}")
        px, py, pz = f[6:9]
        if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
            raise BadFormatError("state message with a non-finite position")
        pos = np.array((px, py, pz), dtype=np.float64)
        vel = np.array((f[9] / _MM, f[10] / _MM, f[11] / _MM), dtype=np.float64)
        frame: Vec3 | None = None
        if flags & _FLAG_FRAME:
            if not all(math.isfinite(v) for v in f[16:19]):
                raise BadFormatError("state message with a non-finite frame offset")
            frame = np.array(f[16:19], dtype=np.float64)
        detections: Mapping[int, Vec3] = {}
        if n_det:
            start = _STATE.size
            peers = data[start : start + DETECTION_LEN * n_det : DETECTION_LEN]
            if len(set(peers)) != n_det or max(peers) >= self.n_drones or sender in peers:
                raise BadFormatError(
                    f"state message from {sender} with detections of {list(peers)}"
                )
            # (n_det, 3) int16 view straight into the wire bytes: 7-byte rows, after the peer byte
            p_mm = np.ndarray((n_det, 3), "<i2", data, start + 1, (DETECTION_LEN, 2))
            detections = dict(zip(peers, p_mm / _MM, strict=True))
        return StateMessage(
            t=t,
            pos_ned=pos,
            vel_ned=vel,
            yaw_rad=f[12] / _YAW_SCALE,
            vio_ok=bool(flags & _FLAG_VIO_OK),
            vio_reset_count=flags >> _RESET_SHIFT,
            frame_offset_ned=frame,
            detections=detections,
            phase=PHASES[phase],
            plan_version=plan_version,
            sender=sender,
            seq=seq,
        )

    def _parse_command(self, data: bytes, sender: int, seq: int, t: float) -> Command:
        if sender != OPERATOR:
            raise UnknownSenderError(f"command from drone {sender}: only the operator commands")
        f = _COMMAND.unpack_from(data)
        command_id, target, kind, speed, start_dt_us, n_starts = f[6:12]
        if n_starts > self.n_drones:
            raise BadFormatError(f"{n_starts} start positions for {self.n_drones} drones")
        starts = tuple(
            (x / _CM, y / _CM, z / _CM)
            for x, y, z in (
                _START.unpack_from(data, _COMMAND.size + k * START_LEN) for k in range(n_starts)
            )
        )
        if kind not in _COMMAND_KINDS:
            raise BadFormatError(f"unknown command kind {kind}")
        if not (target < self.n_drones or target == ALL_DRONES):
            raise BadFormatError(f"command target {target} is not a drone of this swarm")
        if not (math.isfinite(speed) and 0.0 <= speed < 100.0):
            raise BadFormatError(f"command speed {speed} m/s outside 0..100")
        start_t = t + start_dt_us * 1e-6 if kind == CommandKind.FORMATION_START else None
        return Command(
            t=t, command_id=command_id, kind=CommandKind(kind), target=target,
            speed_mps=speed, start_positions_ned=starts or None, start_t=start_t,
            sender=sender, seq=seq,
        )  # fmt: skip

    def _parse_ack(self, data: bytes, sender: int, seq: int, t: float) -> Ack:
        if sender == OPERATOR:
            raise UnknownSenderError("ack from the operator")
        f = _ACK.unpack_from(data)
        command_id, kind, accepted, reason, phase, battery, quality, link = f[6:14]
        px, py, pz = f[14:17]
        if kind not in _COMMAND_KINDS or reason not in _REASONS or accepted > 1:
            raise BadFormatError(f"ack with kind {kind}, reason {reason}, accepted {accepted}")
        if phase >= len(PHASES):
            raise BadFormatError(f"ack with phase code {phase}")
        return Ack(
            t=t, command_id=command_id, kind=CommandKind(kind), accepted=bool(accepted),
            reason=Reason(reason), phase=PHASES[phase],
            battery_v=float("nan") if battery == _BATTERY_UNKNOWN else battery / 1000.0,
            estimate_quality=quality / 255.0, link_quality=link / 255.0,
            pos_ned=None if px == _POS_UNKNOWN else (px / _CM, py / _CM, pz / _CM),
            sender=sender, seq=seq,
        )  # fmt: skip

    def _check_fresh(self, sender: int, kind: int, seq: int, t_us: int, now: float) -> None:
        stamp = (t_us, seq)
        session = self._sessions.get(sender)
        self.restored_session = self.older_session_start = False
        if session is None or now - session.last_accept >= self.resync_after_s:
            estimator = MinOffsetEstimator(self._offset_window_s)
            estimator.update(t_us * 1e-6, now)
            older = False
            if session is not None:
                session.previous = None  # remember one generation only
                newest = session.newest.get(kind)
                older = newest is not None and stamp <= newest
            self.older_session_start = older
            if older:
                self.older_session_starts[sender] += 1
            self._sessions[sender] = _PeerSession({kind: stamp}, now, now, estimator, session)
            self.session_starts[sender] += 1
            self.new_session = True
            return
        self.new_session = False
        try:
            session.admit(sender, kind, stamp, now, self.replay_window_s)
        except MessageError:
            previous = session.previous
            if previous is None or not self._continues(previous, session, kind, stamp, now):
                raise
            # The sender is still on the clock of the session before: the session start was a
            # replayed (or long-delayed) message. Go back to that session; drop this one.
            for k, newest in session.newest.items():  # nothing accepted here is taken again
                old = previous.newest.get(k)
                if old is None or newest > old:
                    previous.newest[k] = newest
            previous.admit(sender, kind, stamp, now, self.replay_window_s)
            self._sessions[sender] = previous
            self.session_restores[sender] += 1
            self.restored_session = True

    def _continues(
        self, previous: _PeerSession, current: _PeerSession, kind: int, stamp: tuple[int, int],
        now: float,
    ) -> bool:  # fmt: skip
        """Whether a message the current session refused belongs to the previous session's
        sender clock and was sent after the current session started: newer than anything either
        session accepted (per kind), fresh under the previous clock offset, and mapped by that
        offset to a time after the current session's first message was received."""
        for newest in (previous.newest.get(kind), current.newest.get(kind)):
            if newest is not None and stamp <= newest:
                return False
        offset = previous.offset.offset
        assert offset is not None
        mapped = stamp[0] * 1e-6 + offset
        return abs(now - mapped) <= self.replay_window_s and mapped >= current.started

    # ------------------------------------------------------------------ peer state

    def clock_offset(self, sender: int) -> float | None:
        """Estimated ``(our clock) - (sender's clock) + L_min`` in s, ``None`` if never heard."""
        session = self._sessions.get(sender)
        return None if session is None else session.offset.offset

    def forget(self, sender: int) -> None:
        """Drop ``sender``'s session: its next authentic message starts a new one."""
        self._sessions.pop(sender, None)


def _time_us(t: float) -> int:
    if not (math.isfinite(t) and abs(t) < 1e12):
        raise BadFormatError(f"message time stamp {t} s is not finite or beyond 1e12 s")
    return round(t * 1e6)


def _components(v: Vec3) -> list[float]:
    xyz: list[float] = v.tolist() if isinstance(v, np.ndarray) else [float(c) for c in v]
    if len(xyz) != 3:
        raise BadFormatError(f"expected a 3-vector, got {len(xyz)} components")
    return xyz


def _finite3(v: Vec3, name: str) -> tuple[float, float, float]:
    x, y, z = _components(v)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise BadFormatError(f"{name} is not finite: {(x, y, z)}")
    return x, y, z


def _scaled3(v: Vec3, scale: float, name: str) -> tuple[int, int, int]:
    x, y, z = _components(v)
    try:
        qx, qy, qz = round(x * scale), round(y * scale), round(z * scale)
    except (ValueError, OverflowError):  # round() of NaN / inf
        raise BadFormatError(f"{name} is not finite: {(x, y, z)}") from None
    if not (-_I16 <= qx <= _I16 and -_I16 <= qy <= _I16 and -_I16 <= qz <= _I16):
        raise BadFormatError(f"{name} {(qx, qy, qz)} outside +-{_I16}")
    return qx, qy, qz


@functools.cache
def _detections_struct(n: int) -> struct.Struct:
    return struct.Struct("<" + "B3h" * n)


def _phase_code(phase: str) -> int:
    code = PHASE_CODES.get(phase)
    if code is None:
        raise BadFormatError(f"unknown phase {phase!r} (known: {', '.join(PHASES)})")
    return code


def _unit_byte(value: float, name: str) -> int:
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise BadFormatError(f"{name} {value} outside 0..1")
    return round(value * 255.0)


def _check_u32(value: int, name: str) -> None:
    if not 0 <= value <= _U32:
        raise BadFormatError(f"{name} {value} outside 0..2^32-1")


__all__ = [
    "ACK_LEN",
    "COMMAND_LEN",
    "DEFAULT_MAX_PAYLOAD",
    "MAX_DETECTION_M",
    "START_LEN",
    "TAG_LEN",
    "VERSION",
    "SwarmCodec",
    "derive_sender_key",
    "split_messages",
    "state_message_size",
]

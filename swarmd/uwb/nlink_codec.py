"""NLink wire format: decode and encode single frames (pure, no I/O).

Wire rules (NLink protocol manual; layouts as in Nooploop's ``nlink_unpack``):

* A frame starts with a *frame header* byte (``0x55`` module output, ``0x54`` host input,
  ``0x57`` TOFSense) followed by a *function mark* naming the frame type.
* Fixed-length frames (Anchor_Frame0 896 B, Tag_Frame0 128 B, TOFSense_Frame0 16 B) carry no
  length field. Variable frames (Node_Frame0..6) carry the *total* frame length as uint16 LE at
  bytes 2..3; their length is ``fixed_part + nodes + 1``. User_Frame1 carries its data length at
  bytes 8..9 (total ``11 + n``).
* The last byte is the *sum check*: the low 8 bits of the sum of every preceding byte. The one
  exception is Anchor_Frame0, which ends in the constant tail ``0xEE`` instead.
* Multi-byte fields are little endian. ``int24`` fields are signed 24-bit; scaled fields are
  ``raw / scale``: positions and ranges x1000 (mm), velocity x10000, angles x100 (centidegrees),
  voltage x1000 (mV; Node_Frame4 tag voltage x20), eop x100, RSSI ``raw / -2`` (dBm), Anchor_Frame0
  range arrays x100 (cm).

An 8-bit sum accepts one random candidate in 256, so every decoder also validates structure:
declared length against the type's fixed size or node count, known roles, unique node ids, finite
floats and physically possible values (:data:`LIMITS`). A candidate that fails anything is
rejected with an :class:`NLinkDecodeError` carrying its :class:`DropReason`.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final

from swarmd.uwb.nlink_frames import (
    AnchorFrame0Node,
    DataNode,
    LinkTrackAnchorFrame0,
    LinkTrackNodeFrame0,
    LinkTrackNodeFrame1,
    LinkTrackNodeFrame2,
    LinkTrackNodeFrame3,
    LinkTrackNodeFrame4,
    LinkTrackNodeFrame5,
    LinkTrackNodeFrame6,
    LinkTrackRole,
    LinkTrackTagFrame0,
    LinkTrackUserFrame1,
    NLinkFrame,
    NodeFrame1Node,
    NodeFrame2Node,
    NodeFrame4Anchor,
    NodeFrame4Tag,
    RangeNode,
    TofSenseFrame0,
)

Buffer = bytes | bytearray | memoryview

HEADER_MODULE: Final = 0x55
HEADER_HOST: Final = 0x54
HEADER_TOFSENSE: Final = 0x57
ANCHOR_FRAME0_TAIL: Final = 0xEE
BROADCAST_ID: Final = 0xFF


class DropReason(enum.Enum):
    """Why a frame candidate was rejected (counted per reason by the streaming decoder)."""

    UNKNOWN_MARK = "unknown_mark"  # header byte followed by a function mark we do not know
    BAD_LENGTH = "bad_length"  # declared length outside the type's possible range
    BAD_CHECKSUM = "bad_checksum"  # sum check (or Anchor_Frame0 tail) mismatch
    BAD_STRUCTURE = "bad_structure"  # length disagrees with node count / node block sizes
    BAD_FIELD = "bad_field"  # unknown role, duplicate id, NaN, impossible value
    TRUNCATED = "truncated"  # fewer bytes than the frame needs (decode_frame only: a stream waits)
    STALLED = "stalled"  # an incomplete candidate given up: its rest did not come in time


class NLinkError(ValueError):
    """Base of every NLink codec error."""


class NLinkDecodeError(NLinkError):
    """Bytes that are not a valid frame; ``reason`` says which check failed."""

    def __init__(self, reason: DropReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason


class NLinkEncodeError(NLinkError):
    """A frame whose values cannot be represented on the wire."""


@dataclass(frozen=True, slots=True)
class FieldLimits:
    """Plausibility limits applied to decoded fields (and to encoded ones)."""

    dis_min_m: float = -2.0  # UWB ranges can read slightly negative at very short distance
    dis_max_m: float = 2000.0  # well beyond any LinkTrack's radio range
    vel_max_mps: float = 100.0
    voltage_max_v: float = 30.0
    gyro_max_radps: float = 100.0
    acc_max_mps2: float = 1000.0
    angle_max_deg: float = 360.0
    quat_norm_tol: float = 0.1  # |q| must be 1 +- tol (or q exactly zero: no attitude)


LIMITS: Final = FieldLimits()
ROLES: Final = tuple(LinkTrackRole)

# --- primitive helpers ---------------------------------------------------------------------------

_I32 = struct.Struct("<i").unpack_from
_U16 = struct.Struct("<H").unpack_from
_U32 = struct.Struct("<I").unpack_from


def checksum(data: Buffer) -> int:
    """NLink sum check of ``data``: ``sum(data) mod 256``."""
    return sum(data) & 0xFF


def int24_at(buf: Buffer, offset: int) -> int:
    """Signed little-endian 24-bit integer at ``offset`` (``offset >= 1``).

    Reads the int32 that ends with the three bytes and shifts the byte before them out
    arithmetically, which sign-extends bit 23.
    """
    return int(_I32(buf, offset - 1)[0] >> 8)


def int24_bytes(value: int) -> bytes:
    """Little-endian signed 24-bit encoding of ``value``; raises if it does not fit."""
    if not -0x800000 <= value <= 0x7FFFFF:
        raise NLinkEncodeError(f"{value} does not fit a signed 24-bit field")
    return (value & 0xFFFFFF).to_bytes(3, "little")


_I24_STRUCTS: dict[int, struct.Struct] = {}


def _vec_i24(buf: Buffer, o: int, n: int, scale: float) -> tuple[float, ...]:
    """``n`` consecutive int24 at ``o``, divided by ``scale``.

    Each int24 is unpacked as its low byte plus its upper two bytes as a signed int16, so the
    whole array is one ``struct`` call: ``value = hi * 256 + lo``.
    """
    s = _I24_STRUCTS.get(n)
    if s is None:
        s = _I24_STRUCTS[n] = struct.Struct("<" + "Bh" * n)
    raw = s.unpack_from(buf, o)
    return tuple([(raw[k + 1] * 256 + raw[k]) / scale for k in range(0, 2 * n, 2)])


def _role(raw: int) -> LinkTrackRole:
    if raw >= len(ROLES):
        raise NLinkDecodeError(DropReason.BAD_FIELD, f"unknown role {raw}")
    return ROLES[raw]


def _bad(detail: str) -> NLinkDecodeError:
    return NLinkDecodeError(DropReason.BAD_FIELD, detail)


def _check_dis(d: float) -> None:
    if not LIMITS.dis_min_m <= d <= LIMITS.dis_max_m:
        raise _bad(f"range {d} m outside [{LIMITS.dis_min_m}, {LIMITS.dis_max_m}]")


def _check_voltage(v: float) -> None:
    if v > LIMITS.voltage_max_v:
        raise _bad(f"voltage {v} V above {LIMITS.voltage_max_v}")


def _check_motion(
    vel: Sequence[float],
    gyro: Sequence[float],
    acc: Sequence[float],
    angle: Sequence[float],
    quat: Sequence[float],
) -> None:
    """Reject NaN/inf floats and impossible kinematics (bound on every component)."""
    if not all(map(math.isfinite, (*gyro, *acc, *quat))):
        raise _bad("non-finite IMU or attitude value")
    for values, bound, what in (
        (vel, LIMITS.vel_max_mps, "velocity"),
        (gyro, LIMITS.gyro_max_radps, "gyro"),
        (acc, LIMITS.acc_max_mps2, "acceleration"),
        (angle, LIMITS.angle_max_deg, "angle"),
    ):
        if max(values) > bound or min(values) < -bound:
            raise _bad(f"{what} component outside +-{bound}")
    n2 = quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]
    if not (n2 == 0.0 or abs(math.sqrt(n2) - 1.0) <= LIMITS.quat_norm_tol):
        raise _bad(f"quaternion norm {math.sqrt(n2)} is not 1")


def _check_unique(ids: Sequence[tuple[int, int]], what: str) -> None:
    if len(set(ids)) != len(ids):
        raise _bad(f"duplicate {what} in one frame")


# --- encode helpers ------------------------------------------------------------------------------


def _scaled(value: float, scale: float, lo: int, hi: int, what: str) -> int:
    if not math.isfinite(value):
        raise NLinkEncodeError(f"{what} is not finite: {value}")
    raw = round(value * scale)
    if not lo <= raw <= hi:
        raise NLinkEncodeError(f"{what} {value} outside the field's range")
    return raw


def _enc_i24(value: float, scale: float, what: str) -> bytes:
    return int24_bytes(_scaled(value, scale, -0x800000, 0x7FFFFF, what))


def _enc_u8(value: int, what: str) -> int:
    if not 0 <= value <= 0xFF:
        raise NLinkEncodeError(f"{what} {value} does not fit uint8")
    return value


def _enc_u32(value: int, what: str) -> int:
    if not 0 <= value <= 0xFFFFFFFF:
        raise NLinkEncodeError(f"{what} {value} does not fit uint32")
    return value


def _enc_voltage(v: float, scale: float = 1000.0, hi: int = 0xFFFF) -> int:
    return _scaled(v, scale, 0, hi, "voltage")


def _enc_rssi(v: float, what: str) -> int:
    return _scaled(v, -2.0, 0, 0xFF, what)


def _finish(body: bytearray) -> bytes:
    body.append(checksum(body))
    return bytes(body)


def _finish_with_length(body: bytearray) -> bytes:
    total = len(body) + 1
    if total > 0xFFFF:
        raise NLinkEncodeError(f"frame of {total} bytes exceeds the uint16 length field")
    body[2:4] = total.to_bytes(2, "little")
    return _finish(body)


# === Anchor_Frame0 (0x55 0x00, 896 bytes, tail 0xEE) ============================================

ANCHOR_FRAME0_LEN: Final = 896
ANCHOR_FRAME0_SLOTS: Final = 30
_AF0_SLOT = struct.Struct("<BB9s8H")  # id role pos(int24 x3) dis_arr(uint16 cm x8): 27 bytes
_AF0_TAIL = struct.Struct("<I4xHIBB")  # local_time reserved voltage system_time id role @879


def _dec_anchor0(b: Buffer, i: int, length: int) -> LinkTrackAnchorFrame0:
    local_time, voltage, system_time, fid, role = _AF0_TAIL.unpack_from(b, i + 879)
    nodes = []
    for k in range(ANCHOR_FRAME0_SLOTS):
        o = i + 2 + 27 * k
        nid = b[o]
        if nid == 0xFF:  # empty slot; its bytes are not meaningful
            continue
        slot = _AF0_SLOT.unpack_from(b, o)
        dis_arr = tuple(d / 100.0 for d in slot[3:])
        nodes.append(
            AnchorFrame0Node(_role(slot[1]), nid, _vec_i24(b, o + 2, 3, 1000.0), dis_arr)  # type: ignore[arg-type]
        )
    _check_unique([(int(n.role), n.id) for n in nodes], "tag id")
    v = voltage / 1000.0
    _check_voltage(v)
    return LinkTrackAnchorFrame0(_role(role), fid, local_time, system_time, v, tuple(nodes))


def _enc_anchor0(f: LinkTrackAnchorFrame0) -> bytes:
    if len(f.nodes) > ANCHOR_FRAME0_SLOTS:
        raise NLinkEncodeError(f"Anchor_Frame0 holds at most {ANCHOR_FRAME0_SLOTS} tags")
    out = bytearray((HEADER_MODULE, 0x00))
    for n in f.nodes:
        if n.id == 0xFF:
            raise NLinkEncodeError("tag id 0xFF marks an empty Anchor_Frame0 slot")
        out += bytes((_enc_u8(n.id, "id"), _enc_u8(n.role, "role")))
        for x in n.pos_3d:
            out += _enc_i24(x, 1000.0, "pos_3d")
        out += struct.pack("<8H", *(_scaled(d, 100.0, 0, 0xFFFF, "dis_arr") for d in n.dis_arr))
    for _ in range(ANCHOR_FRAME0_SLOTS - len(f.nodes)):
        out += b"\xff" + bytes(26)
    out += bytes(67)
    out += _AF0_TAIL.pack(
        _enc_u32(f.local_time, "local_time"),
        _enc_voltage(f.voltage),
        _enc_u32(f.system_time, "system_time"),
        _enc_u8(f.id, "id"),
        _enc_u8(f.role, "role"),
    )
    out.append(ANCHOR_FRAME0_TAIL)
    return bytes(out)


# === Tag_Frame0 (0x55 0x01, 128 bytes) ============================================================

TAG_FRAME0_LEN: Final = 128
_TF0_GYRO_ACC = struct.Struct("<6f")  # @46
_TF0_ATT = struct.Struct("<3h4f")  # angle_3d (cdeg) quaternion @82
_TF0_TIMES = struct.Struct("<II1x3BH")  # local system reserved eop voltage @108


# The whole frame after the header in one call; int24 as low byte + signed high int16.
_TF0_DEC = struct.Struct("<BB" + "Bh" * 14 + "6f12x3h4f4xII1x3BH5x")


def _dec_tag0(b: Buffer, i: int, length: int) -> LinkTrackTagFrame0:
    t = _TF0_DEC.unpack_from(b, i + 2)
    # t[2:30]: 14 int24 as (lo, hi) pairs: pos x3, vel x3, dis_arr x8
    i24 = [t[k + 1] * 256 + t[k] for k in range(2, 30, 2)]
    dis_raw = i24[6:]
    if min(dis_raw) < _DIS_LO_RAW or max(dis_raw) > _DIS_HI_RAW:
        raise _bad("range outside the plausible interval")
    vel = (i24[3] / 10000.0, i24[4] / 10000.0, i24[5] / 10000.0)
    gyro, acc, quat = t[30:33], t[33:36], t[39:43]
    angle = (t[36] / 100.0, t[37] / 100.0, t[38] / 100.0)
    _check_motion(vel, gyro, acc, angle, quat)
    v = t[48] / 1000.0
    _check_voltage(v)
    return LinkTrackTagFrame0(
        _role(t[1]),
        t[0],
        (i24[0] / 1000.0, i24[1] / 1000.0, i24[2] / 1000.0),
        vel,
        tuple([d / 1000.0 for d in dis_raw]),
        gyro,
        acc,
        angle,
        quat,
        t[43],
        t[44],
        (t[45] / 100.0, t[46] / 100.0, t[47] / 100.0),
        v,
    )


def _enc_eop(eop: Sequence[float]) -> tuple[int, ...]:
    return tuple(_scaled(e, 100.0, 0, 0xFF, "eop_3d") for e in eop)


def _enc_angle(angle: Sequence[float]) -> tuple[int, ...]:
    return tuple(_scaled(a, 100.0, -0x8000, 0x7FFF, "angle_3d") for a in angle)


def _enc_tag0(f: LinkTrackTagFrame0) -> bytes:
    out = bytearray((HEADER_MODULE, 0x01, _enc_u8(f.id, "id"), _enc_u8(f.role, "role")))
    for x in f.pos_3d:
        out += _enc_i24(x, 1000.0, "pos_3d")
    for x in f.vel_3d:
        out += _enc_i24(x, 10000.0, "vel_3d")
    for x in f.dis_arr:
        out += _enc_i24(x, 1000.0, "dis_arr")
    out += _TF0_GYRO_ACC.pack(*f.imu_gyro_3d, *f.imu_acc_3d)
    out += bytes(12)
    out += _TF0_ATT.pack(*_enc_angle(f.angle_3d), *f.quaternion)
    out += bytes(4)
    out += _TF0_TIMES.pack(
        _enc_u32(f.local_time, "local_time"),
        _enc_u32(f.system_time, "system_time"),
        *_enc_eop(f.eop_3d),
        _enc_voltage(f.voltage),
    )
    out += bytes(5)
    return _finish(out)


# === Node_Frame0 / Node_Frame6: user data (0x55 0x02 / 0x55 0x09) ================================

NODE_FRAME0_FIXED: Final = 11  # header mark length role id reserved[4] count
NODE_FRAME6_FIXED: Final = 14  # header mark length role id(u32) reserved[4] count


def _dec_data_nodes(b: Buffer, i: int, length: int, fixed: int, id_size: int) -> list[DataNode]:
    count = b[i + fixed - 1]
    if count == 0:
        raise NLinkDecodeError(DropReason.BAD_STRUCTURE, "data frame without data blocks")
    o = i + fixed
    end = i + length - 1
    nodes = []
    for _ in range(count):
        if o + 3 + id_size > end:
            raise NLinkDecodeError(DropReason.BAD_STRUCTURE, "data block header past the frame")
        role = b[o]
        nid = b[o + 1] if id_size == 1 else _U32(b, o + 1)[0]
        n = _U16(b, o + 1 + id_size)[0]
        start = o + 3 + id_size
        if n == 0 or start + n > end:
            raise NLinkDecodeError(DropReason.BAD_STRUCTURE, f"data block of {n} bytes")
        nodes.append(DataNode(_role(role), nid, bytes(b[start : start + n])))
        o = start + n
    if o != end:
        raise NLinkDecodeError(DropReason.BAD_STRUCTURE, f"{end - o} bytes after the data blocks")
    return nodes


def _dec_node0(b: Buffer, i: int, length: int) -> LinkTrackNodeFrame0:
    nodes = _dec_data_nodes(b, i, length, NODE_FRAME0_FIXED, 1)
    return LinkTrackNodeFrame0(_role(b[i + 4]), b[i + 5], tuple(nodes))


def _dec_node6(b: Buffer, i: int, length: int) -> LinkTrackNodeFrame6:
    nodes = _dec_data_nodes(b, i, length, NODE_FRAME6_FIXED, 4)
    return LinkTrackNodeFrame6(_role(b[i + 4]), _U32(b, i + 5)[0], tuple(nodes))


def _enc_data_frame(
    mark: int, role: int, fid: bytes, nodes: Sequence[DataNode], wide: bool
) -> bytes:
    if not nodes:
        raise NLinkEncodeError("a data frame carries at least one data block")
    out = bytearray((HEADER_MODULE, mark, 0, 0, _enc_u8(role, "role")))
    out += fid + bytes(4) + bytes((_enc_u8(len(nodes), "node count"),))
    for n in nodes:
        if not n.data or len(n.data) > 0xFFFF:
            raise NLinkEncodeError(f"data block of {len(n.data)} bytes")
        out.append(_enc_u8(n.role, "role"))
        out += struct.pack("<I", _enc_u32(n.id, "id")) if wide else bytes((_enc_u8(n.id, "id"),))
        out += struct.pack("<H", len(n.data)) + n.data
    return _finish_with_length(out)


def _enc_node0(f: LinkTrackNodeFrame0) -> bytes:
    return _enc_data_frame(0x02, f.role, bytes((_enc_u8(f.id, "id"),)), f.nodes, wide=False)


def _enc_node6(f: LinkTrackNodeFrame6) -> bytes:
    fid = struct.pack("<I", _enc_u32(f.id, "id"))
    return _enc_data_frame(0x09, f.role, fid, f.nodes, wide=True)


# === Node_Frame1: positions (0x55 0x03) ============================================================

NODE_FRAME1_FIXED: Final = 27
NODE_FRAME1_NODE: Final = 20  # role id pos(int24 x3) reserved[9]
_NF1_HEAD = struct.Struct("<BBII10xHB")  # @4


_NF1_NODE = struct.Struct("<BB" + "Bh" * 3 + "9x")  # role id pos(int24 x3) reserved


def _dec_node1(b: Buffer, i: int, length: int) -> LinkTrackNodeFrame1:
    role, fid, system_time, local_time, voltage, count = _NF1_HEAD.unpack_from(b, i + 4)
    nodes = []
    seen = set()
    for r, nid, x0, x1, y0, y1, z0, z1 in _rows(_NF1_NODE, b, i + NODE_FRAME1_FIXED, count):
        if r >= _NROLES:
            raise _bad(f"unknown role {r}")
        seen.add(r << 8 | nid)
        pos = ((x1 * 256 + x0) / 1000.0, (y1 * 256 + y0) / 1000.0, (z1 * 256 + z0) / 1000.0)
        nodes.append(NodeFrame1Node(ROLES[r], nid, pos))
    if len(seen) != count:
        raise _bad("duplicate node id in one frame")
    v = voltage / 1000.0
    _check_voltage(v)
    return LinkTrackNodeFrame1(_role(role), fid, system_time, local_time, v, tuple(nodes))


def _enc_node1(f: LinkTrackNodeFrame1) -> bytes:
    out = bytearray((HEADER_MODULE, 0x03, 0, 0))
    out += _NF1_HEAD.pack(
        _enc_u8(f.role, "role"),
        _enc_u8(f.id, "id"),
        _enc_u32(f.system_time, "system_time"),
        _enc_u32(f.local_time, "local_time"),
        _enc_voltage(f.voltage),
        _enc_u8(len(f.nodes), "node count"),
    )
    for n in f.nodes:
        out += bytes((_enc_u8(n.role, "role"), _enc_u8(n.id, "id")))
        for x in n.pos_3d:
            out += _enc_i24(x, 1000.0, "pos_3d")
        out += bytes(9)
    return _finish_with_length(out)


# === Node_Frame2: own state + ranges (0x55 0x04) ==================================================

NODE_FRAME2_FIXED: Final = 119
NODE_FRAME2_NODE: Final = 13  # role id dis(int24) fp_rssi rx_rssi system_time reserved[2]
_NF2_HEAD = struct.Struct("<BBI3B")  # role id system_time eop_3d @4
_NF2_IMU = struct.Struct("<6f")  # gyro acc @40
_NF2_ATT = struct.Struct("<3h4f")  # angle quaternion @76
_NF2_TAIL = struct.Struct("<I10xHB")  # local_time reserved voltage count @102
# Decoding reads 4..39 and 40..118 in one call each (int24 as low byte + signed high int16).
_NF2_DEC_A = struct.Struct("<BBI3B" + "Bh" * 6)
_NF2_DEC_B = struct.Struct("<6f12x3h4f4xI10xHB")


# ``i`` at the id byte covers id + int24 dis: id = v & 0xFF, dis_raw = v >> 8 (sign-extending).
_NF2_NODE = struct.Struct("<BiBBI2x")  # role id+dis fp_rssi rx_rssi system_time reserved
_NF3_NODE = struct.Struct("<BiBB")  # role id+dis fp_rssi rx_rssi
_NF5_NODE = struct.Struct("<BIBhBB")  # role id(u32) dis(int24 = lo byte + signed hi int16) fp rx


_DIS_LO_RAW: Final = math.ceil(LIMITS.dis_min_m * 1000.0)
_DIS_HI_RAW: Final = math.floor(LIMITS.dis_max_m * 1000.0)


_NROLES: Final = len(ROLES)
_VOLT_HI_RAW: Final = math.floor(LIMITS.voltage_max_v * 1000.0)  # uint16 mV fields


def _bad_range(role: int, dis_raw: int) -> NLinkDecodeError:
    if role >= _NROLES:
        return _bad(f"unknown role {role}")
    return _bad(f"range {dis_raw / 1000.0} m outside [{LIMITS.dis_min_m}, {LIMITS.dis_max_m}]")


def _rows(layout: struct.Struct, b: Buffer, offset: int, count: int) -> Any:
    """Per-node tuples of ``count`` fixed-size blocks at ``offset``."""
    return layout.iter_unpack(memoryview(b)[offset : offset + count * layout.size])


def _dec_node2(b: Buffer, i: int, length: int) -> LinkTrackNodeFrame2:
    a = _NF2_DEC_A.unpack_from(b, i + 4)
    c = _NF2_DEC_B.unpack_from(b, i + 40)
    pos = (
        (a[7] * 256 + a[6]) / 1000.0,
        (a[9] * 256 + a[8]) / 1000.0,
        (a[11] * 256 + a[10]) / 1000.0,
    )
    vel = (
        (a[13] * 256 + a[12]) / 10000.0,
        (a[15] * 256 + a[14]) / 10000.0,
        (a[17] * 256 + a[16]) / 10000.0,
    )
    gyro, acc, quat = c[0:3], c[3:6], c[9:13]
    angle = (c[6] / 100.0, c[7] / 100.0, c[8] / 100.0)
    _check_motion(vel, gyro, acc, angle, quat)
    count = c[15]
    nodes = []
    seen = set()
    for role, packed, fp, rx, t in _rows(_NF2_NODE, b, i + NODE_FRAME2_FIXED, count):
        d = packed >> 8
        if role >= _NROLES or not _DIS_LO_RAW <= d <= _DIS_HI_RAW:
            raise _bad_range(role, d)
        nid = packed & 0xFF
        seen.add(role << 8 | nid)
        nodes.append(NodeFrame2Node(ROLES[role], nid, d / 1000.0, fp / -2.0, rx / -2.0, t))
    if len(seen) != count:
        raise _bad("duplicate node id in one frame")
    volt = c[14] / 1000.0
    _check_voltage(volt)
    return LinkTrackNodeFrame2(
        _role(a[0]),
        a[1],
        a[2],
        c[13],
        volt,
        pos,
        vel,
        gyro,
        acc,
        angle,
        quat,
        (a[3] / 100.0, a[4] / 100.0, a[5] / 100.0),
        tuple(nodes),
    )


def _enc_range(n: RangeNode) -> bytes:
    return _enc_i24(n.dis, 1000.0, "dis") + bytes(
        (_enc_rssi(n.fp_rssi, "fp_rssi"), _enc_rssi(n.rx_rssi, "rx_rssi"))
    )


def _enc_node2(f: LinkTrackNodeFrame2) -> bytes:
    out = bytearray((HEADER_MODULE, 0x04, 0, 0))
    out += _NF2_HEAD.pack(
        _enc_u8(f.role, "role"),
        _enc_u8(f.id, "id"),
        _enc_u32(f.system_time, "system_time"),
        *_enc_eop(f.eop_3d),
    )
    for x in f.pos_3d:
        out += _enc_i24(x, 1000.0, "pos_3d")
    for x in f.vel_3d:
        out += _enc_i24(x, 10000.0, "vel_3d")
    out += bytes(9)
    out += _NF2_IMU.pack(*f.imu_gyro_3d, *f.imu_acc_3d)
    out += bytes(12)
    out += _NF2_ATT.pack(*_enc_angle(f.angle_3d), *f.quaternion)
    out += bytes(4)
    out += _NF2_TAIL.pack(
        _enc_u32(f.local_time, "local_time"),
        _enc_voltage(f.voltage),
        _enc_u8(len(f.nodes), "node count"),
    )
    for n in f.nodes:
        out += bytes((_enc_u8(n.role, "role"), _enc_u8(n.id, "id"))) + _enc_range(n)
        out += struct.pack("<I", _enc_u32(n.system_time, "system_time")) + bytes(2)
    return _finish_with_length(out)


# === Node_Frame3 / Node_Frame5: compact ranges (0x55 0x05 / 0x55 0x08) ===========================

NODE_FRAME3_FIXED: Final = 21
NODE_FRAME5_FIXED: Final = 24
_NF3_HEAD = struct.Struct("<BBII4xHB")  # role id local system reserved voltage count @4
_NF5_HEAD = struct.Struct("<BIII4xHB")  # role id(u32) local system reserved voltage count @4


def _dec_node3(b: Buffer, i: int, length: int) -> LinkTrackNodeFrame3:
    role, fid, local_time, system_time, voltage, count = _NF3_HEAD.unpack_from(b, i + 4)
    nodes = []
    seen = set()
    for r, packed, fp, rx in _rows(_NF3_NODE, b, i + NODE_FRAME3_FIXED, count):
        d = packed >> 8
        if r >= _NROLES or not _DIS_LO_RAW <= d <= _DIS_HI_RAW:
            raise _bad_range(r, d)
        nid = packed & 0xFF
        seen.add(r << 8 | nid)
        nodes.append(RangeNode(ROLES[r], nid, d / 1000.0, fp / -2.0, rx / -2.0))
    if len(seen) != count:
        raise _bad("duplicate node id in one frame")
    volt = voltage / 1000.0
    _check_voltage(volt)
    return LinkTrackNodeFrame3(_role(role), fid, local_time, system_time, volt, tuple(nodes))


def _dec_node5(b: Buffer, i: int, length: int) -> LinkTrackNodeFrame5:
    role, fid, local_time, system_time, voltage, count = _NF5_HEAD.unpack_from(b, i + 4)
    nodes = []
    seen = set()
    for r, nid, lo, hi, fp, rx in _rows(_NF5_NODE, b, i + NODE_FRAME5_FIXED, count):
        d = hi * 256 + lo
        if r >= _NROLES or not _DIS_LO_RAW <= d <= _DIS_HI_RAW:
            raise _bad_range(r, d)
        seen.add(r << 32 | nid)
        nodes.append(RangeNode(ROLES[r], nid, d / 1000.0, fp / -2.0, rx / -2.0))
    if len(seen) != count:
        raise _bad("duplicate node id in one frame")
    volt = voltage / 1000.0
    _check_voltage(volt)
    return LinkTrackNodeFrame5(_role(role), fid, local_time, system_time, volt, tuple(nodes))


def _enc_ranges(
    mark: int, head: struct.Struct, f: LinkTrackNodeFrame3 | LinkTrackNodeFrame5, wide: bool
) -> bytes:
    out = bytearray((HEADER_MODULE, mark, 0, 0))
    out += head.pack(
        _enc_u8(f.role, "role"),
        _enc_u32(f.id, "id") if wide else _enc_u8(f.id, "id"),
        _enc_u32(f.local_time, "local_time"),
        _enc_u32(f.system_time, "system_time"),
        _enc_voltage(f.voltage),
        _enc_u8(len(f.nodes), "node count"),
    )
    for n in f.nodes:
        out.append(_enc_u8(n.role, "role"))
        out += struct.pack("<I", _enc_u32(n.id, "id")) if wide else bytes((_enc_u8(n.id, "id"),))
        out += _enc_range(n)
    return _finish_with_length(out)


def _enc_node3(f: LinkTrackNodeFrame3) -> bytes:
    return _enc_ranges(0x05, _NF3_HEAD, f, wide=False)


def _enc_node5(f: LinkTrackNodeFrame5) -> bytes:
    return _enc_ranges(0x08, _NF5_HEAD, f, wide=True)


# === Node_Frame4: tags' anchor ranges (0x55 0x06) =================================================

NODE_FRAME4_FIXED: Final = 21
_NF4_HEAD = struct.Struct("<BBII4xHB")  # role id local system reserved voltage tag_count @4
_NF4_ANCHOR = struct.Struct("<i")  # id + int24 dis: id = v & 0xFF, dis_raw = v >> 8


def _dec_node4(b: Buffer, i: int, length: int) -> LinkTrackNodeFrame4:
    role, fid, local_time, system_time, voltage, count = _NF4_HEAD.unpack_from(b, i + 4)
    o = i + NODE_FRAME4_FIXED
    end = i + length - 1
    tags = []
    for _ in range(count):
        if o + 5 > end:
            raise NLinkDecodeError(DropReason.BAD_STRUCTURE, "tag block past the frame")
        tid, tag_voltage, n_anchors = b[o], b[o + 3], b[o + 4]
        if o + 5 + 4 * n_anchors > end:
            raise NLinkDecodeError(DropReason.BAD_STRUCTURE, "anchor blocks past the frame")
        anchors = []
        for packed in _rows(_NF4_ANCHOR, b, o + 5, n_anchors):
            d = packed[0] >> 8
            if not _DIS_LO_RAW <= d <= _DIS_HI_RAW:
                raise _bad(f"range {d / 1000.0} m outside the plausible interval")
            anchors.append(NodeFrame4Anchor(packed[0] & 0xFF, d / 1000.0))
        if len({x.id for x in anchors}) != n_anchors:
            raise _bad("duplicate anchor id in one tag block")
        tags.append(NodeFrame4Tag(tid, tag_voltage / 20.0, tuple(anchors)))
        o += 5 + 4 * n_anchors
    if o != end:
        raise NLinkDecodeError(DropReason.BAD_STRUCTURE, f"{end - o} bytes after the tag blocks")
    if len({t.id for t in tags}) != count:
        raise _bad("duplicate tag id in one frame")
    volt = voltage / 1000.0
    _check_voltage(volt)
    return LinkTrackNodeFrame4(_role(role), fid, local_time, system_time, volt, tuple(tags))


def _enc_node4(f: LinkTrackNodeFrame4) -> bytes:
    out = bytearray((HEADER_MODULE, 0x06, 0, 0))
    out += _NF4_HEAD.pack(
        _enc_u8(f.role, "role"),
        _enc_u8(f.id, "id"),
        _enc_u32(f.local_time, "local_time"),
        _enc_u32(f.system_time, "system_time"),
        _enc_voltage(f.voltage),
        _enc_u8(len(f.tags), "tag count"),
    )
    for t in f.tags:
        out += bytes((_enc_u8(t.id, "tag id"), 0, 0, _enc_voltage(t.voltage, 20.0, 0xFF)))
        out.append(_enc_u8(len(t.anchors), "anchor count"))
        for a in t.anchors:
            out.append(_enc_u8(a.id, "anchor id"))
            out += _enc_i24(a.dis, 1000.0, "dis")
    return _finish_with_length(out)


# === User_Frame1: host -> module data (0x54 0xF1) ==================================================

USER_FRAME1_OVERHEAD: Final = 11  # header mark reserved[4] role id length(u16) ... checksum


def _dec_user1(b: Buffer, i: int, length: int) -> LinkTrackUserFrame1:
    data = bytes(b[i + 10 : i + length - 1])
    if not data:
        raise NLinkDecodeError(DropReason.BAD_STRUCTURE, "User_Frame1 without data")
    return LinkTrackUserFrame1(_role(b[i + 6]), b[i + 7], data)


def _enc_user1(f: LinkTrackUserFrame1) -> bytes:
    if not 1 <= len(f.data) <= 0xFFFF - USER_FRAME1_OVERHEAD:
        raise NLinkEncodeError(f"User_Frame1 data of {len(f.data)} bytes")
    out = bytearray((HEADER_HOST, 0xF1, 0xFF, 0xFF, 0xFF, 0xFF))
    out += bytes((_enc_u8(f.remote_role, "remote_role"), _enc_u8(f.remote_id, "remote_id")))
    out += struct.pack("<H", len(f.data)) + f.data
    return _finish(out)


# === TOFSense_Frame0 (0x57 0x00, 16 bytes) =========================================================

TOFSENSE_FRAME0_LEN: Final = 16
_TS0 = struct.Struct("<BI3sBHB")  # id system_time dis(int24) status signal precision @3


def _dec_tof0(b: Buffer, i: int, length: int) -> TofSenseFrame0:
    fid, system_time, _, status, signal, precision = _TS0.unpack_from(b, i + 3)
    dis = int24_at(b, i + 8) / 1000.0
    _check_dis(dis)
    return TofSenseFrame0(fid, system_time, dis, status, signal, precision)


def _enc_tof0(f: TofSenseFrame0) -> bytes:
    out = bytearray((HEADER_TOFSENSE, 0x00, 0xFF))
    dis = _enc_i24(f.dis, 1000.0, "dis")
    out += _TS0.pack(
        _enc_u8(f.id, "id"),
        _enc_u32(f.system_time, "system_time"),
        dis,
        _enc_u8(f.dis_status, "dis_status"),
        _scaled(f.signal_strength, 1.0, 0, 0xFFFF, "signal_strength"),
        _enc_u8(f.range_precision, "range_precision"),
    )
    return _finish(out)


# === registry =======================================================================================


class LengthRule(enum.Enum):
    """Where a frame type's total length comes from."""

    FIXED = "fixed"  # the type's constant size
    TOTAL_U16 = "total_u16"  # uint16 at bytes 2..3 is the total length
    DATA_U16 = "data_u16"  # uint16 at bytes 8..9 is the data length (User_Frame1)


@dataclass(frozen=True, slots=True)
class FrameSpec:
    """What the streaming decoder needs to know about one frame type."""

    cls: type[Any]
    name: str
    header: int
    mark: int
    rule: LengthRule
    min_len: int  # smallest valid total length
    max_len: int  # largest valid total length
    fixed_part: int  # bytes before the first node block (count byte is the last of them)
    node_size: int  # > 0: every node block has this size and len == fixed + n*size + 1
    tail_check: bool  # Anchor_Frame0: constant tail instead of the sum check
    decode: Callable[[Buffer, int, int], Any]
    len_offset: int = -1  # offset of the uint16 length field (-1: fixed length)
    len_add: int = 0  # total length = len_add + that field
    len_need: int = 2  # leading bytes needed to know the length

    def length_of(self, b: Buffer, i: int) -> int:
        """Total length of the candidate at ``i`` (``len_need`` bytes must be present)."""
        o = self.len_offset
        if o < 0:
            return self.min_len
        return self.len_add + (b[i + o] | b[i + o + 1] << 8)


MAX_NODES: Final = 255  # node counts are uint8
DEFAULT_MAX_FRAME_BYTES: Final = 4096  # cap for data frames (module buffers hold far less)


def _make_specs(max_frame: int) -> tuple[FrameSpec, ...]:
    def var(
        cls: type[Any], name: str, mark: int, fixed: int, node: int, dec: Any, min_block: int = 0
    ) -> FrameSpec:
        lo, hi = fixed + 1, min(fixed + MAX_NODES * node + 1, max_frame)
        if node == 0:  # variable blocks: at least ``min_block`` bytes of them
            lo, hi = fixed + 1 + min_block, max_frame
        return FrameSpec(
            cls,
            name,
            HEADER_MODULE,
            mark,
            LengthRule.TOTAL_U16,
            lo,
            hi,
            fixed,
            node,
            False,
            dec,
            len_offset=2,
            len_add=0,
            len_need=4,
        )

    return (
        FrameSpec(
            LinkTrackAnchorFrame0,
            "LinkTrack_Anchor_Frame0",
            HEADER_MODULE,
            0x00,
            LengthRule.FIXED,
            ANCHOR_FRAME0_LEN,
            ANCHOR_FRAME0_LEN,
            0,
            0,
            True,
            _dec_anchor0,
        ),
        FrameSpec(
            LinkTrackTagFrame0,
            "LinkTrack_Tag_Frame0",
            HEADER_MODULE,
            0x01,
            LengthRule.FIXED,
            TAG_FRAME0_LEN,
            TAG_FRAME0_LEN,
            0,
            0,
            False,
            _dec_tag0,
        ),
        var(
            LinkTrackNodeFrame0, "LinkTrack_Node_Frame0", 0x02, NODE_FRAME0_FIXED, 0, _dec_node0, 5
        ),
        var(LinkTrackNodeFrame1, "LinkTrack_Node_Frame1", 0x03, 27, 20, _dec_node1),
        var(LinkTrackNodeFrame2, "LinkTrack_Node_Frame2", 0x04, 119, 13, _dec_node2),
        var(LinkTrackNodeFrame3, "LinkTrack_Node_Frame3", 0x05, 21, 7, _dec_node3),
        var(LinkTrackNodeFrame4, "LinkTrack_Node_Frame4", 0x06, NODE_FRAME4_FIXED, 0, _dec_node4),
        var(LinkTrackNodeFrame5, "LinkTrack_Node_Frame5", 0x08, 24, 10, _dec_node5),
        var(
            LinkTrackNodeFrame6, "LinkTrack_Node_Frame6", 0x09, NODE_FRAME6_FIXED, 0, _dec_node6, 8
        ),
        FrameSpec(
            LinkTrackUserFrame1,
            "LinkTrack_User_Frame1",
            HEADER_HOST,
            0xF1,
            LengthRule.DATA_U16,
            USER_FRAME1_OVERHEAD + 1,
            min(max_frame, 0xFFFF),
            10,
            0,
            False,
            _dec_user1,
            len_offset=8,
            len_add=USER_FRAME1_OVERHEAD,
            len_need=10,
        ),
        FrameSpec(
            TofSenseFrame0,
            "TOFSense_Frame0",
            HEADER_TOFSENSE,
            0x00,
            LengthRule.FIXED,
            TOFSENSE_FRAME0_LEN,
            TOFSENSE_FRAME0_LEN,
            0,
            0,
            False,
            _dec_tof0,
        ),
    )


def frame_specs(max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> tuple[FrameSpec, ...]:
    """Every known frame type; data-frame lengths capped at ``max_frame_bytes``."""
    return _make_specs(max_frame_bytes)


SPECS: Final = frame_specs()
SPEC_BY_CLASS: Final = {s.cls: s for s in SPECS}
_SPEC_BY_KEY: Final = {(s.header, s.mark): s for s in SPECS}

#: What a LinkTrack module emits on its serial port (module -> host).
LINKTRACK_OUTPUT: Final = frozenset(s.cls for s in SPECS if s.header == HEADER_MODULE)
#: What the host writes to a LinkTrack module (host -> module).
LINKTRACK_INPUT: Final = frozenset({LinkTrackUserFrame1})
TOFSENSE_OUTPUT: Final = frozenset({TofSenseFrame0})

_ENCODERS: Final[dict[type[Any], Callable[[Any], bytes]]] = {
    LinkTrackAnchorFrame0: _enc_anchor0,
    LinkTrackTagFrame0: _enc_tag0,
    LinkTrackNodeFrame0: _enc_node0,
    LinkTrackNodeFrame1: _enc_node1,
    LinkTrackNodeFrame2: _enc_node2,
    LinkTrackNodeFrame3: _enc_node3,
    LinkTrackNodeFrame4: _enc_node4,
    LinkTrackNodeFrame5: _enc_node5,
    LinkTrackNodeFrame6: _enc_node6,
    LinkTrackUserFrame1: _enc_user1,
    TofSenseFrame0: _enc_tof0,
}


def _data_blocks_plausible(
    b: Buffer, i: int, avail: int, length: int, fixed: int, wide: bool
) -> bool:
    """Node_Frame0/6 prefix: ``count`` blocks of ``head`` + 1..0xFFFF bytes fill the frame."""
    o, end, stop, head = i + fixed, i + length - 1, i + avail, 7 if wide else 4
    left = b[i + fixed - 1]  # blocks not yet walked
    lo, hi = head + 1, head + 0xFFFF
    if not lo * left <= end - o <= hi * left or left == 0:
        return False
    while left and o + head <= stop:
        n = b[o + head - 2] | b[o + head - 1] << 8
        if b[o] >= _NROLES or n == 0:
            return False
        o += head + n
        left -= 1
        if not lo * left <= end - o <= hi * left:
            return False
    return True


NODE_FRAME4_TAG_MAX: Final = 5 + 4 * 255  # id reserved[2] voltage count, then 4 bytes per anchor


def _tag_blocks_plausible(b: Buffer, i: int, avail: int, length: int) -> bool:
    """Node_Frame4 prefix: voltage, then ``tag_count`` tag blocks that fill the frame exactly,
    each with known-range anchors without duplicates (what :func:`_dec_node4` checks)."""
    if (b[i + 18] | b[i + 19] << 8) > _VOLT_HI_RAW:
        return False
    count = b[i + NODE_FRAME4_FIXED - 1]
    o, end, stop = i + NODE_FRAME4_FIXED, i + length - 1, i + avail
    if not 5 * count <= end - o <= NODE_FRAME4_TAG_MAX * count:
        return False
    tags: set[int] = set()
    while count and o + 5 <= stop:
        tid, n = b[o], b[o + 4]
        count -= 1
        nxt = o + 5 + 4 * n
        if tid in tags or not 5 * count <= end - nxt <= NODE_FRAME4_TAG_MAX * count:
            return False
        tags.add(tid)
        anchors: set[int] = set()
        for a in range(o + 5, min(nxt, stop - 3), 4):
            d = b[a + 1] | b[a + 2] << 8 | b[a + 3] << 16
            d -= (d & 0x800000) << 1
            if b[a] in anchors or not _DIS_LO_RAW <= d <= _DIS_HI_RAW:
                return False
            anchors.add(b[a])
        o = nxt
    return True


def plausible_prefix(spec: FrameSpec, b: Buffer, i: int, avail: int, length: int) -> bool:
    """Can the ``avail`` bytes received so far of a ``length``-byte candidate start a real frame?

    Checked while the decoder waits for the rest of a candidate, so that a stray header (say
    ``55 00``, an 896-byte Anchor_Frame0, or ``55 06 ff 0f``, a 4095-byte Node_Frame4) does not
    hold back the frames behind it: the bytes so far must pass every check of the type's decoder
    that they allow (roles, block counts and sizes that can fill exactly the declared length,
    Node_Frame4 voltage, anchor ranges and ids). Only necessary conditions: whatever
    :func:`decode_frame` accepts passes at every prefix.
    """
    cls = spec.cls
    if cls is LinkTrackAnchorFrame0:
        for o in range(i + 2, i + 2 + 27 * min(ANCHOR_FRAME0_SLOTS, (avail - 2) // 27), 27):
            if b[o] != 0xFF and b[o + 1] >= _NROLES:
                return False
        return True
    if cls is LinkTrackTagFrame0:
        return avail < 4 or b[i + 3] < _NROLES
    if cls is LinkTrackUserFrame1:
        return avail < 7 or b[i + 6] < _NROLES
    if cls is TofSenseFrame0:  # byte 4 is not a role there
        return True
    if avail >= 5 and b[i + 4] >= _NROLES:  # Node_Frame0..6: frame role
        return False
    if spec.node_size:
        stop = i + min(avail, length - 1)
        for o in range(i + spec.fixed_part, stop - spec.node_size + 1, spec.node_size):
            if b[o] >= _NROLES:
                return False
        return True
    fixed = spec.fixed_part
    if avail < fixed:
        return True
    if cls is LinkTrackNodeFrame0 or cls is LinkTrackNodeFrame6:
        return _data_blocks_plausible(b, i, avail, length, fixed, cls is LinkTrackNodeFrame6)
    if cls is LinkTrackNodeFrame4:
        return _tag_blocks_plausible(b, i, avail, length)
    return True


def validate_candidate(spec: FrameSpec, b: Buffer, i: int, length: int) -> DropReason | None:
    """Length, structure and integrity checks of a complete candidate; ``None`` if it passes."""
    if not spec.min_len <= length <= spec.max_len:
        return DropReason.BAD_LENGTH
    if (
        spec.node_size
        and length != spec.fixed_part + b[i + spec.fixed_part - 1] * spec.node_size + 1
    ):
        return DropReason.BAD_STRUCTURE
    last = b[i + length - 1]
    if spec.tail_check:
        return None if last == ANCHOR_FRAME0_TAIL else DropReason.BAD_CHECKSUM
    if sum(b[i : i + length - 1]) & 0xFF != last:
        return DropReason.BAD_CHECKSUM
    return None


def decode_frame(data: Buffer) -> NLinkFrame:
    """Decode exactly one complete frame of any known type.

    Raises :class:`NLinkDecodeError` (with its :class:`DropReason`) for anything that is not a
    valid frame, including trailing bytes after the frame.
    """
    if len(data) < 2:
        raise NLinkDecodeError(DropReason.TRUNCATED, f"{len(data)} bytes")
    spec = _SPEC_BY_KEY.get((data[0], data[1]))
    if spec is None:
        raise NLinkDecodeError(DropReason.UNKNOWN_MARK, f"{data[0]:#04x} {data[1]:#04x}")
    if len(data) < spec.len_need:
        raise NLinkDecodeError(DropReason.TRUNCATED, f"{len(data)} bytes of {spec.name}")
    length = spec.length_of(data, 0)
    if length > len(data) and spec.min_len <= length <= spec.max_len:
        raise NLinkDecodeError(DropReason.TRUNCATED, f"{len(data)} of {length} bytes")
    if length != len(data):
        raise NLinkDecodeError(
            DropReason.BAD_LENGTH, f"{spec.name} declares {length} bytes, got {len(data)}"
        )
    reason = validate_candidate(spec, data, 0, length)
    if reason is not None:
        raise NLinkDecodeError(reason, spec.name)
    frame: NLinkFrame = spec.decode(data, 0, length)
    return frame


def encode_frame(frame: NLinkFrame) -> bytes:
    """Wire bytes of ``frame``; raises :class:`NLinkEncodeError` if a value cannot be carried.

    Reserved bytes are written as zero (User_Frame1 reserved bytes as 0xFF, TOFSense as 0xFF).
    The result is checked to decode again, so an encoder never emits what the decoder rejects.
    """
    enc = _ENCODERS.get(type(frame))
    if enc is None:
        raise NLinkEncodeError(f"not an NLink frame: {type(frame).__name__}")
    data = enc(frame)
    try:
        decode_frame(data)
    except NLinkDecodeError as exc:
        raise NLinkEncodeError(f"{type(frame).__name__} would not decode: {exc}") from exc
    return data


def encode_user_data(
    data: bytes,
    *,
    framing: str = "raw",
    remote_role: LinkTrackRole = LinkTrackRole.NODE,
    remote_id: int = BROADCAST_ID,
) -> bytes:
    """Bytes to write to the module's serial port to send ``data`` over the UWB data channel.

    ``framing="raw"``: LinkTrack LP/DR modes broadcast whatever the host writes to the serial port
    (Nooploop's ``nlink_parser`` writes the raw payload for its data-transmission topic); the
    receivers output it in Node_Frame0 (or Node_Frame6). ``framing="user_frame1"``: DT_MODE0
    expects NLink_LinkTrack_User_Frame1, addressed to ``(remote_role, remote_id)``;
    ``(NODE, 0xFF)`` broadcasts.
    """
    if not data:
        raise NLinkEncodeError("no user data to send")
    if framing == "raw":
        return bytes(data)
    if framing == "user_frame1":
        return encode_frame(LinkTrackUserFrame1(remote_role, remote_id, bytes(data)))
    raise NLinkEncodeError(f"unknown user data framing {framing!r}")


def received_user_data(frame: object) -> tuple[DataNode, ...]:
    """The user-data blocks (sender role, id, bytes) a frame carries; empty for other frames.

    The UWB data-channel transport's receive side: Node_Frame0 and Node_Frame6 carry what remote
    nodes broadcast, one :class:`DataNode` per received payload, in arrival order.
    """
    if isinstance(frame, LinkTrackNodeFrame0 | LinkTrackNodeFrame6):
        return frame.nodes
    return ()

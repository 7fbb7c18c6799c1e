"""NLink single-frame codec: Nooploop's reference vectors, round trips, and rejection reasons."""

from __future__ import annotations

import json
import math
import re
import struct
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.uwb import (
    AnchorFrame0Node,
    DataNode,
    DropReason,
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
    NLinkDecodeError,
    NLinkDecoder,
    NLinkEncodeError,
    NodeFrame1Node,
    NodeFrame2Node,
    NodeFrame4Anchor,
    NodeFrame4Tag,
    RangeNode,
    TofSenseFrame0,
    decode_frame,
    encode_frame,
    encode_user_data,
)
from swarmd.uwb.nlink_codec import (
    LINKTRACK_OUTPUT,
    SPEC_BY_CLASS,
    TOFSENSE_OUTPUT,
    checksum,
    int24_at,
    int24_bytes,
    plausible_prefix,
)

VECTORS_PATH = Path(__file__).resolve().parents[2] / "shared" / "reference" / "nlink_vectors.json"
VECTORS: dict[str, Any] = json.loads(VECTORS_PATH.read_text())
TOL: dict[str, float] = VECTORS["tolerances_used_by_upstream_test"]


def _resolve(obj: Any, path: str) -> Any:
    """``nodes[0].data.size`` -> ``len(obj.nodes[0].data)``."""
    for part in path.split("."):
        if part == "size":
            obj = len(obj)
            continue
        m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", part)
        assert m is not None, part
        obj = getattr(obj, m.group(1))
        if m.group(2) is not None:
            obj = obj[int(m.group(2))]
    return obj


def _assert_close(actual: Any, expected: Any, tol: float, where: str) -> None:
    if isinstance(expected, list):
        assert len(actual) >= len(expected), where
        for k, e in enumerate(expected):
            _assert_close(actual[k], e, tol, f"{where}[{k}]")
    elif isinstance(expected, float) or isinstance(actual, float):
        assert math.isclose(actual, expected, abs_tol=tol), f"{where}: {actual} != {expected}"
    else:
        assert actual == expected, f"{where}: {actual} != {expected}"


def _check_expected(frame: Any, expected: dict[str, Any]) -> int:
    checked = 0
    for key, value in expected.items():
        if key == "note":
            continue
        if key in ("nodes", "tags"):
            items = getattr(frame, key)
            assert len(items) == len(value), key
            for k, item in enumerate(value):
                for field, v in item.items():
                    if field == "anchors":
                        anchors = items[k].anchors
                        assert [(a.id) for a in anchors] == [a[0] for a in v]
                        for a, (_, dis) in zip(anchors, v, strict=True):
                            _assert_close(a.dis, dis, TOL["default"], f"{key}[{k}].anchors")
                    else:
                        tol = TOL.get(field, TOL["default"])
                        _assert_close(getattr(items[k], field), v, tol, f"{key}[{k}].{field}")
                    checked += 1
            continue
        leaf = key.split(".")[-1]
        _assert_close(_resolve(frame, key), value, TOL.get(leaf, TOL["default"]), key)
        checked += 1
    return checked


@pytest.mark.parametrize("vector", VECTORS["vectors"], ids=lambda v: v["name"])
def test_reference_vector_decodes_to_upstream_values(vector: dict[str, Any]) -> None:
    data = bytes.fromhex(vector["hex"])
    assert len(data) == vector["n_bytes"]
    kinds = TOFSENSE_OUTPUT if vector["name"].startswith("tofsense") else LINKTRACK_OUTPUT
    dec = NLinkDecoder(kinds)
    frames = dec.feed(data)
    assert dec.buffered == 0
    assert dec.stats.dropped == 0
    assert dec.stats.bytes_discarded == 0
    assert frames, "no frame decoded"
    frame = frames[-1]  # Node_Frame4's vector holds 4 frames; upstream checks the last
    assert _check_expected(frame, vector["expected"]) >= 2
    if len(frames) == 1:
        assert decode_frame(data) == frame


def test_reference_vectors_cover_every_linktrack_output_type() -> None:
    seen = set()
    for v in VECTORS["vectors"]:
        seen |= {
            type(f)
            for f in NLinkDecoder(LINKTRACK_OUTPUT | TOFSENSE_OUTPUT).feed(bytes.fromhex(v["hex"]))
        }
    assert seen == set(LINKTRACK_OUTPUT) | {TofSenseFrame0}


def test_reference_values_spelled_out() -> None:
    """A few decoded values checked by hand from the bytes (independent of the JSON)."""
    nf3 = decode_frame(bytes.fromhex(VECTORS["vectors"][5]["hex"]))
    assert isinstance(nf3, LinkTrackNodeFrame3)
    assert (nf3.role, nf3.id) == (LinkTrackRole.TAG, 1)
    assert [(n.role, n.id) for n in nf3.nodes] == [(LinkTrackRole.ANCHOR, k) for k in range(4)]
    nf2 = decode_frame(bytes.fromhex(VECTORS["vectors"][4]["hex"]))
    assert isinstance(nf2, LinkTrackNodeFrame2)
    # per-node network time of the measurement, 20 ms before the frame's own system_time
    assert nf2.nodes[0].system_time == 1926822
    nf0 = decode_frame(bytes.fromhex(VECTORS["vectors"][2]["hex"]))
    assert isinstance(nf0, LinkTrackNodeFrame0)
    assert nf0.nodes[0].data == bytes.fromhex("112233445566778899")
    assert [(n.role, n.id) for n in nf0.nodes] == [(LinkTrackRole.TAG, 0), (LinkTrackRole.TAG, 2)]
    af0 = decode_frame(bytes.fromhex(VECTORS["vectors"][0]["hex"]))
    assert isinstance(af0, LinkTrackAnchorFrame0)
    assert [n.id for n in af0.nodes] == [0, 2]  # slots with id 0xFF are empty
    assert af0.role == LinkTrackRole.CONSOLE


def test_field_report_empty_node_frame3() -> None:
    """A real 22-byte Node_Frame3 with no remote node (LinkTrack P-A, DR_MODE0, alone)."""
    frame = decode_frame(bytes.fromhex("5505160000004c780f0058780f00000000003d130072"))
    assert frame == LinkTrackNodeFrame3(LinkTrackRole.NODE, 0, 1013836, 1013848, 4.925, ())


@pytest.mark.parametrize("vector", VECTORS["vectors"], ids=lambda v: v["name"])
def test_reference_vector_reencodes_to_the_same_frames(vector: dict[str, Any]) -> None:
    data = bytes.fromhex(vector["hex"])
    frames = NLinkDecoder(LINKTRACK_OUTPUT | TOFSENSE_OUTPUT).feed(data)
    again = b"".join(encode_frame(f) for f in frames)
    assert NLinkDecoder(LINKTRACK_OUTPUT | TOFSENSE_OUTPUT).feed(again) == frames
    assert len(again) == len(data)  # reserved bytes become zero, the layout is unchanged


def test_int24_and_checksum_primitives() -> None:
    buf = b"\x00" + int24_bytes(-828) + int24_bytes(0x7FFFFF) + int24_bytes(-0x800000)
    assert int24_at(buf, 1) == -828
    assert int24_at(buf, 4) == 0x7FFFFF
    assert int24_at(buf, 7) == -0x800000
    assert int24_bytes(-828) == bytes.fromhex("c4fcff")
    with pytest.raises(NLinkEncodeError):
        int24_bytes(0x800000)
    assert checksum(bytes(range(1, 11))) == 55
    assert checksum(b"\xff\x02") == 1


# --- round trips over every frame type ----------------------------------------------------------

roles = st.sampled_from(list(LinkTrackRole))
u8 = st.integers(0, 0xFF)
u32 = st.integers(0, 0xFFFFFFFF)
dis = st.integers(-2000, 2_000_000).map(lambda r: r / 1000.0)
pos = st.integers(-0x800000, 0x7FFFFF).map(lambda r: r / 1000.0)
vel = st.integers(-1_000_000, 1_000_000).map(lambda r: r / 10000.0)
rssi = st.integers(0, 255).map(lambda r: r / -2.0)
volt = st.integers(0, 30000).map(lambda r: r / 1000.0)
f32 = st.floats(-50.0, 50.0, width=32)
angle = st.integers(-18000, 18000).map(lambda r: r / 100.0)
eop = st.integers(0, 255).map(lambda r: r / 100.0)
payload = st.binary(min_size=1, max_size=300)


def vec(elem: st.SearchStrategy[float], n: int = 3) -> st.SearchStrategy[tuple[float, ...]]:
    return st.tuples(*([elem] * n))


@st.composite
def unit_quaternion(draw: st.DrawFn) -> tuple[float, float, float, float]:
    q = draw(st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: sum(x * x for x in q) > 0.1))
    n = math.sqrt(sum(x * x for x in q))
    return tuple(struct.unpack("<4f", struct.pack("<4f", *(x / n for x in q))))  # type: ignore[return-value]


def unique_ids(node: st.SearchStrategy[Any], max_size: int) -> st.SearchStrategy[tuple[Any, ...]]:
    return st.lists(node, max_size=max_size, unique_by=lambda n: (int(n.role), n.id)).map(tuple)


range_node = st.builds(RangeNode, roles, u8, dis, rssi, rssi)
FRAMES = {
    LinkTrackNodeFrame0: st.builds(
        LinkTrackNodeFrame0,
        roles,
        u8,
        st.lists(st.builds(DataNode, roles, u8, payload), min_size=1, max_size=6).map(tuple),
    ),
    LinkTrackNodeFrame6: st.builds(
        LinkTrackNodeFrame6,
        roles,
        u32,
        st.lists(st.builds(DataNode, roles, u32, payload), min_size=1, max_size=6).map(tuple),
    ),
    LinkTrackNodeFrame1: st.builds(
        LinkTrackNodeFrame1,
        roles,
        u8,
        u32,
        u32,
        volt,
        unique_ids(st.builds(NodeFrame1Node, roles, u8, vec(pos)), 20),
    ),
    LinkTrackNodeFrame2: st.builds(
        LinkTrackNodeFrame2,
        roles,
        u8,
        u32,
        u32,
        volt,
        vec(pos),
        vec(vel),
        vec(f32),
        vec(f32),
        vec(angle),
        unit_quaternion(),
        vec(eop),
        unique_ids(st.builds(NodeFrame2Node, roles, u8, dis, rssi, rssi, u32), 20),
    ),
    LinkTrackNodeFrame3: st.builds(
        LinkTrackNodeFrame3, roles, u8, u32, u32, volt, unique_ids(range_node, 40)
    ),
    LinkTrackNodeFrame5: st.builds(
        LinkTrackNodeFrame5,
        roles,
        u32,
        u32,
        u32,
        volt,
        unique_ids(st.builds(RangeNode, roles, u32, dis, rssi, rssi), 40),
    ),
    LinkTrackNodeFrame4: st.builds(
        LinkTrackNodeFrame4,
        roles,
        u8,
        u32,
        u32,
        volt,
        st.lists(
            st.builds(
                NodeFrame4Tag,
                u8,
                st.integers(0, 255).map(lambda r: r / 20.0),
                st.lists(
                    st.builds(NodeFrame4Anchor, u8, dis), max_size=8, unique_by=lambda a: a.id
                ).map(tuple),
            ),
            max_size=6,
            unique_by=lambda t: t.id,
        ).map(tuple),
    ),
    LinkTrackAnchorFrame0: st.builds(
        LinkTrackAnchorFrame0,
        roles,
        u8,
        u32,
        u32,
        volt,
        unique_ids(
            st.builds(
                AnchorFrame0Node,
                roles,
                st.integers(0, 254),
                vec(pos),
                vec(st.integers(0, 0xFFFF).map(lambda r: r / 100.0), 8),
            ),
            30,
        ),
    ),
    LinkTrackTagFrame0: st.builds(
        LinkTrackTagFrame0,
        roles,
        u8,
        vec(pos),
        vec(vel),
        vec(dis, 8),
        vec(f32),
        vec(f32),
        vec(angle),
        unit_quaternion(),
        u32,
        u32,
        vec(eop),
        volt,
    ),
    LinkTrackUserFrame1: st.builds(LinkTrackUserFrame1, roles, u8, payload),
    TofSenseFrame0: st.builds(TofSenseFrame0, u8, u32, dis, u8, st.integers(0, 0xFFFF), u8),
}


@pytest.mark.parametrize("cls", list(FRAMES), ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_round_trip_every_frame_type(cls: type[Any], data: st.DataObject) -> None:
    frame = data.draw(FRAMES[cls])
    wire = encode_frame(frame)
    assert decode_frame(wire) == frame
    assert NLinkDecoder(FRAMES.keys()).feed(wire) == [frame]


def _every_prefix_plausible(cls: type[Any], wire: bytes) -> None:
    spec = SPEC_BY_CLASS[cls]
    padded = b"\x55\x06\x00" + wire  # the candidate at an offset, behind other bytes
    for avail in range(spec.len_need, len(wire)):
        assert plausible_prefix(spec, wire, 0, avail, len(wire)), (cls.__name__, avail)
        assert plausible_prefix(spec, padded, 3, avail, len(wire)), (cls.__name__, avail)


@pytest.mark.parametrize("cls", list(FRAMES), ids=lambda c: c.__name__)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_every_prefix_of_a_valid_frame_is_plausible(cls: type[Any], data: st.DataObject) -> None:
    """The streaming decoder's early rejection only uses necessary conditions of a valid frame."""
    _every_prefix_plausible(cls, encode_frame(data.draw(FRAMES[cls])))


@pytest.mark.parametrize("vector", VECTORS["vectors"], ids=lambda v: v["name"])
def test_every_prefix_of_the_reference_frames_is_plausible(vector: dict[str, Any]) -> None:
    data, o = bytes.fromhex(vector["hex"]), 0
    while o < len(data):  # Node_Frame4's vector holds four frames
        spec = next(
            s for s in SPEC_BY_CLASS.values() if (s.header, s.mark) == tuple(data[o : o + 2])
        )
        length = spec.length_of(data, o)
        _every_prefix_plausible(spec.cls, data[o : o + length])
        o += length
    assert o == len(data)


def test_every_frame_type_has_a_round_trip_strategy() -> None:
    assert set(FRAMES) == set(LINKTRACK_OUTPUT) | {LinkTrackUserFrame1, TofSenseFrame0}


# --- encoder rejects what the wire cannot carry --------------------------------------------------


@pytest.mark.parametrize(
    "frame",
    [
        LinkTrackNodeFrame3(LinkTrackRole.NODE, 0, 0, 0, 5.0, (RangeNode(1, 300, 1.0, -80, -80),)),
        LinkTrackNodeFrame3(LinkTrackRole.NODE, 0, 0, 0, 5.0, (RangeNode(1, 3, 1e6, -80, -80),)),
        LinkTrackNodeFrame3(LinkTrackRole.NODE, 0, 0, 0, 5.0, (RangeNode(1, 3, 1.0, 5.0, -80),)),
        LinkTrackNodeFrame3(LinkTrackRole.NODE, 0, -1, 0, 5.0, ()),
        LinkTrackNodeFrame3(LinkTrackRole.NODE, 0, 0, 0, math.nan, ()),
        LinkTrackNodeFrame3(
            LinkTrackRole.NODE, 0, 0, 0, 5.0, (RangeNode(1, 3, 1.0, -80, -80),) * 2
        ),
        LinkTrackNodeFrame0(LinkTrackRole.NODE, 0, ()),
        LinkTrackNodeFrame0(LinkTrackRole.NODE, 0, (DataNode(LinkTrackRole.NODE, 1, b""),)),
        LinkTrackUserFrame1(LinkTrackRole.NODE, 0xFF, b""),
        LinkTrackNodeFrame2(
            LinkTrackRole.NODE,
            0,
            0,
            0,
            5.0,
            (0, 0, 0),
            (0, 0, 0),
            (math.nan, 0, 0),
            (0, 0, 0),
            (0, 0, 0),
            (1, 0, 0, 0),
            (0, 0, 0),
            (),
        ),
        LinkTrackNodeFrame2(
            LinkTrackRole.NODE,
            0,
            0,
            0,
            5.0,
            (0, 0, 0),
            (0, 0, 0),
            (0, 0, 0),
            (0, 0, 0),
            (0, 0, 0),
            (0.5, 0, 0, 0),
            (0, 0, 0),
            (),
        ),
    ],
)
def test_encoder_rejects_unrepresentable_frames(frame: Any) -> None:
    with pytest.raises(NLinkEncodeError):
        encode_frame(frame)


def test_encode_rejects_non_frames() -> None:
    with pytest.raises(NLinkEncodeError):
        encode_frame("not a frame")  # type: ignore[arg-type]


def test_user_data_framings() -> None:
    assert encode_user_data(b"abc") == b"abc"
    wire = encode_user_data(b"abc", framing="user_frame1")
    assert wire == bytes.fromhex("54f1ffffffff00ff0300616263") + bytes((checksum(wire[:-1]),))
    assert decode_frame(wire) == LinkTrackUserFrame1(LinkTrackRole.NODE, 0xFF, b"abc")
    directed = encode_user_data(
        b"x", framing="user_frame1", remote_role=LinkTrackRole.DT_SLAVE, remote_id=3
    )
    assert directed[6:8] == b"\x05\x03"
    with pytest.raises(NLinkEncodeError):
        encode_user_data(b"")
    with pytest.raises(NLinkEncodeError):
        encode_user_data(b"x", framing="morse")


# --- decoder rejection reasons -------------------------------------------------------------------

NF3 = bytes.fromhex(VECTORS["vectors"][5]["hex"])
NF2 = bytes.fromhex(VECTORS["vectors"][4]["hex"])


def _with_sum(frame: bytearray) -> bytes:
    frame[-1] = checksum(frame[:-1])
    return bytes(frame)


def _reason(data: bytes) -> DropReason:
    with pytest.raises(NLinkDecodeError) as info:
        decode_frame(data)
    return info.value.reason


def test_decode_rejection_reasons() -> None:
    assert _reason(b"\x55") is DropReason.TRUNCATED
    assert _reason(b"\x55\x07" + NF3[2:]) is DropReason.UNKNOWN_MARK
    assert _reason(NF3[:30]) is DropReason.TRUNCATED
    assert _reason(NF3 + b"\x00") is DropReason.BAD_LENGTH
    assert _reason(NF3[:-1] + bytes(((NF3[-1] + 1) & 0xFF,))) is DropReason.BAD_CHECKSUM
    # node count 3 but length for 4 nodes: structure, even with a correct sum
    bad_count = bytearray(NF3)
    bad_count[20] = 3
    assert _reason(_with_sum(bad_count)) is DropReason.BAD_STRUCTURE
    # an unknown role in a node block, with a correct sum
    bad_role = bytearray(NF3)
    bad_role[21] = 9
    assert _reason(_with_sum(bad_role)) is DropReason.BAD_FIELD
    # two blocks for the same node
    dup = bytearray(NF3)
    dup[29] = dup[22]
    assert _reason(_with_sum(dup)) is DropReason.BAD_FIELD
    # a NaN gyro value in Node_Frame2
    nan_gyro = bytearray(NF2)
    nan_gyro[40:44] = struct.pack("<f", math.nan)
    assert _reason(_with_sum(nan_gyro)) is DropReason.BAD_FIELD
    # a 9 km range
    far = bytearray(NF3)
    far[23:26] = int24_bytes(8_000_000)
    assert _reason(_with_sum(far)) is DropReason.BAD_FIELD
    anchor = bytearray.fromhex(VECTORS["vectors"][0]["hex"])
    anchor[-1] = 0xED
    assert _reason(bytes(anchor)) is DropReason.BAD_CHECKSUM

"""Streaming NLink decoder: splits, concatenation, garbage, corruption, fuzzing, bounded memory."""

from __future__ import annotations

import itertools
import json
import random
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmd.uwb import (
    DropReason,
    LinkTrackAnchorFrame0,
    LinkTrackUserFrame1,
    NLinkDecoder,
    decode_frame,
    encode_frame,
)
from swarmd.uwb.nlink_codec import LINKTRACK_OUTPUT, frame_specs

VECTORS_PATH = Path(__file__).resolve().parents[2] / "shared" / "reference" / "nlink_vectors.json"
RAW = [
    bytes.fromhex(v["hex"])
    for v in json.loads(VECTORS_PATH.read_text())["vectors"]
    if v["name"].startswith("linktrack")
]
STREAM = b"".join(RAW)
EXPECTED = NLinkDecoder().feed(STREAM)
# every LinkTrack vector as single frames (Node_Frame4's vector holds four)
SINGLE = [encode_frame(f) for f in EXPECTED]
KNOWN_TYPES = tuple(LINKTRACK_OUTPUT)
NF2, NF3, NF5 = 4, 5, 10  # indices in EXPECTED / SINGLE (6..9 are the four Node_Frame4)


def test_concatenated_vectors_decode_in_one_feed() -> None:
    assert len(EXPECTED) == 12
    dec = NLinkDecoder()
    assert dec.feed(STREAM) == EXPECTED
    assert dec.stats.frames == 12
    assert dec.stats.bytes_in == len(STREAM)
    assert dec.stats.bytes_discarded == 0
    assert dec.stats.frames_by_type["LinkTrack_Node_Frame4"] == 4


def test_byte_by_byte_feed_gives_the_same_frames() -> None:
    dec = NLinkDecoder()
    out: list[Any] = []
    for k in range(len(STREAM)):
        out += dec.feed(STREAM[k : k + 1])
    assert out == EXPECTED
    assert dec.buffered == 0


@settings(max_examples=80, deadline=None)
@given(cuts=st.lists(st.integers(0, len(STREAM)), max_size=30))
def test_random_splits_give_the_same_frames(cuts: list[int]) -> None:
    dec = NLinkDecoder()
    out: list[Any] = []
    bounds = [0, *sorted(cuts), len(STREAM)]
    for a, b in itertools.pairwise(bounds):
        out += dec.feed(STREAM[a:b])
    assert out == EXPECTED


def _garbage(rng: random.Random, n: int) -> bytes:
    """Random bytes without a frame header, so no candidate can start inside them."""
    return bytes(rng.choice([b for b in range(256) if b != 0x55]) for _ in range(n))


def test_resynchronises_after_garbage_between_frames() -> None:
    rng = random.Random(7)
    pieces = []
    for frame in SINGLE:
        pieces += [_garbage(rng, rng.randrange(0, 40)), frame]
    data = b"".join(pieces)
    dec = NLinkDecoder()
    assert dec.feed(data) == EXPECTED
    assert dec.stats.bytes_discarded == len(data) - sum(map(len, SINGLE))


def test_truncated_frame_followed_by_full_frames() -> None:
    """A frame cut short by a reset: the next frames are still found, the stub is dropped."""
    data = SINGLE[NF2][:100] + b"".join(SINGLE)
    dec = NLinkDecoder()
    assert dec.feed(data) == EXPECTED
    assert dec.stats.bytes_discarded == 100
    assert dec.stats.dropped >= 1


def test_bad_checksum_is_counted_and_the_neighbours_survive() -> None:
    nf3 = bytearray(SINGLE[NF3])
    nf3[-1] ^= 0x01
    dec = NLinkDecoder()
    out = dec.feed(SINGLE[NF2] + bytes(nf3) + SINGLE[NF5])
    assert out == [EXPECTED[NF2], EXPECTED[NF5]]
    assert dec.stats.drops[DropReason.BAD_CHECKSUM] == 1
    assert dec.stats.bytes_discarded == len(nf3)


def test_every_single_byte_corruption_never_yields_a_false_frame() -> None:
    """Flip bits of each byte of each checksummed frame in turn, between two intact frames.

    The sum check catches every single-byte change of a frame; the length/structure checks make
    sure a changed length never turns the neighbours or a payload into a frame. Anchor_Frame0 has
    no sum (only a constant tail), so only its header, tail, roles and length are protected.
    """
    # enough intact frames after the bad one to complete any candidate it may start (896 B)
    after = SINGLE[NF5] * 15
    expected = [EXPECTED[NF3]] + [EXPECTED[NF5]] * 15
    for k, frame in enumerate(SINGLE):
        if isinstance(EXPECTED[k], LinkTrackAnchorFrame0):
            continue
        for pos in range(len(frame)):
            for flip in (0x01, 0x80, 0xFF):
                bad = bytearray(frame)
                bad[pos] ^= flip
                dec = NLinkDecoder()
                out = dec.feed(SINGLE[NF3] + bytes(bad) + after)
                assert out == expected, (k, pos, flip)


def test_anchor_frame0_header_tail_and_role_corruptions_are_rejected() -> None:
    frame = SINGLE[0]
    for pos, flip in ((0, 0x01), (1, 0x01), (895, 0x01), (3, 0x10), (894, 0x10)):
        bad = bytearray(frame)
        bad[pos] ^= flip
        assert NLinkDecoder().feed(bytes(bad) + SINGLE[NF3]) == [EXPECTED[NF3]], pos


def test_buffer_stays_bounded_on_garbage() -> None:
    rng = random.Random(3)
    dec = NLinkDecoder()
    worst = 0
    for _ in range(200):
        # plenty of 0x55 followed by plausible marks and lengths
        chunk = bytes(
            rng.choice((0x55, 0x02, 0x04, 0xFF, 0x00, rng.randrange(256))) for _ in range(997)
        )
        assert all(isinstance(f, KNOWN_TYPES) for f in dec.feed(chunk))
        worst = max(worst, dec.buffered)
    assert worst < dec.max_frame_bytes
    assert dec.stats.bytes_in == 200 * 997
    assert dec.stats.dropped > 1000


def test_waiting_candidate_cannot_hide_frames_forever() -> None:
    """A garbage header declaring a long frame delays, but does not lose, the frames behind it."""
    # a plausible Node_Frame0 prefix claiming 4095 bytes: one block of 4079 bytes
    fake = bytes.fromhex("5502ff0f000000000000010001ef0f")
    dec = NLinkDecoder()
    assert dec.feed(fake + SINGLE[NF3]) == []
    assert dec.buffered == len(fake) + len(SINGLE[NF3])
    out = dec.feed(bytes(4096))
    assert out == [EXPECTED[NF3]]
    assert dec.stats.drops[DropReason.BAD_CHECKSUM] == 1


def test_implausible_prefix_is_not_waited_for() -> None:
    """Stray ``55 00`` (Anchor_Frame0, 896 B) or ``55 02`` with a long length: rejected early."""
    for stray in (b"\x55\x00", b"\x55\x01\x00\x09", bytes.fromhex("5502ff0f0000000000000001")):
        dec = NLinkDecoder()
        assert dec.feed(stray + SINGLE[NF3] + SINGLE[NF5]) == [EXPECTED[NF3], EXPECTED[NF5]], stray
        assert dec.buffered == 0


# stray bytes that start a long Node_Frame4 (0x55 0x06, 4095 bytes), as a resync may meet them
# inside user data: the reviewer's 5 bytes, and a full fixed part (4 tags, 5 V) with a tag header
STRAY_NF4 = (
    bytes.fromhex("5506ff0f01"),
    bytes.fromhex("5506ff0f0100" + "00" * 12 + "8813" + "04"),
    bytes.fromhex("5506ff0f0100" + "00" * 12 + "8813" + "04" + "010000640f"),
)


def test_stray_node_frame4_header_does_not_hold_back_the_frames_behind_it() -> None:
    """Each Node_Frame3 read after the stray comes out at once (it waited for 4095 bytes)."""
    for stray in STRAY_NF4:
        dec = NLinkDecoder()
        assert dec.feed(stray) == []
        for _ in range(5):
            assert dec.feed(SINGLE[NF3]) == [EXPECTED[NF3]], stray.hex()
        assert dec.buffered == 0
        assert dec.stats.drops[DropReason.BAD_STRUCTURE] == 1


def test_node_frame4_tag_blocks_must_fill_the_declared_length() -> None:
    """A Node_Frame4 prefix whose tag blocks cannot end at the declared length is not waited
    for: tag count 0 with room left, blocks past the end, duplicate tags, ranges out of range."""
    frame4 = SINGLE[6]  # 2 tags of 4 anchors
    head = bytearray(frame4[:21])
    cases = []
    for count in (0, 1):  # 1 tag cannot hold the 42 bytes the two blocks take
        h = bytearray(head)
        h[20] = count
        cases.append(bytes(h) + frame4[21:30])
    dup = bytearray(frame4)
    dup[42] = dup[21]  # second tag block with the first one's id
    cases.append(bytes(dup[:48]))
    far = bytearray(frame4)
    far[29:32] = (3_000_000).to_bytes(3, "little")  # 3 km
    cases.append(bytes(far[:40]))
    for prefix in cases:
        dec = NLinkDecoder()
        assert dec.feed(prefix) == [], prefix.hex()
        assert dec.buffered == 0, prefix.hex()
    dec = NLinkDecoder()
    assert dec.feed(frame4[:40]) == [] and dec.buffered == 40  # the real one is waited for
    assert dec.feed(frame4[40:]) == [EXPECTED[6]]


def test_frame_ends_and_skipping_a_stalled_candidate() -> None:
    """``frame_ends`` gives each frame's stream end; ``skip_pending`` gives up a candidate that
    stays plausible (one 4079-byte data block) and returns the frames held behind it."""
    fake = bytes.fromhex("5502ff0f000000000000010001ef0f")
    dec = NLinkDecoder()
    assert dec.feed(SINGLE[NF5] + fake[:3]) == [EXPECTED[NF5]]
    assert dec.frame_ends == [len(SINGLE[NF5])]
    assert dec.pending_length == 0  # length not known yet
    stream = len(SINGLE[NF5]) + len(fake)
    assert dec.feed(fake[3:] + SINGLE[NF3]) == [] and dec.frame_ends == []
    assert dec.pending_length == 4095
    assert dec.feed(SINGLE[NF2][:10]) == []
    assert dec.skip_pending() == [EXPECTED[NF3]]
    assert dec.frame_ends == [stream + len(SINGLE[NF3])]
    assert dec.stats.drops[DropReason.STALLED] == 1
    assert dec.buffered == 10 and dec.pending_length == len(SINGLE[NF2])
    assert dec.feed(SINGLE[NF2][10:]) == [EXPECTED[NF2]]
    total = stream + len(SINGLE[NF3]) + len(SINGLE[NF2])
    assert dec.frame_ends == [total]
    assert dec.stats.bytes_in == total
    assert dec.stats.bytes_discarded == len(fake)
    assert dec.skip_pending() == [] and dec.stats.drops[DropReason.STALLED] == 1


def test_max_frame_bytes_caps_data_frames() -> None:
    specs = {s.name: s for s in frame_specs(1024)}
    assert specs["LinkTrack_Node_Frame0"].max_len == 1024
    dec = NLinkDecoder(max_frame_bytes=1024)
    # a Node_Frame0 declaring 2000 bytes is rejected at once instead of being waited for
    assert dec.feed(bytes.fromhex("5502d007") + SINGLE[NF3]) == [EXPECTED[NF3]]
    assert dec.stats.drops[DropReason.BAD_LENGTH] == 1


def test_reset_discards_partial_frame() -> None:
    dec = NLinkDecoder()
    dec.feed(SINGLE[NF2][:50])
    assert dec.buffered == 50
    dec.reset()
    assert dec.buffered == 0
    assert dec.feed(SINGLE[NF2][50:]) == []
    assert dec.stats.bytes_discarded == len(SINGLE[NF2])


def test_host_side_decoder_reads_user_frames() -> None:
    wire = encode_frame(LinkTrackUserFrame1(0, 0xFF, b"state")) + b"\x55\x05junk"
    dec = NLinkDecoder({LinkTrackUserFrame1})
    assert dec.feed(wire) == [LinkTrackUserFrame1(0, 0xFF, b"state")]


def test_multi_header_decoder() -> None:
    from swarmd.uwb import TofSenseFrame0

    tof = encode_frame(TofSenseFrame0(1, 100, 0.64, 0, 8, 255))
    dec = NLinkDecoder(LINKTRACK_OUTPUT | {TofSenseFrame0})
    assert dec.feed(b"\x57\x57" + tof + SINGLE[NF3]) == [decode_frame(tof), EXPECTED[NF3]]


# --- fuzzing: only documented outcomes --------------------------------------------------------


def _check_outcome(dec: NLinkDecoder, frames: list[Any]) -> None:
    for f in frames:
        assert isinstance(f, KNOWN_TYPES)
        assert decode_frame(encode_frame(f)) == f  # every emitted frame is a valid frame
    assert dec.buffered < dec.max_frame_bytes


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(chunks=st.lists(st.binary(max_size=600), max_size=8))
def test_fuzz_random_bytes(chunks: list[bytes]) -> None:
    dec = NLinkDecoder()
    for c in chunks:
        _check_outcome(dec, dec.feed(c))


header_heavy = st.lists(
    st.sampled_from([0x55, 0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x08, 0x09, 0xEE, 0xFF]),
    max_size=300,
).map(bytes)


@settings(max_examples=300, deadline=None)
@given(chunks=st.lists(header_heavy, max_size=8))
def test_fuzz_header_heavy_bytes(chunks: list[bytes]) -> None:
    dec = NLinkDecoder()
    for c in chunks:
        _check_outcome(dec, dec.feed(c))


@settings(max_examples=200, deadline=None)
@given(
    idx=st.lists(st.integers(0, len(SINGLE) - 1), min_size=1, max_size=6),
    edits=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=6),
    junk=st.binary(max_size=64),
    cuts=st.lists(st.integers(0, 10_000), max_size=6),
)
def test_fuzz_corrupted_real_frames(
    idx: list[int], edits: list[tuple[int, int]], junk: bytes, cuts: list[int]
) -> None:
    data = bytearray(junk + b"".join(SINGLE[k] for k in idx))
    for pos, value in edits:
        data[pos % len(data)] = value
    dec = NLinkDecoder()
    bounds = [0, *sorted(c % (len(data) + 1) for c in cuts), len(data)]
    out: list[Any] = []
    for a, b in itertools.pairwise(bounds):
        frames = dec.feed(bytes(data[a:b]))
        _check_outcome(dec, frames)
        out += frames
    if not edits:
        assert out[-len(idx) :] == [EXPECTED[k] for k in idx]


def test_bench_nlink_runs_and_reports_every_stream(capsys: Any) -> None:
    """Smoke run of ``swarmd bench nlink`` on a tiny stream (no speed asserted here)."""
    import argparse

    from swarmd.bench import nlink

    parser = argparse.ArgumentParser()
    nlink.add_arguments(parser)
    assert nlink.run(parser.parse_args(["--mbytes", "0.02", "--repeat", "1", "--json"])) == 0
    report = json.loads(capsys.readouterr().out)
    names = [r["stream"] for r in report["rows"]]
    assert names[:2] == ["dr-mix", "all-types"] and names[-1] == "noise"
    corrupted = next(r for r in report["rows"] if "corrupted" in r["stream"])
    assert 0.3 < corrupted["frames_kept"] < 1.0
    assert all(r["mb_per_s"] > 0 for r in report["rows"])

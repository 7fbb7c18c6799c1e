"""SwarmCodec: wire round trips, byte budget, authentication, replay protection, fuzzing."""

from __future__ import annotations

import dataclasses
import hmac
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.comms import (
    ALL_DRONES,
    OPERATOR,
    Ack,
    BadFormatError,
    BadTagError,
    Command,
    CommandKind,
    ForeignSwarmError,
    FutureError,
    MessageError,
    OversizedError,
    OwnMessageError,
    Reason,
    ReplayError,
    StaleError,
    StateMessage,
    SwarmCodec,
    UnknownSenderError,
    UnsupportedVersionError,
    derive_sender_key,
    state_message_size,
)
from swarmd.comms.clock_offset import MinOffsetEstimator
from swarmd.comms.codec import ACK_LEN, COMMAND_LEN, HEADER_LEN, START_LEN, TAG_LEN, VERSION

KEY = b"correct horse battery staple"


def codec(index: int, n: int = 4, **kw: object) -> SwarmCodec:
    return SwarmCodec(key=KEY, swarm_id=7, self_index=index, n_drones=n, **kw)  # type: ignore[arg-type]


def state(t: float = 10.0, n_det: int = 0, n: int = 4, sender: int = 0) -> StateMessage:
    peers = [k for k in range(n) if k != sender][:n_det]
    return StateMessage(
        t=t,
        pos_ned=np.array([12.345678, -3.25, -1.5]),
        vel_ned=np.array([1.2344, -0.5, 0.0126]),
        yaw_rad=2.0,
        vio_ok=True,
        detections={k: np.array([0.5 * k, -1.0 + 0.001 * k, 0.25]) for k in peers},
        phase="formation",
        plan_version=42,
        frame_offset_ned=np.array([-1.5, 1.5, -0.25]),
    )


def test_state_round_trip_within_stated_resolution() -> None:
    tx, rx = codec(0), codec(1)
    sent = state(n_det=3)
    data = tx.encode(sent)
    assert len(data) == state_message_size(3) == 93
    got = rx.decode(data, now=100.0)
    assert isinstance(got, StateMessage)
    assert (got.sender, got.seq, got.t) == (0, 1, 10.0)
    np.testing.assert_allclose(got.pos_ned, sent.pos_ned, atol=1e-6)  # float32
    np.testing.assert_allclose(got.vel_ned, [1.234, -0.5, 0.013], atol=1e-12)  # 1 mm/s
    assert got.yaw_rad == pytest.approx(2.0, abs=0.5e-4)
    assert got.phase == "formation" and got.plan_version == 42 and got.vio_ok
    assert got.frame_offset_ned is not None
    np.testing.assert_allclose(got.frame_offset_ned, [-1.5, 1.5, -0.25], atol=1e-6)  # float32
    assert sorted(got.detections) == [1, 2, 3]
    for k, p in sent.detections.items():
        np.testing.assert_allclose(got.detections[k], p, atol=0.5e-3)  # 1 mm


def test_yaw_is_wrapped_and_flags_carried() -> None:
    tx, rx = codec(2), codec(3)
    m = StateMessage(
        t=1.0, pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=3 * math.pi / 2, vio_ok=False
    )
    got = rx.decode(tx.encode(m), now=1.0)
    assert isinstance(got, StateMessage)
    assert got.yaw_rad == pytest.approx(-math.pi / 2, abs=1e-4)
    assert got.vio_ok is False and got.detections == {} and got.phase == "idle"
    assert got.frame_offset_ned is None  # not initialized: no common frame to share yet


def test_a_non_finite_frame_offset_is_refused_both_ways() -> None:
    tx, rx = codec(0), codec(1)
    bad = dataclasses.replace(state(), frame_offset_ned=np.array([0.0, np.nan, 0.0]))
    with pytest.raises(BadFormatError, match="frame_offset_ned"):
        tx.encode(bad)
    # a sender that writes NaN into the field anyway (same key, flag set) is refused on decode
    body = bytearray(tx.encode(state())[:-TAG_LEN])
    struct.pack_into("<f", body, HEADER_LEN + 26, math.nan)  # frame_offset_ned[0]
    with pytest.raises(BadFormatError, match="non-finite frame offset"):
        rx.decode(_forge(0, bytes(body)), now=100.0)


def test_command_and_ack_round_trip() -> None:
    op, d1 = codec(OPERATOR), codec(1)
    cmd = Command(t=5.0, command_id=77, kind=CommandKind.FORMATION_START, target=1, speed_mps=1.5)
    data = op.encode(cmd)
    assert len(data) == COMMAND_LEN == 48
    got = d1.decode(data, now=0.0)
    start = 5.0  # a formation start without a start time starts at its own time stamp
    assert got == Command(
        5.0, 77, CommandKind.FORMATION_START, 1, 1.5, start_t=start, sender=OPERATOR, seq=1
    )
    ack = Ack(
        t=6.0,
        command_id=77,
        kind=CommandKind.FORMATION_START,
        accepted=False,
        reason=Reason.ESTIMATE_NOT_READY,
        phase="hold",
        battery_v=15.432,
        estimate_quality=0.5,
        link_quality=1.0,
    )
    data = d1.encode(ack)
    assert len(data) == ACK_LEN == 51
    back = op.decode(data, now=0.0)
    assert isinstance(back, Ack)
    assert (back.sender, back.command_id, back.accepted, back.reason) == (
        1,
        77,
        False,
        Reason.ESTIMATE_NOT_READY,
    )
    assert back.battery_v == pytest.approx(15.432, abs=1e-9)
    assert back.estimate_quality == pytest.approx(0.5, abs=1 / 510)
    assert back.link_quality == 1.0 and back.phase == "hold"
    unknown = op.decode(
        d1.encode(Ack(t=7.0, command_id=1, kind=CommandKind.HOLD, accepted=True)), now=0.0
    )
    assert isinstance(unknown, Ack) and math.isnan(unknown.battery_v)


@pytest.mark.parametrize(("n", "size"), [(4, 93), (8, 121), (16, 177), (22, 219)])
def test_full_swarm_state_fits_the_uwb_payload(n: int, size: int) -> None:
    tx, rx = codec(0, n), codec(n - 1, n)
    data = tx.encode(state(n_det=n - 1, n=n))
    assert len(data) == size <= 224
    got = rx.decode(data, now=10.0)
    assert isinstance(got, StateMessage) and len(got.detections) == n - 1


def test_a_message_above_the_payload_is_refused() -> None:
    tx = codec(0, 23)
    with pytest.raises(OversizedError):
        tx.encode(state(n_det=22, n=23))
    with pytest.raises(OversizedError):
        codec(1).decode(bytes(225), now=0.0)
    assert tx.encode(state(n_det=21, n=23))  # 219 B still fits


def test_per_sender_keys_and_swarm_ids_are_distinct() -> None:
    keys = {derive_sender_key(KEY, 7, s) for s in (0, 1, 2, OPERATOR)}
    assert len(keys) == 4
    assert derive_sender_key(KEY, 7, 0) != derive_sender_key(KEY, 8, 0)
    assert derive_sender_key(KEY, 7, 0) == derive_sender_key(KEY, 7, 0)


def test_a_sender_cannot_impersonate_another() -> None:
    data = bytearray(codec(1).encode(state()))
    data[4] = 2  # claim to be drone 2: the tag was made with drone 1's key
    with pytest.raises(BadTagError):
        codec(0).decode(bytes(data), now=10.0)


def test_wrong_key_and_corruption_fail_the_tag() -> None:
    other = SwarmCodec(key=b"another swarm key!", swarm_id=7, self_index=1, n_drones=4)
    rx = codec(0)
    with pytest.raises(BadTagError):
        rx.decode(other.encode(state()), now=10.0)
    data = bytearray(codec(1).encode(state(n_det=2, sender=1)))
    data[30] ^= 0x01
    with pytest.raises(BadTagError):
        rx.decode(bytes(data), now=10.0)
    assert rx.rejections["tag"] == 2 and rx.accepted == 0


def test_header_checks_before_the_tag() -> None:
    rx = codec(0)
    good = codec(1).encode(state())
    with pytest.raises(UnsupportedVersionError):
        rx.decode(bytes([VERSION - 1]) + good[1:], now=10.0)  # an older daemon's message
    with pytest.raises(ForeignSwarmError):
        SwarmCodec(key=KEY, swarm_id=8, self_index=0, n_drones=4).decode(good, now=10.0)
    with pytest.raises(OwnMessageError):
        codec(1).decode(good, now=10.0)
    big = SwarmCodec(key=KEY, swarm_id=7, self_index=9, n_drones=10)
    with pytest.raises(UnknownSenderError):
        rx.decode(big.encode(state(sender=9)), now=10.0)
    with pytest.raises(BadFormatError):
        rx.decode(good[:-1], now=10.0)  # not 72 + 7k bytes
    assert dict(rx.rejections) == {"version": 1, "sender": 1, "format": 1}


def _forge(sender: int, body: bytes) -> bytes:
    """A correctly signed message with an arbitrary body (what a buggy peer could send)."""
    return body + hmac.digest(derive_sender_key(KEY, 7, sender), body, "sha256")[:TAG_LEN]


def test_authentic_but_invalid_contents_are_refused() -> None:
    rx = codec(0)
    header = struct.pack("<BBHBIq", VERSION, 2, 7, 1, 1, 0)  # a command from drone 1
    cmd = _forge(
        1, header + struct.pack("<IBBfiB", 1, ALL_DRONES, int(CommandKind.LAND), 0.0, 0, 0)
    )
    with pytest.raises(UnknownSenderError):
        rx.decode(cmd, now=0.0)
    header = struct.pack("<BBHBIq", VERSION, 1, 7, 1, 2, 0)
    fixed = struct.pack("<3f3hhBBI3fB", 0, 0, 0, 0, 0, 0, 0, 99, 0, 0, 0, 0, 0, 0)  # phase code 99
    with pytest.raises(BadFormatError):
        rx.decode(_forge(1, header + fixed), now=0.0)
    fixed = struct.pack("<3f3hhBBI3fB", 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2)
    dup = struct.pack("<B3hB3h", 2, 0, 0, 0, 2, 1, 1, 1)  # drone 2 detected twice
    with pytest.raises(BadFormatError):
        rx.decode(_forge(1, header + fixed + dup), now=0.0)
    nan = struct.pack("<3f3hhBBI3fB", math.nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    with pytest.raises(BadFormatError):
        rx.decode(_forge(1, header + nan), now=0.0)


def test_encode_refuses_values_it_cannot_represent() -> None:
    tx = codec(0)
    base = state(n_det=1)
    bad = [
        StateMessage(t=1.0, pos_ned=np.array([math.nan, 0, 0]), vel_ned=np.zeros(3), yaw_rad=0),
        StateMessage(t=1.0, pos_ned=np.zeros(3), vel_ned=np.array([40.0, 0, 0]), yaw_rad=0),
        StateMessage(t=math.inf, pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=0),
        StateMessage(t=1.0, pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=0, phase="dancing"),
        StateMessage(
            t=1.0, pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=0, detections={0: np.zeros(3)}
        ),
        StateMessage(
            t=1.0,
            pos_ned=np.zeros(3),
            vel_ned=np.zeros(3),
            yaw_rad=0,
            detections={1: np.array([33.0, 0, 0])},
        ),
        StateMessage(
            t=1.0,
            pos_ned=np.zeros(3),
            vel_ned=np.zeros(3),
            yaw_rad=0,
            detections={1: np.array([0.0, math.nan, 0])},
        ),
        StateMessage(t=1.0, pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=0, sender=3),
        Command(t=1.0, command_id=1, kind=CommandKind.LAND),  # drones do not command
    ]
    for message in bad:
        with pytest.raises(BadFormatError):
            tx.encode(message)
    op = codec(OPERATOR)
    with pytest.raises(BadFormatError):
        op.encode(base)
    with pytest.raises(BadFormatError):
        op.encode(Command(t=1.0, command_id=1, kind=CommandKind.FORMATION_START, speed_mps=-1))
    with pytest.raises(BadFormatError):
        op.encode(Command(t=1.0, command_id=1, kind=CommandKind.LAND, target=4))
    # nothing was sent, so the sequence did not move
    assert codec(1).decode(tx.encode(base), now=10.0).seq == 1


def test_replayed_and_reordered_messages_are_refused() -> None:
    tx, rx = codec(0), codec(1)
    first, second = tx.encode(state(10.0)), tx.encode(state(10.04))
    assert rx.decode(second, now=20.0).seq == 2
    with pytest.raises(ReplayError):
        rx.decode(second, now=20.01)
    with pytest.raises(ReplayError):
        rx.decode(first, now=20.02)
    assert rx.rejections["replay"] == 2


def test_timestamp_window_uses_the_estimated_offset() -> None:
    tx, rx = codec(0, replay_window_s=0.5), codec(1, replay_window_s=0.5, resync_after_s=100.0)
    # the receiver's clock is 1000 s ahead of the sender's; the link takes 5 ms
    for k in range(10):
        rx.decode(tx.encode(state(10.0 + 0.04 * k)), now=1010.005 + 0.04 * k)
    assert rx.clock_offset(0) == pytest.approx(1000.005, abs=1e-9)
    held = tx.encode(state(10.4))
    with pytest.raises(StaleError):  # delivered 0.6 s late: a delayed replay
        rx.decode(held, now=1011.005)
    early = tx.encode(state(12.0))
    with pytest.raises(FutureError):  # claims a time 1.4 s in the receiver's future
        rx.decode(early, now=1010.605)
    ok = tx.encode(state(10.7))
    assert rx.decode(ok, now=1010.9).seq == 13  # 0.195 s late: within the window
    assert rx.rejections["stale"] == 1 and rx.rejections["future"] == 1


def test_restarted_sender_resynchronises_only_after_silence() -> None:
    rx = codec(1, resync_after_s=3.0)
    tx = codec(0)
    for k in range(5):
        rx.decode(tx.encode(state(100.0 + k)), now=500.0 + k)  # last accepted at 504
    restarted = codec(0)  # sequence starts again at 1, clock origin moved
    with pytest.raises(ReplayError):
        rx.decode(restarted.encode(state(1.0)), now=505.0)
    got = rx.decode(restarted.encode(state(3.0)), now=507.0)  # 3 s after the last acceptance
    assert got.seq == 2 and rx.new_session and rx.session_starts[0] == 2
    assert rx.clock_offset(0) == pytest.approx(504.0)
    assert rx.decode(restarted.encode(state(3.04)), now=507.04).seq == 3


def test_forget_starts_a_new_session() -> None:
    rx, tx = codec(1), codec(0)
    data = tx.encode(state())
    rx.decode(data, now=1.0)
    rx.forget(0)
    assert rx.clock_offset(0) is None
    assert rx.decode(data, now=1.0).seq == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=260))
def test_fuzz_random_bytes_only_raise_message_errors(data: bytes) -> None:
    rx = codec(0, 8)
    with pytest.raises(MessageError):
        rx.decode(data, now=0.0)


_VALID = codec(3, 8).encode(state(n_det=4, n=8, sender=3))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, len(_VALID) - 1), st.integers(1, 255), st.integers(0, 8))
def test_fuzz_any_corruption_is_rejected(pos: int, xor: int, cut: int) -> None:
    data = bytearray(_VALID)
    data[pos] ^= xor
    if cut:
        data = data[:-cut]
    rx = codec(0, 8)
    with pytest.raises(MessageError):
        rx.decode(bytes(data), now=10.0)
    assert sum(rx.rejections.values()) == 1 and rx.accepted == 0


def test_min_offset_estimator_tracks_the_window_minimum() -> None:
    est = MinOffsetEstimator(window_s=1.0)
    assert est.offset is None
    assert est.update(t_send=0.0, t_recv=5.020) == pytest.approx(5.020)
    assert est.update(0.1, 5.105) == pytest.approx(5.005)  # a faster delivery lowers it
    assert est.update(0.2, 5.230) == pytest.approx(5.005)  # a queued one does not raise it
    assert est.update(1.2, 6.212) == pytest.approx(5.012)  # 5.105 left the window
    assert est.update(2.5, 7.530) == pytest.approx(5.030)
    with pytest.raises(ValueError, match="non-finite"):
        est.update(math.nan, 1.0)
    est.reset()
    assert est.offset is None


def test_min_offset_estimator_follows_drift() -> None:
    rng = np.random.default_rng(3)
    est = MinOffsetEstimator(window_s=2.0)
    drift = 50e-6  # 50 ppm: the receiver gains 50 us per second
    for k in range(2500):  # 100 s at 25 Hz
        t_send = 0.04 * k
        latency = 0.002 + rng.exponential(0.01)
        est.update(t_send, t_send * (1 + drift) + 3.0 + latency)
    true_offset_now = 3.0 + drift * 0.04 * 2499
    assert est.offset == pytest.approx(true_offset_now + 0.002, abs=0.5e-3)


@settings(max_examples=100, deadline=None)
@given(st.binary(min_size=1, max_size=100), st.binary(max_size=300))
def test_prekeyed_hmac_equals_hmac_sha256(key: bytes, data: bytes) -> None:
    from swarmd.comms.codec import _Hmac

    assert _Hmac(key).tag(data) == hmac.digest(key, data, "sha256")[:TAG_LEN]


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 29), st.floats(0.0, 3.0, allow_nan=False)),
        min_size=1,
        max_size=60,
    )
)
def test_property_no_message_is_accepted_twice_or_out_of_order(
    deliveries: list[tuple[int, float]],
) -> None:
    """Any interleaving of duplicates, reordering and delays: accepted seqs strictly increase."""
    tx, rx = codec(0), codec(1, replay_window_s=1.0, resync_after_s=100.0)
    sent = [tx.encode(state(10.0 + 0.04 * k)) for k in range(30)]
    accepted: list[int] = []
    now = 500.0
    for index, delay in deliveries:
        now = max(now, 490.0 + 0.04 * index + delay)  # the receiver's clock only moves forward
        try:
            got = rx.decode(sent[index], now=now)
        except (ReplayError, StaleError, FutureError):
            continue
        assert got.seq is not None
        accepted.append(got.seq)
    assert accepted == sorted(set(accepted))
    assert rx.accepted == len(accepted)


def test_formation_start_carries_start_positions_and_ack_a_position() -> None:
    op, d2 = codec(OPERATOR), codec(2)
    starts = ((-1.5, -1.5, -1.0), (-1.5, 1.5, -1.0), (1.5, 1.5, -1.0), (1.5, -1.23, -1.0))
    cmd = Command(t=1.0, command_id=9, kind=CommandKind.FORMATION_START, speed_mps=2.0,
                  start_positions_ned=starts)  # fmt: skip
    data = op.encode(cmd)
    assert len(data) == COMMAND_LEN + 4 * START_LEN
    got = d2.decode(data, now=0.0)
    assert isinstance(got, Command)
    assert got.start_positions_ned == starts
    tampered = bytearray(data)
    tampered[COMMAND_LEN - TAG_LEN - 1] = 3  # claims 3 starts: length no longer matches
    with pytest.raises(BadFormatError, match="start count"):
        d2.decode(bytes(tampered), now=0.0)
    ack = Ack(t=2.0, command_id=9, kind=CommandKind.STATUS_REQUEST, accepted=True,
              pos_ned=(1.23, -0.5, -1.0))  # fmt: skip
    back = op.decode(d2.encode(ack), now=0.0)
    assert isinstance(back, Ack)
    assert back.pos_ned == (1.23, -0.5, -1.0)
    assert op.decode(d2.encode(Ack(3.0, 10, CommandKind.LAND, True)), now=0.0).pos_ned is None  # type: ignore[union-attr]


def test_formation_start_time_travels_relative_to_the_message_time() -> None:
    op, d2 = codec(OPERATOR), codec(2)
    starts = ((0.0, 0.0, -1.0),) * 4
    cmd = Command(t=100.0, command_id=5, kind=CommandKind.FORMATION_START, speed_mps=1.0,
                  start_positions_ned=starts, start_t=100.4321235)  # fmt: skip
    got = d2.decode(op.encode(cmd), now=0.0)
    assert isinstance(got, Command)
    assert got.start_t == pytest.approx(100.432124, abs=1e-9)  # 1 us on the wire
    assert got.t == 100.0
    land = d2.decode(op.encode(Command(t=101.0, command_id=6, kind=CommandKind.LAND)), now=1.0)
    assert isinstance(land, Command) and land.start_t is None  # only a formation start has one
    too_far = dataclasses.replace(cmd, start_t=100.0 + 2200.0)  # beyond the i32 microseconds
    with pytest.raises(BadFormatError, match="formation start"):
        op.encode(too_far)

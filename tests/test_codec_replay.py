"""SwarmCodec replay protection: ``(t_us, seq)`` ordering per sender and kind, restarted senders,
and session restoration after a replayed session start (see the ``codec`` module docstring)."""

from __future__ import annotations

import numpy as np
import pytest
from structlog.testing import capture_logs

from swarmd.comms import (
    OPERATOR,
    Ack,
    Command,
    CommandKind,
    FutureError,
    Reason,
    ReplayError,
    StaleError,
    StateMessage,
    SwarmCodec,
)
from swarmd.comms.link import SwarmLink
from swarmd.runtime.clock import VirtualClock

KEY = b"correct horse battery staple"


def codec(index: int, **kw: float) -> SwarmCodec:
    return SwarmCodec(key=KEY, swarm_id=7, self_index=index, n_drones=4, **kw)


def state(t: float, x: float = 0.0) -> StateMessage:
    return StateMessage(
        t=t, pos_ned=np.array([x, 0.0, -1.0]), vel_ned=np.zeros(3), yaw_rad=0.0, phase="formation"
    )


def land(t: float, command_id: int) -> Command:
    return Command(t=t, command_id=command_id, kind=CommandKind.LAND)


def ack(t: float, command_id: int = 1) -> Ack:
    return Ack(
        t=t, command_id=command_id, kind=CommandKind.LAND, accepted=True, reason=Reason.OK,
        phase="landing", battery_v=15.2, estimate_quality=1.0, link_quality=1.0,
    )  # fmt: skip


def test_rerun_operator_cli_is_accepted_at_once() -> None:
    """Finding A: a second CLI run (new codec, sequence from 1, same host clock) right after the
    first one is heard at once, not 3 s later; the first run's messages stay refused."""
    drone = codec(0, resync_after_s=3.0)
    run1 = codec(OPERATOR)
    t = 100.0
    recorded = []
    for _ in range(10):  # retries every 0.2 s, no ack: the run gives up
        data = run1.encode(land(t, 1))
        recorded.append(data)
        assert drone.decode(data, now=t + 0.002).command_id == 1  # type: ignore[union-attr]
        t += 0.2
    run2 = codec(OPERATOR)
    t += 0.1
    got = drone.decode(run2.encode(land(t, 2)), now=t + 0.002)
    assert isinstance(got, Command) and (got.command_id, got.seq) == (2, 1)
    assert not drone.new_session and drone.session_starts[OPERATOR] == 1  # same session
    assert drone.decode(run2.encode(land(t + 0.2, 2)), now=t + 0.202).seq == 2
    for data in recorded[-3:]:  # the first run's latest messages, still inside the window
        with pytest.raises(ReplayError):
            drone.decode(data, now=t + 0.3)
    assert drone.rejections["replay"] == 3


def test_restarted_drone_daemon_on_the_same_clock_is_accepted_at_once() -> None:
    rx = codec(1, resync_after_s=3.0)
    first = codec(0)
    for k in range(50):
        rx.decode(first.encode(state(20.0 + 0.04 * k)), now=20.005 + 0.04 * k)
    restarted = codec(0)  # sequence from 1 again, time stamps continue (time.monotonic)
    got = rx.decode(restarted.encode(state(22.5, x=1.0)), now=22.505)
    assert got.seq == 1 and not rx.new_session and rx.session_starts[0] == 1
    assert rx.clock_offset(0) == pytest.approx(0.005)


def test_equal_time_stamps_are_ordered_by_sequence() -> None:
    rx, tx = codec(1), codec(0)
    a, b = tx.encode(state(10.0)), tx.encode(state(10.0))  # one VIO sample broadcast twice
    assert rx.decode(a, now=10.01).seq == 1
    assert rx.decode(b, now=10.05).seq == 2
    for data in (a, b):
        with pytest.raises(ReplayError):
            rx.decode(data, now=10.06)
    # a restarted sender whose first stamp equals the newest accepted one is not newer
    with pytest.raises(ReplayError):
        rx.decode(codec(0).encode(state(10.0)), now=10.07)


def test_time_going_back_with_a_newer_sequence_is_refused() -> None:
    """Ordering is by time first: a higher sequence number does not make an older stamp new."""
    rx, tx = codec(1), codec(0)
    assert rx.decode(tx.encode(state(10.5)), now=10.51).seq == 1
    with pytest.raises(ReplayError):
        rx.decode(tx.encode(state(10.2)), now=10.52)  # within the window, seq 2, but older
    with pytest.raises(StaleError):  # a newer sequence number outside the window: stale
        rx.decode(tx.encode(state(7.0)), now=10.53)


def test_ack_overtaking_a_state_does_not_refuse_the_state() -> None:
    """Finding D: one codec stamps a drone's states (VIO time) and acks (answer time); the ack
    goes over the fast IP command channel and can arrive before an earlier state."""
    drone, peer = codec(0), codec(1)
    s1 = drone.encode(state(9.96))
    s2 = drone.encode(state(9.98))  # VIO sample 20 ms old when sent at 10.0
    a3 = drone.encode(ack(10.0))
    s4 = drone.encode(state(10.02))
    assert peer.decode(s1, now=10.0).seq == 1
    assert peer.decode(a3, now=10.003).seq == 3  # the ack overtook s2
    assert peer.decode(s2, now=10.01).seq == 2
    assert peer.decode(s4, now=10.05).seq == 4
    for data in (s1, s2, a3, s4):
        with pytest.raises(ReplayError):
            peer.decode(data, now=10.06)
    assert peer.rejections["replay"] == 4 and peer.accepted == 4


def test_replayed_state_after_jamming_is_undone_by_the_next_genuine_message() -> None:
    """Finding B (drone side): an old state replayed after 3 s of jamming starts a session; the
    drone's next genuine message restores its real session at once (it was locked out for
    ``resync_after_s`` before), and the rest of the recording is refused."""
    rx, tx = codec(0, resync_after_s=3.0), codec(1)
    old = [tx.encode(state(10.0 + 0.04 * k, x=5.0)) for k in range(3)]  # recorded
    for k in range(5):
        rx.decode(tx.encode(state(20.0 + 0.04 * k)), now=20.0 + 0.04 * k)
    assert rx.clock_offset(1) == pytest.approx(0.0)
    # drone 1 is jammed from 20.16 on; at 23.2 the attacker replays the recording
    assert rx.decode(old[0], now=23.2).seq == 1
    assert rx.new_session and rx.older_session_start and rx.older_session_starts[1] == 1
    assert rx.clock_offset(1) == pytest.approx(13.2)
    genuine = rx.decode(tx.encode(state(23.25)), now=23.25)
    assert genuine.seq == 9 and rx.restored_session and rx.session_restores[1] == 1
    assert rx.clock_offset(1) == pytest.approx(0.0)
    assert rx.session_starts[1] == 2
    with pytest.raises(ReplayError):
        rx.decode(old[1], now=23.28)  # the rest of the recording: older than the real session
    assert rx.decode(tx.encode(state(23.29)), now=23.29).seq == 10
    assert not rx.restored_session


def test_rebooted_sender_keeps_its_new_session_against_its_old_recordings() -> None:
    """A sender host that rebooted (clock restarted) starts a new session after the silence;
    messages of its previous boot -- even ones never delivered, newer than anything accepted
    from it -- cannot take the session back, since they map to before the new session."""
    rx = codec(1, resync_after_s=3.0, replay_window_s=5.0)
    tx = codec(0)
    for k in range(5):
        rx.decode(tx.encode(state(100.0 + k)), now=500.0 + k)  # last accepted at 504
    undelivered = tx.encode(state(104.5))  # recorded, jammed at the receiver
    rebooted = codec(0)
    got = rx.decode(rebooted.encode(state(3.0)), now=507.0)
    assert got.seq == 1 and rx.new_session and rx.older_session_start
    with pytest.raises(FutureError):  # 101 s ahead of the new session's clock, not restored
        rx.decode(undelivered, now=507.5)
    assert rx.session_restores[0] == 0 and rx.clock_offset(0) == pytest.approx(504.0)
    assert rx.decode(rebooted.encode(state(3.6)), now=507.6).seq == 2


def test_genuine_restart_on_the_same_clock_after_silence_is_not_older() -> None:
    rx = codec(1, resync_after_s=3.0)
    rx.decode(codec(0).encode(state(100.0)), now=100.0)
    rx.decode(codec(0).encode(state(110.0)), now=110.0)  # new daemon after 10 s
    assert rx.new_session and not rx.older_session_start and rx.older_session_starts[0] == 0


def test_quiet_operator_replay_is_a_flagged_session_start() -> None:
    """The documented residual risk: after 3 s of operator silence a recorded command starts a
    session (it cannot be told from a rebooted ground station); it is flagged and logged."""
    clock = VirtualClock(start=3700.0)
    op, drone = codec(OPERATOR), codec(0)

    class Nowhere:
        async def send(self, data: bytes) -> None:
            return None

        async def receive(self) -> tuple[bytes, float]:
            raise NotImplementedError

        async def close(self) -> None:
            return None

    link = SwarmLink(drone, Nowhere(), clock)
    recorded = op.encode(Command(t=100.0, command_id=7, kind=CommandKind.TAKEOFF))
    assert link.handle(recorded, 100.01) is not None
    later = op.encode(Command(t=101.0, command_id=8, kind=CommandKind.HOLD))
    assert link.handle(later, 101.01) is not None
    with capture_logs() as logs:
        replayed = link.handle(recorded, 3700.0)
    assert isinstance(replayed, Command) and replayed.command_id == 7
    assert drone.older_session_start and drone.older_session_starts[OPERATOR] == 1
    started = [e for e in logs if e["event"] == "swarm peer session started"]
    assert len(started) == 1 and started[0]["log_level"] == "warning"
    assert started[0]["older_than_last_session"] is True
    # the operator's next genuine command (same clock) restores its session, logged
    with capture_logs() as logs:
        genuine = link.handle(op.encode(land(3700.4, 9)), 3700.41)
    assert isinstance(genuine, Command) and genuine.command_id == 9 and drone.restored_session
    assert drone.clock_offset(OPERATOR) == pytest.approx(0.01)
    assert [e["log_level"] for e in logs if e["event"].startswith("swarm peer session restored")]


def test_a_message_accepted_in_a_new_session_is_not_accepted_again_via_the_old_one() -> None:
    """A genuine session restart on the same clock (the operator was quiet for 3 s) keeps the
    session before as ``previous``; a replay of a message the new session accepted must not
    bring the old session back and be accepted a second time."""
    drone = codec(0, resync_after_s=3.0)
    op = codec(OPERATOR)
    drone.decode(op.encode(land(100.0, 1)), now=100.01)
    drone.decode(op.encode(land(110.0, 2)), now=110.01)  # after 10 s of quiet: new session
    assert drone.new_session and drone.session_starts[OPERATOR] == 2
    m = op.encode(land(111.0, 3))
    assert drone.decode(m, now=111.01).seq == 3
    with pytest.raises(ReplayError):
        drone.decode(m, now=111.5)
    assert drone.session_restores[OPERATOR] == 0

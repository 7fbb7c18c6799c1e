"""Swarm-message attacks against a daemon's SwarmLink over real loopback UDP.

Each attack is sent as a raw datagram from its own socket to drone 0's port, the way a radio
neighbour (or anything on the network) would. For every one: it is refused, counted under its
:class:`MessageError` kind in the link's stats, logged, and it never reaches the daemon (no peer
report, no command); genuine traffic between the attacks is still accepted.
"""

from __future__ import annotations

import asyncio
import hmac
import socket
import struct
from collections import Counter
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from structlog.testing import capture_logs

from swarmd.comms import OPERATOR, Command, CommandKind, StateMessage, SwarmCodec
from swarmd.comms.codec import TAG_LEN, VERSION, derive_sender_key
from swarmd.comms.link import SwarmLink
from swarmd.comms.udp import UdpTransport
from swarmd.runtime.clock import MonotonicClock
from swarmd.runtime.datums import PeerReport

KEY = b"the real swarm key, 32 bytes ok!"
WRONG = b"an attacker's guess at the key!!"
SWARM_ID = 7
N = 4


def state(t: float, sender: int = 1) -> StateMessage:
    return StateMessage(
        t=t,
        pos_ned=np.array([1.0, -1.0, -1.5]),
        vel_ned=np.zeros(3),
        yaw_rad=0.5,
        detections={0: np.array([-1.0, 1.0, 0.0])} if sender != 0 else {},
        phase="formation",
        plan_version=3,
    )


@dataclass
class Daemon:
    """Drone 0's link on a real UDP socket, and what reached the daemon through it."""

    link: SwarmLink
    clock: MonotonicClock
    address: tuple[str, int]
    peers: list[PeerReport] = field(default_factory=list)
    commands: list[Command] = field(default_factory=list)
    sock: socket.socket = field(
        default_factory=lambda: socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    )

    def seen(self) -> int:
        c = self.link.codec
        return c.accepted + sum(c.rejections.values())

    async def deliver(self, data: bytes) -> Counter[str]:
        """Send ``data`` to the daemon and wait until it was judged; the rejections it caused."""
        before, rejected = self.seen(), Counter(self.link.codec.rejections)
        self.sock.sendto(data, self.address)
        for _ in range(400):
            if self.seen() > before:
                break
            await asyncio.sleep(0.005)
        assert self.seen() == before + 1, "the datagram was not processed"
        return Counter(self.link.codec.rejections) - rejected


@pytest.fixture
async def daemon() -> AsyncIterator[Daemon]:
    clock = MonotonicClock()
    transport = await UdpTransport.open(clock=clock, mode="unicast", port=0, interface="127.0.0.1")
    codec = SwarmCodec(key=KEY, swarm_id=SWARM_ID, self_index=0, n_drones=N)
    d = Daemon(
        SwarmLink(codec, transport, clock, log_interval_s=60.0), clock, transport.local_address
    )
    d.link._on_peer = d.peers.append
    d.link._on_command = d.commands.append
    task = asyncio.create_task(d.link.run())
    yield d
    d.sock.close()
    await transport.close()
    await asyncio.wait_for(task, 1.0)


def padded(data: bytes, size: int) -> bytes:
    return data + bytes(size - len(data))


def signed(sender: int, body: bytes, key: bytes = KEY) -> bytes:
    """``body`` with a valid tag of ``sender`` under ``key`` (what a key holder could send)."""
    return body + hmac.digest(derive_sender_key(key, SWARM_ID, sender), body, "sha256")[:TAG_LEN]


async def test_every_attack_is_refused_counted_logged_and_never_delivered(daemon: Daemon) -> None:
    now = daemon.clock.now
    drone1 = SwarmCodec(key=KEY, swarm_id=SWARM_ID, self_index=1, n_drones=N)
    forger = SwarmCodec(key=WRONG, swarm_id=SWARM_ID, self_index=1, n_drones=N)
    outsider = SwarmCodec(key=KEY, swarm_id=SWARM_ID, self_index=9, n_drones=16)
    foreign = SwarmCodec(key=KEY, swarm_id=SWARM_ID + 1, self_index=1, n_drones=N)

    assert await daemon.deliver(drone1.encode(state(now()))) == {}  # genuine: the session starts
    assert [p.peer for p in daemon.peers] == [1]
    held = drone1.encode(state(now()))  # recorded by an eavesdropper, for later
    assert await daemon.deliver(held) == {}
    older, newer = drone1.encode(state(now())), drone1.encode(state(now() + 0.01))

    def impersonation() -> bytes:
        data = bytearray(drone1.encode(state(now())))
        data[4] = 2  # claims to be drone 2, tag made with drone 1's key
        return bytes(data)

    attacks: list[tuple[str, Callable[[], bytes], str]] = [
        ("forged with a wrong key", lambda: forger.encode(state(now())), "tag"),
        ("impersonating another drone", impersonation, "tag"),
        ("truncated (tag cut)", lambda: drone1.encode(state(now()))[:-5], "format"),
        ("truncated (header only)", lambda: drone1.encode(state(now()))[:20], "format"),
        ("replayed", lambda: held, "replay"),
        ("reordered: the older after the newer", lambda: older, "replay"),
        ("unknown sender (index 9 of 4)", lambda: outsider.encode(state(now(), 9)), "sender"),
        ("known sender, 10 s in the future", lambda: drone1.encode(state(now() + 10.0)), "future"),
        ("known sender, 10 s old", lambda: drone1.encode(state(now() - 10.0)), "stale"),
        ("oversized (300 B)", lambda: padded(drone1.encode(state(now())), 300), "oversized"),
        ("another swarm id", lambda: foreign.encode(state(now())), "swarm"),
        ("unknown format version", lambda: b"\x09" + drone1.encode(state(now()))[1:], "version"),
    ]
    assert await daemon.deliver(newer) == {}
    last_seq = daemon.link.peers[1].seq
    with capture_logs() as logs:
        for name, build, kind in attacks:
            assert await daemon.deliver(build()) == {kind: 1}, name
            assert daemon.link.peers[1].seq == last_seq, name  # nothing reached the daemon
        # genuine traffic still flows after the attacks
        assert await daemon.deliver(drone1.encode(state(now()))) == {}
    assert daemon.link.peers[1].seq > last_seq
    assert [p.peer for p in daemon.peers] == [1] * 4 and daemon.commands == []
    stats = daemon.link.stats(now())
    expected = Counter(kind for _, _, kind in attacks)
    assert stats.rejected == dict(expected)
    assert stats.accepted == 4 and stats.peers_alive == (1,)
    refused = [e for e in logs if e["event"] == "swarm message refused"]
    assert {e["kind"] for e in refused} == set(expected)  # each kind logged (rate-limited)
    assert all(e["log_level"] == "warning" for e in refused)


async def test_operator_commands_need_the_swarm_key(daemon: Daemon) -> None:
    """A command signed with a wrong key never reaches ``on_command``; it is counted and logged."""
    clock = daemon.clock
    async with operator_link(WRONG, daemon) as impostor:
        with capture_logs() as logs:
            assert await impostor.send(Command(t=clock.now(), command_id=1, kind=CommandKind.LAND))
            await until(lambda: daemon.seen() == 1)
    assert daemon.commands == []
    assert daemon.link.codec.rejections == {"tag": 1}
    (event,) = [e for e in logs if e["event"] == "swarm message refused"]
    assert event["kind"] == "tag" and "sender 255" in event["error"]

    async with operator_link(KEY, daemon) as operator:  # the real operator: delivered
        cmd = Command(t=clock.now(), command_id=2, kind=CommandKind.HOLD)
        assert await operator.send(cmd)
        await until(lambda: len(daemon.commands) == 1)
        sent = operator.codec.encode(Command(t=clock.now(), command_id=3, kind=CommandKind.LAND))
    got = daemon.commands[0]
    assert (got.command_id, got.kind, got.sender) == (2, CommandKind.HOLD, OPERATOR)
    # a recorded genuine command replayed twice is executed once
    assert await daemon.deliver(sent) == {}
    assert await daemon.deliver(sent) == {"replay": 1}
    assert [c.command_id for c in daemon.commands] == [2, 3]
    # a drone holding the swarm key cannot command its neighbours
    header = struct.pack("<BBHBIq", VERSION, 2, SWARM_ID, 2, 1, round(clock.now() * 1e6))
    body = struct.pack("<IBBfiB", 9, 0xFF, int(CommandKind.LAND), 0.0, 0, 0)
    assert await daemon.deliver(signed(2, header + body)) == {"sender": 1}
    assert [c.command_id for c in daemon.commands] == [2, 3]


class operator_link:  # noqa: N801 -- used as ``async with operator_link(...)``
    """An operator SwarmLink on its own UDP socket, sending to the daemon."""

    def __init__(self, key: bytes, daemon: Daemon) -> None:
        self.key, self.daemon = key, daemon

    async def __aenter__(self) -> SwarmLink:
        host, port = self.daemon.address
        self.transport = await UdpTransport.open(
            clock=self.daemon.clock, mode="unicast", port=0, peers=[f"{host}:{port}"]
        )
        codec = SwarmCodec(key=self.key, swarm_id=SWARM_ID, self_index=OPERATOR, n_drones=N)
        return SwarmLink(codec, self.transport, self.daemon.clock)

    async def __aexit__(self, *exc: object) -> None:
        await self.transport.close()


async def until(predicate: Callable[[], bool], timeout_s: float = 2.0) -> None:
    async def poll() -> None:
        while not predicate():  # noqa: ASYNC110 -- polling another task's state, test only
            await asyncio.sleep(0.005)

    await asyncio.wait_for(poll(), timeout_s)

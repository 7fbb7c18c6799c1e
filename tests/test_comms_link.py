"""SwarmLink over real UDP sockets on loopback (multicast and unicast fan-out), real clock."""

from __future__ import annotations

import asyncio
import contextlib
import random
import socket
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Any

import numpy as np
import pytest

from swarmd.comms import OPERATOR, Ack, Command, CommandKind, Reason, StateMessage, SwarmCodec
from swarmd.comms.codec import STATE_FIXED_LEN, VERSION
from swarmd.comms.link import SwarmLink
from swarmd.comms.transport import ReceiveQueue, TransportClosedError
from swarmd.comms.udp import UdpTransport
from swarmd.config.schema import CommsConfig  # via the schema: importing the section first cycles
from swarmd.runtime.clock import MonotonicClock

KEY = b"0123456789abcdef-swarm"
N = 3


class ShiftedClock(MonotonicClock):
    """A drone whose clock origin differs from ours by ``shift_s``."""

    def __init__(self, shift_s: float) -> None:
        self.shift_s = shift_s

    def now(self) -> float:
        return super().now() + self.shift_s


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def until(predicate: Callable[[], bool], timeout_s: float = 2.0) -> None:
    async def poll() -> None:
        while not predicate():  # noqa: ASYNC110 -- polling another task's state, test only
            await asyncio.sleep(0.005)

    await asyncio.wait_for(poll(), timeout_s)


def make_link(index: int, transport: UdpTransport, clock: MonotonicClock) -> SwarmLink:
    codec = SwarmCodec(key=KEY, swarm_id=3, self_index=index, n_drones=N)
    return SwarmLink(codec, transport, clock, source=f"link{index}", peer_timeout_s=1.0)


@pytest.fixture
async def multicast_links() -> AsyncIterator[list[SwarmLink]]:
    port = free_port()
    group = f"239.255.{random.randint(1, 254)}.{random.randint(1, 254)}"
    clocks = [MonotonicClock(), ShiftedClock(100.0), MonotonicClock()]
    indices = [0, 1, OPERATOR]
    links = []
    for index, clock in zip(indices, clocks, strict=True):
        transport = await UdpTransport.open(
            clock=clock, mode="multicast", port=port, group=group, interface="127.0.0.1", ttl=0
        )
        links.append(make_link(index, transport, clock))
    tasks = [asyncio.create_task(link.run()) for link in links]
    yield links
    for link in links:
        await link.transport.close()
    await asyncio.wait_for(asyncio.gather(*tasks), 1.0)


async def test_state_command_and_ack_over_loopback_multicast(
    multicast_links: list[SwarmLink],
) -> None:
    d0, d1, op = multicast_links
    # drone 1's clock is 100 s ahead of ours: its report must land on our time line
    t_sent = d1.clock.now()
    msg = StateMessage(
        t=t_sent,
        pos_ned=np.array([1.0, 2.0, -1.5]),
        vel_ned=np.array([0.5, 0.0, 0.0]),
        yaw_rad=0.25,
        detections={0: np.array([-1.0, -2.0, 0.0])},
        phase="hold",
        plan_version=5,
    )
    assert await d1.send(msg)
    await until(lambda: 1 in d0.peers)
    report = d0.peers[1]
    assert report.peer == 1 and report.seq == 1 and report.source == "link0"
    np.testing.assert_allclose(report.pos_ned, [1.0, 2.0, -1.5], atol=1e-6)
    np.testing.assert_allclose(report.detections[0], [-1.0, -2.0, 0.0], atol=1e-3)
    assert report.phase == "hold" and report.plan_version == 5
    # on d0's clock: not before the true send time, not after the reception (the link latency)
    assert t_sent - 100.0 - 1e-6 <= report.t <= d0.clock.now()
    assert d0.alive_peers(d0.clock.now()) == (1,)
    assert d0.link_quality(d0.clock.now()) == pytest.approx(0.5)
    assert d1.codec.rejections["own"] == 1  # its own echo, dropped quietly
    await until(lambda: 1 in op.peers)  # the operator sees drone states too

    cmd = Command(t=op.clock.now(), command_id=9, kind=CommandKind.TAKEOFF, target=1)
    assert await op.send(cmd)
    got = await asyncio.wait_for(d1.commands.get(), 2.0)
    assert (got.command_id, got.kind, got.sender) == (9, CommandKind.TAKEOFF, OPERATOR)
    await asyncio.sleep(0.05)
    assert d0.commands.empty()  # addressed to drone 1 only

    ack = Ack(
        t=d1.clock.now(),
        command_id=9,
        kind=CommandKind.TAKEOFF,
        accepted=False,
        reason=Reason.BAD_PHASE,
        phase="hold",
        link_quality=d1.link_quality(d1.clock.now()),
    )
    assert await d1.send(ack)
    back = await asyncio.wait_for(op.acks.get(), 2.0)
    assert (back.sender, back.command_id, back.reason) == (1, 9, Reason.BAD_PHASE)

    # a forged datagram on the medium: counted, nothing delivered
    forged = bytes([VERSION, 1, 3, 0]) + bytes(STATE_FIXED_LEN - 4)  # a state from drone 0
    await d0.transport.send(forged)
    await until(lambda: d1.codec.rejections["tag"] == 1)
    stats = d1.stats(d1.clock.now())
    assert stats.rejected["tag"] == 1 and stats.sent == 2 and stats.accepted >= 1


async def test_unicast_fanout_and_periodic_broadcast() -> None:
    clock = MonotonicClock()
    ports = [free_port(), free_port()]
    transports = [
        await UdpTransport.open(
            clock=clock,
            mode="unicast",
            port=ports[i],
            interface="127.0.0.1",
            peers=[f"127.0.0.1:{ports[1 - i]}"],
        )
        for i in range(2)
    ]
    links = [make_link(i, transports[i], clock) for i in range(2)]
    received: list[tuple[int, float]] = []
    links[1]._on_peer = lambda report: received.append((report.seq, report.t))
    rx = asyncio.create_task(links[1].run())

    def build(tick: float) -> StateMessage:
        return StateMessage(t=tick, pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=0.0)

    tx = asyncio.create_task(links[0].broadcast(0.02, build))
    await until(lambda: len(received) >= 5)
    tx.cancel()
    for t in transports:
        await t.close()
    await asyncio.wait_for(rx, 1.0)
    seqs = [seq for seq, _ in received]
    assert seqs == list(range(1, len(seqs) + 1))  # one report per tick, in order, none lost
    assert all(t <= clock.now() for _, t in received)  # mapped onto our clock: not in the future
    assert links[1].codec.rejections == {}
    assert transports[0].local_address == ("127.0.0.1", ports[0])


async def test_receive_queue_drops_oldest_and_wakes_on_close() -> None:
    q = ReceiveQueue(maxlen=2)
    for k in range(3):
        q.put(bytes([k]), float(k))
    assert q.dropped == 1 and len(q) == 2
    assert await q.get() == (b"\x01", 1.0)
    assert await q.get() == (b"\x02", 2.0)
    waiter = asyncio.create_task(q.get())
    await asyncio.sleep(0)
    q.close()
    with pytest.raises(TransportClosedError):
        await waiter


def test_config_validates_udp_peers() -> None:
    assert CommsConfig(udp_mode="unicast", udp_peers=["127.0.0.1:47101"]).udp_peers
    with pytest.raises(ValueError, match="host:port"):
        CommsConfig(udp_peers=["127.0.0.1"])
    with pytest.raises(ValueError, match="does not appear to be an IPv4 or IPv6"):
        CommsConfig(udp_peers=["drone1:47101"])


def _circle4(**comms: object) -> object:
    import tomllib
    from pathlib import Path

    from swarmd.config import parse_config

    data = tomllib.loads((Path(__file__).parent.parent / "configs/circle4.toml").read_text())
    data["comms"] = comms
    return parse_config(data)


async def test_open_link_from_config_unicast_on_one_host() -> None:
    from swarmd.comms.factory import open_link, unicast_port

    base = free_port()
    cfg: Any = _circle4(transport="udp", udp_mode="unicast", udp_port=base, max_payload_bytes=200)
    clock = MonotonicClock()
    try:
        links = [await open_link(cfg, i, clock, key=KEY) for i in (0, 3, OPERATOR)]
    except OSError as exc:  # a neighbouring port of the free one is taken: not this code's fault
        pytest.skip(f"ports {base}..{base + 4} not all free: {exc}")
    d0, d3, op = links
    assert unicast_port(cfg, OPERATOR) == base + 4
    assert d0.codec.max_payload == 200 and d0.codec.n_drones == 4 and d0.codec.swarm_id == 1
    tasks = [asyncio.create_task(link.run()) for link in links]
    try:
        msg = StateMessage(t=clock.now(), pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=0.0)
        assert await d3.send(msg)
        await until(lambda: 3 in d0.peers and 3 in op.peers)
        assert d0.peers[3].source == "comms.udp"
    finally:
        for link in links:
            await link.transport.close()
        await asyncio.wait_for(asyncio.gather(*tasks), 1.0)


async def test_open_link_uwb_needs_the_driver() -> None:
    from swarmd.comms.factory import make_codec, open_link

    cfg: Any = _circle4(transport="uwb", max_payload_bytes=240)
    with pytest.raises(ValueError, match="LinkTrack driver"):
        await open_link(cfg, 0, MonotonicClock(), key=KEY)
    assert make_codec(cfg, 0, KEY).max_payload == 224  # capped at uwb.max_tx_bytes


async def test_loopback_broadcast() -> None:
    clock = MonotonicClock()
    port = free_port()
    transports = [
        await UdpTransport.open(clock=clock, mode="broadcast", port=port, group="127.255.255.255")
        for _ in range(2)
    ]
    links = [make_link(i, transports[i], clock) for i in range(2)]
    tasks = [asyncio.create_task(link.run()) for link in links]
    try:
        msg = StateMessage(t=clock.now(), pos_ned=np.ones(3), vel_ned=np.zeros(3), yaw_rad=0.0)
        assert await links[0].send(msg)
        await until(lambda: 0 in links[1].peers)
        np.testing.assert_allclose(links[1].peers[0].pos_ned, np.ones(3), atol=1e-6)
        assert transports[0].local_address == ("127.255.255.255", port)
    finally:
        for t in transports:
            await t.close()
        await asyncio.wait_for(asyncio.gather(*tasks), 1.0)


class RecordingTransport:
    """A Transport that keeps what is sent (SwarmLink.handle is fed directly)."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    async def send(self, data: bytes) -> None:
        self.sent.append(data)

    async def receive(self) -> tuple[bytes, float]:
        raise TransportClosedError("nothing to receive")

    async def close(self) -> None:
        return None


async def test_peer_time_is_mapped_with_offset_and_min_latency() -> None:
    from swarmd.runtime.clock import VirtualClock

    clock = VirtualClock(start=1000.0)
    tx = SwarmCodec(key=KEY, swarm_id=3, self_index=1, n_drones=N)
    rx = SwarmCodec(key=KEY, swarm_id=3, self_index=0, n_drones=N)
    link = SwarmLink(rx, RecordingTransport(), clock, min_latency_s=0.003, queue_size=1)
    # the sender's clock reads 50 s less than ours; one-way latencies 8, 3, 5 ms
    reports = []
    for k, latency in enumerate((0.008, 0.003, 0.005)):
        t_send = 950.0 + 0.04 * k
        data = tx.encode(
            StateMessage(t=t_send, pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=0.0)
        )
        assert link.handle(data, t_send + 50.0 + latency) is not None
        reports.append(link.peers[1].t - (t_send + 50.0))
    # biased late by (smallest latency seen so far - min_latency_s); exact once 3 ms was seen
    assert reports == pytest.approx([0.005, 0.0, 0.0], abs=1e-9)
    assert link.stats(clock.now()).clock_offset_s[1] == pytest.approx(50.003)

    op = SwarmCodec(key=KEY, swarm_id=3, self_index=OPERATOR, n_drones=N)
    for cid, target in ((1, 0), (2, 2), (3, 0)):
        cmd = Command(t=5.0 + cid, command_id=cid, kind=CommandKind.HOLD, target=target)
        link.handle(op.encode(cmd), 1001.0 + cid)
    assert link.commands.qsize() == 1 and link.commands.get_nowait().command_id == 1
    assert link.dropped["command"] == 1  # command 3 found the queue (size 1) full
    assert link.handle(b"garbage", 1002.0) is None and rx.rejections["format"] == 1


async def _multicast_links(indices: tuple[int, ...], clock: MonotonicClock) -> list[SwarmLink]:
    """One link per index on a fresh loopback multicast group and port."""
    port = free_port()
    group = f"239.255.{random.randint(1, 254)}.{random.randint(1, 254)}"
    links = []
    for index in indices:
        transport = await UdpTransport.open(
            clock=clock, mode="multicast", port=port, group=group, ttl=0
        )
        links.append(make_link(index, transport, clock))
    return links


def _acking_drone(
    link: SwarmLink, clock: MonotonicClock, on_command: Callable[[Command], None], *, miss: int = 0
) -> Coroutine[Any, Any, None]:
    """A drone that misses the first ``miss`` copies (lossy radio), then hands every command it
    hears to ``on_command`` and acks it."""

    async def serve() -> None:
        missed = 0
        while True:
            cmd = await link.commands.get()
            if missed < miss:
                missed += 1
                continue
            on_command(cmd)
            await link.send(
                Ack(t=clock.now(), command_id=cmd.command_id, kind=cmd.kind, accepted=True)
            )

    return serve()


@contextlib.asynccontextmanager
async def _running(
    links: list[SwarmLink], drones: list[Coroutine[Any, Any, None]]
) -> AsyncIterator[None]:
    """Every link's receive loop and every drone coroutine, stopped and closed on exit."""
    tasks = [asyncio.create_task(link.run()) for link in links]
    tasks += [asyncio.create_task(d) for d in drones]
    try:
        yield
    finally:
        for t in tasks[len(links) :]:
            t.cancel()
        for link in links:
            await link.transport.close()
        await asyncio.wait_for(asyncio.gather(*tasks, return_exceptions=True), 1.0)


async def test_operator_retries_until_every_drone_acks() -> None:
    from swarmd.comms.operator import CommandDeduplicator, command_and_collect

    clock = MonotonicClock()
    links = await _multicast_links((0, 1, 2, OPERATOR), clock)
    *drones, op = links
    executed: list[tuple[int, int]] = []

    def executor(i: int) -> Callable[[Command], None]:
        dedup = CommandDeduplicator()

        def execute(cmd: Command) -> None:
            if dedup.is_new(cmd):
                executed.append((i, cmd.command_id))

        return execute

    servers = [_acking_drone(drones[i], clock, executor(i), miss=i // 2) for i in range(3)]
    async with _running(links, servers):  # drone 2 misses the first copy
        acks = await command_and_collect(
            op, CommandKind.LAND, command_id=41, timeout_s=2.0, retry_s=0.05
        )
        assert sorted(acks) == [0, 1, 2] and all(a.accepted for a in acks.values())
        assert sorted(executed) == [(0, 41), (1, 41), (2, 41)]  # once each despite re-sends
        only_1 = await command_and_collect(
            op, CommandKind.HOLD, command_id=42, target=1, timeout_s=0.3, retry_s=0.1
        )
        assert list(only_1) == [1]  # addressed to drone 1 alone


async def test_formation_start_time_is_the_same_on_every_drone_whichever_copy_it_heard() -> None:
    from swarmd.comms.operator import FORMATION_START_LEAD_S, command_and_collect

    clock = MonotonicClock()
    links = await _multicast_links((0, 2, OPERATOR), clock)
    *drones, op = links
    heard: dict[int, tuple[float, float]] = {}  # drone -> (reception time, start_t)

    def record(k: int) -> Callable[[Command], None]:
        def on(cmd: Command) -> None:
            assert cmd.start_t is not None
            heard.setdefault(k, (clock.now(), cmd.start_t))

        return on

    # drones[1] (drone 2) misses the first copy: it acts on a re-send
    servers = [_acking_drone(drones[k], clock, record(k), miss=k) for k in range(2)]
    async with _running(links, servers):
        await asyncio.sleep(0.1)  # states first: the drones know no operator clock yet anyway
        sent = clock.now()
        acks = await command_and_collect(
            op, CommandKind.FORMATION_START, command_id=77, speed_mps=1.0,
            start_positions_ned=((0.0, 0.0, -1.0),) * N, timeout_s=2.0, retry_s=0.1,
        )  # fmt: skip
        assert sorted(acks) == [0, 2]
        (t_first, start_a), (t_resend, start_b) = heard[0], heard[1]
        assert t_resend - t_first >= 0.09  # drone 2 acted on a copy sent a retry later ...
        assert abs(start_a - start_b) < 0.005  # ... and starts the reference with drone 0
        assert start_a == pytest.approx(sent + FORMATION_START_LEAD_S, abs=0.02)


def test_state_from_vio_and_detections() -> None:
    from swarmd.runtime.datums import Detection, VioSample, VioStatus

    rx = SwarmCodec(key=KEY, swarm_id=3, self_index=1, n_drones=N)
    link = SwarmLink(
        SwarmCodec(key=KEY, swarm_id=3, self_index=0, n_drones=N),
        RecordingTransport(),
        MonotonicClock(),
    )
    vio = VioSample(
        t=3.0,
        source="vio",
        pos_ned=np.array([1.0, 2.0, -1.0]),
        vel_ned=np.array([0.5, 0.0, 0.0]),
        yaw_rad=0.2,
        status=VioStatus.RESET,
        reset_count=17,
    )
    dets = [
        Detection(t=3.0, source="cam", peer=1, rel_pos_ned=np.array([1.0, 0.5, 0.0]), sigma_m=0.05),
        Detection(t=3.0, source="cam", peer=2, rel_pos_ned=np.array([40.0, 0.0, 0.0]), sigma_m=1),
        Detection(t=3.0, source="cam", peer=0, rel_pos_ned=np.zeros(3), sigma_m=0.05),  # self
    ]
    msg = link.state_from(vio, dets, phase="formation", plan_version=4)
    assert list(msg.detections) == [1] and link.dropped["detection"] == 2
    assert msg.vio_ok is False and msg.t == 3.0
    got = rx.decode(link.codec.encode(msg), now=3.0)
    assert isinstance(got, StateMessage)
    assert got.vio_reset_count == 17 % 16 and got.vio_ok is False
    np.testing.assert_allclose(got.detections[1], [1.0, 0.5, 0.0], atol=1e-3)


def test_callbacks_replace_queues_and_their_failures_are_contained() -> None:
    from swarmd.runtime.clock import VirtualClock

    clock = VirtualClock()
    d1 = SwarmCodec(key=KEY, swarm_id=3, self_index=1, n_drones=N)
    op = SwarmCodec(key=KEY, swarm_id=3, self_index=OPERATOR, n_drones=N)
    seen: list[int] = []

    def broken(report: object) -> None:
        raise RuntimeError("consumer bug")

    link = SwarmLink(
        SwarmCodec(key=KEY, swarm_id=3, self_index=0, n_drones=N),
        RecordingTransport(),
        clock,
        on_peer=broken,
        on_command=lambda c: seen.append(c.command_id),
    )
    state_msg = StateMessage(t=0.0, pos_ned=np.zeros(3), vel_ned=np.zeros(3), yaw_rad=0.0)
    assert link.handle(d1.encode(state_msg), 0.0) is not None
    assert link.callback_errors == 1 and 1 in link.peers  # stored even though the callback failed
    link.handle(op.encode(Command(t=0.0, command_id=5, kind=CommandKind.LAND)), 0.0)
    assert seen == [5] and link.commands.empty()  # callback instead of the queue
    ack = Ack(t=0.1, command_id=5, kind=CommandKind.LAND, accepted=True)
    assert link.handle(d1.encode(ack), 0.1) is not None
    assert link.acks.empty()  # a drone ignores the acks meant for the operator

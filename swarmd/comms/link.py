"""``SwarmLink``: the daemon's swarm-link service over any :class:`Transport`.

It signs and sends our messages, and for every received one: decodes and verifies it with the
:class:`SwarmCodec` (rejections are counted per kind and logged at most once per
``log_interval_s`` per kind), then

* a neighbour's ``StateMessage`` becomes a :class:`~swarmd.runtime.datums.PeerReport` whose ``t`` is
  the sender's time stamp mapped onto our clock: ``t = t_send + offset_hat - min_latency_s``
  (``offset_hat``: the codec's sliding-minimum estimate of ``t_recv - t_send``, see
  :mod:`swarmd.comms.clock_offset`). Positions stay in the sender's own local NED frame.
* an operator ``Command`` addressed to us (or to all) goes to ``on_command`` if given, else to the
  :attr:`commands` queue, its formation ``start_t`` mapped onto our clock the same way;
* on the operator's link, a drone's ``Ack`` goes to ``on_ack`` if given, else to :attr:`acks`
  (drones ignore each other's acks).

A callback that raises is logged and counted (``callback_errors``); the link keeps running.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.comms.codec import MAX_DETECTION_M, SwarmCodec
from swarmd.comms.errors import MessageError, OwnMessageError
from swarmd.comms.messages import ALL_DRONES, OPERATOR, Ack, Command, Message, StateMessage
from swarmd.comms.transport import Transport, TransportClosedError
from swarmd.runtime.clock import Clock, ticks
from swarmd.runtime.datums import Detection, PeerReport, VioSample, VioStatus

log = structlog.get_logger(__name__)

_M = TypeVar("_M", Command, Ack)


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Link health at one instant."""

    t: float
    sent: int
    send_errors: int
    accepted: int
    rejected: Mapping[str, int]  # per MessageError kind ("tag", "replay", ...); "own" = echoes
    peers_alive: tuple[int, ...]
    peer_age_s: Mapping[int, float]  # since the last accepted state message, per heard peer
    clock_offset_s: Mapping[int, float]
    link_quality: float  # share of the other drones heard within peer_timeout_s


class SwarmLink:
    """Authenticated swarm messaging over one transport (see the module docstring)."""

    def __init__(
        self,
        codec: SwarmCodec,
        transport: Transport,
        clock: Clock,
        *,
        source: str = "comms",
        min_latency_s: float = 0.0,
        peer_timeout_s: float = 1.0,
        on_peer: Callable[[PeerReport], None] | None = None,
        on_command: Callable[[Command], None] | None = None,
        on_ack: Callable[[Ack], None] | None = None,
        queue_size: int = 64,
        log_interval_s: float = 5.0,
    ) -> None:
        self.codec = codec
        self.transport = transport
        self.clock = clock
        self.source = source
        self.min_latency_s = min_latency_s
        self.peer_timeout_s = peer_timeout_s
        self._on_peer = on_peer
        self._on_command = on_command
        self._on_ack = on_ack
        self._log_interval_s = log_interval_s
        self._last_log: dict[str, float] = {}
        self.peers: dict[int, PeerReport] = {}
        self._heard: dict[int, float] = {}
        self.commands: asyncio.Queue[Command] = asyncio.Queue(queue_size)
        self.acks: asyncio.Queue[Ack] = asyncio.Queue(queue_size)
        self.sent = 0
        self.send_errors = 0
        self.dropped: Counter[str] = Counter()  # queue overflows, per kind
        self.callback_errors = 0

    # ------------------------------------------------------------------ sending

    async def send(self, message: Message) -> bool:
        """Encode, sign and transmit ``message``; ``False`` (logged) if it cannot be sent."""
        try:
            data = self.codec.encode(message)
        except MessageError as exc:
            self.send_errors += 1
            log.error("swarm message not encodable", kind=exc.kind, error=str(exc))
            return False
        try:
            await self.transport.send(data)
        except (OSError, TransportClosedError) as exc:
            self.send_errors += 1
            self._log_rejection("send", f"transport send failed: {exc}")
            return False
        self.sent += 1
        return True

    def state_from(
        self,
        vio: VioSample,
        detections: Iterable[Detection] = (),
        *,
        phase: str,
        plan_version: int,
        frame_offset_ned: NDArray[np.float64] | None = None,
    ) -> StateMessage:
        """Our state message from the latest VIO sample, the current detections and our common-
        frame offset (``None`` before the initialization).

        ``vio_ok`` is VIO status OK or DEGRADED. A detection the wire cannot carry (a component
        beyond +-32.767 m, non-finite, or of a drone outside the swarm) is left out, counted in
        ``dropped["detection"]`` and logged: it is a bad detection, not something to clip.
        """
        keep: dict[int, NDArray[np.float64]] = {}
        for d in detections:
            p = d.rel_pos_ned
            if (
                0 <= d.peer < self.codec.n_drones
                and d.peer != self.codec.self_index
                and bool(np.isfinite(p).all())
                and float(np.abs(p).max()) < MAX_DETECTION_M
            ):
                keep[d.peer] = p
            else:
                self.dropped["detection"] += 1
                log.warning("detection not sent", peer=d.peer, rel_pos_ned=p.tolist())
        return StateMessage(
            t=vio.t,
            pos_ned=vio.pos_ned,
            vel_ned=vio.vel_ned,
            yaw_rad=vio.yaw_rad,
            vio_ok=vio.status in (VioStatus.OK, VioStatus.DEGRADED),
            detections=keep,
            phase=phase,
            plan_version=plan_version,
            vio_reset_count=vio.reset_count,
            frame_offset_ned=frame_offset_ned,
        )

    async def broadcast(
        self, period_s: float, build: Callable[[float], StateMessage | None]
    ) -> None:
        """Send ``build(tick)`` every ``period_s`` of the clock (skipped when it returns ``None``)."""
        async for tick in ticks(self.clock, period_s):
            message = build(tick)
            if message is not None:
                await self.send(message)

    # ------------------------------------------------------------------ receiving

    async def run(self) -> None:
        """Receive and dispatch until the transport is closed."""
        while True:
            try:
                data, t_recv = await self.transport.receive()
            except TransportClosedError:
                return
            self.handle(data, t_recv)

    def handle(self, data: bytes, t_recv: float) -> Message | None:
        """Decode one received payload and dispatch it; ``None`` if it was refused."""
        try:
            message = self.codec.decode(data, now=t_recv)
        except OwnMessageError:
            return None
        except MessageError as exc:
            self._log_rejection(exc.kind, str(exc))
            return None
        sender = message.sender
        assert sender is not None  # decoded messages always carry their sender
        if self.codec.new_session:
            (log.warning if self.codec.older_session_start else log.info)(
                "swarm peer session started",
                older_than_last_session=self.codec.older_session_start,
                sender=sender,
                seq=message.seq,
                sessions=self.codec.session_starts[sender],
                clock_offset_s=self.codec.clock_offset(sender),
            )
        elif self.codec.restored_session:
            log.warning(
                "swarm peer session restored: its last session start was a replayed or "
                "long-delayed message",
                sender=sender,
                seq=message.seq,
                restores=self.codec.session_restores[sender],
            )
        if isinstance(message, StateMessage):
            self._on_state(message, t_recv)
        elif isinstance(message, Command):
            if message.target in (self.codec.self_index, ALL_DRONES):
                if message.start_t is not None:  # the formation's time zero, on our clock
                    offset = self.codec.clock_offset(OPERATOR)
                    assert offset is not None  # the codec just accepted the operator's message
                    start_t = message.start_t + offset - self.min_latency_s
                    message = dataclasses.replace(message, start_t=start_t)
                self._deliver(self.commands, message, self._on_command, "command")
        elif self.codec.is_operator:  # acks are addressed to the operator; drones ignore them
            self._deliver(self.acks, message, self._on_ack, "ack")
        return message

    def _on_state(self, m: StateMessage, t_recv: float) -> None:
        assert m.sender is not None and m.seq is not None
        offset = self.codec.clock_offset(m.sender)
        assert offset is not None  # the codec just accepted a message from this sender
        report = PeerReport(
            t=m.t + offset - self.min_latency_s,
            source=self.source,
            peer=m.sender,
            seq=m.seq,
            pos_ned=m.pos_ned,
            vel_ned=m.vel_ned,
            yaw_rad=m.yaw_rad,
            detections=m.detections,
            phase=m.phase,
            plan_version=m.plan_version,
            vio_ok=m.vio_ok,
            vio_reset_count=m.vio_reset_count,
            frame_offset_ned=m.frame_offset_ned,
        )
        self.peers[m.sender] = report
        self._heard[m.sender] = t_recv
        if self._on_peer is not None:
            self._call(self._on_peer, report, "peer")

    def _deliver(
        self,
        queue: asyncio.Queue[_M],
        message: _M,
        callback: Callable[[_M], None] | None,
        kind: str,
    ) -> None:
        if callback is not None:
            self._call(callback, message, kind)
            return
        try:
            queue.put_nowait(message)
        except asyncio.QueueFull:
            self.dropped[kind] += 1
            log.error(f"{kind} queue full: message dropped", command_id=message.command_id)

    def _call(self, callback: Callable[[Any], None], value: object, kind: str) -> None:
        """Run a consumer's callback; its failure is logged and counted, the link keeps going."""
        try:
            callback(value)
        except Exception:
            self.callback_errors += 1
            log.exception(f"{kind} callback failed", total=self.callback_errors)

    def _log_rejection(self, kind: str, error: str) -> None:
        now = self.clock.now()
        last = self._last_log.get(kind)
        if last is None or now - last >= self._log_interval_s:
            self._last_log[kind] = now
            log.warning(
                "swarm message refused",
                kind=kind,
                error=error,
                total=self.codec.rejections.get(kind, self.send_errors),
            )

    # ------------------------------------------------------------------ health

    def alive_peers(self, now: float) -> tuple[int, ...]:
        """Drones whose state was accepted within ``peer_timeout_s`` before ``now``."""
        return tuple(sorted(p for p, t in self._heard.items() if now - t <= self.peer_timeout_s))

    def link_quality(self, now: float) -> float:
        """Share of the other drones heard within ``peer_timeout_s`` (0..1)."""
        others = self.codec.n_drones - (0 if self.codec.self_index == OPERATOR else 1)
        return len(self.alive_peers(now)) / others if others else 1.0

    def stats(self, now: float) -> LinkStats:
        """A snapshot of the counters and per-peer figures."""
        offsets = {}
        for peer in self._heard:
            offset = self.codec.clock_offset(peer)
            if offset is not None:
                offsets[peer] = offset
        return LinkStats(
            t=now,
            sent=self.sent,
            send_errors=self.send_errors,
            accepted=self.codec.accepted,
            rejected=dict(self.codec.rejections),
            peers_alive=self.alive_peers(now),
            peer_age_s={p: now - t for p, t in self._heard.items()},
            clock_offset_s=offsets,
            link_quality=self.link_quality(now),
        )

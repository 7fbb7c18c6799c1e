"""Build a drone's (or the operator's) :class:`SwarmLink` from the swarm config.

* ``comms.transport = "uwb"``: the LinkTrack driver's data channel (pass the running driver);
  the payload limit is the smaller of ``comms.max_payload_bytes`` and ``uwb.max_tx_bytes``.
* ``comms.transport = "udp"``: ``udp_mode`` multicast/broadcast on ``udp_group:udp_port``, or
  unicast fan-out. In unicast mode drone ``i`` binds ``udp_interface:(udp_port + i)`` and the
  operator ``udp_port + n_drones``; without explicit ``udp_peers`` every daemon sends to all the
  others' ports on ``udp_interface`` (N daemons on one host: SITL).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from swarmd.comms.codec import SwarmCodec
from swarmd.comms.link import SwarmLink
from swarmd.comms.messages import OPERATOR, Ack, Command
from swarmd.comms.transport import Transport
from swarmd.comms.udp import UdpTransport
from swarmd.comms.uwb import UwbDataChannel, UwbTransport
from swarmd.runtime.clock import Clock
from swarmd.runtime.datums import PeerReport

if TYPE_CHECKING:  # a runtime import would cycle: swarmd.config imports every layer's section
    from swarmd.config.schema import SwarmConfig


def unicast_port(cfg: SwarmConfig, index: int) -> int:
    """The UDP port drone ``index`` (or ``OPERATOR``) binds in unicast mode."""
    return cfg.comms.udp_port + (cfg.n_drones if index == OPERATOR else index)


def make_codec(cfg: SwarmConfig, self_index: int, key: bytes) -> SwarmCodec:
    """The codec for ``self_index`` with the configured payload limit and replay parameters."""
    c = cfg.comms
    return SwarmCodec(
        key=key,
        swarm_id=cfg.swarm.id,
        self_index=self_index,
        n_drones=cfg.n_drones,
        max_payload=cfg.link_payload_bytes,
        replay_window_s=c.replay_window_s,
        resync_after_s=c.resync_after_s,
        offset_window_s=c.offset_window_s,
    )


async def open_transport(
    cfg: SwarmConfig, self_index: int, clock: Clock, *, uwb: UwbDataChannel | None = None
) -> Transport:
    """The configured transport, opened (UDP sockets bound; UWB wraps the given driver)."""
    c = cfg.comms
    if c.transport == "uwb":
        if uwb is None:
            raise ValueError("comms.transport 'uwb' needs the LinkTrack driver")
        return UwbTransport(uwb)
    if c.udp_mode == "unicast":
        port = unicast_port(cfg, self_index)
        peers = list(c.udp_peers) or [
            f"{c.udp_interface}:{unicast_port(cfg, k)}"
            for k in (*range(cfg.n_drones), OPERATOR)
            if k != self_index
        ]
        return await UdpTransport.open(
            clock=clock, mode="unicast", port=port, interface=c.udp_interface, peers=peers
        )
    return await UdpTransport.open(
        clock=clock,
        mode=c.udp_mode,
        port=c.udp_port,
        group=c.udp_group,
        interface=c.udp_interface,
        ttl=c.udp_ttl,
    )


async def open_link(
    cfg: SwarmConfig,
    self_index: int,
    clock: Clock,
    *,
    key: bytes | None = None,
    uwb: UwbDataChannel | None = None,
    on_peer: Callable[[PeerReport], None] | None = None,
    on_command: Callable[[Command], None] | None = None,
    on_ack: Callable[[Ack], None] | None = None,
) -> SwarmLink:
    """A ready :class:`SwarmLink` (run ``link.run()`` as a task); the key defaults to the
    configured secret (``swarm.secret_file`` / ``swarm.secret_env``)."""
    codec = make_codec(cfg, self_index, cfg.swarm.read_secret() if key is None else key)
    transport = await open_transport(cfg, self_index, clock, uwb=uwb)
    return SwarmLink(
        codec,
        transport,
        clock,
        source=f"comms.{cfg.comms.transport}",
        min_latency_s=cfg.comms.min_latency_s,
        peer_timeout_s=cfg.comms.peer_timeout_s,
        on_peer=on_peer,
        on_command=on_command,
        on_ack=on_ack,
    )

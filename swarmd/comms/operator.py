"""The operator's side of commanding: send a command until every addressed drone acks it.

The swarm link is lossy (UWB frames drop), so :func:`command_and_collect` re-sends the command
every ``retry_s`` -- same ``command_id``, new sequence number -- until each addressed drone has
acked or ``timeout_s`` passed. Drones must therefore treat a repeated ``command_id`` as the same
command and just ack it again (:class:`CommandDeduplicator` does the bookkeeping on the drone).
A formation start carries one start time for all its copies, ``start_lead_s`` after the first:
a drone that only heard a later copy still starts the reference when the others do.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import OrderedDict

from swarmd.comms.link import SwarmLink
from swarmd.comms.messages import ALL_DRONES, Ack, Command, CommandKind

FORMATION_START_LEAD_S = 0.5
"""A formation starts this long after its first copy is sent: two re-sends (``retry_s``) reach
a drone that missed the first before the reference moves."""


async def command_and_collect(
    link: SwarmLink,
    kind: CommandKind,
    *,
    command_id: int,
    target: int = ALL_DRONES,
    speed_mps: float = 0.0,
    start_positions_ned: tuple[tuple[float, float, float], ...] | None = None,
    timeout_s: float = 2.0,
    retry_s: float = 0.2,
    start_lead_s: float = FORMATION_START_LEAD_S,
) -> dict[int, Ack]:
    """Send the command and return the acks received by the deadline, per drone index.

    Acks of other command ids are left out (they answered an earlier command). The caller sees
    which drones did not answer from the missing keys.
    """
    clock = link.clock
    expected = set(range(link.codec.n_drones)) if target == ALL_DRONES else {target}
    acks: dict[int, Ack] = {}
    deadline = clock.now() + timeout_s
    start_t = clock.now() + start_lead_s if kind == CommandKind.FORMATION_START else None

    async def collect() -> None:
        while not expected <= acks.keys():
            ack = await link.acks.get()
            if ack.command_id == command_id and ack.sender in expected:
                assert ack.sender is not None
                acks[ack.sender] = ack

    collector = asyncio.create_task(collect())
    try:
        while not collector.done() and clock.now() < deadline:
            await link.send(
                Command(
                    t=clock.now(),
                    command_id=command_id,
                    kind=kind,
                    target=target,
                    speed_mps=speed_mps,
                    start_positions_ned=start_positions_ned,
                    start_t=start_t,
                )
            )
            wake = min(deadline, clock.now() + retry_s)
            sleeper = asyncio.ensure_future(clock.sleep_until(wake))
            await asyncio.wait({collector, sleeper}, return_when=asyncio.FIRST_COMPLETED)
            sleeper.cancel()
    finally:
        collector.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await collector
    return acks


class CommandDeduplicator:
    """Drone side: recognise re-sent commands by ``(sender, command_id)`` (bounded memory)."""

    def __init__(self, capacity: int = 256) -> None:
        self._seen: OrderedDict[tuple[int | None, int], None] = OrderedDict()
        self._capacity = capacity

    def is_new(self, command: Command) -> bool:
        """True the first time a command id is seen; later copies only need an ack."""
        key = (command.sender, command.command_id)
        if key in self._seen:
            self._seen.move_to_end(key)
            return False
        self._seen[key] = None
        if len(self._seen) > self._capacity:
            self._seen.popitem(last=False)
        return True

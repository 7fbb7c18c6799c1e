"""Streaming NLink decoder: bytes in arbitrary chunks -> typed frames, with resynchronisation.

    from swarmd.uwb import NLinkDecoder
    dec = NLinkDecoder()
    frames = dec.feed(chunk)          # list of typed frames, possibly empty
    dec.stats.drops                   # rejected candidates per DropReason

Algorithm: find the next frame header byte (``bytes.find``), look up the function mark, read the
declared length and reject at once what cannot be (outside the type's range, or, for fixed-size
node blocks, disagreeing with the node count as soon as the count byte has arrived). A plausible
candidate waits for its remaining bytes (as long as the bytes received so far stay plausible:
known roles in every complete block header, data blocks that fit the length); a complete one must pass the sum check (or tail) and the
frame type's field validation. Any rejection discards only the header byte and the search resumes
one byte later, so a frame hidden behind garbage or a corrupted frame is still found; an accepted
frame is consumed whole, so header bytes inside its payload never start a false frame.

Memory is bounded: after each :meth:`NLinkDecoder.feed` the decoder keeps at most one incomplete
candidate, shorter than the largest accepted frame (``max_frame_bytes``).

A candidate that stays plausible to the end holds back the frames behind it until its declared
length has arrived (a data block's payload cannot be checked). :attr:`NLinkDecoder.frame_ends`
tells where in the stream each returned frame ended, so the caller can stamp it with the arrival
of its last byte rather than with the read that released it; a caller that knows the line rate
gives up a candidate whose rest is overdue with :meth:`NLinkDecoder.skip_pending`.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from swarmd.uwb.nlink_codec import (
    ANCHOR_FRAME0_TAIL,
    DEFAULT_MAX_FRAME_BYTES,
    LINKTRACK_OUTPUT,
    DropReason,
    FrameSpec,
    NLinkDecodeError,
    frame_specs,
    plausible_prefix,
)


@dataclass(slots=True)
class DecoderStats:
    """Running counters of one decoder.

    ``drops`` counts rejected frame candidates per reason (a burst of garbage may hold many
    header bytes, each one a candidate); ``bytes_discarded`` counts input bytes that ended up in
    no frame.
    """

    bytes_in: int = 0
    bytes_discarded: int = 0
    frames: int = 0
    frames_by_type: dict[str, int] = field(default_factory=dict)
    drops: dict[DropReason, int] = field(default_factory=lambda: dict.fromkeys(DropReason, 0))

    @property
    def dropped(self) -> int:
        """Total rejected candidates."""
        return sum(self.drops.values())

    def snapshot(self) -> DecoderStats:
        """An independent copy (for health reports)."""
        return DecoderStats(
            self.bytes_in,
            self.bytes_discarded,
            self.frames,
            dict(self.frames_by_type),
            dict(self.drops),
        )


class NLinkDecoder:
    """Incremental decoder for the frame types in ``kinds`` (default: all LinkTrack outputs).

    Pass ``kinds={LinkTrackUserFrame1}`` to decode what a host writes to a module (the simulator
    does), or ``{TofSenseFrame0}`` for a TOFSense sensor.
    """

    def __init__(
        self,
        kinds: Iterable[type[Any]] = LINKTRACK_OUTPUT,
        *,
        max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES,
    ) -> None:
        wanted = set(kinds)
        specs = [s for s in frame_specs(max_frame_bytes) if s.cls in wanted]
        unknown = wanted - {s.cls for s in specs}
        if unknown or not specs:
            raise ValueError(f"not NLink frame types: {sorted(k.__name__ for k in unknown)}")
        headers = sorted({s.header for s in specs})
        self._tables: dict[int, list[FrameSpec | None]] = {h: [None] * 256 for h in headers}
        for s in specs:
            self._tables[s.header][s.mark] = s
        self._single_header: int | None = headers[0] if len(headers) == 1 else None
        self._header_re = re.compile(
            b"[" + b"".join(re.escape(bytes((h,))) for h in headers) + b"]"
        )
        self.max_frame_bytes = max(s.max_len for s in specs)
        self._buf = bytearray()
        self._pending = 0
        self.stats = DecoderStats(frames_by_type={s.name: 0 for s in specs})
        #: stream offset (``stats.bytes_in`` counting) just past each frame of the last feed
        self.frame_ends: list[int] = []

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a candidate frame."""
        return len(self._buf)

    @property
    def pending_length(self) -> int:
        """Declared length of the held candidate (0: none held, or its length not known yet)."""
        return self._pending if self._buf else 0

    def reset(self) -> None:
        """Forget any partial frame (after a reconnect the stream restarts anywhere)."""
        self.stats.bytes_discarded += len(self._buf)
        self._buf.clear()
        self._pending = 0

    def skip_pending(self) -> list[Any]:
        """Give up the held candidate (counted as ``STALLED``) and decode what was held behind
        its header byte; ``frame_ends`` then refers to those frames."""
        if not self._buf:
            self.frame_ends = []
            return []
        self.stats.drops[DropReason.STALLED] += 1
        rest = bytes(self._buf[1:])
        self.stats.bytes_discarded += 1
        self.stats.bytes_in -= len(rest)  # fed again below, counted once
        self._buf = bytearray()
        return self.feed(rest)

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[Any]:
        """Decode every complete frame that ``chunk`` completes; keep the tail for the next call."""
        self.stats.bytes_in += len(chunk)
        if self._buf:
            self._buf += chunk
            data: bytes | bytearray = self._buf
        else:
            data = bytes(chunk)
        n = len(data)
        base = self.stats.bytes_in - n  # stream offset of data[0]
        out: list[Any] = []
        ends: list[int] = []
        self._pending = 0
        drops = self.stats.drops
        by_type = self.stats.frames_by_type
        single = self._single_header
        tables = self._tables
        table = tables[single] if single is not None else None
        search = self._header_re.search
        find = data.find
        pos = 0
        framed = 0
        while True:
            if single is not None:
                i = find(single, pos)
            else:
                m = search(data, pos)
                i = -1 if m is None else m.start()
            if i < 0:
                pos = n
                break
            if i + 1 >= n:
                pos = i
                break
            spec = (table if table is not None else tables[data[i]])[data[i + 1]]
            if spec is None:
                drops[DropReason.UNKNOWN_MARK] += 1
                pos = i + 1
                continue
            avail = n - i
            if avail < spec.len_need:
                pos = i
                break
            lo = spec.len_offset
            length = (
                spec.min_len if lo < 0 else spec.len_add + (data[i + lo] | data[i + lo + 1] << 8)
            )
            if not spec.min_len <= length <= spec.max_len:
                drops[DropReason.BAD_LENGTH] += 1
                pos = i + 1
                continue
            fixed = spec.fixed_part
            if (
                spec.node_size
                and avail >= fixed
                and length != fixed + data[i + fixed - 1] * spec.node_size + 1
            ):
                drops[DropReason.BAD_STRUCTURE] += 1
                pos = i + 1
                continue
            if avail < length:
                if plausible_prefix(spec, data, i, avail, length):
                    self._pending = length
                    pos = i
                    break
                drops[DropReason.BAD_STRUCTURE] += 1
                pos = i + 1
                continue
            last = data[i + length - 1]
            if spec.tail_check:
                ok = last == ANCHOR_FRAME0_TAIL
            else:
                ok = sum(data[i : i + length - 1]) & 0xFF == last
            if not ok:
                drops[DropReason.BAD_CHECKSUM] += 1
                pos = i + 1
                continue
            try:
                frame = spec.decode(data, i, length)
            except NLinkDecodeError as exc:
                drops[exc.reason] += 1
                pos = i + 1
                continue
            out.append(frame)
            by_type[spec.name] += 1
            framed += length
            pos = i + length
            ends.append(base + pos)
        self.frame_ends = ends
        self.stats.frames += len(out)
        self.stats.bytes_discarded += pos - framed
        self._buf = bytearray(data[pos:]) if pos < n else bytearray()
        return out

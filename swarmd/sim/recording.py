"""Flight logs in MCAP with JSON schemas (Foxglove opens them), and reading them back.

Every record is a JSON object on a topic; each topic kind has a JSON schema registered once.
Times: ``log_time`` is simulated (or daemon-clock) nanoseconds. Vectors are lists in the frame
their key names. Topics:

* ``/truth``            -- true state of every drone (common NED): ``pos_ned``, ``vel_ned``, attitude
* ``/estimator_input/<i>`` -- exactly what drone i's estimator was fed at one update
* ``/estimate/<i>``     -- drone i's relative-position estimate ``rel_pos_ned`` (N x 3)
* ``/setpoint/<i>``, ``/phase/<i>`` -- controller output and flight phase changes
* ``/meta``             -- the run's configuration and options (first record)
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from mcap.reader import make_reader
from mcap.writer import Writer

_SCHEMAS: dict[str, dict[str, Any]] = {
    "meta": {
        "type": "object",
        "properties": {"config": {"type": "object"}, "options": {"type": "object"}},
    },
    "truth": {
        "type": "object",
        "properties": {
            "t": {"type": "number"},
            "pos_ned": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
            "vel_ned": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
            "rpy_rad": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        },
    },
    "estimator_input": {
        "type": "object",
        "properties": {
            "t": {"type": "number"},
            "own_vio": {"type": "array"},
            "peer_vio": {"type": "object"},
            "detections": {"type": "object"},
            "peer_detections": {"type": "object"},
            "ranges": {"type": "object"},
        },
    },
    "estimate": {
        "type": "object",
        "properties": {
            "t": {"type": "number"},
            "rel_pos_ned": {"type": "array"},
            "stale": {"type": "array"},
        },
    },
    "setpoint": {
        "type": "object",
        "properties": {
            "t": {"type": "number"},
            "vel_ned": {"type": "array"},
            "acc_ned": {"type": "array"},
            "yaw_rad": {"type": "number"},
        },
    },
    "phase": {
        "type": "object",
        "properties": {
            "t": {"type": "number"},
            "phase": {"type": "string"},
            "reason": {"type": "string"},
        },
    },
}


class LogFormatError(Exception):
    """A flight log that cannot be read (not MCAP, truncated, or records of the wrong shape)."""


def _kind(topic: str) -> str:
    return topic.strip("/").split("/")[0]


def _clean(value: Any) -> Any:
    """JSON-safe copy: NaN/inf become null (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


class FlightRecorder:
    """Writes records to an MCAP file; one channel per topic, one schema per topic kind."""

    def __init__(self, path: Path | str) -> None:
        self._file: IO[bytes] = open(path, "wb")  # noqa: SIM115 -- closed in close()
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="swarmd")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq = 0

    def _channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            kind = _kind(topic)
            if kind not in _SCHEMAS:
                raise ValueError(f"no schema for topic {topic!r}")
            sid = self._schemas.get(kind)
            if sid is None:
                schema = {"title": kind, **_SCHEMAS[kind]}
                sid = self._writer.register_schema(kind, "jsonschema", json.dumps(schema).encode())
                self._schemas[kind] = sid
            ch = self._writer.register_channel(topic, "json", sid)
            self._channels[topic] = ch
        return ch

    def write(self, topic: str, t: float, record: dict[str, Any]) -> None:
        """Append ``record`` on ``topic`` at time ``t`` seconds."""
        ns = max(0, round(t * 1e9))
        self._seq += 1
        data = json.dumps(_clean(record), separators=(",", ":")).encode()
        self._writer.add_message(self._channel(topic), ns, data, ns, self._seq)

    def close(self) -> None:
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._file.close()

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_log(path: Path | str) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """Yield ``(topic, t_seconds, record)`` in log order; raises :class:`LogFormatError`."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                try:
                    record = json.loads(message.data)
                except (ValueError, UnicodeDecodeError) as exc:
                    raise LogFormatError(f"{channel.topic}: record is not JSON: {exc}") from None
                if not isinstance(record, dict):
                    raise LogFormatError(f"{channel.topic}: record is not a JSON object")
                yield channel.topic, message.log_time / 1e9, record
    except LogFormatError:
        raise
    except OSError as exc:
        raise LogFormatError(f"cannot read it: {exc.strerror}") from None
    except Exception as exc:  # the mcap reader raises many kinds on corrupt input
        raise LogFormatError(f"not a readable MCAP log ({type(exc).__name__}: {exc})") from None

"""Load a ``SwarmConfig`` from TOML and turn every validation problem into one readable line."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from swarmd.config.schema import SwarmConfig


@dataclass(frozen=True, slots=True)
class ConfigIssue:
    """One problem: where in the TOML (``drones[2].marker_id``) and what is wrong."""

    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}" if self.where else self.message


class ConfigError(Exception):
    """A config file that cannot be used; ``issues`` lists every problem found."""

    def __init__(self, path: Path | str, issues: list[ConfigIssue]) -> None:
        self.path = str(path)
        self.issues = issues
        super().__init__(f"{path}: " + "; ".join(str(i) for i in issues))


def toml_path(loc: tuple[int | str, ...]) -> str:
    """Render a pydantic error location as a TOML path: ``('drones', 2, 'id')`` -> ``drones[2].id``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


#: How a fixed-length vector's components read, by the frame suffix of its key.
_AXES = {"_ned": "[north, east, down]", "_frd": "[forward, right, down]"}


def _vector_issue(
    loc: tuple[int | str, ...], err: Any, lengths: dict[tuple[int | str, ...], int]
) -> ConfigIssue | None:
    """A fixed-length vector (a tuple field) with too few or too many numbers, as one line;
    None if ``err`` is not about one. ``lengths``: the vectors' lengths the missing-item errors
    imply (a short vector gives one error per missing item)."""
    short = err["type"] == "missing" and len(loc) >= 2 and isinstance(loc[-1], int)
    long = err["type"] == "too_long" and err.get("ctx", {}).get("field_type") == "Tuple"
    if not (short or long) or not isinstance(err.get("input"), list | tuple):
        return None
    key = loc[:-1] if short else loc
    want = lengths[key] if short else int(err["ctx"]["max_length"])
    axes = next((f" {a}" for sfx, a in _AXES.items() if str(key[-1]).endswith(sfx)), "")
    return ConfigIssue(toml_path(key), f"expected {want} numbers{axes}, got {len(err['input'])}")


def issues_from_validation(exc: ValidationError) -> list[ConfigIssue]:
    """One :class:`ConfigIssue` per pydantic error; cross-checks joined by ``;`` are split up; a
    vector with the wrong number of components is one line however many are missing."""
    issues: list[ConfigIssue] = []
    errors = [
        (tuple(p for p in e["loc"] if not (isinstance(p, str) and p.startswith("function-"))), e)
        for e in exc.errors(include_url=False)
    ]
    lengths: dict[tuple[int | str, ...], int] = {}
    for loc, err in errors:
        if err["type"] == "missing" and len(loc) >= 2 and isinstance(loc[-1], int):
            lengths[loc[:-1]] = max(lengths.get(loc[:-1], 0), loc[-1] + 1)
    for loc, err in errors:
        vector = _vector_issue(loc, err, lengths)
        if vector is not None:
            if vector not in issues:
                issues.append(vector)
            continue
        msg = str(err["msg"]).removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        elif err["type"] == "missing":
            msg = "required key is missing"
        for part in msg.split("; "):
            issues.append(ConfigIssue(toml_path(loc), part))
    return issues


def parse_config(data: dict[str, Any], *, origin: str = "<config>") -> SwarmConfig:
    """Validate an already-parsed TOML document, reporting every problem at once."""
    try:
        return SwarmConfig.model_validate(data)
    except ValidationError as exc:
        issues = issues_from_validation(exc)
    raise ConfigError(origin, issues + _cross_check_issues(data, issues))


def _cross_check_issues(data: dict[str, Any], found: list[ConfigIssue]) -> list[ConfigIssue]:
    """Cross-section checks do not run while a section is invalid; run them on the valid rest.

    Broken top-level sections are replaced by their defaults for a second pass, whose
    whole-config findings are kept unless they concern a replaced section.
    """
    broken = {i.where.split(".")[0].split("[")[0] for i in found if i.where}
    if not broken or broken & {"swarm", "drones"}:
        return []
    rest = {k: v for k, v in data.items() if k not in broken}
    try:
        SwarmConfig.model_validate(rest)
    except ValidationError as exc:
        extra = [i for i in issues_from_validation(exc) if not i.where]
        if broken & {"formation", "safety"}:
            extra = [i for i in extra if not i.message.startswith("formation")]
        return extra
    return []


def load_config(path: Path | str) -> SwarmConfig:
    """Read and validate a swarm config file; raises :class:`ConfigError` on any problem."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(p, [ConfigIssue("", f"cannot read file: {exc.strerror}")]) from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(p, [ConfigIssue("", "file is not UTF-8 text")]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(p, [ConfigIssue("", f"TOML syntax error: {exc}")]) from None
    return parse_config(data, origin=str(p))

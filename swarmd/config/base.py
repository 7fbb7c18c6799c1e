"""Common base for every configuration section: strict, immutable pydantic models."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """Base of all config sections: unknown keys are errors, values are validated on assignment,
    and no float may be ``inf`` or ``nan`` (TOML allows both; a bound compared with ``nan`` is
    never exceeded, and an infinite timeout or speed limit is none)."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )

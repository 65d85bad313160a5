"""Checks the experiment kinds' own tables share (the top level is
:func:`edcjax.config.validate_top_level`).

Pure Python (no JAX): every ``validate`` of :mod:`edcjax.jobs` answers before anything is
compiled.
"""

from __future__ import annotations

from ..config import ConfigError
from ..schema import key

__all__ = ["check_nonempty", "check_positive_speeds"]


def check_nonempty(values: list | None, prefix: str, name: str) -> None:
    """A list that was given must not be empty."""
    if values is not None and not values:
        raise ConfigError(key(prefix, name), "must not be empty")


def check_positive_speeds(values: list[float] | None, prefix: str, name: str) -> None:
    """A list of speeds ω [rad/s]: non-empty, every entry > 0 (eq. 3 divides by ω)."""
    check_nonempty(values, prefix, name)
    for v in values or ():
        if not v > 0:
            raise ConfigError(key(prefix, name), f"entries must be > 0 (eq. 3 needs ω > 0), got {v}")

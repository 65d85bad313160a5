"""What the experiment kinds' own tables share: the top-level check and a few list checks.

Pure Python (no JAX): every ``validate`` of :mod:`edcjax.jobs` answers before anything is
compiled.
"""

from __future__ import annotations

from collections.abc import Iterable

from ..config import ConfigError, check_top_level
from ..schema import key

__all__ = ["check_kind_top_level", "check_nonempty", "check_positive_speeds"]


def check_kind_top_level(config: dict, kind: str, tables: Iterable[str]) -> str | None:
    """The top level of a ``kind`` config: ``kind`` is that kind, no key outside ``tables``
    (the shared :func:`edcjax.config.check_top_level`, which also checks ``title`` and
    ``seed``). Returns the title, or None if not given."""
    if "kind" not in config:
        raise ConfigError("kind", "is required")
    if config["kind"] != kind:
        raise ConfigError("kind", f"must be one of [{kind!r}], got {config['kind']!r}")
    title = check_top_level(config, tuple(tables))
    return title if "title" in config else None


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

"""Config schemas (pydantic v2): one declaration per table, with units, defaults and bounds.

- :mod:`edcjax.schema.base`: the :class:`Table` base, :func:`quantity` / :func:`option`
  field declarations and :func:`validate` (one-line dotted-key errors).
"""

from .base import Table, dotted, key, option, quantity, suggest, validate

__all__ = ["Table", "dotted", "key", "option", "quantity", "suggest", "validate"]

"""The base of every config schema: pydantic v2 models with one-line, dotted-key errors.

Every table of a TOML config is a :class:`Table` (a pydantic ``BaseModel``) with
``extra="forbid"`` (a typo is an error, with a did-you-mean), ``strict=True`` (no silent
``"1.0"`` → 1.0 or ``true`` → 1; an integer is accepted where a float is asked) and
``allow_inf_nan=False``. Each field is declared once with :func:`quantity` (unit, default,
bounds, one-line description) or :func:`option`; the README's config reference is
generated from those declarations (:mod:`edcjax.schema.reference`).

:func:`validate` turns a raw table into a model. A pydantic ``ValidationError`` becomes
the package's one-line :class:`~edcjax.config.ConfigError`: the dotted key from the
error's location, then what is wrong (``motor.inertia_kgm2: must be > 0, got -1.0``).
Checks that involve several fields (a delay shorter than the pulse period, sheet geometry)
are written in :meth:`Table.check`, which gets the dotted prefix of its table and raises
``ConfigError`` itself, so that its message names the right key; :func:`validate` calls
it on every table of the tree after the field checks, parents before children.

Why not pydantic's own ``model_validator`` for those checks: pydantic wraps a
``ValueError`` raised there into an error located at the *table*, not at the key that is
wrong, and prefixes "Value error, " to it.

This module is pure Python (pydantic, no JAX), so a bad config is answered before
anything heavy is imported.
"""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Iterable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = ["Table", "dotted", "key", "option", "quantity", "suggest", "validate"]


class Table(BaseModel):
    """One TOML table. Subclasses declare fields with :func:`quantity` / :func:`option`."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False,
                              validate_default=False, arbitrary_types_allowed=False)

    def check(self, prefix: str) -> None:
        """Cross-field checks; raise ``ConfigError(key(prefix, name), message)``. Default: none."""

    def given(self, name: str) -> bool:
        """Whether the config set ``name`` (rather than leaving the default)."""
        return name in self.model_fields_set


def quantity(default: Any = ..., *, unit: str, description: str, gt: float | None = None,
             ge: float | None = None, lt: float | None = None, le: float | None = None,
             toml_type: str | None = None, default_text: str | None = None, **kwargs) -> Any:
    """A numeric field: its unit (``"rad/s"``, ``"1"`` for dimensionless), default, bounds and
    a one-line description. ``default=...``: required; ``None``: optional (absent).
    ``toml_type``: the type as the reference writes it, where a field takes more than its
    annotation says (``number or "cpuload"``). ``default_text``: the default as the reference
    writes it, where the declared one does not say it (``"required"`` for a key that is
    required unless another is given)."""
    extra = {"unit": unit, **({"toml_type": toml_type} if toml_type else {}),
             **({"default_text": default_text} if default_text else {})}
    return Field(default, description=description, gt=gt, ge=ge, lt=lt, le=le,
                 json_schema_extra=extra, **kwargs)


def option(default: Any = ..., *, description: str, default_text: str | None = None, **kwargs) -> Any:
    """A non-numeric field (a name, a flag, a list, a sub-table): default and description
    (``default_text``: as in :func:`quantity`)."""
    if default_text:
        kwargs["json_schema_extra"] = {**(kwargs.get("json_schema_extra") or {}), "default_text": default_text}
    return Field(default, description=description, **kwargs)


def key(prefix: str, name: str | int) -> str:
    """The dotted key of ``name`` under ``prefix``: ``key("motor", "inertia_kgm2")``,
    ``key("disturbance.sine", 0)`` → ``disturbance.sine[0]``."""
    if isinstance(name, int):
        return f"{prefix}[{name}]"
    return f"{prefix}.{name}" if prefix else str(name)


def dotted(loc: Iterable[str | int], prefix: str = "") -> str:
    """A pydantic error location as a dotted key (``("sheets", 0, "torque_Nm")`` →
    ``sheets[0].torque_Nm``) under ``prefix``."""
    out = prefix
    for part in loc:
        out = key(out, part)
    return out


def suggest(name: str, valid: Iterable[str], prefix: str) -> str:
    """`` (did you mean PREFIX.KEY?)`` for the valid key closest to ``name``, or ``""``."""
    close = difflib.get_close_matches(str(name), sorted(str(v) for v in valid), n=1)
    if not close:
        return ""
    return f" (did you mean {key(prefix, close[0])}?)"


def _models_in(annotation) -> list[type[Table]]:
    """The Table classes an annotation can hold (through Optional, list, dict, unions)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[Table]] = []
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _models_in(typing.get_args(annotation)[0])
    if origin is not None or isinstance(annotation, types.UnionType):
        for arg in typing.get_args(annotation):
            out.extend(_models_in(arg))
    return out


def _model_at(model: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The model class that holds the last key of ``loc`` (for did-you-mean)."""
    current: type[BaseModel] | None = model
    for part in loc:
        if current is None:
            return None
        if isinstance(part, int):
            continue
        info = current.model_fields.get(part)
        if info is None:
            return None
        inner = _models_in(info.annotation)
        current = inner[0] if inner else None
    return current


def _type_word(kind: str) -> str:
    return {"float_type": "a number", "int_type": "an integer", "bool_type": "true or false",
            "string_type": "a string", "list_type": "a list", "dict_type": "a table",
            "model_type": "a table", "model_attributes_type": "a table",
            "int_from_float": "an integer", "float_parsing": "a number",
            "int_parsing": "an integer", "bool_parsing": "true or false",
            "tuple_type": "a list"}.get(kind, "")


def _message(model: type[BaseModel], err: dict, prefix: str) -> tuple[str, str]:
    """(dotted key, what is wrong) of one pydantic error."""
    loc = tuple(p for p in err["loc"] if isinstance(p, (str, int)))
    # pydantic adds the member's name of a tagged or plain union to the location; keep
    # only the field names and indices the user wrote.
    kind, ctx, value = err["type"], err.get("ctx") or {}, err.get("input")
    where = dotted(loc, prefix)
    if kind == "extra_forbidden":
        holder = _model_at(model, loc[:-1])
        # The names a config writes (a field's alias if it has one), not internal fields.
        valid = [info.alias or name for name, info in holder.model_fields.items()
                 if info.description != "internal"] if holder is not None else ()
        return where, "unknown key" + suggest(str(loc[-1]), valid, dotted(loc[:-1], prefix))
    if kind == "missing":
        return where, "is required"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
              "less_than_equal": "<="}[kind]
        bound = next(iter(ctx.values())) if ctx else "?"
        # pydantic casts a bound to the field's type (gt=0 of a float field is 0.0); write
        # it as declared, so that the message reads "must be > 0" as documented above.
        if isinstance(bound, float) and bound.is_integer() and abs(bound) < 1e15:
            bound = int(bound)
        return where, f"must be {op} {bound}, got {value!r}"
    if kind == "finite_number":
        return where, f"must be finite, got {value!r}"
    if kind == "literal_error":
        return where, f"must be one of {ctx.get('expected', '?')}, got {value!r}"
    if kind in ("float_type", "int_type") and isinstance(value, dict):
        return where, (f"must be a number, got a table {value!r} (a random variable needs "
                       "distribution = ..., or pct/abs for a tolerance, and only the kinds montecarlo, "
                       "tune and worstcase draw them)")
    if kind in ("too_short", "too_long"):
        return where, err["msg"].replace("List should", "must").replace("Value should", "must")
    word = _type_word(kind)
    if word:
        return where, f"must be {word}, got {value!r}"
    msg = str(err.get("msg", "is invalid"))
    for head in ("Value error, ", "Assertion failed, "):
        if msg.startswith(head):
            msg = msg[len(head):]
    return where, msg


def validate(model: type[Table], data: Any, prefix: str = "") -> Table:
    """Validate a raw table (``None``: empty) into ``model``; raise a one-line ConfigError.

    The first error (pydantic's order: the order of the fields) is reported, with its dotted
    key under ``prefix``. Then :meth:`Table.check` runs on every table of the result.
    """
    from ..config import ConfigError  # config imports this module; import at call time

    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(prefix, f"must be a table, got {type(data).__name__}")
    try:
        out = model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        # A typo first: "unknown key (did you mean max?)" explains the "max: is required"
        # that pydantic reports before it.
        first = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        where, what = _message(model, first, prefix)
        raise ConfigError(where, what) from None
    _check_tree(out, prefix)
    return out


def _check_tree(node: Any, prefix: str) -> None:
    if isinstance(node, Table):
        node.check(prefix)
        for name in type(node).model_fields:
            _check_tree(getattr(node, name), key(prefix, name))
    elif isinstance(node, (list, tuple)):
        for i, item in enumerate(node):
            _check_tree(item, key(prefix, i))
    elif isinstance(node, dict):
        for k, item in node.items():
            _check_tree(item, key(prefix, str(k)))

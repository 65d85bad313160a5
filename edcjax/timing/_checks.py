"""Constructor checks shared by the timing modules (one-line ``ValueError`` naming the key).

A value that is traced (built inside ``jit``/``vmap``/``grad``) is not checked here: it is
checked when the scenario is built outside, as in :mod:`edcjax.scenario`.
"""

from __future__ import annotations

import hashlib

import jax
import numpy as np


def concrete(x):
    """``x`` as a float64 numpy array, or None if it is None or traced."""
    if x is None:
        return None
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(x)):
        return None
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return None


def require(cond, message: str) -> None:
    if not cond:
        raise ValueError(message)


def check_nonneg(name: str, x, *, positive: bool = False) -> None:
    """``x`` (any shape) finite and >= 0 (> 0 with ``positive``); silent when traced."""
    v = concrete(x)
    if v is None:
        return
    ok = np.isfinite(v) & ((v > 0) if positive else (v >= 0))
    if not np.all(ok):
        bad = v.ravel()[~ok.ravel()][0]
        raise ValueError(f"{name} must be {'> 0' if positive else '>= 0'} and finite, got {bad:g}")


def check_probability(name: str, x) -> None:
    v = concrete(x)
    if v is None:
        return
    ok = np.isfinite(v) & (v >= 0) & (v < 1)
    if not np.all(ok):
        raise ValueError(f"{name} must be in [0, 1), got {v.ravel()[~ok.ravel()][0]:g}")


class StaticArray:
    """A read-only numpy array that can sit in a static (treedef) field: hashable by its
    bytes (hashed once), equal by value. Keeps tables such as the release times out of the
    pytree's leaves (not batched, not cast by ``astype``, no gradient)."""

    __slots__ = ("array", "_hash")

    def __init__(self, array):
        a = np.array(array, copy=True)
        a.setflags(write=False)
        self.array = a
        digest = hashlib.sha1(a.tobytes() + str((a.dtype, a.shape)).encode()).digest()
        self._hash = int.from_bytes(digest[:8], "little")

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return (isinstance(other, StaticArray) and self._hash == other._hash
                and self.array.dtype == other.array.dtype and np.array_equal(self.array, other.array))

    def __repr__(self):
        return f"StaticArray(shape={self.array.shape}, dtype={self.array.dtype})"

"""Realisations of a discrete controller, operation counts and C code (lecture 6.3; docs/modelling.md §5).

A two-input, one-output controller as in lecture 6.3.2::

    R(z) u = T(z) r − S(z) y,         u(z) = T(z)/R(z) r(z) − S(z)/R(z) y(z)

with R, S, T polynomials in z given in DESCENDING powers (scipy's convention), R made
monic, and deg S, deg T ≤ deg R (causality). The single-input case (T = None) is the
error-driven controller u = −S(z)/R(z) y; feeding y = e_t = t_r − t_m with S/R = H(ẑ)
gives the paper's u_fb = −H(ẑ) e_t, i.e. the sign convention of
:mod:`edcjax.controllers` (docs/modelling.md §3).

Two realisations, both pure (state in, state out) and numpy-only:

- :class:`DirectForm` — the difference equation of lecture 6.3.2/6.3.9, everything
  computed before the output is written;
- :class:`StateSpaceForm` — x[n+1] = F x[n] + G y[n] + Gc r[n], u[n] = C x[n] + D y[n] +
  Dc r[n], by default in the "improved version" of lecture 6.3.5: u = z + D y + Dc r is
  computed and written first, then the state is updated and z[n+1] = C x[n+1] is
  precomputed for the next sample.

**Counting rule** (:meth:`op_counts`, the lecture's way, 6.3.9–6.3.10). Every statement
is a linear combination Σ c_i v_i of variables. A term whose coefficient is exactly 0
does not exist; a coefficient exactly ±1 costs no multiplication; any other coefficient
costs one multiplication; the sign of a coefficient is folded into the binary operator
(``a - 0.35*u2``) or into the constant (``-0.7*xc2``) and costs nothing; a statement of
m terms costs m − 1 additions (one per binary + or −). Pure copies (shifting the delay
line, ``xc1 = xc1_next``) are counted separately as *moves*; the lecture counts them as
neither. With this rule the lecture's example gives exactly its numbers: direct form
8 mult + 7 add before the output; state-space form 2 mult + 2 add before and
8 mult + 5 add after (``xc1_next``: 3 mult 2 add; ``xc2_next``: 4 mult 3 add;
``z = 4*xc2_next``: 1 mult 0 add).

Note on lecture 6.3.2: its general statement "3l − 1 multiplications and 3l − 2
additions" does not agree with its own l = 2 example (8 and 7). A monic R of degree l
with full T and S has l + (l + 1) + (l + 1) = 3l + 2 coefficients, hence 3l + 2
multiplications and 3l + 1 additions; we follow the worked example.

Note on lecture 6.3.10: its matrices are a rounded realisation (two to three digits)
and have D = +10.9, i.e. they realise u = T/R r **+** S/R y (the sign of the general
formula of 6.3.2), while 6.3.8/6.3.9 write u = T/R r − S/R y. Their characteristic
polynomial is z² − 1.34 z + 0.35, not z² − 1.35 z + 0.35. :class:`StateSpaceForm`
accepts those matrices as given so that the lecture's operation counts are reproduced.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

__all__ = [
    "ControllerTF",
    "DirectForm",
    "DirectFormState",
    "OpCounts",
    "StateSpaceForm",
    "StateSpaceState",
    "hc1_tf",
    "hc2_schedule_op_counts",
    "hc2_tf",
    "lecture_pid_state_space",
    "lecture_pid_tf",
    "lincomb_op_counts",
]


# --------------------------------------------------------------------------- counting


@dataclass(frozen=True)
class OpCounts:
    """Operation counts of one controller update (lecture 6.3.9–6.3.10).

    ``*_before`` is what is computed before the output write (it sets the computational
    delay, lecture 6.2); ``*_after`` is done after the write (state update, precompute).
    ``moves_*`` are pure copies (delay-line shifts), which the lecture does not count;
    :mod:`edcjax.cpuload` charges them. Counts add with ``+``.
    """

    mul_before: int = 0
    add_before: int = 0
    mul_after: int = 0
    add_after: int = 0
    div_before: int = 0
    div_after: int = 0
    moves_before: int = 0
    moves_after: int = 0

    def __post_init__(self):
        for name, value in self.__dict__.items():
            if int(value) != value or value < 0:
                raise ValueError(f"OpCounts.{name} must be a non-negative integer, got {value!r}")

    @property
    def mul_total(self) -> int:
        return self.mul_before + self.mul_after

    @property
    def add_total(self) -> int:
        return self.add_before + self.add_after

    @property
    def div_total(self) -> int:
        return self.div_before + self.div_after

    @property
    def moves_total(self) -> int:
        return self.moves_before + self.moves_after

    def __add__(self, other: OpCounts) -> OpCounts:
        if not isinstance(other, OpCounts):
            return NotImplemented
        return OpCounts(**{k: getattr(self, k) + getattr(other, k) for k in self.__dict__})

    def as_after(self) -> OpCounts:
        """The same work, moved entirely after the output write."""
        return OpCounts(
            mul_after=self.mul_total,
            add_after=self.add_total,
            div_after=self.div_total,
            moves_after=self.moves_total,
        )

    def as_before(self) -> OpCounts:
        """The same work, moved entirely before the output write."""
        return OpCounts(
            mul_before=self.mul_total,
            add_before=self.add_total,
            div_before=self.div_total,
            moves_before=self.moves_total,
        )

    def as_dict(self) -> dict[str, int]:
        d = dict(self.__dict__)
        d.update(
            mul_total=self.mul_total,
            add_total=self.add_total,
            div_total=self.div_total,
            moves_total=self.moves_total,
        )
        return d


def lincomb_op_counts(coefficients) -> tuple[int, int]:
    """(multiplications, additions) of one statement Σ c_i v_i under the lecture's rule.

    Zero coefficients cost nothing, ±1 costs no multiplication, m non-zero terms cost
    m − 1 additions. Example: ``u = z + 10.9*y + 0.65*r`` has coefficients (1, 10.9, 0.65)
    → (2, 2), as in lecture 6.3.10.
    """
    c = np.asarray(coefficients, dtype=np.float64).ravel()
    nz = c[c != 0.0]
    mul = int(np.count_nonzero(np.abs(nz) != 1.0))
    add = max(int(nz.size) - 1, 0)
    return mul, add


def _c_number(value: float, dtype: str) -> str:
    s = repr(float(value))
    if "e" not in s and "." not in s and "inf" not in s and "nan" not in s:
        s += ".0"
    if dtype == "float":
        s += "f"
    return s


def _c_lincomb(terms, dtype: str) -> str:
    """C expression for Σ c_i v_i, written so that it costs exactly lincomb_op_counts."""
    parts: list[str] = []
    for coef, var in terms:
        coef = float(coef)
        if coef == 0.0:
            continue
        neg = coef < 0.0
        mag = abs(coef)
        body = var if mag == 1.0 else f"{_c_number(mag, dtype)}*{var}"
        if not parts:
            if neg:
                # A leading negative coefficient is folded into the constant
                # (``-0.7*xc2``); a leading ``-var`` is a negation that the lecture's
                # rule does not count either.
                body = f"-{var}" if mag == 1.0 else f"{_c_number(-mag, dtype)}*{var}"
            parts.append(body)
        else:
            parts.append(("- " if neg else "+ ") + body)
    if not parts:
        return _c_number(0.0, dtype)
    return " ".join(parts)


def _lincomb_eval(terms) -> float:
    """Evaluate Σ c_i v_i left to right, skipping zero coefficients (same order as the C)."""
    acc = None
    for coef, value in terms:
        coef = float(coef)
        if coef == 0.0:
            continue
        if coef == 1.0:
            term = value
        elif coef == -1.0:
            term = -value
        else:
            term = coef * value
        acc = term if acc is None else acc + term
    return 0.0 if acc is None else acc


# --------------------------------------------------------------------------- the TF


def _poly(p, name: str) -> np.ndarray:
    a = np.atleast_1d(np.asarray(p, dtype=np.float64))
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"ControllerTF.{name} must be a non-empty 1-D coefficient sequence")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"ControllerTF.{name} must be finite")
    a = np.trim_zeros(a, "f")
    return a if a.size else np.zeros(1)


class ControllerTF:
    """R(z) u = T(z) r − S(z) y, lecture 6.3.2, normalised so that R is monic.

    Args:
        R, S: polynomials in z, descending powers. S acts on the measurement y.
        T: polynomial acting on the reference r, or ``None`` for the single-input
            (error-driven) controller u = −S/R y.

    After normalisation ``R`` has length l + 1 (l = deg R, ``R[0] == 1``) and ``S`` and
    ``T`` are left-padded with zeros to the same length, so ``S[i]`` is the coefficient
    of z^(l−i), equivalently of z^(−i) after multiplying by z^(−l) (lecture 6.3.2).

    Raises:
        ValueError: if deg S or deg T exceeds deg R (improper, non-causal) or R is zero.
    """

    def __init__(self, R, S, T=None):
        R = _poly(R, "R")
        S = _poly(S, "S")
        T = None if T is None else _poly(T, "T")
        if R[0] == 0.0:
            raise ValueError("ControllerTF.R must have a non-zero coefficient")
        l = R.size - 1
        for name, p in (("S", S), ("T", T)):
            if p is not None and p.size - 1 > l:
                raise ValueError(
                    f"improper (non-causal) controller: deg {name} = {p.size - 1} > deg R = {l}"
                )
        lead = R[0]
        self.R = R / lead
        self.S = np.concatenate([np.zeros(l + 1 - S.size), S]) / lead
        self.T = None if T is None else np.concatenate([np.zeros(l + 1 - T.size), T]) / lead

    @property
    def order(self) -> int:
        """l = deg R."""
        return self.R.size - 1

    @property
    def two_input(self) -> bool:
        return self.T is not None

    def __repr__(self) -> str:
        T = None if self.T is None else self.T.tolist()
        return f"ControllerTF(R={self.R.tolist()}, S={self.S.tolist()}, T={T})"

    def allclose(self, other: ControllerTF, rtol=1e-9, atol=1e-12) -> bool:
        """Coefficient-wise equality (same order assumed)."""
        if self.order != other.order or self.two_input != other.two_input:
            return False
        ok = np.allclose(self.R, other.R, rtol, atol) and np.allclose(self.S, other.S, rtol, atol)
        if self.two_input:
            ok = ok and np.allclose(self.T, other.T, rtol, atol)
        return bool(ok)


def _as_tf(tf_or_R, S=None, T=None) -> ControllerTF:
    if isinstance(tf_or_R, ControllerTF):
        if S is not None or T is not None:
            raise ValueError("pass either a ControllerTF or the polynomials R, S, T, not both")
        return tf_or_R
    if S is None:
        raise ValueError("S is required when R is given as a polynomial")
    return ControllerTF(tf_or_R, S, T)


# --------------------------------------------------------------------------- direct form


class DirectFormState(NamedTuple):
    """Past values, most recent first: u[n−1], …; r[n−1], …; y[n−1], … ."""

    u_past: np.ndarray
    r_past: np.ndarray
    y_past: np.ndarray


class DirectForm:
    """The difference equation of lecture 6.3.2 / 6.3.9::

        u[n] = −r_{l−1} u[n−1] − … − r_0 u[n−l]
               + t_l r[n] + … + t_0 r[n−l]  −  s_l y[n] − … − s_0 y[n−l]

    (the sign of the y terms follows R u = T r − S y; the lecture's general formula in
    6.3.2 writes "+ s" but its example 6.3.9 has ``- 10.9*y + 20*y1 - 9*y2``).
    Everything is computed before the output write; afterwards the delay lines are
    shifted (moves only). Only as many past values are kept as non-zero coefficients
    need (H_c1: one past error, no past outputs).

    ``DirectForm(tf)`` or ``DirectForm(R, S, T=None)``.
    """

    def __init__(self, tf_or_R, S=None, T=None):
        self.tf = _as_tf(tf_or_R, S, T)
        tf = self.tf
        a = tf.R[1:]  # r_{l-1}, …, r_0 (coefficients of z^-1 … z^-l)
        self._a = a
        self._b_y = tf.S
        self._b_r = tf.T if tf.two_input else np.zeros(tf.order + 1)

        def need(c):  # how many past values a coefficient vector c[1:] needs
            nz = np.flatnonzero(c)
            return int(nz[-1]) + 1 if nz.size else 0

        self.n_u = need(a)
        self.n_r = need(self._b_r[1:])
        self.n_y = need(self._b_y[1:])

    # -- pure interface -------------------------------------------------------------
    def init(self) -> DirectFormState:
        """Zero initial state (arrays of past values)."""
        return DirectFormState(np.zeros(self.n_u), np.zeros(self.n_r), np.zeros(self.n_y))

    def _terms(self, state: DirectFormState, y, r):
        terms = [(-self._a[i], state.u_past[i]) for i in range(self.n_u)]
        if self.tf.two_input:
            terms.append((self._b_r[0], r))
            terms += [(self._b_r[i + 1], state.r_past[i]) for i in range(self.n_r)]
        terms.append((-self._b_y[0], y))
        terms += [(-self._b_y[i + 1], state.y_past[i]) for i in range(self.n_y)]
        return terms

    def step(self, state: DirectFormState, y, r=0.0):
        """One update: returns (u[n], state for n + 1). Does not modify ``state``."""
        y = float(y)
        r = float(r)
        u = _lincomb_eval(self._terms(state, y, r))

        def shift(past, new):
            if past.size == 0:
                return past
            out = np.empty_like(past)
            out[0] = new
            out[1:] = past[:-1]
            return out

        new = DirectFormState(
            shift(state.u_past, u), shift(state.r_past, r), shift(state.y_past, y)
        )
        return u, new

    def simulate(self, y_seq, r_seq=None, state: DirectFormState | None = None) -> np.ndarray:
        """u for whole sequences (time on axis 0; trailing axes are a batch).

        From the zero state this is vectorised with ``scipy.signal.lfilter``; from a
        given ``state`` it loops over :meth:`step` (1-D sequences only).
        """
        y_seq = np.asarray(y_seq, dtype=np.float64)
        r_seq = (
            np.zeros_like(y_seq)
            if r_seq is None
            else np.broadcast_to(np.asarray(r_seq, dtype=np.float64), y_seq.shape)
        )
        if state is not None:
            if y_seq.ndim != 1:
                raise ValueError("DirectForm.simulate with a given state needs 1-D sequences")
            out = np.empty_like(y_seq)
            for n in range(y_seq.size):
                out[n], state = self.step(state, y_seq[n], r_seq[n])
            return out
        import scipy.signal  # here: validation imports this module

        u = -scipy.signal.lfilter(self.tf.S, self.tf.R, y_seq, axis=0)
        if self.tf.two_input:
            u = u + scipy.signal.lfilter(self.tf.T, self.tf.R, r_seq, axis=0)
        return u

    # -- counting and code ------------------------------------------------------------
    def op_counts(self) -> OpCounts:
        """Lecture rule; all arithmetic is before the write, the shifts after (moves)."""
        coefs = [c for c, _ in self._terms(self.init(), 0.0, 0.0)]
        mul, add = lincomb_op_counts(coefs)
        return OpCounts(mul_before=mul, add_before=add, moves_after=self.n_u + self.n_r + self.n_y)

    def to_c(self, name: str = "controller", dtype: str = "double") -> str:
        """C99 source: static globals for the past values and ``<dtype> name_step(y, r)``.

        The function computes u, marks the write point, shifts the delay lines and returns
        u (lecture 6.3.9). ``void name_reset(void)`` zeroes the state.
        """
        _check_c_args(name, dtype)
        us = [f"{name}_u{i + 1}" for i in range(self.n_u)]
        rs = [f"{name}_r{i + 1}" for i in range(self.n_r)]
        ys = [f"{name}_y{i + 1}" for i in range(self.n_y)]
        state = DirectFormState(
            np.array(us, dtype=object), np.array(rs, dtype=object), np.array(ys, dtype=object)
        )
        expr = _c_lincomb(self._terms(state, "y", "r"), dtype)
        zero = _c_number(0.0, dtype)
        lines = [
            f"/* {name}: direct form (lecture 6.3.2, 6.3.9), generated by edcjax.realisation */",
            f"/* {self.tf!r} */",
        ]
        lines += [f"static {dtype} {v} = {zero};" for v in us + rs + ys]
        lines += ["", f"void {name}_reset(void)", "{"]
        lines += [f"    {v} = {zero};" for v in us + rs + ys]
        lines += ["}", "", f"{dtype} {name}_step({dtype} y, {dtype} r)", "{", f"    {dtype} u;"]
        if not self.tf.two_input:
            lines.append("    (void)r; /* single-input controller: r unused */")
        lines += [
            f"    u = {expr};",
            "    /* ---- write point: write_to_output(u) here ---- */",
        ]
        for vs, new in ((us, "u"), (rs, "r"), (ys, "y")):
            for i in range(len(vs) - 1, 0, -1):
                lines.append(f"    {vs[i]} = {vs[i - 1]};")
            if vs:
                lines.append(f"    {vs[0]} = {new};")
        lines += ["    return u;", "}", ""]
        return "\n".join(lines)


# --------------------------------------------------------------------------- state space


class StateSpaceState(NamedTuple):
    """Controller state x[n] and the precomputed z[n] = C x[n] (lecture 6.3.5)."""

    x: np.ndarray
    z: float


class StateSpaceForm:
    """x[n+1] = F x[n] + G y[n] + Gc r[n];  u[n] = C x[n] + D y[n] + Dc r[n] (lecture 6.3.4).

    With ``improved=True`` (default, lecture 6.3.5): u = z + D y + Dc r is computed and
    written first; then x[n+1] is computed and z[n+1] = C x[n+1] precomputed. With
    ``improved=False`` (6.3.4): u = C x + D y + Dc r before the write, update after.

    Construct directly from matrices (e.g. the lecture's 6.3.10 example, see
    :func:`lecture_pid_state_space`) or from a transfer function with :meth:`from_tf`.
    ``Gc`` and ``Dc`` may be ``None`` for a single-input controller.
    """

    def __init__(self, F, G, Gc, C, D, Dc=None, improved: bool = True):
        F = np.atleast_2d(np.asarray(F, dtype=np.float64))
        n = F.shape[0]
        if F.size == 0:
            F = np.zeros((0, 0))
            n = 0
        if F.shape != (n, n):
            raise ValueError(f"StateSpaceForm.F must be square, got shape {F.shape}")

        def vec(v, name, size):
            a = np.asarray(v, dtype=np.float64)
            if a.size != size:
                raise ValueError(f"StateSpaceForm.{name} must have {size} element(s), got {a.size}")
            return a.reshape(size) if size != 1 or name in ("G", "Gc", "C") else a.reshape(())

        G = vec(G, "G", n)
        C = vec(C, "C", n)
        D = float(vec(D, "D", 1))
        self.two_input = Gc is not None or Dc is not None
        Gc = np.zeros(n) if Gc is None else vec(Gc, "Gc", n)
        Dc = 0.0 if Dc is None else float(vec(Dc, "Dc", 1))
        for nm, v in (("F", F), ("G", G), ("Gc", Gc), ("C", C), ("D", D), ("Dc", Dc)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f"StateSpaceForm.{nm} must be finite")
        self.F, self.G, self.Gc, self.C, self.D, self.Dc = F, G, Gc, C, D, Dc
        self.improved = bool(improved)

    @property
    def n_states(self) -> int:
        return self.F.shape[0]

    # -- construction from a TF ---------------------------------------------------------
    @classmethod
    def from_tf(
        cls,
        tf_or_R,
        S=None,
        T=None,
        form: Literal["observable", "controllable"] = "observable",
        improved: bool = True,
    ) -> StateSpaceForm:
        """Realise R u = T r − S y in state-space form (lecture 6.3.6–6.3.7).

        The direct feedthrough uses the trick of 6.3.7: S/R = s_l + (S − s_l R)/R, so
        D = −s_l and Dc = t_l, and the strictly proper remainders are realised.

        ``form="observable"`` (default): observable canonical form, l states shared by
        both inputs (6.3.3: same F for both), F = [[−r_{l−1}, 1, 0…], …, [−r_0, 0…]],
        C = [1, 0, …, 0], so z = x_1 costs nothing to precompute.
        ``form="controllable"``: ``scipy.signal.tf2ss`` (controllable canonical form) for
        each input; for two inputs the two blocks are stacked (2l states, non-minimal),
        which shows that the cost depends on the conversion (6.3.6).
        """
        tf = _as_tf(tf_or_R, S, T)
        l = tf.order
        R = tf.R
        rem_y = (tf.S - tf.S[0] * R)[1:]  # coefficients of z^{l-1} … z^0
        rem_r = None if not tf.two_input else (tf.T - tf.T[0] * R)[1:]
        D = -tf.S[0]
        Dc = None if not tf.two_input else tf.T[0]
        if form == "observable":
            F = np.zeros((l, l))
            if l:
                F[:, 0] = -R[1:]
                F[: l - 1, 1:] = np.eye(l - 1)
            C = np.zeros(l)
            if l:
                C[0] = 1.0
            G = -rem_y
            Gc = rem_r
            return cls(F, G, Gc, C, D, Dc, improved=improved)
        if form == "controllable":
            if l == 0:
                return cls(
                    np.zeros((0, 0)),
                    np.zeros(0),
                    None if Dc is None else np.zeros(0),
                    np.zeros(0),
                    D,
                    Dc,
                    improved,
                )

            import scipy.linalg
            import scipy.signal

            def ctrb(num):
                # strictly proper num/R (deg num < l); tf2ss gives l states, D = 0
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", scipy.signal.BadCoefficients)
                    A, B, Cm, _ = scipy.signal.tf2ss(np.concatenate([[0.0], num]), R)
                return A, B.ravel(), Cm.ravel()

            Ay, By, Cy = ctrb(-rem_y)
            if not tf.two_input:
                return cls(Ay, By, None, Cy, D, None, improved=improved)
            Ar, Br, Cr = ctrb(rem_r)
            F = scipy.linalg.block_diag(Ay, Ar)
            G = np.concatenate([By, np.zeros(l)])
            Gc = np.concatenate([np.zeros(l), Br])
            C = np.concatenate([Cy, Cr])
            return cls(F, G, Gc, C, D, Dc, improved=improved)
        raise ValueError(
            f"StateSpaceForm.from_tf form must be 'observable' or 'controllable', got {form!r}"
        )

    def to_tf(self) -> ControllerTF:
        """The realised transfer function, as R u = T r − S y (via scipy.signal.ss2tf)."""
        import scipy.signal

        n = self.n_states
        if n == 0:
            return ControllerTF([1.0], [-self.D], [self.Dc] if self.two_input else None)
        Cm = self.C.reshape(1, n)
        T = None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", scipy.signal.BadCoefficients)
            num_y, den = scipy.signal.ss2tf(self.F, self.G.reshape(n, 1), Cm, [[self.D]])
            if self.two_input:
                num_r, _ = scipy.signal.ss2tf(self.F, self.Gc.reshape(n, 1), Cm, [[self.Dc]])
                T = num_r.ravel()
        return ControllerTF(den, -num_y.ravel(), T)

    # -- pure interface -------------------------------------------------------------
    def init(self, x0=None) -> StateSpaceState:
        """Initial state (zero by default) with z = C x0 precomputed."""
        x = (
            np.zeros(self.n_states)
            if x0 is None
            else np.array(x0, dtype=np.float64).reshape(self.n_states)
        )
        return StateSpaceState(x, _lincomb_eval(zip(self.C, x)))

    def _out_terms(self, state, y, r):
        if self.improved:
            terms = [(1.0 if np.any(self.C != 0.0) else 0.0, state.z)]
        else:
            terms = list(zip(self.C, state.x))
        terms.append((self.D, y))
        if self.two_input:
            terms.append((self.Dc, r))
        return terms

    def _update_terms(self, i, x, y, r):
        terms = list(zip(self.F[i], x))
        terms.append((self.G[i], y))
        if self.two_input:
            terms.append((self.Gc[i], r))
        return terms

    def step(self, state: StateSpaceState, y, r=0.0):
        """One update: returns (u[n], state for n + 1). Does not modify ``state``."""
        y = float(y)
        r = float(r)
        u = _lincomb_eval(self._out_terms(state, y, r))
        # ---- write point ----
        x = state.x
        x_next = np.array(
            [_lincomb_eval(self._update_terms(i, x, y, r)) for i in range(self.n_states)]
        )
        z_next = _lincomb_eval(zip(self.C, x_next))
        return u, StateSpaceState(x_next, z_next)

    def simulate(self, y_seq, r_seq=None, state: StateSpaceState | None = None) -> np.ndarray:
        """u for whole sequences (time on axis 0; trailing axes are a batch), matrix form."""
        y_seq = np.asarray(y_seq, dtype=np.float64)
        r_seq = (
            np.zeros_like(y_seq)
            if r_seq is None
            else np.broadcast_to(np.asarray(r_seq, dtype=np.float64), y_seq.shape)
        )
        batch = y_seq.shape[1:]
        if state is None:
            x = np.zeros((self.n_states,) + batch)
        else:
            x = np.broadcast_to(
                np.asarray(state.x, dtype=np.float64).reshape((self.n_states,) + (1,) * len(batch)),
                (self.n_states,) + batch,
            ).copy()
        Fm = self.F
        out = np.empty_like(y_seq)
        Dc = self.Dc if self.two_input else 0.0
        for n in range(y_seq.shape[0]):
            yn, rn = y_seq[n], r_seq[n]
            out[n] = np.tensordot(self.C, x, axes=1) + self.D * yn + Dc * rn
            x = (
                np.tensordot(Fm, x, axes=1)
                + np.multiply.outer(self.G, yn)
                + np.multiply.outer(self.Gc, rn)
            )
        return out

    # -- counting and code ------------------------------------------------------------
    def op_counts(self) -> OpCounts:
        """Lecture rule (6.3.10). Improved form: before = u = z + D y + Dc r; after = the
        state update rows plus z = C x_next; moves = n (x = x_next)."""
        dummy = self.init()
        mb, ab = lincomb_op_counts([c for c, _ in self._out_terms(dummy, 0.0, 0.0)])
        ma = aa = 0
        for i in range(self.n_states):
            m, a = lincomb_op_counts([c for c, _ in self._update_terms(i, dummy.x, 0.0, 0.0)])
            ma, aa = ma + m, aa + a
        if self.improved:
            m, a = lincomb_op_counts(self.C)
            ma, aa = ma + m, aa + a
        return OpCounts(
            mul_before=mb, add_before=ab, mul_after=ma, add_after=aa, moves_after=self.n_states
        )

    def to_c(self, name: str = "controller", dtype: str = "double") -> str:
        """C99 source in the lecture's 6.3.10 layout: globals x1…xn (and z), then
        ``<dtype> name_step(y, r)``: compute u, write point, update state, precompute z,
        shift, return u. ``void name_reset(void)`` zeroes the state."""
        _check_c_args(name, dtype)
        n = self.n_states
        xs = [f"{name}_x{i + 1}" for i in range(n)]
        xn = [f"x{i + 1}_next" for i in range(n)]
        zvar = f"{name}_z"
        zero = _c_number(0.0, dtype)
        globals_ = xs + ([zvar] if self.improved else [])
        sym = StateSpaceState(np.array(xs, dtype=object), zvar)
        lines = [
            (
                f"/* {name}: state-space form ({'improved, lecture 6.3.5' if self.improved else 'lecture 6.3.4'}), "
                "generated by edcjax.realisation */"
            ),
        ]
        lines += [f"static {dtype} {v} = {zero};" for v in globals_]
        lines += ["", f"void {name}_reset(void)", "{"]
        lines += [f"    {v} = {zero};" for v in globals_]
        lines += ["}", "", f"{dtype} {name}_step({dtype} y, {dtype} r)", "{", f"    {dtype} u;"]
        lines += [f"    {dtype} {v};" for v in xn]
        if not self.two_input:
            lines.append("    (void)r; /* single-input controller: r unused */")
        lines += [
            f"    u = {_c_lincomb(self._out_terms(sym, 'y', 'r'), dtype)};",
            "    /* ---- write point: write_to_output(u) here ---- */",
        ]
        for i in range(n):
            lines.append(
                f"    {xn[i]} = {_c_lincomb(self._update_terms(i, sym.x, 'y', 'r'), dtype)};"
            )
        if self.improved:
            lines.append(f"    {zvar} = {_c_lincomb(zip(self.C, xn), dtype)};")
        for i in range(n):
            lines.append(f"    {xs[i]} = {xn[i]};")
        lines += ["    return u;", "}", ""]
        return "\n".join(lines)


def _check_c_args(name: str, dtype: str) -> None:
    if not name.isidentifier() or not name.isascii():
        raise ValueError(f"to_c name must be a C identifier, got {name!r}")
    if dtype not in ("double", "float"):
        raise ValueError(f"to_c dtype must be 'double' or 'float', got {dtype!r}")


# --------------------------------------------------------------------------- examples


def lecture_pid_tf() -> ControllerTF:
    """Lecture 6.3.8: u = (0.65z² − 0.82z + 0.27)/(z² − 1.35z + 0.35) r
    − (10.9z² − 20z + 9)/(z² − 1.35z + 0.35) y."""
    return ControllerTF([1.0, -1.35, 0.35], [10.9, -20.0, 9.0], [0.65, -0.82, 0.27])


def lecture_pid_state_space() -> StateSpaceForm:
    """Lecture 6.3.10's matrices exactly as printed (a rounded realisation; D = +10.9)."""
    return StateSpaceForm(
        F=[[0.0, -0.7], [0.5, 1.34]],
        G=[2.6, -1.28],
        Gc=[0.024, 0.013],
        C=[0.0, 4.0],
        D=10.9,
        Dc=0.65,
    )


def hc1_tf(kp: float = 1.0, kd: float = 12.0) -> ControllerTF:
    """Paper eq. (8), H_c1(ẑ) = ((Kp + Kd) ẑ − Kd)/ẑ, as the single-input S/R (T = None).

    Fed with y = e_t (in ms, docs/modelling.md §3) the realisation outputs u_fb = −H_c1 e_t.
    Direct form: ``u = -13*e + 12*e1`` → 2 mult, 1 add before the write, 1 move after.
    """
    return ControllerTF([1.0, 0.0], [kp + kd, -kd], None)


def hc2_tf(
    speed_rad_s: float,
    kp: float = 1.0,
    kd: float = 12.0,
    schedule_speed_unit_rad_s: float = 1000.0,
) -> ControllerTF:
    """Paper eq. (9), H_c2(ẑ) = w² ((Kp + Kd w) ẑ − Kd w)/ẑ with w = ω_e /
    ``schedule_speed_unit_rad_s`` (default rad/ms, docs/modelling.md §3), as single-input S/R.

    Same structure as H_c1, so the same operation counts per update; computing the
    two coefficients online is counted by :func:`hc2_schedule_op_counts`.
    """
    if schedule_speed_unit_rad_s <= 0:
        raise ValueError("hc2_tf schedule_speed_unit_rad_s must be positive")
    w = speed_rad_s / schedule_speed_unit_rad_s
    g = w * w
    return ControllerTF([1.0, 0.0], [g * (kp + kd * w), -g * kd * w], None)


def hc2_schedule_op_counts(
    speed: Literal["reference", "measured"] = "reference",
    placement: Literal["before", "after"] = "after",
) -> OpCounts:
    """Cost of computing H_c2's two coefficients online (paper eq. 9), per update.

    Statements (the unit conversion 1/1000 and 2π/PPR are folded into constants)::

        w     = c_dtheta / (t_m - t_m_prev)   # only if speed == "measured": 1 add, 1 div
        g     = w*w                           # 1 mult
        kdw   = kd*w                          # 1 mult
        s1    = g*(kp + kdw)                  # 1 add, 1 mult
        s0    = -g*kdw                        # 1 mult (sign folded)

    ``speed="reference"``: w from the (constant) reference speed; 4 mult, 1 add.
    ``speed="measured"``: w from the last pulse interval; 4 mult, 2 add, 1 div.
    ``placement="after"``: the coefficients for the next pulse are computed after the
    output write (the 6.3.5 idea), so they add no computational delay; ``"before"``:
    they are computed from the newest interval before u is written.
    """
    if speed not in ("reference", "measured"):
        raise ValueError(
            f"hc2_schedule_op_counts speed must be 'reference' or 'measured', got {speed!r}"
        )
    if placement not in ("before", "after"):
        raise ValueError(
            f"hc2_schedule_op_counts placement must be 'before' or 'after', got {placement!r}"
        )
    ops = OpCounts(mul_before=4, add_before=1)
    if speed == "measured":
        ops = ops + OpCounts(add_before=1, div_before=1)
    return ops.as_before() if placement == "before" else ops.as_after()

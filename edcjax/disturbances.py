"""Disturbance torques as functions of the motor angle θ (paper section 3.1, docs/modelling.md §6).

In a printer most disturbances are tied to position, not time: eccentric rollers, gear
meshing, and sheets entering and leaving nips. edcjax therefore writes every disturbance
as ``d(θ)`` [N·m]. Because the spatial simulator's θ grid is known in advance, ``d`` is
evaluated on the whole grid before the scan (no ``sin`` in the hot loop, docs/modelling.md §2).

A :class:`Disturbance` is the sum of

- a constant mean load ``load_Nm`` (d_e of eq. 6),
- spatial sinusoids ``amplitude_Nm · sin(ν θ + phase_rad)`` with ν in rad/rad,
- trains of sheets passing a nip at a given pages-per-minute.

**Sheet edges.** A sheet's leading and trailing edges would be discontinuities in θ, and a
fixed-step integrator loses its order across a discontinuity. edcjax uses *smooth edges*:
each edge is a ramp of configurable angular width with a C² quintic ("smootherstep")
shape by default (C¹ "cosine" and C⁰ "linear" are available). With an edge at least as
wide as one integrator sub-step the RK4 error stays at the level of the rest of the run;
narrower edges still converge, but at a lower order.

Each ramp is *centred* on its nominal edge: a ramp of width w over [e − w/2, e + w/2].
Every shape satisfies r(x) + r(1 − x) = 1, so the smooth sheet differs from the
rectangular one of the configured nip length by an odd, zero-mean correction at each
edge: its integral (the torque impulse) is exact and the rectangle is the limit w → 0 at
O(w²) (a ramp over [e, e + w] would act like a step at e + w/2, an O(w) shift).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

__all__ = ["EDGE_SHAPES", "Disturbance", "GridSpectrumDisturbance", "SheetTrain", "Sinusoids", "check_sheet_geometry",
           "edge_ramp", "sheet_profile"]

from .config import EDGE_SHAPES  # noqa: E402  (jax-free, for validation)


def edge_ramp(x, shape: str):
    """A monotone ramp from 0 (x ≤ 0) to 1 (x ≥ 1) with the named shape."""
    x = jnp.clip(x, 0.0, 1.0)
    if shape == "quintic":
        return x * x * x * (x * (6.0 * x - 15.0) + 10.0)
    if shape == "cosine":
        return 0.5 - 0.5 * jnp.cos(jnp.pi * x)
    if shape == "linear":
        return x
    raise ValueError(f"edge_shape must be one of {EDGE_SHAPES}, got {shape!r}")


class Sinusoids(eqx.Module):
    """A sum of spatial sinusoids Σ a_i sin(ν_i θ + φ_i). Arrays of shape (n,)."""

    amplitude_Nm: jnp.ndarray
    freq_rad_per_rad: jnp.ndarray
    phase_rad: jnp.ndarray

    def torque_Nm(self, theta_rad):
        theta = jnp.asarray(theta_rad)[..., None]
        terms = self.amplitude_Nm * jnp.sin(self.freq_rad_per_rad * theta + self.phase_rad)
        return jnp.sum(terms, axis=-1)


    def torque_on_grid_Nm(self, theta_start_rad, offsets_rad):
        """Σ a_i sin(ν_i (θ_k + o_j) + φ_i) on the grid θ_k + o_j, shape (n, m).

        Uses sin(x + y) = sin x cos y + cos x sin y, so only n + m sines and cosines are
        evaluated per component instead of n · m (the grid is a product grid).
        """
        nu, amp = self.freq_rad_per_rad, self.amplitude_Nm
        arg = nu * jnp.asarray(theta_start_rad)[:, None] + self.phase_rad  # (n, c)
        off = nu * jnp.asarray(offsets_rad)[:, None]  # (m, c)
        s_a, c_a = (amp * jnp.sin(arg))[:, None, :], (amp * jnp.cos(arg))[:, None, :]
        # Broadcast-and-sum rather than a matmul: under vmap a (n, c) @ (c, m) product
        # becomes a batched dot of tiny matrices, which XLA:CPU runs far slower than this
        # fused elementwise form.
        return jnp.sum(s_a * jnp.cos(off)[None] + c_a * jnp.sin(off)[None], axis=-1)


def sheet_profile(theta, torque, pitch, length, w_in, w_out, first, shape: str):
    """The torque of one sheet train at θ (any broadcastable arrays; ``shape`` static).

    Sheet j (j = 0, 1, …) has its nominal leading edge at θ_j = first + j·pitch and its
    trailing edge at θ_j + length; the entry ramp runs over [θ_j − w_in/2, θ_j + w_in/2]
    and the exit ramp over [θ_j + length − w_out/2, θ_j + length + w_out/2]. The train
    starts with sheet 0: no torque before first − w_in/2 (with first < w_in/2 that is
    before θ = 0, so the first sheet is already partly in the nip at θ = 0).
    """
    rel = theta - (first - 0.5 * w_in)  # from the start of sheet 0's entry ramp
    # rel − P·floor(rel/P) rather than jnp.mod: it vectorises on XLA:CPU (fmod does not).
    phi = rel - pitch * jnp.floor(rel / pitch)
    exit_start = length + 0.5 * (w_in - w_out)
    bump = edge_ramp(phi / w_in, shape) * (1.0 - edge_ramp((phi - exit_start) / w_out, shape))
    return jnp.where(rel >= 0.0, torque * bump, 0.0)


class SheetTrain(eqx.Module):
    """Sheets passing a nip, one entry per train (arrays of shape (n,)).

    Sheet j of a train occupies the nip for θ in [θ0 + jP, θ0 + jP + L] (θ0 =
    ``first_sheet_rad``, L = ``nip_length_rad``); the torque rises over ``entry_width_rad``
    centred on the leading edge and falls over ``exit_width_rad`` centred on the trailing
    edge (:func:`sheet_profile`), so it starts at θ0 − w_in/2. The pitch P follows from
    the paper speed and the page rate: P = ω_r · 60 / pages_per_min (291 rad at 388 rad/s
    and 80 pages/min).
    """

    torque_Nm: jnp.ndarray
    pitch_rad: jnp.ndarray
    nip_length_rad: jnp.ndarray
    entry_width_rad: jnp.ndarray
    exit_width_rad: jnp.ndarray
    first_sheet_rad: jnp.ndarray
    edge_shape: tuple[str, ...] = eqx.field(static=True, default=())

    def torque_Nm_at(self, theta_rad):
        theta = jnp.asarray(theta_rad)
        total = jnp.zeros_like(theta)
        for i, shape in enumerate(self.edge_shape):
            total = total + sheet_profile(
                theta, self.torque_Nm[i], self.pitch_rad[i], self.nip_length_rad[i],
                self.entry_width_rad[i], self.exit_width_rad[i], self.first_sheet_rad[i], shape)
        return total


def check_sheet_geometry(length, w_in, w_out, pitch, where: str) -> None:
    """Raise ValueError unless a sheet train's centred ramps fit (:func:`sheet_profile`).

    The entry ramp must end before the exit ramp starts, w_in/2 + w_out/2 ≤ L (so that
    :meth:`Disturbance.stream` evaluates one ramp per point), and a sheet must have left
    before the next one's entry ramp starts, L + w_in/2 + w_out/2 < pitch.
    """
    half = 0.5 * (w_in + w_out)
    if half > length:
        raise ValueError(
            f"{where}.entry_width_rad: (entry_width_rad + exit_width_rad)/2 = {half:.4g} exceeds "
            f"nip_length_rad = {length:.4g} (the centred entry ramp must end before the exit "
            f"ramp starts)")
    if length + half >= pitch:
        raise ValueError(
            f"{where}.nip_length_rad: nip_length_rad + (entry_width_rad + exit_width_rad)/2 = "
            f"{length + half:.4g} is not below the sheet pitch {pitch:.4g} rad (a sheet must "
            f"have left before the next one enters)")


def _arr(values, dtype=None):
    return jnp.asarray(np.asarray(values, dtype=np.float64).reshape(-1), dtype=dtype)


class Disturbance(eqx.Module):
    """Total disturbance torque d(θ) [N·m]: constant load + sinusoids + sheet trains.

    Build one with :meth:`Disturbance.build` (plain Python numbers) and evaluate it with
    :meth:`torque_Nm`. Every numeric field is a JAX leaf, so batches of disturbances vmap.

    Example:
        >>> d = Disturbance.build(load_Nm=1e-3, sines=[dict(amplitude_Nm=5e-4,
        ...     freq_rad_per_rad=8.0e-3)])
        >>> round(float(d.torque_Nm(0.0)), 9)
        0.001
    """

    load_Nm: jnp.ndarray
    sines: Sinusoids
    sheets: SheetTrain

    @classmethod
    def build(
        cls,
        *,
        load_Nm: float = 0.0,
        sines: Sequence[dict] = (),
        sheets: Sequence[dict] = (),
        speed_rad_s: float | None = None,
    ) -> "Disturbance":
        """Construct from plain numbers.

        Args:
            load_Nm: constant mean load torque d_e.
            sines: dicts with ``amplitude_Nm``, exactly one of ``freq_rad_per_rad`` or
                ``freq_cycles_per_rad``, and optionally ``phase_rad``.
            sheets: dicts with ``pages_per_min``, ``torque_Nm``, ``nip_length_rad``,
                ``entry_width_rad``, ``exit_width_rad`` and optionally ``first_sheet_rad``
                and ``edge_shape``; ``pages_per_min`` needs ``speed_rad_s`` for the pitch.
            speed_rad_s: reference speed, used only for the sheet pitch.
        """
        amp, freq, phase = [], [], []
        for s in sines:
            unknown = set(s) - {"amplitude_Nm", "freq_rad_per_rad", "freq_cycles_per_rad", "phase_rad"}
            if unknown:
                raise ValueError(f"disturbance.sine: unknown key(s) {sorted(unknown)}; the keys are "
                                 "amplitude_Nm, freq_rad_per_rad or freq_cycles_per_rad, phase_rad")
            if ("freq_rad_per_rad" in s) == ("freq_cycles_per_rad" in s):
                raise ValueError(
                    "disturbance.sine needs exactly one of freq_rad_per_rad, freq_cycles_per_rad"
                )
            nu = s.get("freq_rad_per_rad", None)
            if nu is None:
                nu = 2.0 * math.pi * s["freq_cycles_per_rad"]
            amp.append(s["amplitude_Nm"])
            freq.append(nu)
            phase.append(s.get("phase_rad", 0.0))
        cols = {k: [] for k in ("torque", "pitch", "length", "w_in", "w_out", "first")}
        shapes = []
        for i, sh in enumerate(sheets):
            if speed_rad_s is None:
                raise ValueError("disturbance.sheets needs the reference speed for the pitch")
            pitch = speed_rad_s * 60.0 / sh["pages_per_min"]
            check_sheet_geometry(sh["nip_length_rad"], sh["entry_width_rad"], sh["exit_width_rad"],
                                 pitch, f"disturbance.sheets[{i}]")
            cols["torque"].append(sh["torque_Nm"])
            cols["pitch"].append(pitch)
            cols["length"].append(sh["nip_length_rad"])
            cols["w_in"].append(sh["entry_width_rad"])
            cols["w_out"].append(sh["exit_width_rad"])
            cols["first"].append(sh.get("first_sheet_rad", 0.0))
            shapes.append(sh.get("edge_shape", "quintic"))
        return cls(
            load_Nm=jnp.asarray(float(load_Nm)),
            sines=Sinusoids(_arr(amp), _arr(freq), _arr(phase)),
            sheets=SheetTrain(
                torque_Nm=_arr(cols["torque"]),
                pitch_rad=_arr(cols["pitch"]),
                nip_length_rad=_arr(cols["length"]),
                entry_width_rad=_arr(cols["w_in"]),
                exit_width_rad=_arr(cols["w_out"]),
                first_sheet_rad=_arr(cols["first"]),
                edge_shape=tuple(shapes),
            ),
        )

    def torque_on_grid_Nm(self, theta_start_rad, offsets_rad):
        """d on the product grid θ_k + o_j, shape (n, m): what the spatial scan consumes."""
        theta = jnp.asarray(theta_start_rad)[:, None] + jnp.asarray(offsets_rad)[None, :]
        return (
            self.load_Nm
            + self.sines.torque_on_grid_Nm(theta_start_rad, offsets_rad)
            + self.sheets.torque_Nm_at(theta)
        )

    # --- streaming evaluation inside the spatial scan -----------------------------------
    def stream(self, pulse_distance_rad: float, offsets_rad, dtype, scale=1.0):
        """Evaluate scale · d on θ_k + o_j pulse by pulse inside a scan, without a stored grid.

        Returns ``(state0, values, advance)``: ``values(state)`` is a tuple of m arrays,
        scale · d(θ_k + o_j) for each offset o_j, and ``advance(state)`` moves the state
        from θ_k to θ_{k+1} = θ_k + Δθ. ``offsets_rad`` must be a static sequence (or a
        concrete array) of m angles; ``scale`` (e.g. 1/J) is folded into the amplitudes, so
        the loop does not multiply each value again.

        Sinusoids are carried as phasors (sin, cos of ν θ_k + φ) and rotated by ν Δθ each
        pulse: a few multiplications instead of a ``sin`` per stage (rounding grows like
        k · eps, 1e-13 relative after 1e3 pulses in float64). Sheet trains carry their phase
        within the pitch, measured from the start of the train's first entry ramp; before it
        the phase is carried unwrapped (negative), which is what masks the torque there.
        The stored-grid alternative streams 2S + 1 numbers per pulse from memory, which
        measured 3× slower on a 2-core CPU.

        **Why a tuple of scalars per offset.** The rotation constants cos(ν o_j), sin(ν o_j)
        are kept as one scalar per (offset, sinusoid) pair. Under ``vmap`` each becomes its
        own contiguous array over the batch; as one (c, m) table per scenario they became a
        (batch, c, m) array whose column j XLA:CPU read with scalar strided loads in every
        stage kernel: 1.35× slower for the whole loop (one sinusoid plus sheets, S = 6).
        """
        m = len(offsets_rad)
        off = [jnp.asarray(o, dtype) for o in np.asarray(offsets_rad, dtype=np.float64)]
        dth = jnp.asarray(pulse_distance_rad, dtype)
        scale = jnp.asarray(scale, dtype)
        sn = self.sines
        nu = sn.freq_rad_per_rad.astype(dtype)
        amp = sn.amplitude_Nm.astype(dtype) * scale
        phase = sn.phase_rad.astype(dtype)
        n_sines = int(nu.shape[-1])
        cos_off = [[jnp.cos(nu[i] * off[j]) for i in range(n_sines)] for j in range(m)]
        sin_off = [[jnp.sin(nu[i] * off[j]) for i in range(n_sines)] for j in range(m)]
        rot_c, rot_s = jnp.cos(nu * dth), jnp.sin(nu * dth)
        sh = self.sheets
        cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        pitch, w_in, w_out = cast(sh.pitch_rad), cast(sh.entry_width_rad), cast(sh.exit_width_rad)
        torque = cast(sh.torque_Nm) * scale
        # Phases are measured from the start of sheet 0's entry ramp (sheet_profile): the
        # entry ramp is [0, w_in], the exit ramp [exit_start, exit_start + w_out].
        exit_start = cast(sh.nip_length_rad) + 0.5 * (w_in - w_out)
        inv_pitch = 1.0 / pitch
        inv_w_in, inv_w_out = 1.0 / w_in, 1.0 / w_out

        def wrap(p):
            # p mod pitch for p ≥ 0; a negative p (before sheet 0) is left as it is, and
            # gives zero torque below (it is neither leaving nor past the entry ramp start).
            # The max is the whole "has the first sheet come" test, exact for any geometry
            # (gaps shorter than a pulse, first sheets beyond the gap, pitches below Δθ).
            return p - pitch * jnp.floor(jnp.maximum(p, 0.0) * inv_pitch)

        # θ_0 = 0: the phase starts unwrapped at w_in/2 − first (negative until sheet 0).
        phi0 = wrap(0.5 * w_in - cast(sh.first_sheet_rad))
        state0 = (amp * jnp.sin(phase), amp * jnp.cos(phase), phi0)
        load = cast(self.load_Nm) * scale

        def values(state):
            a_sin, a_cos, phi = state
            out = []
            for j in range(m):  # static and short: unrolled multiply-adds per offset
                total = load
                for i in range(n_sines):
                    total = total + a_sin[i] * cos_off[j][i] + a_cos[i] * sin_off[j][i]
                for i, shape in enumerate(sh.edge_shape):
                    p = phi[i] + off[j]
                    p = p - pitch[i] * jnp.floor(jnp.maximum(p, 0.0) * inv_pitch[i])
                    # One ramp per point: the entry ramp has ended before the exit ramp
                    # starts (w_in/2 + w_out/2 ≤ nip_length, checked by build), so this
                    # equals ramp_in · (1 − ramp_out) of sheet_profile exactly, at half the
                    # work; p < 0 gives ramp_in(p/w_in) = 0.
                    leaving = p >= exit_start[i]
                    r = edge_ramp(jnp.where(leaving, (p - exit_start[i]) * inv_w_out[i],
                                            p * inv_w_in[i]), shape)
                    total = total + torque[i] * jnp.where(leaving, 1.0 - r, r)
                out.append(total)
            return tuple(out)

        def advance(state):
            a_sin, a_cos, phi = state
            a_sin, a_cos = a_sin * rot_c + a_cos * rot_s, a_cos * rot_c - a_sin * rot_s
            return a_sin, a_cos, wrap(phi + dth)

        return state0, values, advance

    def torque_Nm(self, theta_rad):
        """d(θ) [N·m] at any array of angles."""
        theta = jnp.asarray(theta_rad)
        return self.load_Nm + self.sines.torque_Nm(theta) + self.sheets.torque_Nm_at(theta)


class GridSpectrumDisturbance(eqx.Module):
    """d(θ) = load + Σ_i a_i sin(ν_i θ + φ_i) + one sheet train, with a *static* ν grid.

    The same torque as the equivalent :class:`~edcjax.disturbances.Disturbance`
    (:meth:`to_disturbance`), evaluated faster on the simulator's θ grid: the frequencies
    are static, so sin(ν_i θ) and cos(ν_i θ) on the grid do not depend on the scenario and
    are computed once per batch; each scenario then contributes one coefficient vector
    (a_i cos φ_i, a_i sin φ_i), and under ``vmap`` the sum becomes a single matrix
    product over the whole batch (7× faster than per-scenario sines with 32 sinusoids).

    Attributes (per scenario; arrays of shape (n_sines,) for amplitude and phase):
        load_Nm: mean load d_e. amplitude_Nm, phase_rad: a_i, φ_i.
        sheet_*: the sheet train (torque, pitch, nip length, entry/exit widths, first sheet
            position), as in :class:`~edcjax.disturbances.SheetTrain`.
        freq_rad_per_rad: ν_i (static). edge_shape: sheet edge shape, None without sheets.
    """

    load_Nm: jnp.ndarray
    amplitude_Nm: jnp.ndarray
    phase_rad: jnp.ndarray
    sheet_torque_Nm: jnp.ndarray
    sheet_pitch_rad: jnp.ndarray
    sheet_nip_length_rad: jnp.ndarray
    sheet_entry_width_rad: jnp.ndarray
    sheet_exit_width_rad: jnp.ndarray
    first_sheet_rad: jnp.ndarray
    freq_rad_per_rad: tuple[float, ...] = eqx.field(static=True, default=())
    edge_shape: str | None = eqx.field(static=True, default=None)

    @classmethod
    def from_spec(cls, dist: dict, speed_rad_s) -> GridSpectrumDisturbance:
        """From a spec's ``disturbance`` table with a realised ``spectrum`` (``freq_rad_per_rad``
        static, ``amplitude_Nm`` and ``phase_rad`` arrays, any of them traced), its fixed
        ``sine`` entries (appended to the grid) and at most one ``sheets`` entry; the leaves
        may be traced (the Monte Carlo space builds its scenarios this way under ``vmap``).
        The sheet pitch is ω_r · (60 / pages_per_min)."""
        sp = dist.get("spectrum") or {}
        freqs = tuple(float(v) for v in sp.get("freq_rad_per_rad", ()))
        dtype = jnp.result_type(float)
        amp = [jnp.reshape(jnp.asarray(sp["amplitude_Nm"]), (-1,))] if freqs else []
        phase = [jnp.reshape(jnp.asarray(sp["phase_rad"]), (-1,))] if freqs else []
        for s in dist.get("sine", ()):
            nu = s.get("freq_rad_per_rad")
            nu = 2.0 * math.pi * s["freq_cycles_per_rad"] if nu is None else nu
            freqs = freqs + (float(nu),)
            amp.append(jnp.reshape(jnp.asarray(s["amplitude_Nm"], dtype), (1,)))
            phase.append(jnp.reshape(jnp.asarray(s.get("phase_rad", 0.0), dtype), (1,)))
        sheets = list(dist.get("sheets", ()))
        if len(sheets) > 1:
            raise ValueError("GridSpectrumDisturbance takes at most one sheet train")
        speed = jnp.asarray(speed_rad_s)
        if sheets:
            sh = sheets[0]
            sheet = {"sheet_torque_Nm": sh["torque_Nm"],
                     "sheet_pitch_rad": speed * (60.0 / sh["pages_per_min"]),
                     "sheet_nip_length_rad": sh["nip_length_rad"],
                     "sheet_entry_width_rad": sh.get("entry_width_rad", 2 * math.pi),
                     "sheet_exit_width_rad": sh.get("exit_width_rad", 2 * math.pi),
                     "first_sheet_rad": sh.get("first_sheet_rad", 0.0)}
            edge = sh.get("edge_shape", "quintic")
        else:
            sheet = {"sheet_torque_Nm": 0.0, "sheet_pitch_rad": 1.0, "sheet_nip_length_rad": 1.0,
                     "sheet_entry_width_rad": 1.0, "sheet_exit_width_rad": 1.0, "first_sheet_rad": 0.0}
            edge = None
        cat = lambda xs: jnp.concatenate(xs) if xs else jnp.zeros((0,), dtype)  # noqa: E731
        return cls(load_Nm=jnp.asarray(dist.get("load_Nm", 0.0), dtype), amplitude_Nm=cat(amp),
                   phase_rad=cat(phase),
                   **{k: jnp.asarray(v, dtype) for k, v in sheet.items()},
                   freq_rad_per_rad=freqs, edge_shape=edge)

    def _coefficients(self, dtype):
        """(a_i cos φ_i, a_i sin φ_i): sin(ν θ + φ) = sin(ν θ) cos φ + cos(ν θ) sin φ."""
        return ((self.amplitude_Nm * jnp.cos(self.phase_rad)).astype(dtype),
                (self.amplitude_Nm * jnp.sin(self.phase_rad)).astype(dtype))

    def _sines_on_shared_grid(self, theta):
        """Σ a_i sin(ν_i θ + φ_i) for a θ grid that is the same for every scenario.

        sin(ν_i θ) and cos(ν_i θ) do not depend on the scenario; the 2-D matrix-vector
        product becomes one (N, 2c) × (2c, B) GEMM under vmap.
        """
        if not self.freq_rad_per_rad:
            return jnp.zeros_like(theta)
        nu = jnp.asarray(self.freq_rad_per_rad, theta.dtype)
        arg = theta.reshape(-1)[:, None] * nu  # (N, c)
        basis = jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)
        cs, cc = self._coefficients(theta.dtype)
        return (basis @ jnp.concatenate([cs, cc])).reshape(theta.shape)

    def _sines(self, theta):
        """Σ a_i sin(ν_i θ + φ_i) at angles that may differ per scenario (the baseline's stages).

        On a linear frequency grid ν_i = ν_0 + i Δν the terms are rotated along with
        z_i = exp(j ν_i θ) = z_0 · w^i, w = exp(j Δν θ): four trigonometric calls per angle
        instead of one per sinusoid (the rounding error grows like i · eps).
        """
        nus = self.freq_rad_per_rad
        if not nus:
            return jnp.zeros_like(theta)
        cs, cc = self._coefficients(theta.dtype)
        step = (nus[-1] - nus[0]) / (len(nus) - 1) if len(nus) > 1 else 0.0
        linear = len(nus) > 2 and all(
            abs((nus[i + 1] - nus[i]) - step) <= 1e-9 * abs(step) for i in range(len(nus) - 1))
        if not linear:
            nu = jnp.asarray(nus, theta.dtype)
            arg = theta[..., None] * nu
            return jnp.sum(cs * jnp.sin(arg) + cc * jnp.cos(arg), axis=-1)
        a0, a1 = nus[0] * theta, step * theta
        re, im = jnp.cos(a0), jnp.sin(a0)
        wr, wi = jnp.cos(a1), jnp.sin(a1)
        acc = cs[..., 0] * im + cc[..., 0] * re
        for i in range(1, len(nus)):  # static, unrolled: a chain of FMAs per scenario
            re, im = re * wr - im * wi, re * wi + im * wr
            acc = acc + cs[..., i] * im + cc[..., i] * re
        return acc

    def _sheets(self, theta):
        if self.edge_shape is None:
            return jnp.zeros_like(theta)
        # The same centred-ramp profile as SheetTrain (edge ramps centred on the edges).
        return sheet_profile(theta, self.sheet_torque_Nm, self.sheet_pitch_rad,
                             self.sheet_nip_length_rad, self.sheet_entry_width_rad,
                             self.sheet_exit_width_rad, self.first_sheet_rad, self.edge_shape)

    def torque_Nm(self, theta_rad):
        """d(θ) [N·m] at any array of angles."""
        theta = jnp.asarray(theta_rad)
        return self.load_Nm + self._sines(theta) + self._sheets(theta)

    def torque_on_grid_Nm(self, theta_start_rad, offsets_rad):
        """d on the product grid θ_k + o_j, shape (n, m): what the spatial scan consumes.

        The grid must be the same for every scenario of a batch (it is: the pulse grid).
        """
        theta = jnp.asarray(theta_start_rad)[:, None] + jnp.asarray(offsets_rad)[None, :]
        return self.load_Nm + self._sines_on_shared_grid(theta) + self._sheets(theta)

    def to_disturbance(self) -> Disturbance:
        """The equivalent :class:`~edcjax.disturbances.Disturbance` (one unbatched scenario)."""
        one = lambda x: jnp.reshape(jnp.asarray(x), (1,))
        dtype = jnp.result_type(self.load_Nm)
        if self.edge_shape is None:
            e = jnp.zeros((0,), dtype)
            sheets = SheetTrain(e, e, e, e, e, e, edge_shape=())
        else:
            sheets = SheetTrain(
                torque_Nm=one(self.sheet_torque_Nm), pitch_rad=one(self.sheet_pitch_rad),
                nip_length_rad=one(self.sheet_nip_length_rad),
                entry_width_rad=one(self.sheet_entry_width_rad),
                exit_width_rad=one(self.sheet_exit_width_rad),
                first_sheet_rad=one(self.first_sheet_rad), edge_shape=(self.edge_shape,),
            )
        return Disturbance(
            load_Nm=jnp.asarray(self.load_Nm),
            sines=Sinusoids(jnp.asarray(self.amplitude_Nm),
                            jnp.asarray(self.freq_rad_per_rad, dtype), jnp.asarray(self.phase_rad)),
            sheets=sheets,
        )

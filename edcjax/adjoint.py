"""One pulse of the spatial RK4 map, and its hand-written discrete adjoint for ``jax.grad``.

Between two pulses the speed deviation Δω and the running time integral τ = ∫ Δω/ω dθ
are advanced by S classical RK4 sub-steps of eq. (3) with the voltage held (see
:mod:`edcjax.spatial`). :func:`rk4_pulse` is that map, differentiated by JAX like any other
function (forward and reverse mode). :func:`rk4_pulse_adjoint` computes the same values
(bit for bit: it runs the same forward code) but carries a ``jax.custom_vjp`` whose
backward pass is the *discrete adjoint* of the RK4 stages, written out by hand.

Why by hand: JAX's reverse mode through the stage chain produced 141 XLA:CPU kernels per
pulse against 74 forward; the stacked state (Δω, τ) turns every slice into a padded
cotangent, and the reciprocal 1/ω is recomputed in several backward kernels (66 divisions
per pulse against 24 forward). The adjoint below works on plain arrays and takes each
stage's reciprocal from the forward pass as a residual: 84 backward kernels per pulse,
and ``jax.grad`` of the benchmark suite's tuning loss at 3.75× the forward pass instead
of 5.9×. The price is forward mode: a ``custom_vjp`` function cannot be
``jax.jvp``'d, so :func:`edcjax.simulate` takes ``adjoint="discrete"`` only on
request (as diffrax's ``RecursiveCheckpointAdjoint`` is reverse-mode only).

The adjoint of one RK4 sub-step (the classical form; the forward's chain of partial
sums is the same map), with stage inputs w_1 = W, w_2 = W + (h/2) k_1, w_3 = W + (h/2) k_2,
w_4 = W + h k_3, slopes k_j = (i_j (g − d_j) − c, w_j i_j), i_j = 1/max(ω_r + w_j, floor)
and weights e = h/6 · (1, 2, 2, 1): given the output cotangents (W̄', T̄'),

    k̄_j,w = e_j W̄' + (stage input cotangent of the next stage) · (its step),  k̄_j,t = e_j T̄'
    ī_j = k̄_j,w (g − d_j) + k̄_j,t w_j
    w̄_j = k̄_j,t i_j − ī_j i_j² [ω_r + w_j > floor]
    W̄ = W̄' + Σ_j w̄_j,   T̄ = T̄'

and the parameters collect ḡ = Σ k̄_j,w i_j, d̄_j = −k̄_j,w i_j, c̄ = −Σ k̄_j,w,
ω̄_r = −Σ ī_j i_j² [·], floor̄ = −Σ ī_j i_j² [not ·], and h̄/6 from the weights and steps.
``tests/test_adjoint.py`` checks it against JAX's own reverse mode.

**The looped form.** Above :data:`SUBSTEP_UNROLL` sub-steps the unrolled chain makes the
program, and XLA's compile time, grow with S; :func:`rk4_pulse_loop` runs the same chain one
sub-step per iteration of an inner ``jax.lax.scan`` (:func:`rk4_substep`, τ carried), and
its discrete adjoint is this adjoint with S = 1 per iteration
(:func:`rk4_substep_adjoint`), transposed around the scan by JAX.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["rk4_pulse", "rk4_pulse_adjoint", "rk4_pulse_loop", "rk4_substep",
           "rk4_substep_adjoint", "ADJOINTS", "SUBSTEP_UNROLL"]

#: ``simulate(scenario, loop, window, adjoint=...)``: "checkpoint" = JAX reverse mode through
#: the rematerialised scan (forward mode works too); "discrete" = the hand-written adjoint
#: (reverse mode only).
ADJOINTS = ("checkpoint", "discrete")

#: The largest sub-step count whose RK4 stages are unrolled into the pulse body
#: (:func:`rk4_pulse`); above it a pulse is an inner ``jax.lax.scan`` over sub-steps
#: (:func:`rk4_pulse_loop`), so the program, and the compile time, no longer grow with S.
#: Measured (2-core CPU, N = 4,096, 600 pulses, interleaved): the looped pulse runs 10 %
#: below the unrolled one at S = 6, 7 % at S = 8 and 5 % at S = 16, while unrolling costs
#: compile time: 3.0 s at S = 6, 3.4 s at 8, 5.4 s at 16 and 21 s at 64 for the forward
#: pass, against 1.6–1.7 s looped at any S (``jax.grad``: 5.7 s at S = 6, 6.3 s at 8,
#: against 3.5–3.9 s). 6 keeps the defaults (``EventDriven(substeps=4)``, 6 in the
#: benchmarks) on the unrolled programs, unchanged; ``EventDriven(substep_unroll=k)`` moves
#: the threshold. The delayed split step (a scenario with ``actuator.delay_s``) loops at any
#: S: unrolled it compiled in 14 s at S = 4 and ran at half the looped rate.
SUBSTEP_UNROLL = 6


@jax.custom_jvp
def _recip(x):
    """1/x, whose derivative −(1/x)² reuses the forward value: JAX's rule for a division
    divides again, and a division is the costliest operation of the loop (lecture 6.3:
    count the operations)."""
    return 1.0 / x


@_recip.defjvp
def _recip_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    r = 1.0 / x
    return r, -(r * r) * dx


def _chain(dw, g, xd, wr, floor, c_damp, sixth, tau0=None):
    """The RK4 chain of :func:`rk4_pulse`; also returns each stage's (input w_j, 1/ω_j).

    ``tau0`` (the looped form, one sub-step at a time) starts τ at a carried value."""
    S = (len(xd) - 1) // 2
    third = 2.0 * sixth
    stages = []

    def f(w, d):
        i = _recip(jnp.maximum(wr + w, floor))
        stages.append((w, i))
        return jnp.stack([i * (g - d) - c_damp, w * i])

    y = jnp.stack([dw, jnp.zeros_like(dw) if tau0 is None else tau0])
    for s in range(S):  # unrolled at trace time: S is static
        d0, dm, d1 = xd[2 * s], xd[2 * s + 1], xd[2 * s + 2]
        y0 = y[0]
        a1 = y + sixth * f(y0, d0)
        a2 = a1 + third * f(3.0 * a1[0] - 2.0 * y0, dm)
        a3 = a2 + third * f(y0 + 1.5 * (a2[0] - a1[0]), dm)
        y = a3 + sixth * f(y0 + 3.0 * (a3[0] - a2[0]), d1)
    return (y[0], y[1]), stages


def rk4_pulse(dw, g, xd, wr, floor, c_damp, sixth):
    """S RK4 sub-steps in θ with the torque term g = k u/(R J) held; returns (Δω', τ').

    ``xd`` holds d/J at the 2S + 1 stage angles (sub-step starts, midpoints, ends);
    ``sixth`` = h/6 with h the sub-step. Classic RK4 on y = (Δω, τ), written as a chain
    of partial sums a_j = y + h Σ_(i≤j) b_i k_i: each stage input is a combination of the
    last two sums (y + h/2 k_1 = 3a_1 − 2y, y + h/2 k_2 = y + 3/2 (a_2 − a_1),
    y + h k_3 = y + 3 (a_3 − a_2)). Algebraically this is the textbook scheme; the point
    is the data flow. A stage value k_i is used once, inside the kernel that forms a_i,
    so XLA:CPU computes a stage, its reciprocal included, in one kernel over the batch
    instead of three (74 instead of about 100 kernels per pulse at S = 6; 1.4× the
    throughput). The differences of partial sums are rounded relative to |Δω|, like the
    increments they replace, not relative to ω, so the float32 path keeps its accuracy.
    """
    return _chain(dw, g, xd, wr, floor, c_damp, sixth)[0]


@jax.custom_vjp
def rk4_pulse_adjoint(dw, g, xd, wr, floor, c_damp, sixth):
    """:func:`rk4_pulse`, with the hand-written discrete adjoint as its reverse mode."""
    return rk4_pulse(dw, g, xd, wr, floor, c_damp, sixth)


def _fwd(dw, g, xd, wr, floor, c_damp, sixth):
    # The residuals are the inputs and every stage's (w_j, 1/ω_j), so the backward pass
    # divides no more. Under simulate's rematerialised scan this runs again inside each
    # backward iteration: nothing is stored across pulses.
    out, stages = _chain(dw, g, xd, wr, floor, c_damp, sixth)
    return out, (g, xd, wr, floor, c_damp, sixth, stages)


def _like(ct, x):
    """Cotangents of broadcast (unbatched) inputs are summed back, in the input's dtype."""
    x = jnp.asarray(x)
    ct = jnp.sum(ct, axis=tuple(range(ct.ndim - x.ndim))) if ct.ndim > x.ndim else ct
    return ct.astype(x.dtype)


def _bwd(res, cts):
    g, xd, wr, floor, c_damp, sixth, stages = res
    ct_W, ct_T = cts
    S = (len(xd) - 1) // 2
    h = 6.0 * sixth
    weights = (1.0, 2.0, 2.0, 1.0)
    steps = (0.5, 0.5, 1.0)  # w_(j+1) = W + steps[j] h k_j,w
    z = jnp.zeros_like(ct_W)
    ct_g, ct_wr, ct_floor, ct_c, ct_sixth = z, z, z, z, z
    ct_d = [z] * len(xd)
    A, B = ct_W, ct_T  # cotangents of the sub-step output (Δω, τ); τ̄ is the same throughout
    for s in reversed(range(S)):
        d_index = (2 * s, 2 * s + 1, 2 * s + 1, 2 * s + 2)
        ct_Win = A
        ct_next = z  # w̄ of the stage after j, to be pushed into k_j,w through its step
        for j in reversed(range(4)):
            w, i = stages[4 * s + j]
            mask = wr + w > floor
            gd = g - xd[d_index[j]]
            kw = i * gd - c_damp
            e = weights[j] * sixth
            ct_kw = e * A
            if j < 3:
                ct_kw = ct_kw + (steps[j] * h) * ct_next
                ct_sixth = ct_sixth + (6.0 * steps[j]) * ct_next * kw
            ct_kt = e * B
            ct_sixth = ct_sixth + weights[j] * (A * kw + B * (w * i))
            ct_i = ct_kw * gd + ct_kt * w
            q = jnp.where(mask, ct_i * (i * i), 0.0)  # ī · (−d(1/x)/dx) where ω > floor
            ct_w = ct_kt * i - q
            ct_g = ct_g + ct_kw * i
            ct_d[d_index[j]] = ct_d[d_index[j]] - ct_kw * i
            ct_c = ct_c - ct_kw
            ct_wr = ct_wr - q
            ct_floor = ct_floor - (ct_i * (i * i) - q)
            ct_Win = ct_Win + ct_w
            ct_next = ct_w
        A = ct_Win

    return (A, _like(ct_g, g), tuple(_like(c, x) for c, x in zip(ct_d, xd)), _like(ct_wr, wr),
            _like(ct_floor, floor), _like(ct_c, c_damp), _like(ct_sixth, sixth))


rk4_pulse_adjoint.defvjp(_fwd, _bwd)


# --- the looped form: one sub-step per iteration of an inner scan --------------------------
def rk4_substep(dw, tau, g, d, wr, floor, c_damp, sixth):
    """One RK4 sub-step of :func:`rk4_pulse` that carries τ: (Δω, τ) → (Δω', τ').

    ``d`` = (d_0, d_m, d_1), d/J at the sub-step's start, midpoint and end. The arithmetic
    is that of one sub-step of the unrolled chain, so S of these in a row give the values
    of :func:`rk4_pulse` (``tests/test_substep_loop.py``)."""
    return _chain(dw, g, tuple(d), wr, floor, c_damp, sixth, tau0=tau)[0]


@jax.custom_vjp
def rk4_substep_adjoint(dw, tau, g, d, wr, floor, c_damp, sixth):
    """:func:`rk4_substep` with the hand-written discrete adjoint of its four stages."""
    return rk4_substep(dw, tau, g, d, wr, floor, c_damp, sixth)


def _sub_fwd(dw, tau, g, d, wr, floor, c_damp, sixth):
    d = tuple(d)
    out, stages = _chain(dw, g, d, wr, floor, c_damp, sixth, tau0=tau)
    return out, ((g, d, wr, floor, c_damp, sixth, stages), tau)


def _sub_bwd(res, cts):
    res, tau = res
    ct = _bwd(res, cts)
    # τ' = τ + (terms without τ): τ̄ = τ̄'.
    return (ct[0], _like(cts[1], tau)) + ct[1:]


rk4_substep_adjoint.defvjp(_sub_fwd, _sub_bwd)


def rk4_pulse_loop(dw, g, stages, wr, floor, c_damp, sixth, substeps: int, *,
                   discrete: bool = False):
    """:func:`rk4_pulse` as an inner ``jax.lax.scan`` over the S sub-steps: O(1) program size.

    ``stages = (state0, d_next)`` streams d/J over the pulse's 2S + 1 stage angles
    θ_start + j h/2 in order: ``d_next(state, j)`` returns (d/J at stage j, the state for
    stage j + 1), j a traced int32 (:mod:`edcjax.spatial` carries rotated sinusoid phasors
    in the state). d is evaluated inside the loop, so nothing of size S is stored or
    unrolled; the scan carries (Δω, τ), the stream state and the sub-step's end value, which
    is the next one's start. Each iteration is :func:`rk4_substep` (``discrete``:
    :func:`rk4_substep_adjoint`, whose reverse mode is the hand-written adjoint of the four
    stages; JAX transposes the scan around it and differentiates the d stream). The values
    equal :func:`rk4_pulse` on the same d to rounding: the same operations in the same order.

    :mod:`edcjax.spatial` uses it for S > :data:`SUBSTEP_UNROLL`: unrolled, the pulse body
    grows by one RK4 sub-step per S and XLA's compile time with it (S = 202: 107 s for
    ``jax.grad``); looped, it stays at a few seconds for any S (benchmarks/suite.py,
    compile-time figure). Below the threshold the unrolled chain is faster.
    """
    sub = rk4_substep_adjoint if discrete else rk4_substep
    state0, d_next = stages
    d0, state = d_next(state0, jnp.asarray(0, jnp.int32))

    def body(carry, s):
        w, t, d_start, st = carry
        j = 2 * s
        d_mid, st = d_next(st, j + 1)
        d_end, st = d_next(st, j + 2)
        w, t = sub(w, t, g, (d_start, d_mid, d_end), wr, floor, c_damp, sixth)
        return (w, t, d_end, st), None

    (w, t, _, _), _ = jax.lax.scan(body, (dw, jnp.zeros_like(dw), d0, state),
                                   jnp.arange(substeps, dtype=jnp.int32))
    return w, t

"""The event-driven loop in the spatial domain: one fixed-step ``jax.lax.scan`` over pulses.

In the spatial domain (eq. 3) the encoder pulses are equidistant, Δθ = 2π/PPR, so the
event-driven controller, which updates at every pulse, becomes a fixed-step discrete loop:

    for each pulse k = 1 … n:
        integrate eq. (3) over [θ_{k−1}, θ_k] with u_{k−1} held (zero-order hold)
        measure t_k; e_t = t_r(θ_k) − t_k (eq. 4); u_k = u_ff + sign · H(ẑ) e_t

**State.** The carry holds the time error δt = t − t_r(θ) (so e_t = −δt) and the speed
deviation Δω = ω − ω_r, never absolute time or absolute speed: t grows without bound and
ω ≈ ω_r, so absolute values waste the float32 mantissa (DESIGN §2). The dynamics are

    dδt/dθ = 1/ω − 1/ω_r = −Δω / (ω ω_r)
    dΔω/dθ = (k u / R − d(θ)) / (J ω) − (k²/R + B) / J

**Integrator.** Classical RK4 with ``substeps`` fixed sub-steps per pulse distance. The
disturbance d(θ)/J at the stage angles (pulse starts, half steps and ends) is streamed
pulse by pulse (:meth:`~edcjax.disturbances.Disturbance.stream`: phasors and a carried sheet
phase) or, for disturbances without a stream, evaluated before the scan on the whole θ
grid, so the scan body has one reciprocal per RK4 stage and no transcendental calls. The time error is integrated with the same RK4 weights
(a quadrature of the stage values of 1/ω), so it is fourth order too. The scheme is
written as a chain of partial sums, one fused kernel per stage on XLA:CPU
(:func:`edcjax.adjoint.rk4_pulse`), and under ``jax.grad`` the scan is rematerialised
pulse by pulse (``jax.checkpoint``) instead of storing every stage. With
``adjoint="discrete"`` each pulse's reverse mode is the hand-written adjoint of the RK4
stages (:func:`edcjax.adjoint.rk4_pulse_adjoint`): 3.75× the forward pass for
``jax.grad`` instead of 5.9× (suite medians), but no forward mode.

**Sub-steps: unrolled, then looped.** Up to :data:`~edcjax.adjoint.SUBSTEP_UNROLL` (6)
sub-steps the RK4 stages are unrolled into the pulse body, as above. Unrolled, the program
grows with S and XLA's compile time with it (S = 202: 107 s), so above the threshold each
pulse is an inner ``jax.lax.scan`` over its sub-steps (:func:`edcjax.adjoint.rk4_pulse_loop`,
the discrete adjoint per sub-step) with d(θ) evaluated inside it: sinusoid phasors rotated
by ν h/2 per stage, sheets at the stage angle, nothing of size S stored (the slot-error
path keeps only each pulse's true start angle). Compile time then stays at 2–3 s for any S
(benchmarks/suite.py). The delayed split step loops at any S.

**Failure as data.** If ω falls below ``min_speed_fraction · ω_r`` (stall or reversal:
``STALLED``), rises above ``max_speed_fraction · ω_r`` (a runaway: ``OVERSPEED``; checked
at every pulse, as the time-driven baseline checks at every sample) or the state turns
non-finite, the scenario gets a :class:`~edcjax.status.Status` code, its state is
frozen at the last good pulse, and the rest of the batch is
untouched. 1/ω is evaluated at max(ω, ½ · threshold) so that no stage can produce inf
on the way to a stall (which also keeps gradients finite).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .adjoint import ADJOINTS, SUBSTEP_UNROLL, rk4_pulse, rk4_pulse_adjoint, rk4_pulse_loop
from .disturbances import Disturbance
from .scenario import Scenario
from .sharding import cpu_block_size, shard_batch
from .status import Status

__all__ = ["simulate", "EDCResult", "EDCSummary", "EDCTrace"]


class EDCTrace(eqx.Module):
    """Per-pulse trace, arrays of shape (..., n_pulses); row k is pulse k = 1 … n.

    ``u_V`` is the voltage computed at the pulse and held until the next one.
    """

    pulse: jnp.ndarray
    theta_rad: jnp.ndarray
    t_s: jnp.ndarray
    omega_rad_s: jnp.ndarray
    u_V: jnp.ndarray
    time_error_s: jnp.ndarray  # e_t = t_r − t_m, eq. (4)
    position_error_rad: jnp.ndarray  # e_θ = −ω_r e_t, eq. (5)


class EDCSummary(eqx.Module):
    """Per-scenario summary over the printing window (pulses k > settle_pulses).

    Attributes:
        deviation_rad: max |e_θ − mean(e_θ)| over the window: the print-quality metric.
        mean_position_error_rad: mean e_θ over the window (the constant offset, invisible
            in print).
        update_rate_Hz: average control-update (pulse) rate over the window.
        status: :class:`~edcjax.status.Status` code (0 = ok).
        failed_at_pulse: first pulse at which the scenario failed (-1 if it did not).
        n_window_pulses: pulses that entered the window statistics.
        u_min_V, u_max_V: extremes of the applied voltage over the whole run.
        saturated_fraction: fraction of pulses at which the voltage limit clipped u.

    For a failed scenario the statistics cover the window pulses before the failure;
    they are finite, and the status says not to trust them.
    """

    deviation_rad: jnp.ndarray
    mean_position_error_rad: jnp.ndarray
    update_rate_Hz: jnp.ndarray
    status: jnp.ndarray
    failed_at_pulse: jnp.ndarray
    n_window_pulses: jnp.ndarray
    u_min_V: jnp.ndarray
    u_max_V: jnp.ndarray
    saturated_fraction: jnp.ndarray


class EDCResult(eqx.Module):
    summary: EDCSummary
    trace: EDCTrace | None

    def summary_frame(self):
        """The summary as a pandas DataFrame (one row per scenario)."""
        import pandas as pd

        from .status import status_message

        cols = {
            name: np.atleast_1d(np.asarray(getattr(self.summary, name)))
            for name in EDCSummary.__dataclass_fields__
        }
        frame = pd.DataFrame(cols)
        frame["status_message"] = status_message(frame["status"].to_numpy())
        frame.index.name = "scenario"
        return frame

    def trace_frame(self, scenario: int | None = None):
        """The trace as a pandas DataFrame with the CLI's columns (one scenario)."""
        import pandas as pd

        if self.trace is None:
            raise ValueError("this result has no trace; simulate with trace=True")
        arrays = {name: np.asarray(getattr(self.trace, name)) for name in EDCTrace.__dataclass_fields__}
        if arrays["pulse"].ndim > 1:
            if scenario is None:
                raise ValueError("batched result: pass scenario=<index>")
            arrays = {k: v[scenario] for k, v in arrays.items()}
        return pd.DataFrame(arrays)


def _control(b, a, sign, uff, unit_s, dt, e_hist, v_hist):
    """u = u_ff + sign · H(ẑ) e_t, H in direct form (lecture 6.3.2).

    ``b`` holds the numerator over powers of ẑ⁻¹, ``a`` the denominator without a0 = 1;
    ``e_hist`` and ``v_hist`` are the past inputs and outputs (tuples, newest first).
    """
    e = dt * (-1.0 / unit_s)  # e_t = t_r − t_m = −δt, in controller time units
    # Explicit sums over the (static, short) histories: under vmap a dot would become a
    # batched matmul that XLA cannot fuse with the rest of the step.
    v = b[0] * e
    for i in range(len(e_hist)):
        v = v + b[i + 1] * e_hist[i]
    for i in range(len(v_hist)):
        v = v - a[i] * v_hist[i]
    u = uff + sign * v
    e_hist = (e,) + tuple(e_hist[:-1]) if e_hist else ()
    v_hist = (v,) + tuple(v_hist[:-1]) if v_hist else ()
    return u, e_hist, v_hist


def _control_state_space(b, a, sign, uff, unit_s, dt, state, _unused=()):
    """The same H(ẑ) as a state-space form that computes the output first (lecture 6.3.5).

    Observable canonical form: v = b0 e + s1 is written at once (one multiplication and
    one addition before the output), then s_i ← s_{i+1} + b_i e − a_i v updates the state.
    """
    e = dt * (-1.0 / unit_s)
    n = len(state)
    v = b[0] * e + (state[0] if n else 0.0)
    u = uff + sign * v
    new = []
    for i in range(n):
        bi = b[i + 1] if i + 1 < b.shape[0] else 0.0
        ai = a[i] if i < a.shape[0] else 0.0
        nxt = state[i + 1] if i + 1 < n else 0.0
        new.append(nxt + bi * e - ai * v)
    return u, tuple(new), ()


REALISATIONS = ("direct", "state_space")


def _simulate_one(
    sc: Scenario,
    n_pulses: int,
    settle_pulses: int,
    substeps: int,
    trace: bool,
    min_speed_fraction: float,
    realisation: str = "direct",
    delay_s=None,
    slot_errors_rad=None,
    timer_resolution_s: float = 0.0,
    inductance_H=None,
    voltage_limit_V=None,
    anti_windup: bool = True,
    adjoint: str = "checkpoint",
    max_speed_fraction: float = 3.0,
    substep_unroll: int | None = None,
):
    dtype = jnp.result_type(sc.initial_speed_rad_s)
    S = substeps
    # Up to SUBSTEP_UNROLL sub-steps the RK4 stages are unrolled into the pulse body (the
    # fastest form); beyond it each pulse is an inner scan over sub-steps with d(θ) evaluated
    # inside it, so the program's size and compile time do not grow with S (edcjax.adjoint).
    if substep_unroll is None:
        # The delayed split step evaluates d(θ) at state-dependent angles in the time-domain
        # part: unrolled, it compiled slowest (S = 4: 14 s, S = 6: 28 s) and ran at half the
        # looped rate (S = 4, N = 4,096), so it loops at any S.
        substep_unroll = 0 if delay_s is not None else SUBSTEP_UNROLL
    looped = S > substep_unroll
    dth = 2.0 * math.pi / sc.ppr
    h = dth / S
    m = sc.motor
    wr = jnp.asarray(sc.reference.speed_rad_s, dtype)
    inv_wr = 1.0 / wr
    J = m.inertia_kgm2

    # The whole θ grid is known in advance: pulse starts, half steps and ends.
    slots = slot_errors_rad is not None
    streaming = (delay_s is None and not slots and not looped
                 and hasattr(sc.disturbance, "stream"))
    if slots and looped:
        # As below, but the scan gets each pulse's true start angle instead of d on the grid
        # (n × (2S + 1) values): d is evaluated inside the sub-step loop.
        eps = jnp.asarray(slot_errors_rad, dtype)
        k_idx = jnp.arange(n_pulses + 1)
        theta_true = k_idx.astype(dtype) * jnp.asarray(dth, dtype) + eps[k_idx % sc.ppr] - eps[0]
        lengths = theta_true[1:] - theta_true[:-1]
        xs = (theta_true[:-1], lengths / S,
              (lengths - jnp.asarray(dth, dtype)) / jnp.asarray(sc.reference.speed_rad_s, dtype),
              eps[k_idx[1:] % sc.ppr] - eps[0])
        d_state0 = ()
    elif slots:
        # Encoder slot errors: pulse k sits at θ_k = kΔθ + ε_(k mod PPR) − ε_0, so the
        # pulse distances vary, but are known in advance: the step stays fixed in count,
        # with a per-pulse sub-step h_k carried in xs together with d on the true grid.
        eps = jnp.asarray(slot_errors_rad, dtype)
        k_idx = jnp.arange(n_pulses + 1)
        theta_true = k_idx.astype(dtype) * jnp.asarray(dth, dtype) + eps[k_idx % sc.ppr] - eps[0]
        lengths = theta_true[1:] - theta_true[:-1]
        hk = lengths / S
        grid = theta_true[:-1, None] + jnp.arange(2 * S + 1, dtype=dtype)[None, :] * (0.5 * hk[:, None])
        xs = ((sc.disturbance.torque_Nm(grid) / J).astype(dtype), hk,
              (lengths - jnp.asarray(dth, dtype)) / jnp.asarray(sc.reference.speed_rad_s, dtype),
              eps[k_idx[1:] % sc.ppr] - eps[0])
        d_state0 = ()
    elif streaming:
        # d(θ)/J evaluated pulse by pulse inside the scan (Disturbance.stream): no stored
        # grid, which is what limits the loop's speed on a CPU.
        # A pulse's last stage angle is the next pulse's first, so the scan carries that
        # value and the stream evaluates the 2S new angles θ_k + j h/2, j = 1 … 2S.
        inv_J = 1.0 / J
        s0, d_values, d_advance = sc.disturbance.stream(
            dth, [j * 0.5 * h for j in range(1, 2 * S + 1)], dtype, scale=inv_J)
        d_state0 = (s0, (sc.disturbance.torque_Nm(0.0) * inv_J).astype(dtype))
        xs = None
    elif delay_s is None and looped:
        d_state0 = ()
        xs = None  # looped: d(θ) at the stage angles is evaluated inside the sub-step loop
    elif delay_s is None:
        # Disturbances without a stream method are evaluated on the whole θ grid first.
        d_state0 = ()
        theta_start = jnp.arange(n_pulses, dtype=dtype) * jnp.asarray(dth, dtype)
        offsets = jnp.arange(2 * S + 1, dtype=dtype) * jnp.asarray(0.5 * h, dtype)
        # Each pulse's last stage angle is also the next pulse's first; evaluating it twice
        # is cheaper than stitching the grid together (measured: the concatenation costs
        # a third of the scan's time on XLA:CPU).
        xs = (sc.disturbance.torque_on_grid_Nm(theta_start, offsets) / J).astype(dtype)
    else:
        d_state0 = ()
        xs = None  # the split point is state dependent: d(θ) is evaluated in the scan

    c_damp = (m.total_damping_Nms_per_rad / J).astype(dtype)
    c_volt = (m.voltage_to_torque_Nm_per_V / J).astype(dtype)
    b, a = sc.controller.coefficients(wr)
    b, a = b.astype(dtype), a.astype(dtype)
    sign = sc.controller.sign
    unit_s = sc.controller.error_time_unit_s
    uff = (sc.feedforward_gain_V_s_per_rad * wr).astype(dtype)
    thr = min_speed_fraction * wr
    thr_hi = max_speed_fraction * wr  # over-speed: ω > max_speed_fraction · ω_r
    floor = 0.5 * thr
    h_ = jnp.asarray(h, dtype)
    half = 0.5 * h_
    sixth = h_ / 6.0

    n_e, n_v = sc.controller.order
    zero = jnp.zeros((), dtype)
    dt0 = zero
    dw0 = (sc.initial_speed_rad_s - wr).astype(dtype)
    if realisation == "direct":
        control = functools.partial(_control, b, a, sign, uff, unit_s)
        hist0 = ((zero,) * n_e, (zero,) * n_v)
    else:
        control = functools.partial(_control_state_space, b, a, sign, uff, unit_s)
        hist0 = ((zero,) * max(n_e, n_v), ())
    def limit(u, e_h, v_h):
        """Clip u to the supply; with anti-windup the controller remembers the *applied*
        output: the direct form stores it as v_k, the state-space form corrects its state
        by −a_i (v_applied − v), so an integrator (a pole at ẑ = 1) cannot wind up."""
        if voltage_limit_V is None:
            return u, e_h, v_h
        u_clip = jnp.clip(u, -voltage_limit_V, voltage_limit_V)
        if anti_windup:
            dv = sign * (u_clip - u)  # v = sign (u − u_ff), sign = ±1
            if realisation == "direct":
                v_h = (v_h[0] + dv,) + tuple(v_h[1:]) if v_h else v_h
            else:
                e_h = tuple(s_ - a[i] * dv if i < a.shape[0] else s_ for i, s_ in enumerate(e_h))
        return u_clip, e_h, v_h

    u0, e_hist0, v_hist0 = limit(*control(dt0, *hist0))

    pulse_map = rk4_pulse_adjoint if adjoint == "discrete" else rk4_pulse

    def integrate(dt, dw, u, xd, h_=h_, half=half, sixth=sixth):
        """S RK4 sub-steps of size h_ in θ with u held; xd = d/J at the stage angles.

        :func:`~edcjax.adjoint.rk4_pulse` on y = (Δω, τ), τ the running integral of Δω/ω,
        so that δt_new = δt − τ/ω_r. ``adjoint="discrete"`` swaps in the same map with the
        hand-written adjoint as its reverse mode. Looped (S > SUBSTEP_UNROLL), ``xd`` is the
        stage stream of ``stages_at`` and the pulse is
        :func:`~edcjax.adjoint.rk4_pulse_loop`.
        """
        # Only the weight h/6 enters; h_ and half are accepted for the signature that
        # integrate_L shares (integ() passes the same keywords to both).
        if looped:
            dw_new, tau = rk4_pulse_loop(dw, c_volt * u, xd, wr, floor, c_damp, sixth, S,
                                         discrete=adjoint == "discrete")
        else:
            dw_new, tau = pulse_map(dw, c_volt * u, tuple(xd[j] for j in range(2 * S + 1)),
                                    wr, floor, c_damp, sixth)
        return dt - inv_wr * tau, dw_new

    def sine_phasors(theta_start, step):
        """Per sinusoid of a Disturbance: the phasor d/J · (sin, cos) of ν θ_start + φ, and
        the rotation (cos, sin) of ν · step. One scalar each, not (c,) arrays: under vmap a
        (batch, c) array and its sum measured 2× the cost of the looped pulse (as in
        ``Disturbance.stream``)."""
        sn = sc.disturbance.sines
        phasors, rot = [], []
        for i in range(int(jnp.shape(sn.freq_rad_per_rad)[-1])):
            nu = jnp.asarray(sn.freq_rad_per_rad[..., i], dtype)
            amp = jnp.asarray(sn.amplitude_Nm[..., i], dtype) / J
            arg = nu * theta_start + jnp.asarray(sn.phase_rad[..., i], dtype)
            phasors.append((amp * jnp.sin(arg), amp * jnp.cos(arg)))
            rot.append((jnp.cos(nu * step), jnp.sin(nu * step)))
        return tuple(phasors), tuple(rot)

    def rotate(phasors, rot):
        return tuple((a_sin * c + a_cos * s_, a_cos * c - a_sin * s_)
                     for (a_sin, a_cos), (c, s_) in zip(phasors, rot))

    def stages_at(theta_start, half_step, phasors=None, rot=None):
        """Looped path: d/J at the stage angles θ_start + j · h/2, j = 0 … 2S, in order, as
        ``(state0, d_next)`` for :func:`~edcjax.adjoint.rk4_pulse_loop` (j traced).

        For a :class:`~edcjax.disturbances.Disturbance` the sinusoids are phasors, rotated by
        ν h/2 per stage (a ``sin`` per stage measured 3× the cost of the rest of the looped
        pulse; rounding: 2S rotations, reset every pulse). ``phasors`` at θ_start and ``rot``
        are carried and precomputed on the streamed path (rotated by ν Δθ per pulse, as
        ``Disturbance.stream`` does); otherwise they cost a sin and a cos per pulse. Load and
        sheets are evaluated at the angle (``SheetTrain.torque_Nm_at``). Other disturbances:
        ``torque_Nm`` at each angle.
        """
        dist = sc.disturbance
        inv_J = 1.0 / J

        def angle(j):  # the stored grid's angles: start + j · (h/2)
            return theta_start + j.astype(dtype) * half_step

        if type(dist) is not Disturbance:
            return (), lambda st, j: ((dist.torque_Nm(angle(j)) * inv_J).astype(dtype), st)
        if phasors is None:
            phasors, rot = sine_phasors(theta_start, half_step)
        load = jnp.asarray(dist.load_Nm, dtype) * inv_J

        def d_next(phasors, j):
            d = load + dist.sheets.torque_Nm_at(angle(j)) * inv_J
            for a_sin, _ in phasors:
                d = d + a_sin
            return d.astype(dtype), rotate(phasors, rot)

        return phasors, d_next

    # The looped streamed path carries the sinusoid phasors at the pulse start.
    carry_phasors = (looped and not slots and delay_s is None
                     and type(sc.disturbance) is Disturbance)
    if carry_phasors:
        d_state0, rot_half = sine_phasors(zero, half)
        rot_pulse = sine_phasors(zero, jnp.asarray(dth, dtype))[1]

    has_L = inductance_H is not None
    if has_L:
        L = jnp.asarray(inductance_H, dtype)
        k_t = m.torque_constant_Nm_per_A
        c_cur = (k_t / J).astype(dtype)  # torque per amp / J
        c_visc = (m.damping_Nms_per_rad / J).astype(dtype)
        inv_L = 1.0 / L
        R_ = m.resistance_ohm

    def integrate_L(dt, dw, cur, u, xd, h_=h_, half=half, sixth=sixth):
        """Third-order motor with armature inductance (issue 6), spatial form::

            dΔω/dθ = (k i − B ω − d) / (J ω),   di/dθ = (u − R i − k ω) / (L ω)

        RK4 on (Δω, i); the time error is integrated with the same stage values of 1/ω.
        Explicit RK4 needs h · R/(L ω) < 2.7: :func:`simulate` checks the sub-step count.
        """
        tau = zero

        def f(w, i, d):
            inv = 1.0 / jnp.maximum(wr + w, floor)
            return inv, inv * (c_cur * i - c_visc * (wr + w) - d), inv * inv_L * (u - R_ * i - k_t * (wr + w))

        def sub(dw, cur, tau, d0, dm, d1):
            i1, a1, b1 = f(dw, cur, d0)
            w2, c2 = dw + half * a1, cur + half * b1
            i2, a2, b2 = f(w2, c2, dm)
            w3, c3 = dw + half * a2, cur + half * b2
            i3, a3, b3 = f(w3, c3, dm)
            w4, c4 = dw + h_ * a3, cur + h_ * b3
            i4, a4, b4 = f(w4, c4, d1)
            tau = tau + (dw * i1 + 2.0 * (w2 * i2 + w3 * i3) + w4 * i4)
            dw = dw + sixth * (a1 + 2.0 * (a2 + a3) + a4)
            cur = cur + sixth * (b1 + 2.0 * (b2 + b3) + b4)
            return dw, cur, tau

        if looped:  # xd = stages_at(...): one sub-step per iteration, d evaluated inside
            st0, d_next = xd
            d0, st0 = d_next(st0, jnp.asarray(0, jnp.int32))

            def body(carry, s_):
                dw, cur, tau, d0, st = carry
                dm, st = d_next(st, 2 * s_ + 1)
                d1, st = d_next(st, 2 * s_ + 2)
                dw, cur, tau = sub(dw, cur, tau, d0, dm, d1)
                return (dw, cur, tau, d1, st), None

            (dw, cur, tau, _, _), _ = jax.lax.scan(
                body, (dw, cur, jnp.zeros_like(dw), d0, st0), jnp.arange(S, dtype=jnp.int32))
        else:
            for s in range(S):
                dw, cur, tau = sub(dw, cur, tau, xd[2 * s], xd[2 * s + 1], xd[2 * s + 2])
        return dt - inv_wr * sixth * tau, dw, cur

    delay = None if delay_s is None else jnp.asarray(delay_s, dtype)
    dist = sc.disturbance

    def delayed_interval(dt, dw, u_old, u_new, k_prev):
        """One pulse interval when the u computed at pulse k−1 acts only τ later.

        [t_{k−1}, t_{k−1} + τ]: u_old still acts. This part has a known *duration*, so it
        is integrated in the time domain (RK4 in t, S sub-steps), giving the angle φ
        covered during the delay. [θ_{k−1} + φ, θ_k]: u_new acts, integrated in the
        spatial domain with S sub-steps of (Δθ − φ)/S. The split point depends on the
        state; the number of steps is fixed. The disturbance is evaluated inside the
        scan here, at the state-dependent angles.
        """
        theta0 = k_prev.astype(dtype) * dth
        tau_t = delay / S
        g_old = c_volt * u_old

        def f_t(phi, w):  # time domain, eq. (1), in deviation form
            d = dist.torque_Nm(theta0 + phi) / J
            return wr + w, g_old - c_damp * (wr + w) - d

        def sub_t(phi, w):
            a1, b1 = f_t(phi, w)
            a2, b2 = f_t(phi + 0.5 * tau_t * a1, w + 0.5 * tau_t * b1)
            a3, b3 = f_t(phi + 0.5 * tau_t * a2, w + 0.5 * tau_t * b2)
            a4, b4 = f_t(phi + tau_t * a3, w + tau_t * b3)
            phi = phi + tau_t / 6.0 * (a1 + 2.0 * (a2 + a3) + a4)
            w = w + tau_t / 6.0 * (b1 + 2.0 * (b2 + b3) + b4)
            return phi, w

        phi, w = zero, dw
        if looped:
            phi, w = jax.lax.fori_loop(0, S, lambda _, c: sub_t(*c), (phi, w))
        else:
            for _ in range(S):
                phi, w = sub_t(phi, w)
        # The pulse must not arrive before the delay is over (validated: τ < period);
        # clamp so that an overspeeding scenario stays finite.
        phi = jnp.clip(phi, 0.0, dth)
        dt = dt + delay - phi * inv_wr  # δt advances by τ − φ/ω_r over the delay
        h2 = (dth - phi) / S
        if looped:
            xd = stages_at(theta0 + phi, 0.5 * h2)
        else:
            offs = jnp.arange(2 * S + 1, dtype=dtype) * (0.5 * h2)
            xd = dist.torque_Nm(theta0 + phi + offs) / J
        return integrate(dt, w, u_new, xd, h_=h2, half=0.5 * h2, sixth=h2 / 6.0)

    def step(carry, x):
        (dt, dw, e_hist, v_hist, u, u_prev, status, failed_at, pulse,
         s_sum, s_max, s_min, count, dt_first, u_min, u_max, d_state, cur, n_sat) = carry
        pulse = pulse + 1
        cur_new = cur
        if has_L:
            def integ(dt, dw, u, xd, **kw):
                out = integrate_L(dt, dw, cur[0], u, xd, **kw)
                return out[0], out[1], (out[2],)
        else:
            def integ(dt, dw, u, xd, **kw):
                return integrate(dt, dw, u, xd, **kw) + (cur,)
        if slots:
            xd, hk, extra_dt, _ = x
            if looped:  # xs holds the pulse's true start angle
                xd = stages_at(xd, 0.5 * hk)
            dt_new, dw_new, cur_new = integ(dt, dw, u, xd, h_=hk, half=0.5 * hk, sixth=hk / 6.0)
            dt_new = dt_new + extra_dt  # (true pulse distance − Δθ) / ω_r of the reference
        elif streaming:
            s_state, d_first = d_state
            xd = (d_first,) + d_values(s_state)
            dt_new, dw_new, cur_new = integ(dt, dw, u, xd)
            d_state = (d_advance(s_state), xd[-1])
        elif delay is None and looped:
            theta0 = (pulse - 1).astype(dtype) * jnp.asarray(dth, dtype)
            if carry_phasors:
                stages = stages_at(theta0, half, d_state, rot_half)
                dt_new, dw_new, cur_new = integ(dt, dw, u, stages)
                d_state = rotate(d_state, rot_pulse)
            else:
                dt_new, dw_new, cur_new = integ(dt, dw, u, stages_at(theta0, half))
        elif delay is None:
            dt_new, dw_new, cur_new = integ(dt, dw, u, x)
        else:
            dt_new, dw_new = delayed_interval(dt, dw, u_prev[0], u, pulse - 1)
        finite = jnp.isfinite(dt_new) & jnp.isfinite(dw_new)
        for c_ in cur_new:
            finite = finite & jnp.isfinite(c_)
        fast_enough = wr + dw_new > thr
        not_too_fast = wr + dw_new <= thr_hi
        still_ok = status == Status.OK
        good = still_ok & finite & fast_enough & not_too_fast
        new_status = jnp.where(
            still_ok & ~good,
            jnp.where(finite, jnp.where(fast_enough, Status.OVERSPEED, Status.STALLED),
                      Status.NONFINITE),
            status,
        ).astype(status.dtype)
        failed_at = jnp.where(still_ok & ~good, pulse, failed_at)
        dt = jnp.where(good, dt_new, dt)
        dw = jnp.where(good, dw_new, dw)
        if timer_resolution_s > 0.0:
            # The pulse is time-stamped by a timer of finite resolution: the controller sees
            # the quantised measured time t_m = res · round(t / res).
            t_ref = pulse.astype(dtype) * jnp.asarray(dth, dtype) * inv_wr
            t_meas = timer_resolution_s * jnp.round((t_ref + dt) / timer_resolution_s)
            dt_seen = t_meas - t_ref
        else:
            dt_seen = dt
        u_new, e_new, v_new = control(dt_seen, e_hist, v_hist)
        cur = tuple(jnp.where(good, a_, b_) for a_, b_ in zip(cur_new, cur))
        if voltage_limit_V is not None:
            # Supply limit: the applied voltage is clipped (H_c1/H_c2 have no integrator;
            # a generic tf with one gets anti-windup, see limit()).
            n_sat = n_sat + (good & (jnp.abs(u_new) > voltage_limit_V)).astype(n_sat.dtype)
            u_new, e_new, v_new = limit(u_new, e_new, v_new)
        # The previous u is only needed while a delay keeps it acting into the next step;
        # without a delay it is not carried at all (a dead loop value still costs).
        u_prev = (u,) if delay is not None else ()
        u = jnp.where(good, u_new, u)
        e_hist = tuple(jnp.where(good, x, y) for x, y in zip(e_new, e_hist))
        v_hist = tuple(jnp.where(good, x, y) for x, y in zip(v_new, v_hist))

        e_theta = wr * dt  # e_θ = −ω_r e_t = ω_r δt, eq. (5)
        if slots:
            # The print sees the true position: subtract the slot's angular error.
            e_theta = e_theta - jnp.where(good, x[3], 0.0)
        in_window = good & (pulse > settle_pulses)
        s_sum = s_sum + jnp.where(in_window, e_theta, 0.0)
        s_max = jnp.where(in_window, jnp.maximum(s_max, e_theta), s_max)
        s_min = jnp.where(in_window, jnp.minimum(s_min, e_theta), s_min)
        dt_first = jnp.where(in_window & (count == 0), dt, dt_first)
        count = count + in_window.astype(count.dtype)
        u_min = jnp.where(good, jnp.minimum(u_min, u), u_min)
        u_max = jnp.where(good, jnp.maximum(u_max, u), u_max)
        carry = (dt, dw, e_hist, v_hist, u, u_prev, new_status, failed_at, pulse,
                 s_sum, s_max, s_min, count, dt_first, u_min, u_max, d_state, cur, n_sat)
        return carry, ((dt, dw, u) if trace else None)

    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    carry0 = (
        dt0, dw0, e_hist0, v_hist0, u0, (u0,) if delay is not None else (),
        jnp.asarray(Status.OK, jnp.int32), jnp.asarray(-1, jnp.int32), jnp.asarray(0, jnp.int32),
        zero, -big, big, jnp.asarray(0, jnp.int32), zero, u0, u0, d_state0,
        # armature current at pulse 0: steady state of the electrical equation
        ((u0 - m.torque_constant_Nm_per_A * sc.initial_speed_rad_s) / m.resistance_ohm,) if has_L else (),
        jnp.asarray(0, jnp.int32),
    )
    # jax.grad through the scan: the backward pass recomputes each pulse from its carry
    # instead of storing every RK4 stage's residuals (about a hundred batch arrays per
    # pulse, streamed through memory). 1,000 scenarios × 600 pulses: 1.25 s → 0.24 s per
    # gradient. Saving the sub-step states or the disturbance values as well measured no
    # faster. A no-op without differentiation.
    step = jax.checkpoint(step, prevent_cse=False)
    # unroll=1: unrolling pulses gained nothing on a CPU (1, 2, 4, 8 measured) and
    # multiplies the compile time of the gradient.
    carry, ys = jax.lax.scan(step, carry0, xs, length=n_pulses)
    (dt, _, _, _, _, _, status, failed_at, _, s_sum, s_max, s_min, count, dt_first,
     u_min, u_max, _, _, n_sat) = carry

    n = jnp.maximum(count, 1).astype(dtype)
    mean = s_sum / n
    deviation = jnp.where(count > 0, jnp.maximum(s_max - mean, mean - s_min), zero)
    # Average pulse rate over the window: (count − 1) pulse distances in t_last − t_first.
    span_s = (count - 1).astype(dtype) * dth * inv_wr + (dt - dt_first)
    rate = jnp.where(count > 1, (count - 1).astype(dtype) / jnp.where(count > 1, span_s, 1.0), zero)
    summary = EDCSummary(
        deviation_rad=deviation,
        mean_position_error_rad=jnp.where(count > 0, mean, zero),
        update_rate_Hz=rate,
        status=status,
        failed_at_pulse=failed_at,
        n_window_pulses=count,
        u_min_V=u_min,
        u_max_V=u_max,
        saturated_fraction=n_sat.astype(dtype) / n_pulses,
    )
    tr = None
    if trace:
        dts, dws, us = ys
        slot_offset = xs[3] if slots else 0.0
        pulses = jnp.arange(1, n_pulses + 1, dtype=jnp.int32)
        theta = pulses.astype(dtype) * jnp.asarray(dth, dtype)
        tr = EDCTrace(
            pulse=pulses,
            theta_rad=theta,
            t_s=theta * inv_wr + dts,
            omega_rad_s=wr + dws,
            u_V=us,
            time_error_s=-dts,
            position_error_rad=wr * dts - slot_offset,
        )
    return EDCResult(summary=summary, trace=tr)


@functools.partial(
    jax.jit,
    static_argnames=("n_pulses", "settle_pulses", "substeps", "trace", "min_speed_fraction",
                     "batched", "realisation", "timer_resolution_s", "voltage_limit_V",
                     "anti_windup", "adjoint", "max_speed_fraction", "substep_unroll"),
)
def _simulate_jit(scenario, delay_s, slot_errors_rad, inductance_H, *, n_pulses, settle_pulses,
                  substeps, trace, min_speed_fraction, batched, realisation, timer_resolution_s,
                  voltage_limit_V, anti_windup=True, adjoint="checkpoint", max_speed_fraction=3.0,
                  substep_unroll=None):
    fn = functools.partial(
        _simulate_one,
        n_pulses=n_pulses,
        settle_pulses=settle_pulses,
        substeps=substeps,
        trace=trace,
        min_speed_fraction=min_speed_fraction,
        realisation=realisation,
        delay_s=delay_s,
        timer_resolution_s=timer_resolution_s,
        inductance_H=inductance_H,
        voltage_limit_V=voltage_limit_V,
        anti_windup=anti_windup,
        adjoint=adjoint,
        max_speed_fraction=max_speed_fraction,
        substep_unroll=substep_unroll,
    )
    if not batched:
        return fn(scenario, slot_errors_rad=slot_errors_rad)
    if slot_errors_rad is not None and jnp.ndim(slot_errors_rad) == 2:
        return jax.vmap(lambda sc, e: fn(sc, slot_errors_rad=e))(scenario, slot_errors_rad)
    return jax.vmap(lambda sc: fn(sc, slot_errors_rad=slot_errors_rad))(scenario)


def simulate(
    scenario: Scenario,
    *,
    n_pulses: int,
    settle_pulses: int = 0,
    substeps: int = 4,
    trace: bool = True,
    min_speed_fraction: float = 0.1,
    max_speed_fraction: float = 3.0,
    delay_s: float = 0.0,
    realisation: str = "direct",
    allow_delay_beyond_period: bool = False,
    slot_errors_rad=None,
    timer_resolution_s: float = 0.0,
    inductance_H: float | None = None,
    voltage_limit_V: float | None = None,
    anti_windup: bool = True,
    adjoint: str = "checkpoint",
    _in_block: bool = False,
    _substep_unroll: int | None = None,
) -> EDCResult:
    """Simulate the event-driven loop in the spatial domain (eqs. 3–9).

    Args:
        scenario: one :class:`~edcjax.scenario.Scenario`, or a batch (leaves with a
            leading axis, e.g. from :func:`~edcjax.scenario.stack`), which is vmapped.
        n_pulses: number of pulse intervals to simulate (pulses 1 … n).
        settle_pulses: pulses excluded from the summary statistics (start-up/settling).
        substeps: RK4 sub-steps per pulse distance. Up to
            :data:`~edcjax.adjoint.SUBSTEP_UNROLL` (6) they are unrolled into the pulse
            body; above (with ``delay_s``: always), each pulse loops over them, so the
            compile time does not grow with S; the values are the same to rounding.
            ``_substep_unroll`` (private, for tests and benchmarks) sets that threshold.
        trace: keep the per-pulse trace (set False for large batches: summaries only).
        min_speed_fraction: stall threshold as a fraction of ω_r.
        max_speed_fraction: over-speed threshold as a multiple of ω_r (> 1): a scenario
            whose speed exceeds it at a pulse gets ``Status.OVERSPEED`` and is frozen at
            the last good pulse, as for a stall (the same meaning as in
            :func:`~edcjax.timedriven.simulate_timedriven`).
        delay_s: computational delay τ (lecture 6.2): the u computed at a pulse takes
            effect τ seconds later; until then the previous u acts. Must be smaller than
            the nominal pulse period 2π/(PPR·ω_r).
        realisation: ``"direct"`` (difference equation, lecture 6.3.2) or
            ``"state_space"`` (output first, then the state update, lecture 6.3.5). The
            closed loop is the same up to rounding; the operation counts differ
            (:mod:`edcjax.realisation`).
        slot_errors_rad: encoder slot errors ε_j (shape (PPR,), or (batch, PPR) for one
            encoder per scenario): pulse k sits at kΔθ + ε_(k mod PPR) − ε_0 while the
            controller assumes kΔθ. The position error in the trace and the deviation are
            the *true* ones (what the print sees). With 1 PPR the error is the same every
            revolution and drops out. Eccentricity: ε_j = a sin(2πj/PPR + φ).
        timer_resolution_s: resolution of the pulse time stamps (0 = exact); the
            controller sees t_m rounded to a multiple of it.
        inductance_H: armature inductance L; None (default) is the paper's second-order
            model. With L the motor is third order and the RK4 sub-step must resolve the
            electrical time constant: h · R / (L ω_min) ≤ 2.5 is required.
        voltage_limit_V: supply limit; the applied voltage is clipped to ±limit and the
            summary reports the saturated fraction of pulses.
        anti_windup: with a voltage limit, the controller keeps the applied (clipped)
            output in its history, so a controller with an integrator does not wind up
            (back-calculation for the realised difference equation). H_c1 and H_c2 have no
            integrator and are unaffected.
        adjoint: how ``jax.grad`` differentiates the loop. ``"checkpoint"`` (default): JAX's
            reverse mode through the scan, each pulse rematerialised; forward mode
            (``jax.jvp``, ``jax.jacfwd``) works too. ``"discrete"``: the hand-written
            discrete adjoint of each pulse's RK4 map (:mod:`edcjax.adjoint`), the faster
            reverse mode, but ``jax.jvp`` raises. The forward values are identical. The
            third-order model (``inductance_H``) always uses ``"checkpoint"``.

    Returns:
        :class:`EDCResult` with ``summary`` and (optionally) ``trace``.

    The computation runs in the dtype of the scenario's leaves; use
    ``scenario.astype(jnp.float32)`` for the float32 path.

    Example:
        >>> from edcjax import Scenario, Disturbance
        >>> sc = Scenario.build(speed_rad_s=388.0, disturbance=Disturbance.build(load_Nm=1e-3))
        >>> res = simulate(sc, n_pulses=200, settle_pulses=150)
        >>> round(float(res.summary.mean_position_error_rad), 4)
        0.092
    """
    if int(n_pulses) < 1:
        raise ValueError(f"simulation.n_pulses must be >= 1, got {n_pulses}")
    if not 0 <= int(settle_pulses) < int(n_pulses):
        raise ValueError(
            f"simulation.settle_pulses must be in [0, n_pulses), got {settle_pulses}"
        )
    if int(substeps) < 1:
        raise ValueError(f"simulation.substeps must be >= 1, got {substeps}")
    if not 0.0 < float(min_speed_fraction) < 1.0:
        raise ValueError(
            f"simulation.min_speed_fraction must be in (0, 1), got {min_speed_fraction}"
        )
    if not float(max_speed_fraction) > 1.0:  # NaN fails too; +inf switches the check off
        raise ValueError(
            f"simulation.max_speed_fraction must be > 1, got {max_speed_fraction}"
        )
    if adjoint not in ADJOINTS:
        raise ValueError(f"adjoint must be one of {ADJOINTS}, got {adjoint!r}")
    if realisation not in REALISATIONS:
        raise ValueError(f"realisation must be one of {REALISATIONS}, got {realisation!r}")
    delay_s = float(delay_s)
    if not (math.isfinite(delay_s) and delay_s >= 0.0):
        raise ValueError(f"delay_s must be >= 0, got {delay_s}")
    if delay_s > 0.0:
        speeds = np.asarray(scenario.reference.speed_rad_s, dtype=np.float64)
        period_s = float(np.min(2.0 * np.pi / (scenario.ppr * speeds)))
        if delay_s >= period_s:
            # The split-step model needs the delay to end before the next pulse.
            raise ValueError(
                f"delay_s = {delay_s:g} s is not shorter than the pulse period {period_s:g} s"
                + ("" if allow_delay_beyond_period else
                   "; delays beyond one period are not modelled by the spatial loop")
            )
    if voltage_limit_V is not None:
        voltage_limit_V = float(voltage_limit_V)
        if not voltage_limit_V > 0.0:
            raise ValueError(f"voltage_limit_V must be > 0, got {voltage_limit_V}")
    if inductance_H is not None:
        inductance_H = float(inductance_H)
        if not (math.isfinite(inductance_H) and inductance_H > 0.0):
            raise ValueError(f"inductance_H must be > 0 (or None for the 2nd-order model), got {inductance_H}")
        if delay_s > 0.0:
            raise ValueError("inductance_H cannot be combined with delay_s yet")
        speeds = np.asarray(scenario.reference.speed_rad_s, dtype=np.float64)
        R = np.asarray(scenario.motor.resistance_ohm, dtype=np.float64)
        stiff = np.max((2 * np.pi / scenario.ppr / substeps) * R / (inductance_H * 0.5 * speeds))
        if stiff > 2.5:
            need = int(np.ceil(substeps * stiff / 2.5))
            raise ValueError(
                f"substeps = {substeps} is too few for the electrical time constant L/R: "
                f"explicit RK4 needs h·R/(L·ω) ≤ 2.5; use substeps >= {need}")
    timer_resolution_s = float(timer_resolution_s)
    if not (math.isfinite(timer_resolution_s) and timer_resolution_s >= 0.0):
        raise ValueError(f"timer_resolution_s must be >= 0, got {timer_resolution_s}")
    if slot_errors_rad is not None:
        eps = np.asarray(slot_errors_rad, dtype=np.float64)
        if eps.shape[-1:] != (scenario.ppr,) or eps.ndim > 2:
            raise ValueError(
                f"slot_errors_rad must have shape ({scenario.ppr},) or (batch, {scenario.ppr}), "
                f"got {eps.shape}")
        if not np.all(np.isfinite(eps)) or np.any(np.abs(eps) >= 0.5 * 2 * np.pi / scenario.ppr):
            raise ValueError("slot_errors_rad must be finite and smaller than half a pulse distance")
        if delay_s > 0.0:
            raise ValueError("slot_errors_rad cannot be combined with delay_s yet")
    batched = jnp.ndim(scenario.initial_speed_rad_s) > 0
    n_batch = int(jnp.shape(scenario.initial_speed_rad_s)[0]) if batched else 1
    if slot_errors_rad is not None and np.ndim(slot_errors_rad) == 2:
        if not batched or np.shape(slot_errors_rad)[0] != n_batch:
            raise ValueError(
                f"slot_errors_rad of shape {np.shape(slot_errors_rad)} needs a batch of "
                f"{np.shape(slot_errors_rad)[0]} scenarios, got "
                + (f"{n_batch}" if batched else "one unbatched scenario"))
    block = cpu_block_size()
    if batched and block is not None and n_batch > block and not _in_block:
        # Large batches on a CPU run as cache-sized blocks, dispatched back to back
        # (asynchronously) and concatenated; the last block is padded to the same shape,
        # so one compiled program serves them all.
        per_row = slot_errors_rad is not None and np.ndim(slot_errors_rad) == 2
        kw = dict(n_pulses=n_pulses, settle_pulses=settle_pulses, substeps=substeps, trace=trace,
                  min_speed_fraction=min_speed_fraction, max_speed_fraction=max_speed_fraction,
                  delay_s=delay_s, realisation=realisation,
                  allow_delay_beyond_period=allow_delay_beyond_period,
                  timer_resolution_s=timer_resolution_s, inductance_H=inductance_H,
                  voltage_limit_V=voltage_limit_V, anti_windup=anti_windup, adjoint=adjoint,
                  _in_block=True, _substep_unroll=_substep_unroll)
        # Equal blocks (10,000 in blocks of 4,096 would compute 12,288 scenarios).
        n_blocks = -(-n_batch // block)
        unit = 8 * jax.local_device_count()
        block = -(-(-(-n_batch // n_blocks)) // unit) * unit
        # Blocks are cut and joined on the host. Indexing or concatenating a batch-sharded
        # array on the devices compiles to collectives (an all-reduce per gather); queued
        # between the blocks' simulations they deadlocked XLA:CPU on a 2-core machine (a
        # rendezvous timeout at 100,000 scenarios on 2 devices).
        host = jax.tree.map(np.asarray, scenario)
        slots_host = np.asarray(slot_errors_rad) if per_row else slot_errors_rad
        parts = []
        for start in range(0, n_batch, block):
            idx = np.minimum(np.arange(start, start + block), n_batch - 1)
            parts.append(simulate(jax.tree.map(lambda x: x[idx], host),  # noqa: B023
                                  slot_errors_rad=slots_host[idx] if per_row else slots_host, **kw))
        parts = jax.device_get(parts)
        return jax.tree.map(lambda *xs: jnp.asarray(np.concatenate(xs, axis=0)[:n_batch]), *parts)
    if batched:
        # Spread the batch over every local device (a no-op with one device).
        scenario, padded = shard_batch(scenario, n_batch)
        if slot_errors_rad is not None and np.ndim(slot_errors_rad) == 2:
            slot_errors_rad, _ = shard_batch(jnp.asarray(slot_errors_rad), n_batch)
    result = _simulate_jit(
        scenario,
        None if delay_s == 0.0 else jnp.asarray(delay_s),
        None if slot_errors_rad is None else jnp.asarray(slot_errors_rad),
        None if inductance_H is None else jnp.asarray(inductance_H),
        n_pulses=int(n_pulses),
        settle_pulses=int(settle_pulses),
        substeps=int(substeps),
        trace=bool(trace),
        min_speed_fraction=float(min_speed_fraction),
        max_speed_fraction=float(max_speed_fraction),
        batched=bool(batched),
        realisation=realisation,
        timer_resolution_s=timer_resolution_s,
        voltage_limit_V=voltage_limit_V,
        anti_windup=bool(anti_windup),
        adjoint=adjoint,
        substep_unroll=None if _substep_unroll is None else int(_substep_unroll),
    )
    if batched and padded != n_batch:
        result = jax.tree.map(lambda x: x[:n_batch], result)
    return result

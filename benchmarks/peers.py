"""Peer implementations of the spatial event-driven loop, for the benchmarks to compare against.

The same physics and the same step count as :func:`edcjax.simulate` with the
:class:`edcjax.EventDriven` loop (``edcjax/spatial.py``, ``event_driven``, direct realisation,
no delay/slot errors/timer resolution/inductance/voltage limit), written without JAX and
without importing ``edcjax.spatial``:

- :func:`run_numpy`: a Python loop over pulses, numpy-vectorised over scenarios;
- :func:`run_numba`: ``numba.njit(parallel=True, fastmath=False)`` with ``prange`` over
  scenarios and a scalar loop over pulses and RK4 sub-steps inside (the "numba prange scalar
  loop"), float64 or float32.

Per scenario the state is δt = t − t_r(θ) and Δω = ω − ω_r. Per encoder pulse (Δθ = 2π/PPR)
classical RK4 takes S fixed sub-steps h = Δθ/S in θ with u held, in one of two forms:

- ``form="speed"`` (RK4 on Δω, the disturbance d(θ) at the stage angles)::

      dΔω/dθ = (c_volt u − d(θ)/J) / ω − c_damp,     ω = ω_r + Δω

  with 1/ω evaluated at max(ω, ½ · thr);
- ``form="energy"`` (the work–energy form: RK4 on z = ½ω² − ½ω_k² + W(θ), W = ∫ d/J from the
  pulse start, closed form)::

      dz/dθ = c_volt u − c_damp ω,    ω = sqrt(max(ω_r² + Δω_k (2ω_r + Δω_k) + 2(z − W), ¼ thr²))

  which sees the disturbance only through ω, so sheet edges cost RK4 no order.

In both, δt is the RK4 quadrature of dδt/dθ = −Δω / (ω ω_r) with the same stage values. Then
u = u_ff + sign · (b0 e + Σ b_i e_{k−i} − Σ a_i v_{k−i}), e = −δt / unit (direct form). A
scenario whose speed falls to thr = min_speed_fraction · ω_r (or whose state turns non-finite)
gets status 1 (2) and is frozen at its last good pulse. The deviation is max |e_θ − mean e_θ|
over the pulses k > settle_pulses, e_θ = ω_r δt.

Which form :func:`edcjax.simulate` runs is spatial.py's choice (the speed form was its loop
when these peers were written; an energy-form loop appeared in the working tree meanwhile); the
peers offer both, so that a benchmark compares like with like: pass the same ``form``.

**Disturbance evaluation.** d(θ) = load + Σ a_i sin(ν_i θ + φ_i) + sheet trains with smooth
edges, at the 2S + 1 stage angles θ_k + j h/2 of every pulse (or its work from θ_k).

- numba (default ``sines="phasor"``): as ``Disturbance.stream`` in the JAX path, the sines are
  carried as phasors (a sin, a cos of ν θ_k + φ) rotated by ν Δθ per pulse and combined with
  per-scenario tables of cos(ν o_j), sin(ν o_j) (and of their integrals); each sheet train
  carries its phase within the pitch (from the start of its entry ramp: the ramps are centred
  on the nominal edges, and :func:`peer_inputs` passes the ramps' start angles). Stage angle
  j = 2S of pulse k is reused as j = 0 of pulse
  k + 1. The edge ramps (and their integrals) are evaluated only on the edges (branches), not
  on the flat parts. ``sines="direct"`` calls ``sin`` at every stage angle instead (speed form;
  measured slower, see the CLI).
- numpy (default ``sines="phasor"``): the disturbance is evaluated on blocks of pulses at once,
  (pulses, 2S + 1, N), the sines on the product grid via sin(x + y) = sin x cos y + cos x sin y
  (one sin/cos per pulse start and component), the sheets in closed form on the pulses that
  lie on a flat part and with the ramps only on the pulses that touch an edge; the per-pulse
  Python loop then runs only the RK4 and the controller, with preallocated buffers (``out=``).

Inputs come from :func:`peer_inputs`, which reads a batched :class:`edcjax.Scenario` into plain
float64 numpy arrays. numba is imported lazily: this module imports without it, and
:func:`run_numba` raises ImportError when it is missing (``pip install -e ".[bench]"``).

CLI (a script, not a timed test)::

    python benchmarks/peers.py --n 10000 --pulses 600 [--substeps 6] [--forms speed,energy]
        [--numpy-pulses P] [--float32] [--direct] [--check 64] [--json out.json]

builds the bench_core scenario set and prints the pulse-steps/s of both peers (numba: compile
time, then the median of 3 runs; numpy: the median of 3, optionally on fewer pulses), and their
agreement with :func:`edcjax.simulate` on a subsample.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["EDGE_CODES", "FORMS", "INPUT_KEYS", "numba_kernel", "peer_inputs", "run_numba",
           "run_numpy"]

#: edge shape name -> code in ``sheet_edge_shape`` (edcjax.disturbances.EDGE_SHAPES order)
EDGE_CODES = {"quintic": 0.0, "cosine": 1.0, "linear": 2.0}

#: keys of the dict returned by :func:`peer_inputs`; (N,) unless marked
INPUT_KEYS = (
    "omega_r",  # reference speed ω_r [rad/s]
    "omega0",  # initial speed ω(0) [rad/s]
    "pulse_distance_rad",  # Δθ = 2π / PPR
    "c_volt",  # (k/R) / J   [rad/s² per V]
    "c_damp",  # (k²/R + B) / J   [1/s]
    "inv_inertia",  # 1 / J
    "b",  # (N, n_e + 1) numerator of H(ẑ⁻¹)
    "a",  # (N, n_v) denominator without a0 = 1
    "sign",  # u = u_ff + sign · H e
    "error_unit_s",  # time unit of the controller's error e
    "u_ff",  # K_ff ω_r [V]
    "load_Nm",
    "sine_amplitude_Nm",  # (N, n_sines)
    "sine_freq_rad_per_rad",  # (N, n_sines)
    "sine_phase_rad",  # (N, n_sines)
    "sheet_torque_Nm",  # (N, n_sheets)
    "sheet_pitch_rad",  # (N, n_sheets)
    "sheet_exit_start_rad",  # (N, n_sheets) exit ramp start, from the entry ramp start
    "sheet_entry_width_rad",  # (N, n_sheets)
    "sheet_exit_width_rad",  # (N, n_sheets)
    "sheet_entry_start_rad",  # (N, n_sheets) where the first sheet's entry ramp starts
    "sheet_edge_shape",  # (N, n_sheets) EDGE_CODES
)


# --------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------
def _check_modelled(sc) -> None:
    """Refuse a scenario with an effect the peers do not model (they would silently drop it)."""
    present = [name for name, value in (
        ("plant.inductance_H", sc.plant.inductance_H),
        ("encoder.slot_errors_rad", sc.encoder.slot_errors_rad),
        ("encoder.timer_resolution_s", sc.encoder.timer_resolution_s),
        ("encoder.missed_pulse_probability", sc.encoder.missed_pulse_probability),
        ("encoder.missed_slots", sc.encoder.missed_slots),
        ("actuator.voltage_limit_V", sc.actuator.voltage_limit_V),
        ("actuator.delay_s", sc.actuator.delay_s),
        ("actuator.drive", sc.actuator.drive)) if value is not None]
    if getattr(sc.controller, "realisation", "direct") != "direct":
        present.append("controller.realisation")
    if present:
        raise ValueError("the peers model the ideal event-driven loop only (direct realisation, "
                         f"no delay, limit, inductance or encoder errors); got {', '.join(present)}")


def peer_inputs(batch_scenario, *, n_sines: int | None = None, n_sheets: int | None = None) -> dict:
    """Everything the peer loops need, from a batched (or single) :class:`edcjax.Scenario`.

    Returns a dict of float64 numpy arrays with the keys :data:`INPUT_KEYS`. The sines and sheet
    trains are padded with inert entries (zero amplitude / zero torque) to at least ``n_sines``
    / ``n_sheets`` columns. The controller coefficients come from
    ``sc.controller.coefficients(ω_r)`` under ``jax.vmap``, as in spatial.py.
    """
    import jax
    import jax.numpy as jnp

    sc = batch_scenario
    _check_modelled(sc)
    if not sc.batch_shape:
        sc = jax.tree.map(lambda x: jnp.asarray(x)[None], sc)

    def f64(x):
        return np.asarray(x, dtype=np.float64)

    wr = f64(sc.reference.speed_rad_s)
    n = wr.shape[0]

    def col(x):  # a per-scenario column, broadcast from a shared scalar if need be
        return np.broadcast_to(f64(x), (n,)).copy()

    m = sc.motor
    J = col(m.inertia_kgm2)
    k, R, B = col(m.torque_constant_Nm_per_A), col(m.resistance_ohm), col(m.damping_Nms_per_rad)
    b, a = jax.vmap(lambda s: s.controller.coefficients(s.reference.speed_rad_s))(sc)
    b = f64(b).reshape(n, -1)
    a = f64(a).reshape(n, -1)
    ctrl = sc.controller
    out = {
        "omega_r": wr.copy(),
        "omega0": col(sc.plant.initial_speed_rad_s),
        "pulse_distance_rad": np.full(n, 2.0 * math.pi / sc.ppr),
        "c_volt": (k / R) / J,
        "c_damp": (k * k / R + B) / J,
        "inv_inertia": 1.0 / J,
        "b": b,
        "a": a,
        "sign": np.full(n, float(ctrl.sign)),
        "error_unit_s": np.full(n, float(ctrl.error_time_unit_s)),
        "u_ff": col(sc.controller.feedforward_gain_V_s_per_rad) * wr,
    }
    d = sc.disturbance
    out["load_Nm"] = col(d.load_Nm)

    def table(x, width, fill):
        x = f64(x).reshape(n, -1)
        if width is not None and x.shape[1] < width:
            x = np.concatenate([x, np.full((n, width - x.shape[1]), fill)], axis=1)
        return np.ascontiguousarray(x)

    s = d.sines
    out["sine_amplitude_Nm"] = table(s.amplitude_Nm, n_sines, 0.0)
    out["sine_freq_rad_per_rad"] = table(s.freq_rad_per_rad, n_sines, 0.0)
    out["sine_phase_rad"] = table(s.phase_rad, n_sines, 0.0)
    h = d.sheets
    n_sh = len(h.edge_shape)
    # The edge ramps are centred on the nominal edges (edcjax.disturbances.sheet_profile):
    # the loops take the ramps' start angles, entry over [start, start + w_in] from
    # first − w_in/2, exit over [exit_start, exit_start + w_out] with exit_start =
    # L + (w_in − w_out)/2 from the entry ramp's start.
    w_in, w_out = f64(h.entry_width_rad), f64(h.exit_width_rad)
    for key, leaf, fill in (
        ("sheet_torque_Nm", h.torque_Nm, 0.0),
        ("sheet_pitch_rad", h.pitch_rad, 1.0e6),
        ("sheet_exit_start_rad", f64(h.nip_length_rad) + 0.5 * (w_in - w_out), 1.0),
        ("sheet_entry_width_rad", w_in, 1.0),
        ("sheet_exit_width_rad", w_out, 1.0),
        ("sheet_entry_start_rad", f64(h.first_sheet_rad) - 0.5 * w_in, 0.0),
    ):
        out[key] = table(f64(leaf).reshape(n, n_sh), n_sheets, fill)
    codes = np.array([EDGE_CODES[e] for e in h.edge_shape], dtype=np.float64)
    out["sheet_edge_shape"] = table(np.broadcast_to(codes, (n, n_sh)), n_sheets, 0.0)
    assert set(out) == set(INPUT_KEYS)
    return out


FORMS = ("speed", "energy")


def _check_args(inputs, n_pulses, settle_pulses, substeps, min_speed_fraction, form, sines):
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    if sines not in ("phasor", "direct"):
        raise ValueError(f"sines must be 'phasor' or 'direct', got {sines!r}")
    missing = set(INPUT_KEYS) - set(inputs)
    if missing:
        raise KeyError(f"peer inputs lack {sorted(missing)}; build them with peer_inputs()")
    if int(n_pulses) < 1 or not 0 <= int(settle_pulses) < int(n_pulses) or int(substeps) < 1:
        raise ValueError("need n_pulses >= 1, 0 <= settle_pulses < n_pulses, substeps >= 1")
    if not 0.0 < float(min_speed_fraction) < 1.0:
        raise ValueError("min_speed_fraction must be in (0, 1)")


# --------------------------------------------------------------------------------------
# numpy: Python loop over pulses, vectorised over scenarios
# --------------------------------------------------------------------------------------
def _ramp_np(x, code):
    """edge_ramp of an array already clipped to [0, 1]."""
    if code == 0.0:
        return x * x * x * (x * (6.0 * x - 15.0) + 10.0)
    if code == 1.0:
        return 0.5 - 0.5 * np.cos(np.pi * x)
    return x


def _ramp_integral_np(x, code):
    """∫₀ˣ edge_ramp: 0 for x ≤ 0, x − ½ for x ≥ 1."""
    xc = np.clip(x, 0.0, 1.0)
    if code == 0.0:
        inner = xc * xc * xc * xc * (xc * (xc - 3.0) + 2.5)
    elif code == 1.0:
        inner = 0.5 * xc - np.sin(np.pi * xc) * (0.5 / np.pi)
    else:
        inner = 0.5 * xc * xc
    return inner + np.maximum(x - 1.0, 0.0)


def _disturbance_block_np(p, k0, kn, offsets, sines, cache, work):
    """d/J on θ_k + o_j, or (``work``) W/J = ∫ d/J over [θ_k, θ_k + o_j], for the pulses
    k0 … k0+kn−1: shape (kn, 2S+1, N).

    Sheets: a pulse whose whole interval lies on a flat part of a train (inside the nip past
    the entry ramp, past the exit ramp before the next sheet, or before the first sheet) gets
    the closed form of the flat part (torque T or 0; work T·o or 0); only the pulses that touch
    an edge evaluate the ramps (gathered), as the scalar loop does with branches.
    """
    invj = p["inv_inertia"]
    dth = p["pulse_distance_rad"]
    ks = np.arange(k0, k0 + kn, dtype=np.float64)
    theta0 = ks[:, None] * dth[None, :]  # (kn, N) pulse starts
    total = np.empty((kn,) + offsets.shape)
    total[...] = p["load_Nm"] * invj * (offsets if work else 1.0)
    amp, nu, ph = p["sine_amplitude_Nm"], p["sine_freq_rad_per_rad"], p["sine_phase_rad"]
    tmp = np.empty_like(total) if amp.shape[1] else None
    for i in range(amp.shape[1]):
        aj = amp[:, i] * invj
        if sines == "direct" and not work:
            theta = theta0[:, None, :] + offsets[None, :, :]
            total += aj * np.sin(nu[:, i] * theta + ph[:, i])
            continue
        # product grid: one sin and cos per pulse start, tables over the offsets
        arg = nu[:, i] * theta0 + ph[:, i]
        sa, ca = (aj * np.sin(arg))[:, None, :], (aj * np.cos(arg))[:, None, :]
        if work:  # ∫₀ᵒ sin(x + νs) ds = cos x (1 − cos νo)/ν + sin x sin(νo)/ν
            icos, isin = cache["sine_work"][i]
            np.multiply(ca, icos[None], out=tmp)
            total += tmp
            np.multiply(sa, isin[None], out=tmp)
        else:
            coff, soff = cache["sine_offsets"][i]
            np.multiply(sa, coff[None], out=tmp)
            total += tmp
            np.multiply(ca, soff[None], out=tmp)
        total += tmp
    span = offsets[-1]  # = Δθ, the last stage angle of a pulse
    for i in range(p["sheet_torque_Nm"].shape[1]):
        pitch, first = p["sheet_pitch_rad"][:, i], p["sheet_entry_start_rad"][:, i]
        length = p["sheet_exit_start_rad"][:, i]  # ramps from their start angles
        w_in, w_out = p["sheet_entry_width_rad"][:, i], p["sheet_exit_width_rad"][:, i]
        tq = p["sheet_torque_Nm"][:, i] * invj
        code = p["sheet_edge_shape"][0, i]
        rel0 = theta0 - first
        lo = rel0 - pitch * np.floor(rel0 / pitch)
        hi = lo + span
        started = rel0 >= 0.0
        on = started & (lo >= w_in) & (hi <= length) & (hi < pitch)
        off = (rel0 + span < 0.0) | (started & (lo >= length + w_out) & (hi < pitch))
        if work:
            total += (tq * on)[:, None, :] * offsets[None]
        else:
            total += (tq * on)[:, None, :]
        kk, nn = np.nonzero(~(on | off))
        if kk.size == 0:
            continue
        o = offsets.T[nn]  # (G, M)
        P, L_ = pitch[nn, None], length[nn, None]
        wi, wo = w_in[nn, None], w_out[nn, None]
        if work:
            def G(x, wi=wi, wo=wo, L_=L_, code=code):  # ∫₀ˣ (ramp_in − ramp_out)
                return (wi * _ramp_integral_np(x * (1.0 / wi), code)
                        - wo * _ramp_integral_np((x - L_) * (1.0 / wo), code))

            phi0 = lo[kk, nn][:, None]
            p1 = phi0 + o
            wrapped = p1 >= P
            p1 = np.where(wrapped, p1 - P, p1)
            sheet_work = L_ + 0.5 * wo - 0.5 * wi
            began = G(p1) - G(phi0) + np.where(wrapped, sheet_work, 0.0)
            r1 = rel0[kk, nn][:, None] + o
            not_yet = np.where(r1 >= 0.0, G(np.maximum(r1, 0.0)), 0.0)
            val = tq[nn, None] * np.where(rel0[kk, nn][:, None] >= 0.0, began, not_yet)
        else:
            rel = rel0[kk, nn][:, None] + o
            pp = rel - P * np.floor(rel / P)
            x = np.clip(pp / wi, 0.0, 1.0)
            y = np.clip((pp - L_) / wo, 0.0, 1.0)
            bump = _ramp_np(x, code) * (1.0 - _ramp_np(y, code))
            val = np.where(rel >= 0.0, tq[nn, None] * bump, 0.0)
        total[kk, :, nn] += val
    return total


def run_numpy(inputs: dict, n_pulses: int, settle_pulses: int, substeps: int, *,
              trace: bool = True, min_speed_fraction: float = 0.1, form: str = "speed",
              sines: str = "phasor", block_elements: int = 1 << 19) -> dict:
    """The loop in plain numpy: a Python loop over pulses, vectorised over the N scenarios.

    Args:
        inputs: :func:`peer_inputs` output.
        n_pulses, settle_pulses, substeps, min_speed_fraction: as :func:`edcjax.simulate`.
        trace: also return ``position_error_rad`` (N, n_pulses).
        form: ``"speed"`` (RK4 on Δω, d at the stage angles) or ``"energy"`` (RK4 on the
            work–energy form, the disturbance's closed-form work; see the module docstring).
        sines: ``"phasor"`` (product grid, default) or ``"direct"`` (``sin`` at every stage
            angle; speed form only, the work is closed-form either way).
        block_elements: the disturbance is evaluated for blocks of pulses of about this many
            values at a time (bounded memory).

    Returns:
        dict with ``deviation_rad``, ``mean_position_error_rad`` (N,), ``status``,
        ``failed_at_pulse``, ``n_window_pulses`` (N,) int32, and ``position_error_rad``.
    """
    _check_args(inputs, n_pulses, settle_pulses, substeps, min_speed_fraction, form, sines)
    energy = form == "energy"
    p = {k: np.asarray(v, dtype=np.float64) for k, v in inputs.items()}
    S, M = int(substeps), 2 * int(substeps) + 1
    n = p["omega_r"].shape[0]
    wr = p["omega_r"]
    inv_wr = 1.0 / wr
    h = p["pulse_distance_rad"] / S
    half, sixth = 0.5 * h, h / 6.0
    thr = min_speed_fraction * wr
    floor = 0.5 * thr
    cv, cd = p["c_volt"], p["c_damp"]
    c_lin = cd * wr
    wr2, floor2 = wr * wr, floor * floor
    b, a = p["b"], p["a"]
    n_e, n_v = b.shape[1] - 1, a.shape[1]
    neg_inv_unit = -1.0 / p["error_unit_s"]
    sign, uff = p["sign"], p["u_ff"]
    offsets = np.arange(M, dtype=np.float64)[:, None] * half[None, :]  # (M, N)
    nu = p["sine_freq_rad_per_rad"]
    cache = {"sine_offsets": [], "sine_work": []}
    for i in range(nu.shape[1]):
        x = nu[:, i] * offsets
        cache["sine_offsets"].append((np.cos(x), np.sin(x)))
        zero_nu = nu[:, i] == 0.0
        safe = np.where(zero_nu, 1.0, nu[:, i])
        cache["sine_work"].append((np.where(zero_nu, 0.0, 2.0 * np.sin(0.5 * x) ** 2 / safe),
                                   np.where(zero_nu, offsets, np.sin(x) / safe)))
    block = max(1, min(n_pulses, block_elements // max(1, M * n)))

    dt = np.zeros(n)
    dw = p["omega0"] - wr
    u = uff.copy()  # u0 = u_ff + sign · H(0) with zero history
    eh = np.zeros((n_e, n))
    vh = np.zeros((n_v, n))
    status = np.zeros(n, np.int32)
    failed = np.full(n, -1, np.int32)
    count = np.zeros(n, np.int32)
    s_sum = np.zeros(n)
    big = np.finfo(np.float64).max
    s_max = np.full(n, -big)
    s_min = np.full(n, big)
    pos = np.empty((n_pulses, n)) if trace else None

    w, tau, g, t, c = (np.empty(n) for _ in range(5))
    i1, i2, i3, i4 = (np.empty(n) for _ in range(4))
    k1, k2, k3, k4 = (np.empty(n) for _ in range(4))
    w2, w3, w4 = (np.empty(n) for _ in range(3))
    gd = np.empty((M, n))
    base, nb, om, den, zz = (np.empty(n) for _ in range(5))

    def inv(x, out):  # out = 1 / max(ω_r + x, floor)
        np.add(wr, x, out=out)
        np.maximum(out, floor, out=out)
        np.divide(1.0, out, out=out)
        return out

    def slope(ii, gdj, out):  # out = ii · (g − d) − c_damp
        np.multiply(ii, gdj, out=out)
        out -= cd
        return out

    def rk4_speed(xd):
        nonlocal w, w2, w3, w4, t, c, tau  # updated in place (augmented assignment)
        np.multiply(cv, u, out=g)
        np.subtract(g, xd, out=gd)  # g − d/J at every stage angle of the pulse
        w[:] = dw
        tau[:] = 0.0
        for s in range(S):
            d0, dm, d1 = gd[2 * s], gd[2 * s + 1], gd[2 * s + 2]
            slope(inv(w, i1), d0, k1)
            np.multiply(half, k1, out=w2)
            w2 += w
            slope(inv(w2, i2), dm, k2)
            np.multiply(half, k2, out=w3)
            w3 += w
            slope(inv(w3, i3), dm, k3)
            np.multiply(h, k3, out=w4)
            w4 += w
            slope(inv(w4, i4), d1, k4)
            # τ += Δω i1 + 2 (w2 i2 + w3 i3) + w4 i4, the δt quadrature
            np.multiply(w, i1, out=c)
            np.multiply(w2, i2, out=t)
            t += w3 * i3
            t *= 2.0
            c += t
            np.multiply(w4, i4, out=t)
            c += t
            tau += c
            # Δω += h/6 (k1 + 2 (k2 + k3) + k4)
            np.add(k2, k3, out=t)
            t *= 2.0
            t += k1
            t += k4
            t *= sixth
            w += t
        return w

    def stage(zc, wc, a_out, t_out):
        """Δω and Δω/ω at the stage with z = zc and work wc (the energy form)."""
        nonlocal nb, den
        np.subtract(zc, wc, out=nb)
        nb *= 2.0
        nb += base  # ω² − ω_r²
        np.add(wr2, nb, out=om)
        np.maximum(om, floor2, out=om)
        np.sqrt(om, out=om)
        np.add(om, wr, out=den)
        den *= om
        np.divide(1.0, den, out=den)  # 1 / ((ω + ω_r) ω)
        np.multiply(nb, om, out=a_out)
        a_out *= den  # Δω
        np.add(om, wr, out=t_out)
        np.multiply(a_out, t_out, out=t_out)
        t_out *= den  # Δω / ω

    def rk4_energy(xw):
        nonlocal g, t, tau
        np.multiply(cv, u, out=g)
        g -= c_lin  # z' = g − c Δω
        np.multiply(2.0 * wr + dw, dw, out=base)  # ω_k² − ω_r²
        z = zz
        z[:] = 0.0
        tau[:] = 0.0
        for s in range(S):
            W0, Wm, W1 = xw[2 * s], xw[2 * s + 1], xw[2 * s + 2]
            stage(z, W0, k1, i1)  # k_ ← Δω, i_ ← Δω/ω, then k_ ← g − c Δω
            np.multiply(cd, k1, out=k1)
            np.subtract(g, k1, out=k1)
            stage(z + half * k1, Wm, k2, i2)
            np.multiply(cd, k2, out=k2)
            np.subtract(g, k2, out=k2)
            stage(z + half * k2, Wm, k3, i3)
            np.multiply(cd, k3, out=k3)
            np.subtract(g, k3, out=k3)
            stage(z + h * k3, W1, k4, i4)
            np.multiply(cd, k4, out=k4)
            np.subtract(g, k4, out=k4)
            np.add(i2, i3, out=t)
            t *= 2.0
            t += i1
            t += i4
            tau += t
            np.add(k2, k3, out=t)
            t *= 2.0
            t += k1
            t += k4
            t *= sixth
            z += t
        stage(z, xw[2 * S], w, c)
        return w

    with np.errstate(all="ignore"):
        for kp in range(n_pulses):
            if kp % block == 0:
                grid = _disturbance_block_np(p, kp, min(block, n_pulses - kp), offsets, sines,
                                             cache, energy)
            xd = grid[kp % block]
            w_new = rk4_energy(xd) if energy else rk4_speed(xd)
            dt_new = dt - inv_wr * sixth * tau
            finite = np.isfinite(dt_new) & np.isfinite(w_new)
            ok = status == 0
            good = ok & finite & (wr + w_new > thr)
            newly = ok & ~good
            if newly.any():
                status[newly] = np.where(finite[newly], 1, 2)
                failed[newly] = kp + 1
            np.copyto(dt, dt_new, where=good)
            np.copyto(dw, w_new, where=good)
            e = dt * neg_inv_unit
            v = b[:, 0] * e
            for i in range(n_e):
                v += b[:, i + 1] * eh[i]
            for i in range(n_v):
                v -= a[:, i] * vh[i]
            np.copyto(u, uff + sign * v, where=good)
            for i in range(n_e - 1, 0, -1):
                np.copyto(eh[i], eh[i - 1], where=good)
            if n_e:
                np.copyto(eh[0], e, where=good)
            for i in range(n_v - 1, 0, -1):
                np.copyto(vh[i], vh[i - 1], where=good)
            if n_v:
                np.copyto(vh[0], v, where=good)
            e_theta = wr * dt
            if trace:
                pos[kp] = e_theta
            if kp + 1 > settle_pulses:
                s_sum += np.where(good, e_theta, 0.0)
                np.maximum(s_max, e_theta, out=s_max, where=good)
                np.minimum(s_min, e_theta, out=s_min, where=good)
                count += good
    mean = s_sum / np.maximum(count, 1)
    dev = np.where(count > 0, np.maximum(s_max - mean, mean - s_min), 0.0)
    out = {"deviation_rad": dev, "mean_position_error_rad": np.where(count > 0, mean, 0.0),
           "status": status, "failed_at_pulse": failed, "n_window_pulses": count}
    if trace:
        out["position_error_rad"] = np.ascontiguousarray(pos.T)
    return out


# --------------------------------------------------------------------------------------
# numba: prange over scenarios, scalar loop over pulses and sub-steps
# --------------------------------------------------------------------------------------
_KERNELS: dict = {}


def _make_kernel(F, ENERGY):
    """Compile-on-first-call kernel for the float type F (np.float64 or np.float32) and the
    form (``ENERGY``, a compile-time constant: one kernel per form keeps each compile short).

    Every literal goes through F(...) so that the float32 kernel stays in float32.
    ``error_model="numpy"``: a division by zero gives inf as in numpy instead of raising (the
    default "python" model tests every divisor); no divisor here can be zero.

    The scalar loop is written for the latency of its dependency chain, which is what bounds
    it (each RK4 stage's reciprocal waits for the previous one): the argument of the next
    stage's reciprocal (speed form) or square root (energy form) is formed one multiply and one
    add after the previous stage's value, e.g. ω_r + Δω_2 = (ω_r + Δω − c h/2) + (h/2 ·
    (g − d_0)) · i_1, while the stage values and slopes used for the state update and the δt
    quadrature are computed as spatial.py writes them, off that chain. The next pulse's
    disturbance values (or work), which do not depend on the state, are computed inside the
    current pulse's sub-step loop so that they fill the gaps between the divisions. Measured on
    one core (speed form, 6 sub-steps): 5.5e6 pulse-steps/s against 3.2e6 for the line-by-line
    transcription of spatial.py. (Several scenarios per prange iteration in lock step, to keep
    several chains in flight, measured only ~1.4x more and is not kept: numba leaves SLP
    vectorisation off, so it is not SIMD.)
    """
    import numba
    from numba import prange

    @numba.njit(inline="always", error_model="numpy")
    def ramp(x, code):  # edge_ramp for x in [0, 1]
        if code == 0:
            return x * x * x * (x * (F(6.0) * x - F(15.0)) + F(10.0))
        if code == 1:
            return F(0.5) - F(0.5) * math.cos(F(math.pi) * x)
        return x

    @numba.njit(inline="always", error_model="numpy")
    def ramp_integral(x, code):  # ∫₀ˣ edge_ramp: 0 for x ≤ 0, x − ½ for x ≥ 1
        if x <= F(0.0):
            return F(0.0)
        if x >= F(1.0):
            return F(0.5) + (x - F(1.0))
        if code == 0:
            return x * x * x * x * (x * (x - F(3.0)) + F(2.5))
        if code == 1:
            return F(0.5) * x - math.sin(F(math.pi) * x) * F(0.5 / math.pi)
        return F(0.5) * x * x

    @numba.njit(inline="always", error_model="numpy")
    def sheet_G(n, i, pp, h_win, h_wout, h_len, inv_win, inv_wout, code):
        """∫₀ᵖ (ramp_in − ramp_out) dθ of train i, p within [0, pitch]."""
        return (h_win[n, i] * ramp_integral(pp * inv_win[i], code[i])
                - h_wout[n, i] * ramp_integral((pp - h_len[n, i]) * inv_wout[i], code[i]))

    @numba.njit(inline="always", error_model="numpy")
    def dist(n, j, o, theta, direct, load, invj, s_amp, s_nu, s_ph, asn, acs, coff, soff,
             rel, phi, h_tq, h_p, h_len, inv_p, inv_win, inv_wout, code):
        """d(θ + o)/J at the stage angle θ + o, o = j h/2, of a pulse starting at θ."""
        zero, one = F(0.0), F(1.0)
        tot = load
        if direct:
            for i in range(s_amp.shape[1]):
                tot += s_amp[n, i] * math.sin(s_nu[n, i] * (theta + o) + s_ph[n, i])
        else:
            for i in range(s_amp.shape[1]):
                tot += asn[i] * coff[i, j] + acs[i] * soff[i, j]
        for i in range(h_tq.shape[1]):
            if rel[i] + o >= zero:  # no sheet before the first one
                pp = phi[i] + o
                pp = pp - h_p[n, i] * np.floor(pp * inv_p[i])  # phase within the pitch
                x = pp * inv_win[i]
                r_in = one if x >= one else ramp(max(x, zero), code[i])
                y = (pp - h_len[n, i]) * inv_wout[i]
                if y <= zero:
                    tot += h_tq[n, i] * r_in
                elif y < one:
                    tot += h_tq[n, i] * (r_in * (one - ramp(y, code[i])))
        return tot * invj

    @numba.njit(inline="always", error_model="numpy")
    def work(n, j, o, load, invj, asn, acs, icos, isin, rel, phi, gphi, h_tq, h_p, h_len,
             h_win, h_wout, inv_win, inv_wout, code):
        """W/J = ∫ d/J over [θ, θ + o] of a pulse starting at θ (closed form)."""
        zero = F(0.0)
        tot = load * o
        for i in range(asn.shape[0]):
            tot += acs[i] * icos[i, j] + asn[i] * isin[i, j]
        for i in range(h_tq.shape[1]):
            if rel[i] >= zero:  # G(p1) − G(φ) (+ a whole sheet's work if p1 wrapped)
                p1 = phi[i] + o
                c0 = -gphi[i]
                if p1 >= h_p[n, i]:
                    p1 = p1 - h_p[n, i]
                    c0 = c0 + (h_len[n, i] + F(0.5) * h_wout[n, i] - F(0.5) * h_win[n, i])
            elif rel[i] + o >= zero:  # the first sheet starts inside this interval
                p1 = rel[i] + o
                c0 = zero
            else:
                continue
            tot += h_tq[n, i] * (sheet_G(n, i, p1, h_win, h_wout, h_len, inv_win, inv_wout, code)
                                 + c0)
        return tot * invj

    @numba.njit(inline="always", error_model="numpy")
    def advance(n, dth, asn, acs, rc, rs, rel, phi, h_p, inv_p):
        """Move the disturbance state by one pulse distance: rotate phasors, wrap phases."""
        for i in range(asn.shape[0]):
            sn = asn[i] * rc[i] + acs[i] * rs[i]
            acs[i] = acs[i] * rc[i] - asn[i] * rs[i]
            asn[i] = sn
        for i in range(rel.shape[0]):
            rel[i] += dth
            pv = phi[i] + dth
            phi[i] = pv - h_p[n, i] * np.floor(pv * inv_p[i])

    @numba.njit(parallel=True, fastmath=False, cache=False, error_model="numpy")
    def kernel(wr_a, w0_a, dth_a, cv_a, cd_a, invj_a, b_a, a_a, sign_a, unit_a, uff_a, load_a,
               s_amp, s_nu, s_ph, h_tq, h_p, h_len, h_win, h_wout, h_first, h_code,
               n_pulses, settle, S, msf, direct, trace, pos_out,
               dev_out, mean_out, status_out, failed_out, count_out):
        N = wr_a.shape[0]
        ns = s_amp.shape[1]
        nh = h_tq.shape[1]
        ne = b_a.shape[1] - 1
        nv = a_a.shape[1]
        M = 2 * S + 1
        zero, one, two = F(0.0), F(1.0), F(2.0)
        big = np.finfo(F).max
        for n in prange(N):
            # ---- per-scenario constants and buffers (allocated once per scenario) ----
            wr = wr_a[n]
            inv_wr = one / wr
            thr = F(msf) * wr
            fl = F(0.5) * thr
            wr2 = wr * wr
            fl2 = fl * fl
            dth = dth_a[n]
            h = dth / F(S)
            half = F(0.5) * h
            sixth = h / F(6.0)
            cv = cv_a[n]
            cd = cd_a[n]
            c_lin = cd * wr
            hcd = half * cd
            fcd = h * cd
            fcd2 = F(2.0) * fcd
            scd2 = F(2.0) * sixth * cd
            invj = invj_a[n]
            neg_inv_unit = -one / unit_a[n]
            sgn = sign_a[n]
            uff = uff_a[n]
            b0 = b_a[n, 0]
            load = load_a[n]
            coff = np.empty((ns, M), F)
            soff = np.empty((ns, M), F)
            icos = np.empty((ns, M), F)
            isin = np.empty((ns, M), F)
            asn = np.empty(ns, F)
            acs = np.empty(ns, F)
            rc = np.empty(ns, F)
            rs = np.empty(ns, F)
            for i in range(ns):
                nu = s_nu[n, i]
                amp = s_amp[n, i]
                for j in range(M):
                    x = nu * (F(j) * half)
                    coff[i, j] = amp * math.cos(x)
                    soff[i, j] = amp * math.sin(x)
                    if nu == zero:
                        icos[i, j] = zero
                        isin[i, j] = amp * (F(j) * half)
                    else:
                        sh = math.sin(F(0.5) * x)
                        icos[i, j] = amp * (two * sh * sh / nu)
                        isin[i, j] = amp * (math.sin(x) / nu)
                asn[i] = math.sin(s_ph[n, i])
                acs[i] = math.cos(s_ph[n, i])
                rc[i] = math.cos(nu * dth)
                rs[i] = math.sin(nu * dth)
            inv_p = np.empty(nh, F)
            inv_win = np.empty(nh, F)
            inv_wout = np.empty(nh, F)
            rel = np.empty(nh, F)
            phi = np.empty(nh, F)
            gphi = np.empty(nh, F)
            code = np.empty(nh, np.int64)
            for i in range(nh):
                inv_p[i] = one / h_p[n, i]
                inv_win[i] = one / h_win[n, i]
                inv_wout[i] = one / h_wout[n, i]
                rel[i] = -h_first[n, i]
                phi[i] = rel[i] - h_p[n, i] * np.floor(rel[i] * inv_p[i])
                code[i] = np.int64(h_code[n, i])
            xd = np.empty(M, F)  # d/J (or W/J) at the stage angles of this pulse
            xn = np.empty(M, F)  # ... and of the next one
            eh = np.zeros(max(ne, 1), F)
            vh = np.zeros(max(nv, 1), F)
            dt = zero
            dw = w0_a[n] - wr
            u = uff  # zero error and history at pulse 0
            st = 0
            failed = -1
            s_sum = zero
            s_max = -big
            s_min = big
            cnt = 0
            w = zero
            g = zero
            base = zero
            z = zero
            nn = zero
            q = zero
            # k = −1 only primes xn with pulse 0's values; every later k integrates pulse k and
            # fills xn with pulse k + 1's (one call site per helper: numba inlines each site)
            for k in range(-1, n_pulses):
                run = k >= 0
                theta_n = F(k + 1) * dth
                if ENERGY:  # ∫ up to the pulse start's phase, for the work of pulse k + 1
                    for i in range(nh):
                        gphi[i] = sheet_G(n, i, phi[i], h_win, h_wout, h_len, inv_win,
                                          inv_wout, code)
                tau = zero
                if ENERGY:
                    # ---- S RK4 sub-steps of the energy form, u held ----
                    xn[0] = zero
                    if run:
                        g = cv * u - c_lin
                        base = dw * (two * wr + dw)  # ω_k² − ω_r²
                        z = zero
                        nn = base - two * xd[0]  # ω² − ω_r² at the sub-step start (z = 0)
                        q = wr2 + nn
                    for s in range(S):
                        if run:
                            W1 = xd[2 * s + 2]
                            pm = base + two * (z - xd[2 * s + 1])
                            om = math.sqrt(fl2 if q < fl2 else q)  # NaN propagates
                            r = one / ((om + wr) * om)
                            a1 = nn * om * r
                            n2 = (pm + h * g) - fcd * a1
                            q = (wr2 + (pm + h * g)) - fcd * a1
                            om2 = math.sqrt(fl2 if q < fl2 else q)
                            r2 = one / ((om2 + wr) * om2)
                            a2 = n2 * om2 * r2
                            n3 = (pm + h * g) - fcd * a2
                            q = (wr2 + (pm + h * g)) - fcd * a2
                            om3 = math.sqrt(fl2 if q < fl2 else q)
                            r3 = one / ((om3 + wr) * om3)
                            a3 = n3 * om3 * r3
                            p4 = base + two * (z - W1) + two * h * g
                            n4 = p4 - fcd2 * a3
                            q = (wr2 + p4) - fcd2 * a3
                            om4 = math.sqrt(fl2 if q < fl2 else q)
                            r4 = one / ((om4 + wr) * om4)
                            a4 = n4 * om4 * r4
                            # slopes, quadrature and state as spatial.py forms them
                            k1 = g - cd * a1
                            k2 = g - cd * a2
                            k3 = g - cd * a3
                            k4 = g - cd * a4
                            tau = tau + (a1 * (om + wr) * r + two * (a2 * (om2 + wr) * r2
                                         + a3 * (om3 + wr) * r3) + a4 * (om4 + wr) * r4)
                            zp = z + sixth * (k1 + two * (k2 + k3) + g)
                            nn = (base + two * (zp - W1)) - scd2 * a4  # the next sub-step's
                            q = (wr2 + (base + two * (zp - W1))) - scd2 * a4
                            z = z + sixth * (k1 + two * (k2 + k3) + k4)
                        # next pulse's work: independent of the state, fills the gaps
                        for j in range(2 * s + 1, 2 * s + 3):
                            xn[j] = work(n, j, F(j) * half, load, invj, asn, acs, icos, isin,
                                         rel, phi, gphi, h_tq, h_p, h_len, h_win, h_wout,
                                         inv_win, inv_wout, code)
                    if run:
                        nn = base + two * (z - xd[2 * S])
                        q = wr2 + nn
                        om = math.sqrt(fl2 if q < fl2 else q)
                        w = nn * om * (one / ((om + wr) * om))
                else:
                    # ---- S RK4 sub-steps of the speed form, u held ----
                    xn[0] = xd[M - 1]
                    if run:
                        g = cv * u
                        w = dw
                        base = wr + dw  # ω at the sub-step start: the first reciprocal's argument
                    for s in range(S):
                        if run:
                            g0 = g - xd[2 * s]
                            gm = g - xd[2 * s + 1]
                            g1 = g - xd[2 * s + 2]
                            # 1/max(ω, floor), written so that a NaN propagates (as jnp.maximum)
                            q = base
                            i1 = one / (fl if q < fl else q)
                            q = (base - hcd) + (half * g0) * i1  # = ω_r + Δω_2
                            i2 = one / (fl if q < fl else q)
                            q = (base - hcd) + (half * gm) * i2  # = ω_r + Δω_3
                            i3 = one / (fl if q < fl else q)
                            q = (base - fcd) + (h * gm) * i3  # = ω_r + Δω_4
                            i4 = one / (fl if q < fl else q)
                            # slopes, stage values, quadrature and state as spatial.py forms them
                            k1 = i1 * g0 - cd
                            w2 = w + half * k1
                            k2 = i2 * gm - cd
                            w3 = w + half * k2
                            k3 = i3 * gm - cd
                            w4 = w + h * k3
                            k4 = i4 * g1 - cd
                            tau = tau + (w * i1 + two * (w2 * i2 + w3 * i3) + w4 * i4)
                            part = k1 + two * (k2 + k3) - cd
                            base = (wr + (w + sixth * part)) + (sixth * g1) * i4
                            w = w + sixth * (k1 + two * (k2 + k3) + k4)
                        # next pulse's d: independent of the state, fills the gaps
                        for j in range(2 * s + (0 if (k < 0 and s == 0) else 1), 2 * s + 3):
                            xn[j] = dist(n, j, F(j) * half, theta_n, direct, load, invj, s_amp,
                                         s_nu, s_ph, asn, acs, coff, soff, rel, phi, h_tq, h_p,
                                         h_len, inv_p, inv_win, inv_wout, code)
                if run:  # k = −1 only primed xn with pulse 0's values
                    dt_new = dt - inv_wr * sixth * tau
                    finite = math.isfinite(dt_new) and math.isfinite(w)
                    if not (finite and wr + w > thr):
                        # failure: freeze at the last good pulse; the rest of the trace repeats it
                        st = 1 if finite else 2
                        failed = k + 1
                        if trace:
                            for kk in range(k, n_pulses):
                                pos_out[n, kk] = wr * dt
                        break
                    dt = dt_new
                    dw = w
                    # ---- controller, direct form ----
                    e = dt * neg_inv_unit
                    v = b0 * e
                    for i in range(ne):
                        v += b_a[n, i + 1] * eh[i]
                    for i in range(nv):
                        v -= a_a[n, i] * vh[i]
                    u = uff + sgn * v
                    for i in range(ne - 1, 0, -1):
                        eh[i] = eh[i - 1]
                    if ne > 0:
                        eh[0] = e
                    for i in range(nv - 1, 0, -1):
                        vh[i] = vh[i - 1]
                    if nv > 0:
                        vh[0] = v
                    # ---- window statistics ----
                    e_th = wr * dt
                    if trace:
                        pos_out[n, k] = e_th
                    if k + 1 > settle:
                        s_sum += e_th
                        s_max = max(s_max, e_th)
                        s_min = min(s_min, e_th)
                        cnt += 1
                xd, xn = xn, xd
                advance(n, dth, asn, acs, rc, rs, rel, phi, h_p, inv_p)
            if cnt > 0:
                mean = s_sum / F(cnt)
                dev_out[n] = max(s_max - mean, mean - s_min)
                mean_out[n] = mean
            else:
                dev_out[n] = zero
                mean_out[n] = zero
            status_out[n] = st
            failed_out[n] = failed
            count_out[n] = cnt

    return kernel


def numba_kernel(dtype="float64", form="speed"):
    """The numba kernel for ``dtype`` and ``form`` (compiled on its first call)."""
    try:
        import numba  # noqa: F401  (availability check; the kernel imports it again)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "run_numba needs numba: pip install numba (or pip install -e '.[bench]')") from exc
    F = np.dtype(dtype).type
    if F not in (np.float64, np.float32):
        raise ValueError(f"dtype must be float64 or float32, got {dtype}")
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    key = (F, form)
    if key not in _KERNELS:
        _KERNELS[key] = _make_kernel(F, form == "energy")
    return _KERNELS[key]


_ORDER = ("omega_r", "omega0", "pulse_distance_rad", "c_volt", "c_damp", "inv_inertia", "b", "a",
          "sign", "error_unit_s", "u_ff", "load_Nm", "sine_amplitude_Nm",
          "sine_freq_rad_per_rad", "sine_phase_rad", "sheet_torque_Nm", "sheet_pitch_rad",
          "sheet_exit_start_rad", "sheet_entry_width_rad", "sheet_exit_width_rad",
          "sheet_entry_start_rad", "sheet_edge_shape")


def run_numba(inputs: dict, n_pulses: int, settle_pulses: int, substeps: int, trace: bool = False,
              *, min_speed_fraction: float = 0.1, form: str = "speed", dtype="float64",
              sines: str = "phasor") -> dict:
    """The loop as a numba ``prange`` over scenarios with a scalar loop over pulses inside.

    Same arguments and result as :func:`run_numpy`; ``dtype`` is ``"float64"`` or
    ``"float32"`` (inputs are cast; all arithmetic in that type); ``sines="direct"`` calls
    ``sin`` at every stage angle instead of rotating phasors (speed form). Raises ImportError
    without numba. The first call per dtype compiles (about 10 s here; ``cache=False``).
    """
    _check_args(inputs, n_pulses, settle_pulses, substeps, min_speed_fraction, form, sines)
    kernel = numba_kernel(dtype, form)
    F = np.dtype(dtype).type
    args = [np.ascontiguousarray(inputs[k], dtype=F) for k in _ORDER]
    n = args[0].shape[0]
    args[6] = args[6].reshape(n, -1)
    args[7] = args[7].reshape(n, -1)
    pos = np.empty((n, n_pulses) if trace else (1, 1), F)
    dev, mean = np.empty(n, F), np.empty(n, F)
    status, failed, count = (np.empty(n, np.int32) for _ in range(3))
    kernel(*args, int(n_pulses), int(settle_pulses), int(substeps), float(min_speed_fraction),
           sines == "direct", bool(trace), pos, dev, mean, status, failed, count)
    out = {"deviation_rad": dev, "mean_position_error_rad": mean, "status": status,
           "failed_at_pulse": failed, "n_window_pulses": count}
    if trace:
        out["position_error_rad"] = pos
    return out


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
def _main(argv=None):
    import argparse
    import json
    import os
    import sys
    import time
    from pathlib import Path

    ap = argparse.ArgumentParser(description="pulse-steps/s of the numpy and numba peers")
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--pulses", type=int, default=600)
    ap.add_argument("--substeps", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--forms", default="speed,energy", help="comma-separated: speed, energy")
    ap.add_argument("--numpy-n", type=int, default=None, help="scenarios for numpy (default --n)")
    ap.add_argument("--numpy-pulses", type=int, default=None,
                    help="pulses for numpy (default --pulses)")
    ap.add_argument("--float32", action="store_true", help="also time the float32 numba kernel")
    ap.add_argument("--direct", action="store_true", help="also time sines='direct' (speed)")
    ap.add_argument("--check", type=int, default=64,
                    help="scenarios compared with edcjax.simulate (0: skip)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    forms = [f.strip() for f in args.forms.split(",") if f.strip()]
    for f in forms:
        if f not in FORMS:
            ap.error(f"--forms: unknown form {f!r}")

    here = Path(__file__).resolve().parent
    sys.path.insert(0, str(here.parent))  # benchmark this checkout's edcjax
    sys.path.insert(0, str(here))
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numba
    from bench_core import random_specs

    import edcjax

    specs = random_specs(args.n, args.seed, args.pulses, args.substeps)
    t0 = time.perf_counter()
    # edcjax.stack (jnp.stack over 10,000 device arrays per leaf) takes minutes; stacking the
    # leaves in numpy gives the same batch
    batch = jax.tree.map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])),
                         *[edcjax.scenario_from_spec(s) for s in specs])
    inputs = peer_inputs(batch)
    P, S = args.pulses, args.substeps
    settle = P // 6
    print(f"built {args.n} scenarios in {time.perf_counter() - t0:.1f} s; {os.cpu_count()} CPUs, "
          f"{numba.get_num_threads()} numba threads; {args.n} x {P} pulses x {S} sub-steps",
          flush=True)
    res = {"n": args.n, "pulses": P, "substeps": S, "cpu_count": os.cpu_count(),
           "numba_threads": numba.get_num_threads()}

    def sub(d, m):
        return {k: v[:m] for k, v in d.items()}

    def time_numba(label, **kw):
        t0 = time.perf_counter()
        run_numba(sub(inputs, 2), P, settle, S, **kw)
        compile_s = time.perf_counter() - t0
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            out = run_numba(inputs, P, settle, S, **kw)
            runs.append(time.perf_counter() - t0)
        steady = float(np.median(runs))
        rate = args.n * P / steady
        print(f"numba {label}: compile {compile_s:.2f} s, median {steady:.3f} s "
              f"(runs {', '.join(f'{r:.3f}' for r in runs)}), {rate:.3g} pulse-steps/s", flush=True)
        res[f"numba_{label}"] = {"compile_s": compile_s, "steady_s": steady, "runs_s": runs,
                                 "pulse_steps_per_s": rate}
        return out

    def time_numpy(label, **kw):
        nn = args.numpy_n or args.n
        pn = args.numpy_pulses or P
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            run_numpy(sub(inputs, nn), pn, pn // 6, S, trace=False, **kw)
            runs.append(time.perf_counter() - t0)
        wall = float(np.median(runs))
        rate = nn * pn / wall
        print(f"numpy {label}: {nn} x {pn} pulses, median {wall:.2f} s "
              f"(runs {', '.join(f'{r:.2f}' for r in runs)}), {rate:.3g} pulse-steps/s", flush=True)
        res[f"numpy_{label}"] = {"n": nn, "pulses": pn, "steady_s": wall, "runs_s": runs,
                                 "pulse_steps_per_s": rate}

    outs = {}
    for form in forms:
        outs[form] = time_numba(f"{form}_float64", form=form)
        if args.float32:
            o32 = time_numba(f"{form}_float32", form=form, dtype="float32")
            res[f"{form}_float32_vs_float64_deviation_rad"] = float(np.max(np.abs(
                o32["deviation_rad"].astype(np.float64) - outs[form]["deviation_rad"])))
        if args.direct and form == "speed":
            time_numba("speed_float64_direct", form=form, sines="direct")
    for form in forms:
        time_numpy(form, form=form)
        if args.direct and form == "speed":
            time_numpy("speed_direct", form=form, sines="direct")

    if args.check:
        m = min(args.check, args.n)
        jx = edcjax.simulate(jax.tree.map(lambda x: x[:m], batch), edcjax.EventDriven(substeps=S),
                             edcjax.Window.of(P, settle), saveat=edcjax.SaveAt(trace=False))
        dj = np.asarray(jx.summary.deviation_rad)
        res["check"] = {"scenarios": m}
        for form in forms:
            d_nb = float(np.max(np.abs(outs[form]["deviation_rad"][:m] - dj)))
            npo = run_numpy(sub(inputs, m), P, settle, S, trace=False, form=form)
            d_np = float(np.max(np.abs(npo["deviation_rad"] - dj)))
            same = bool(np.all(outs[form]["status"][:m] == np.asarray(jx.summary.status)))
            print(f"{form} form vs edcjax.simulate on {m} scenarios: max |deviation difference| "
                  f"numba {d_nb:.1e} rad, numpy {d_np:.1e} rad; status equal: {same}")
            res["check"][form] = {"numba_vs_jax_deviation_rad": d_nb,
                                  "numpy_vs_jax_deviation_rad": d_np, "status_equal": same}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return res


if __name__ == "__main__":
    _main()

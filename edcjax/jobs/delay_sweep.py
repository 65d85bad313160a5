"""``kind = "delay-sweep"``: how a computational delay τ degrades the event-driven loop
(lecture 6.2 "timing and computational delay"; DESIGN §5).

The voltage computed at pulse k does not act at the pulse: it is written τ seconds later,
at t_k + τ, and the previous voltage stays on until then. The job sweeps τ from 0 to a
large fraction of the pulse period T_pulse = 2π/(PPR·ω) at each configured speed, for
the paper scenario (the scenario tables of ``experiments/edc_388.toml``), and reports

- the **deviation** max |e_θ − mean e_θ| over the printing window of the nonlinear
  spatial simulator, :func:`edcjax.simulate` with ``delay_s = τ``;
- the **spectral radius** ρ of the linearised delayed loop (below) and the **largest
  stable delay**: the smallest τ > 0 at which ρ reaches 1 (the loop is stable for every
  smaller delay).

**Exact linear model of the delayed loop.** Around the steady state (eq. 6) the plant is
eq. (7), d/dθ [Δt, Δω] = A [Δt, Δω] + B_u Δu with
A = [[0, −1/ω_e²], [0, −(k²/R + B)/(J ω_e)]], B_u = [0, (k/R)/(J ω_e)]. To first order the
motor turns through α = ω_e τ' while the old voltage is still on, where τ = m·T_pulse + τ'
(m = 0 for τ < T_pulse). Over one pulse distance Δθ the input is therefore u_{k−m−1} on
[θ_k, θ_k + α] and u_{k−m} on [θ_k + α, θ_{k+1}], and the ZOH splits into two exact
sub-intervals (scipy.linalg.expm of the augmented matrix)::

    x_{k+1} = Φ2 (Φ1 x_k + Γ1 u_{k−m−1}) + Γ2 u_{k−m}
    Φ1, Γ1 = ZOH over α;   Φ2, Γ2 = ZOH over Δθ − α

closed with the controller of :mod:`edcjax.controllers` in direct form (DESIGN §3):
e_k = −Δt_k / error_time_unit_s, v_k = Σ b_i e_{k−i} − Σ a_i v_{k−i}, Δu_k = sign · K · v_k.
The state is (Δt, Δω, past errors, past v, the m + 1 voltages not yet applied). With
τ = 0 this is exactly :func:`edcjax.linear.closed_loop`.

Config (scenario tables as for ``kind = "simulate"``; unknown keys are rejected)::

    kind = "delay-sweep"
    [motor] [encoder] [reference] [controller] [disturbance] [simulation]
    [delay_sweep]
    speeds_rad_s = [388.0]             # default: [reference.speed_rad_s]
    delay_fractions = [0.0, 0.1, ..., 0.9]   # τ / T_pulse; or delays_s = [...] (seconds)
    allow_delay_beyond_period = false  # τ ≥ T_pulse is refused unless true
    stability_search_max_fraction = 10.0   # the ρ < 1 search range, in T_pulse
    n_linear_points = 400              # grid of the ρ(τ) curve
    spec_deviation_rad = 0.25          # section 2

**The time-driven baseline** (``include_baseline = true``, the default) is swept too: the
observer-based PD of :mod:`edcjax.observer` (``[baseline]`` table as for
``kind = "compare"``: ``ppr`` (12), ``sample_period_s``, ``substeps``, gains, …) on the
same disturbance and time window, with the u computed at sample t_k acting from t_k + τ
(:func:`edcjax.simulate_timedriven` with ``delay_s``). Its delays are the same
*fractions*, of its own period T_s (with ``delays_s``, the same seconds, those ≥ T_s
skipped). Table ``baseline_delay_sweep``; figure ``deviation_vs_delay_fraction_both``.

With ``allow_delay_beyond_period = true`` the linear analysis covers τ ≥ T_pulse (m ≥ 1);
the nonlinear sweep is attempted too and, if the simulator cannot apply a voltage more
than one pulse late, the job stops with a one-line ConfigError saying so.
"""

from __future__ import annotations

import copy
import inspect
import itertools
import math

import numpy as np

from ..config import Checker, ConfigError, validate_scenario_spec, validate_simulation

__all__ = [
    "DEFAULT_DELAY_FRACTIONS",
    "DelayedLoop",
    "delayed_closed_loop_matrix",
    "delayed_spectral_radius",
    "max_stable_delay_s",
    "max_stable_gain_with_delay",
    "pulse_period_s",
    "run",
    "simulator_supports_delay",
    "validate",
]

TOP_LEVEL = ("kind", "title", "seed", "motor", "encoder", "reference", "controller",
             "disturbance", "simulation", "delay_sweep", "baseline")
DEFAULT_DELAY_FRACTIONS = [round(0.1 * i, 10) for i in range(10)]  # 0, 0.1, …, 0.9
FAST_SETTLE_S = 1.0
FAST_PRINT_S = 1.5
FAST_N_DELAYS = 4


# --------------------------------------------------------------------------- linear model
def pulse_period_s(speed_rad_s: float, ppr: int = 1) -> float:
    """T_pulse = 2π / (PPR · ω) [s]: 16.2 ms at 388 rad/s and 1 PPR."""
    return 2.0 * math.pi / (int(ppr) * float(speed_rad_s))


def _zoh(A: np.ndarray, Bu: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """(Φ, Γ) = exact ZOH of d/dθ x = A x + B_u u over ``angle`` rad."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = Bu
    import scipy.linalg  # here: validating a config imports this module, and needs no scipy

    E = scipy.linalg.expm(M * angle)
    return E[:n, :n], E[:n, n]


def _split_delay(delay_s: float, period_s: float) -> tuple[int, float]:
    """(m, τ'/T) with τ = (m + τ'/T)·T, 0 ≤ τ'/T < 1 (robust to rounding at integers)."""
    r = float(delay_s) / period_s
    m = math.floor(r)
    frac = r - m
    if frac > 1.0 - 1e-12:
        m, frac = m + 1, 0.0
    return m, max(frac, 0.0)


class DelayedLoop:
    """The linearised delayed loop of one (motor, controller, speed, PPR), with the plant
    (eq. 7) and H's coefficients computed once so that sweeps over τ and K are cheap.

    Example:
        >>> from edcjax import MotorParams, hc2
        >>> loop = DelayedLoop(MotorParams(), hc2(), 388.0)
        >>> round(loop.spectral_radius(0.0), 3)
        0.929
    """

    def __init__(self, motor, controller, speed_rad_s: float, *, ppr: int = 1):
        from .. import linear as lin

        plant = lin.linearise(motor, speed_rad_s)
        self.A, self.B_u = plant.A, plant.B_u
        self.speed_rad_s = float(speed_rad_s)
        self.ppr = int(ppr)
        self.pulse_distance_rad = 2.0 * math.pi / self.ppr
        self.period_s = pulse_period_s(speed_rad_s, ppr)
        self.b, self.a = lin.controller_coefficients(controller, speed_rad_s)
        self.sign = float(getattr(controller, "sign", -1.0))
        self.unit = float(getattr(controller, "error_time_unit_s", 1e-3))

    def matrix(self, delay_s: float, gain: float = 1.0) -> np.ndarray:
        """Closed-loop matrix M: X_{k+1} = M X_k (see the module docstring)."""
        if not (math.isfinite(float(delay_s)) and float(delay_s) >= 0):
            raise ValueError(f"delay_s must be finite and >= 0, got {delay_s}")
        dth = self.pulse_distance_rad
        m, frac = _split_delay(delay_s, self.period_s)
        alpha = frac * dth
        Phi1, Gam1 = _zoh(self.A, self.B_u, alpha)
        Phi2, Gam2 = _zoh(self.A, self.B_u, dth - alpha)
        b, a = self.b, self.a
        ne, na, nq = b.size - 1, a.size, m + 1
        ie, iv, iq = 2, 2 + ne, 2 + ne + na
        n = iq + nq
        row_e = np.zeros(n)
        row_e[0] = -1.0 / self.unit  # e_k = t_r − t_m = −Δt_k, in controller time units
        row_v = b[0] * row_e
        for i in range(ne):
            row_v[ie + i] += b[i + 1]
        for i in range(na):
            row_v[iv + i] -= a[i]
        row_u = self.sign * gain * row_v

        M = np.zeros((n, n))
        M[:2, :2] = Phi2 @ Phi1
        M[:2, iq + m] += Phi2 @ Gam1  # u_{k−m−1} acts over the first α rad
        if m == 0:
            M[:2, :] += np.outer(Gam2, row_u)  # u_k itself, from θ_k + α on
        else:
            M[:2, iq + m - 1] += Gam2  # u_{k−m}
        if ne:
            M[ie] = row_e
            for i in range(1, ne):
                M[ie + i, ie + i - 1] = 1.0
        if na:
            M[iv] = row_v
            for i in range(1, na):
                M[iv + i, iv + i - 1] = 1.0
        M[iq] = row_u
        for j in range(1, nq):
            M[iq + j, iq + j - 1] = 1.0
        return M

    def spectral_radius(self, delay_s: float, gain: float = 1.0) -> float:
        """max |eig M|; the loop is stable iff < 1."""
        return float(np.max(np.abs(np.linalg.eigvals(self.matrix(delay_s, gain)))))

    def max_stable_gain(self, delay_s: float, *, gain_max: float = 100.0,
                        n_grid: int = 400) -> float:
        """The largest loop-gain multiplier K such that the loop is stable for every gain in
        (0, K): the gain margin the delay leaves. M(K) is affine in K (only the rows fed by
        Δu scale), so it is assembled twice. NaN if unstable at small K, inf if stable up
        to ``gain_max``.
        """
        M0 = self.matrix(delay_s, 0.0)
        dM = self.matrix(delay_s, 1.0) - M0

        def f(k):
            return float(np.max(np.abs(np.linalg.eigvals(M0 + k * dM)))) - 1.0

        ks = np.linspace(0.0, gain_max, int(n_grid))[1:]
        lo = ks[0] * 1e-3
        if f(lo) >= 0:
            return math.nan
        for k in ks:
            if f(k) >= 0:
                import scipy.optimize

                return float(scipy.optimize.brentq(f, lo, k, xtol=1e-10, rtol=1e-10))
            lo = k
        return math.inf

    def max_stable_delay_s(self, *, max_fraction: float = 10.0, n_grid: int = 400,
                           gain: float = 1.0) -> tuple[float, str]:
        """The largest τ such that the loop is stable for every delay in [0, τ).

        Scans ρ(τ) on ``n_grid`` points of [0, max_fraction·T_pulse] and refines the
        first crossing of ρ = 1 with brentq. Returns (τ [s], note): τ = 0 with note
        "unstable without delay" if ρ(0) ≥ 1; τ = inf if ρ < 1 over the whole range.
        """
        T = self.period_s

        def f(tau):
            return self.spectral_radius(tau, gain) - 1.0

        if f(0.0) >= 0:
            return 0.0, "unstable without delay"
        taus = np.linspace(0.0, max_fraction * T, int(n_grid))
        for lo, hi in itertools.pairwise(taus):
            if f(hi) >= 0:
                import scipy.optimize

                tau = scipy.optimize.brentq(f, lo, hi, xtol=1e-12 * T, rtol=1e-12)
                return float(tau), "first crossing of rho = 1"
        return math.inf, f"stable over the searched range (tau <= {max_fraction:g} T_pulse)"


def delayed_closed_loop_matrix(motor, controller, speed_rad_s: float, delay_s: float, *,
                               ppr: int = 1, gain: float = 1.0) -> np.ndarray:
    """Closed-loop matrix X_{k+1} = M X_k of the linearised loop with computational delay.

    X = (Δt [s], Δω [rad/s], e_{k−1}…, v_{k−1}…, u_{k−1}, …, u_{k−m−1}); see the module
    docstring for the model. ``controller`` is any object with ``coefficients(ω)`` and the
    ``sign`` / ``error_time_unit_s`` convention (``hc1()``, ``hc2()``, ``DiscreteTF``).

    Example:
        >>> from edcjax import MotorParams, hc2
        >>> M = delayed_closed_loop_matrix(MotorParams(), hc2(), 388.0, 0.0)
        >>> round(float(max(abs(np.linalg.eigvals(M)))), 3)
        0.929
    """
    return DelayedLoop(motor, controller, speed_rad_s, ppr=ppr).matrix(delay_s, gain)


def delayed_spectral_radius(motor, controller, speed_rad_s: float, delay_s: float, *,
                            ppr: int = 1, gain: float = 1.0) -> float:
    """max |eig| of :func:`delayed_closed_loop_matrix`; stable iff < 1."""
    return DelayedLoop(motor, controller, speed_rad_s, ppr=ppr).spectral_radius(delay_s, gain)


def max_stable_gain_with_delay(motor, controller, speed_rad_s: float, delay_s: float, *,
                               ppr: int = 1, gain_max: float = 100.0,
                               n_grid: int = 400) -> float:
    """:meth:`DelayedLoop.max_stable_gain`."""
    return DelayedLoop(motor, controller, speed_rad_s, ppr=ppr).max_stable_gain(
        delay_s, gain_max=gain_max, n_grid=n_grid)


def max_stable_delay_s(motor, controller, speed_rad_s: float, *, ppr: int = 1,
                       max_fraction: float = 10.0, n_grid: int = 400,
                       gain: float = 1.0) -> tuple[float, str]:
    """:meth:`DelayedLoop.max_stable_delay_s`."""
    return DelayedLoop(motor, controller, speed_rad_s, ppr=ppr).max_stable_delay_s(
        max_fraction=max_fraction, n_grid=n_grid, gain=gain)


def simulator_supports_delay() -> bool:
    """Whether :func:`edcjax.simulate` has the ``delay_s`` keyword."""
    from ..spatial import simulate

    return "delay_s" in inspect.signature(simulate).parameters


# --------------------------------------------------------------------------- validation
def _spec_at(config: dict, speed: float) -> dict:
    c = {k: copy.deepcopy(config.get(k)) for k in ("motor", "encoder", "controller",
                                                   "disturbance", "simulation")}
    ref = copy.deepcopy(config.get("reference")) or {}
    if isinstance(ref, dict):
        ref["speed_rad_s"] = speed
    c["reference"] = ref
    return {k: v for k, v in c.items() if v is not None}


def validate(config: dict) -> dict:
    """Check a ``kind = "delay-sweep"`` config; return it normalised (defaults filled).

    Raises :class:`ConfigError` (one line, naming the dotted key) on any problem.
    """
    top = Checker(config, "")
    top.str("kind", required=True, choices=("delay-sweep",))
    for key in TOP_LEVEL[1:]:
        top.raw(key)
    top.reject_unknown()
    title = top.str("title", None)
    top.int("seed", None, ge=0, le=2**32 - 1)
    base = validate_scenario_spec(config)
    ppr = base["encoder"]["ppr"]

    d = Checker(config.get("delay_sweep"), "delay_sweep")
    speeds = d.floats("speeds_rad_s")
    if speeds is None:
        speeds = [base["reference"]["speed_rad_s"]]
    for w in speeds:
        if not w > 0:
            raise ConfigError("delay_sweep.speeds_rad_s",
                              f"entries must be > 0 (eq. 3 needs ω > 0), got {w}")
    allow = d.bool("allow_delay_beyond_period", False)
    has_frac, has_s = d.has("delay_fractions"), d.has("delays_s")
    if has_frac and has_s:
        raise ConfigError("delay_sweep.delays_s", "give either delay_fractions or delays_s, not both")
    min_period = min(pulse_period_s(w, ppr) for w in speeds)
    if has_s:
        delays = d.floats("delays_s")
        for v in delays:
            if v < 0:
                raise ConfigError("delay_sweep.delays_s", f"a delay must be >= 0, got {v}")
            if v >= min_period and not allow:
                raise ConfigError(
                    "delay_sweep.delays_s",
                    f"τ = {v:g} s is not shorter than the pulse period {min_period:g} s "
                    f"(2π/(PPR·ω) at {max(speeds):g} rad/s); set "
                    "delay_sweep.allow_delay_beyond_period = true to analyse it")
        mode, values = "seconds", delays
    else:
        fr = d.floats("delay_fractions")
        fr = list(DEFAULT_DELAY_FRACTIONS) if fr is None else fr
        for v in fr:
            if v < 0:
                raise ConfigError("delay_sweep.delay_fractions", f"a delay must be >= 0, got {v}")
            if v >= 1.0 and not allow:
                raise ConfigError(
                    "delay_sweep.delay_fractions",
                    f"τ/T_pulse = {v:g} is a delay not shorter than the pulse period; set "
                    "delay_sweep.allow_delay_beyond_period = true to analyse it")
        mode, values = "fractions", fr
    ds = {
        "speeds_rad_s": speeds,
        "mode": mode,
        "values": values,
        "allow_delay_beyond_period": allow,
        "stability_search_max_fraction": d.float("stability_search_max_fraction", 10.0, gt=0,
                                                 le=100.0),
        "n_linear_points": d.int("n_linear_points", 400, ge=10, le=100_000),
        "spec_deviation_rad": d.float("spec_deviation_rad", 0.25, gt=0),
        "include_baseline": d.bool("include_baseline", True),
    }
    d.reject_unknown()
    baseline = None
    if ds["include_baseline"]:
        from .compare import _validate_baseline

        baseline = _validate_baseline(config, base)
    elif config.get("baseline") is not None:
        raise ConfigError("baseline", "given, but delay_sweep.include_baseline = false")

    specs = []
    for w in speeds:
        sc = _spec_at(config, w)
        try:
            spec = validate_scenario_spec(sc)
            spec["simulation"] = validate_simulation(sc, spec, batch=len(values), trace=False)
        except ConfigError as exc:
            msg = str(exc)[len(exc.key) + 2:] if exc.key else str(exc)
            raise ConfigError(exc.key, f"{msg} (at delay_sweep speed {w:g} rad/s)") from None
        specs.append(spec)
    if baseline is not None:
        from .compare import baseline_budget

        sim0 = specs[0]["simulation"]
        n0, s0 = sim0["n_pulses"], sim0["settle_pulses"]
        f0 = speeds[0] * ppr / (2 * math.pi)  # the baseline runs the same seconds
        baseline_budget(baseline, print_s=(n0 - s0) / f0, settle_s=s0 / f0,
                        batch=len(values) * len(speeds), substeps=baseline["substeps"], trace=False)
    out = {"kind": "delay-sweep", "delay_sweep": ds, "specs": specs, "spec": base,
           "baseline": baseline}
    if title is not None:
        out["title"] = title
    return out


# --------------------------------------------------------------------------- the run
def _fast_subset(values: list[float], k: int) -> list[float]:
    if len(values) <= k:
        return list(values)
    idx = np.unique(np.round(np.linspace(0, len(values) - 1, k)).astype(int))
    return [values[i] for i in idx]


def _processor_delay_s() -> tuple[float, float]:
    """Work before the output write of one event-driven update under the default
    :mod:`edcjax.cpuload` model: (cycles, seconds). An illustration, not a measurement."""
    from ..cpuload import EventDrivenSpec, ProcessorModel
    from ..realisation import OpCounts

    p, e = ProcessorModel(), EventDrivenSpec()
    ops = e.controller_ops + e.error_ops + e.feedforward_ops
    before = OpCounts(mul_before=ops.mul_before, add_before=ops.add_before,
                      div_before=ops.div_before, moves_before=ops.moves_before)
    cycles = (p.cycles_per_interrupt + p.cycles_per_timestamp_read + p.op_cycles(before)
              + p.cycles_per_update_overhead + p.cycles_per_output_write)
    return cycles, cycles / p.clock_Hz


def _plot_deviation(frame, limits, spec_rad):
    import matplotlib.pyplot as plt

    from .. import plots  # noqa: F401  (selects the headless backend)

    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    notes = []
    for i, (w, sub) in enumerate(frame.groupby("speed_rad_s")):
        ok = sub["status"] == 0
        ax.plot(sub["delay_fraction"][ok], sub["deviation_rad"][ok], "o-", color=f"C{i}",
                label=f"{w:g} rad/s (nonlinear sim)")
        bad = ~ok & np.isfinite(sub["deviation_rad"])
        if bad.any():
            ax.plot(sub["delay_fraction"][bad], sub["deviation_rad"][bad], "x", color=f"C{i}",
                    ms=9, label=f"{w:g} rad/s: failed run")
        lim = limits.loc[limits["speed_rad_s"] == w, "max_stable_delay_fraction"].iloc[0]
        x_max = float(np.nanmax(frame["delay_fraction"])) if len(frame) else 1.0
        if math.isfinite(lim) and lim <= 1.5 * max(x_max, 1e-12):
            ax.axvline(lim, color=f"C{i}", ls=":", lw=1.0)
        else:
            notes.append(f"{w:g} rad/s: linear limit τ/T = {lim:.3g}")
    ax.axhline(spec_rad, color="C3", ls="-.", lw=0.9, label=f"spec {spec_rad:g} rad")
    if notes:
        ax.text(0.98, 0.03, "; ".join(notes) + " (off the axis)", transform=ax.transAxes,
                va="bottom", ha="right", fontsize=7)
    ax.set_xlabel("computational delay τ / T_pulse [-]")
    ax.set_ylabel("deviation max|e_θ − mean| [rad]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Deviation against computational delay (dotted: linear stability limit)")
    fig.tight_layout()
    return fig


def _plot_rho(curve, frame, limits):
    import matplotlib.pyplot as plt

    from .. import plots  # noqa: F401

    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for i, (w, sub) in enumerate(curve.groupby("speed_rad_s")):
        ax.plot(sub["delay_fraction"], sub["spectral_radius"], "-", color=f"C{i}",
                label=f"{w:g} rad/s")
        pts = frame[frame["speed_rad_s"] == w]
        ax.plot(pts["delay_fraction"], pts["spectral_radius"], "o", color=f"C{i}", ms=4)
        lim = limits.loc[limits["speed_rad_s"] == w, "max_stable_delay_fraction"].iloc[0]
        if math.isfinite(lim):
            ax.axvline(lim, color=f"C{i}", ls=":", lw=1.0)
    ax.axhline(1.0, color="C3", ls="-.", lw=0.9, label="ρ = 1")
    ax.axvline(1.0, color="0.5", ls="--", lw=0.8)
    ax.set_xlabel("computational delay τ / T_pulse [-]")
    ax.set_ylabel("spectral radius ρ [-]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Linearised delayed loop: spectral radius against delay")
    fig.tight_layout()
    return fig


def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Sweep the computational delay and write tables, figures and values through ``out``."""
    import jax
    import jax.numpy as jnp
    import pandas as pd

    from ..scenario import Scenario
    from ..spatial import simulate
    from ..status import status_message

    ds = cfg["delay_sweep"]
    supported = simulator_supports_delay()
    dtype = cfg["specs"][0]["simulation"]["dtype"]
    if dtype == "float64" and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)  # the CLI does this; direct callers may not
    values = _fast_subset(ds["values"], FAST_N_DELAYS) if fast else list(ds["values"])
    n_lin = min(ds["n_linear_points"], 100) if fast else ds["n_linear_points"]

    def sim_window(spec):
        sim = spec["simulation"]
        n, settle = sim["n_pulses"], sim["settle_pulses"]
        if fast:
            f_p = spec["reference"]["speed_rad_s"] * spec["encoder"]["ppr"] / (2 * math.pi)
            settle = min(settle, math.ceil(FAST_SETTLE_S * f_p))
            n = min(n, settle + math.ceil(FAST_PRINT_S * f_p))
        return n, settle

    def run_sim(sc, spec, tau):
        sim = spec["simulation"]
        n, settle = sim_window(spec)
        kw = {"delay_s": float(tau)} if supported else {}
        res = simulate(sc, n_pulses=n, settle_pulses=settle, substeps=sim["substeps"],
                       trace=False, min_speed_fraction=sim["min_speed_fraction"],
                       max_speed_fraction=sim["max_speed_fraction"], **kw)
        jax.block_until_ready(res)
        return res.summary

    # τ ≥ T_pulse: refuse before the sweep if the simulator cannot apply it.
    scenarios = []
    for spec in cfg["specs"]:
        sc = Scenario.from_spec(spec)
        scenarios.append(sc.astype(jnp.float32) if dtype == "float32" else sc)
    for spec, sc in zip(cfg["specs"], scenarios):
        w, ppr = spec["reference"]["speed_rad_s"], spec["encoder"]["ppr"]
        T = pulse_period_s(w, ppr)
        taus = [v * T for v in values] if ds["mode"] == "fractions" else values
        big = [t for t in taus if t >= T]
        if big and supported:
            try:
                simulate(sc, n_pulses=3, settle_pulses=0, substeps=spec["simulation"]["substeps"],
                         trace=False, delay_s=float(max(big)))
            except (ValueError, NotImplementedError) as exc:
                raise ConfigError(
                    "delay_sweep.allow_delay_beyond_period",
                    f"the spatial simulator cannot handle τ ≥ T_pulse ({max(big):g} s ≥ "
                    f"{T:g} s at {w:g} rad/s): {str(exc).splitlines()[0]}") from None

    rows, curve_rows, limit_rows = [], [], []
    for spec, sc in zip(cfg["specs"], scenarios):
        w, ppr = spec["reference"]["speed_rad_s"], spec["encoder"]["ppr"]
        sc64 = Scenario.from_spec(spec)  # the linear analysis is float64 numpy
        loop = DelayedLoop(sc64.motor, sc64.controller, w, ppr=ppr)
        T = loop.period_s
        taus = [v * T for v in values] if ds["mode"] == "fractions" else list(values)
        lim_s, note = loop.max_stable_delay_s(max_fraction=ds["stability_search_max_fraction"],
                                              n_grid=n_lin)
        rho0 = loop.spectral_radius(0.0)
        dev0 = None
        for tau in taus:
            rho = loop.spectral_radius(tau)
            kmax = loop.max_stable_gain(tau, n_grid=100 if fast else 400)
            if supported or tau == 0.0:
                s = run_sim(sc, spec, tau)
                dev, status = float(s.deviation_rad), int(s.status)
                mean_err = float(s.mean_position_error_rad)
                rate = float(s.update_rate_Hz)
            else:
                dev, status, mean_err, rate = math.nan, -1, math.nan, math.nan
            if tau == 0.0 and status == 0:
                dev0 = dev
            rows.append({
                "speed_rad_s": w, "ppr": ppr, "pulse_period_s": T,
                "delay_s": tau, "delay_fraction": tau / T, "delay_angle_rad": w * tau,
                "spectral_radius": rho, "linear_stable": bool(rho < 1.0),
                "max_stable_gain": kmax,
                "deviation_rad": dev,
                "mean_position_error_rad": mean_err, "update_rate_Hz": rate,
                "status": status,
                "status_message": (status_message(status) if status >= 0 else
                                   "not simulated: edcjax.simulate has no delay_s"),
                "spec_met": bool(status == 0 and dev <= ds["spec_deviation_rad"]),
            })
        for r in rows:
            if r["speed_rad_s"] == w:
                r["deviation_vs_no_delay"] = (r["deviation_rad"] / dev0
                                              if dev0 and math.isfinite(r["deviation_rad"]) else math.nan)
        grid = np.linspace(0.0, ds["stability_search_max_fraction"] * T, n_lin)
        for tau in grid:
            curve_rows.append({"speed_rad_s": w, "delay_s": tau, "delay_fraction": tau / T,
                               "spectral_radius": loop.spectral_radius(tau)})
        limit_rows.append({
            "speed_rad_s": w, "ppr": ppr, "pulse_period_s": T, "rho_no_delay": rho0,
            "max_stable_delay_s": lim_s, "max_stable_delay_fraction": lim_s / T,
            "max_stable_delay_angle_rad": w * lim_s,
            "searched_up_to_fraction": ds["stability_search_max_fraction"], "note": note,
        })
    frame = pd.DataFrame(rows)
    curve = pd.DataFrame(curve_rows)
    limits = pd.DataFrame(limit_rows)

    ctrl = cfg["spec"]["controller"]
    cyc, tau_cpu = _processor_delay_s()
    T_ref = pulse_period_s(ds["speeds_rad_s"][0], cfg["spec"]["encoder"]["ppr"])
    out.text(
        "## Computational delay (lecture 6.2)\n\n"
        f"The voltage computed at pulse k acts from t_k + τ on; the previous one stays on until "
        f"then. Controller {ctrl['type']}, {cfg['spec']['encoder']['ppr']} PPR, paper scenario. "
        "Deviation: nonlinear spatial simulator (edcjax.simulate with delay_s = τ). Stability: "
        "spectral radius ρ of the linearised loop (eq. 7) whose ZOH is split exactly at "
        "θ_k + ω_e τ into two sub-intervals (Φ1, Γ1 over ω_e τ with the old voltage; Φ2, Γ2 "
        "over Δθ − ω_e τ with the new one).\n\n"
        f"For scale: under the default CPU-load model (edcjax.cpuload, assumed 20 MHz MCU) the "
        f"work before the output write is ≈ {cyc:g} cycles = {tau_cpu * 1e6:.1f} µs, i.e. "
        f"τ/T_pulse ≈ {tau_cpu / T_ref:.1e} at {ds['speeds_rad_s'][0]:g} rad/s."
        + ("" if supported else
           "\n\n**edcjax.simulate has no `delay_s` keyword yet: only τ = 0 was simulated; the "
           "nonlinear columns of the other delays are NaN. The linear analysis is complete.**")
    )
    out.table("delay_sweep", frame,
              "Per speed and delay: τ, τ/T_pulse (T_pulse = 2π/(PPR·ω)), ω·τ, ρ of the "
              "linearised delayed loop, the nonlinear deviation over the printing window, its "
              "ratio to the deviation without delay, status, and whether the "
              f"{ds['spec_deviation_rad']:g} rad spec is met.")
    out.table("stability_limit", limits,
              "Largest delay for which the linearised loop is stable for every smaller delay "
              "(first crossing of ρ = 1; inf: no crossing in the searched range).")
    out.table("spectral_radius_curve", curve,
              "ρ of the linearised delayed loop on a fine grid of delays.", floatfmt=".5g")
    out.figure("deviation_vs_delay", _plot_deviation(frame, limits, ds["spec_deviation_rad"]),
               "Nonlinear deviation against τ/T_pulse per speed; dotted: the linear stability "
               "limit; dash-dot: the spec.")
    out.figure("spectral_radius_vs_delay", _plot_rho(curve, frame, limits),
               "Spectral radius of the linearised delayed loop against τ/T_pulse (dots: the "
               "sweep's delays; dotted: stability limit; dashed: one pulse period).")

    out.value("nonlinear_delay_supported", supported)
    for lr in limit_rows:
        tag = f"{lr['speed_rad_s']:g}"
        out.value(f"max_stable_delay_s_at_{tag}", lr["max_stable_delay_s"])
        out.value(f"max_stable_delay_fraction_at_{tag}", lr["max_stable_delay_fraction"])
        out.value(f"rho_no_delay_at_{tag}", lr["rho_no_delay"])
        sub = frame[frame["speed_rad_s"] == lr["speed_rad_s"]]
        first, last = sub.iloc[0], sub.iloc[-1]
        out.value(f"deviation_rad_at_{tag}_delay_fraction_{first['delay_fraction']:.3g}",
                  float(first["deviation_rad"]))
        out.value(f"deviation_rad_at_{tag}_delay_fraction_{last['delay_fraction']:.3g}",
                  float(last["deviation_rad"]))
        out.value(f"max_stable_gain_at_{tag}_delay_fraction_{first['delay_fraction']:.3g}",
                  float(first["max_stable_gain"]))
        out.value(f"max_stable_gain_at_{tag}_delay_fraction_{last['delay_fraction']:.3g}",
                  float(last["max_stable_gain"]))
        out.value(f"all_runs_ok_at_{tag}", bool((sub["status"] == 0).all()))
    if cfg.get("baseline") is not None:
        _baseline_sweep(cfg, out, frame, values, fast, sim_window)

    lines = []
    for lr in limit_rows:
        lim = lr["max_stable_delay_fraction"]
        sub = frame[frame["speed_rad_s"] == lr["speed_rad_s"]]
        first, last = sub.iloc[0], sub.iloc[-1]
        lines.append(
            f"- {lr['speed_rad_s']:g} rad/s: ρ(0) = {lr['rho_no_delay']:.4f}; "
            + (f"the linearised loop is stable for τ < {lr['max_stable_delay_s'] * 1e3:.3f} ms "
               f"= {lim:.3f} T_pulse"
               if math.isfinite(lim) and lim > 0 else lr["note"])
            + f". Gain margin (largest stable K): {first['max_stable_gain']:.3g} at τ/T = "
            f"{first['delay_fraction']:.3g}, {last['max_stable_gain']:.3g} at τ/T = "
            f"{last['delay_fraction']:.3g}; deviation {first['deviation_rad']:.4g} → "
            f"{last['deviation_rad']:.4g} rad.")
    out.text("### Stability limit\n\n" + "\n".join(lines))


def _baseline_sweep(cfg, out, edc_frame, values, fast, sim_window) -> None:
    """Sweep the same delays (as fractions of T_s) on the time-driven baseline."""
    import jax
    import jax.numpy as jnp
    import pandas as pd

    from ..disturbances import Disturbance
    from ..motor import MotorParams
    from ..observer import ObserverPD
    from ..status import status_message
    from ..timedriven import baseline_scenario, simulate_timedriven

    ds, bl = cfg["delay_sweep"], cfg["baseline"]
    Ts = bl["sample_period_s"]
    rows = []
    for spec in cfg["specs"]:
        w = spec["reference"]["speed_rad_s"]
        n_p, settle_p = sim_window(spec)
        T_p = pulse_period_s(w, spec["encoder"]["ppr"])
        settle = math.ceil(settle_p * T_p / Ts - 1e-9)
        n = max(settle + 1, math.ceil(n_p * T_p / Ts - 1e-9))
        d = spec["disturbance"]
        dist = Disturbance.build(load_Nm=d["load_Nm"], sines=d["sine"], sheets=d["sheets"],
                                 speed_rad_s=w)
        motor = MotorParams(**spec["motor"])
        ctrl = ObserverPD(**{k: bl[k] for k in ObserverPD().tuning_parameters()}, model=motor,
                          sample_period_s=Ts)
        sc = baseline_scenario(w, controller=ctrl, motor=motor, disturbance=dist, ppr=bl["ppr"],
                               feedforward_gain_V_s_per_rad=spec["controller"].get(
                                   "feedforward_gain_V_s_per_rad"))
        if spec["simulation"]["dtype"] == "float32":
            sc = sc.astype(jnp.float32)
        taus = ([v * Ts for v in values] if ds["mode"] == "fractions"
                else [v for v in values if v < Ts])
        dev0 = None
        for tau in taus:
            if tau >= Ts:
                continue  # the split-step baseline needs τ < T_s
            res = simulate_timedriven(sc, n_samples=n, settle_samples=settle,
                                      substeps=bl["substeps"],
                                      timer_resolution_s=bl["timer_resolution_s"], trace=False,
                                      min_speed_fraction=spec["simulation"]["min_speed_fraction"],
                                      max_speed_fraction=spec["simulation"]["max_speed_fraction"],
                                      delay_s=float(tau))
            jax.block_until_ready(res)
            s = res.summary
            dev, status = float(s.deviation_rad), int(s.status)
            if tau == 0.0 and status == 0:
                dev0 = dev
            rows.append({"speed_rad_s": w, "ppr": bl["ppr"], "sample_period_s": Ts,
                         "delay_s": tau, "delay_fraction": tau / Ts, "deviation_rad": dev,
                         "mean_position_error_rad": float(s.mean_position_error_rad),
                         "status": status, "status_message": status_message(status),
                         "spec_met": bool(status == 0 and dev <= ds["spec_deviation_rad"])})
        for r in rows:
            if r["speed_rad_s"] == w:
                r["deviation_vs_no_delay"] = (r["deviation_rad"] / dev0 if dev0 else math.nan)
    frame = pd.DataFrame(rows)
    out.table("baseline_delay_sweep", frame,
              f"Time-driven baseline (observer-based PD, {bl['ppr']} PPR, T_s = {Ts * 1e3:g} ms): "
              "deviation over the same printing window with the u computed at t_k acting from "
              "t_k + τ; τ/T_s as for the event-driven sweep's τ/T_pulse.")
    out.figure("deviation_vs_delay_fraction_both", _plot_both(edc_frame, frame, ds["spec_deviation_rad"]),
               "Deviation against the delay as a fraction of each controller's own update "
               "period: T_pulse = 2π/(PPR·ω) for the event-driven loop, T_s for the baseline.")
    for w, sub in frame.groupby("speed_rad_s"):
        first, last = sub.iloc[0], sub.iloc[-1]
        out.value(f"baseline_deviation_rad_at_{w:g}_delay_fraction_{first['delay_fraction']:.3g}",
                  float(first["deviation_rad"]))
        out.value(f"baseline_deviation_rad_at_{w:g}_delay_fraction_{last['delay_fraction']:.3g}",
                  float(last["deviation_rad"]))
        out.value(f"baseline_all_runs_ok_at_{w:g}", bool((sub["status"] == 0).all()))


def _plot_both(edc, base, spec_rad):
    import matplotlib.pyplot as plt

    from .. import plots  # noqa: F401

    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for i, (w, sub) in enumerate(edc.groupby("speed_rad_s")):
        ok = sub["status"] == 0
        ax.plot(sub["delay_fraction"][ok], sub["deviation_rad"][ok], "o-", color=f"C{i}",
                label=f"event-driven, {w:g} rad/s (τ/T_pulse)")
    for i, (w, sub) in enumerate(base.groupby("speed_rad_s")):
        ok = sub["status"] == 0
        ax.plot(sub["delay_fraction"][ok], sub["deviation_rad"][ok], "s--", color=f"C{i}",
                mfc="none", label=f"baseline, {w:g} rad/s (τ/T_s)")
    ax.axhline(spec_rad, color="C3", ls="-.", lw=0.9, label=f"spec {spec_rad:g} rad")
    ax.set_xlabel("computational delay / own update period [-]")
    ax.set_ylabel("deviation max|e_θ − mean| [rad]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Computational delay: event-driven vs time-driven baseline")
    fig.tight_layout()
    return fig

"""The time-driven loop of the industrial baseline: one ``jax.lax.scan`` over sample periods.

The baseline of the paper's section 4 samples at a fixed T_s (4 ms, 250 Hz) and reads a
12 PPR encoder whose pulses are counted and time-stamped asynchronously. Its controller
(:class:`~edcjax.observer.ObserverPD`) is an observer plus a PD. The loop is::

    for each sample k = 0 … n−1, with u_k held over [t_k, t_{k+1}) (zero-order hold):
        integrate eq. (1) over T_s (RK4, ``substeps`` sub-steps), d = d(θ) at the stages
        locate every encoder pulse θ = n Δθ crossed (Δθ = 2π/PPR) and time-stamp the last
        at t_{k+1}: observer update from (count, last stamp), then u_{k+1} (ObserverPD)

**State.** Like the spatial simulator (:mod:`edcjax.spatial`, DESIGN §2) the carry holds
deviations from the reference, never absolute values: the position error
e_θ = θ_r − θ with θ_r = ω_r t (eq. 5's e_θ, the print-quality signal) and Δω = ω − ω_r;
the observer likewise carries ê = θ_r − θ̂ and Δω̂ = ω̂ − ω_r. The dynamics (eq. 1) are::

    de_θ/dt = −Δω
    dΔω/dt  = a₀ + (k/(R J)) Δu − ((k²/R + B)/J) Δω − d(θ)/J,   θ = θ_r − e_θ

with u = u_ff + Δu and a₀ = (k/(R J)) u_ff − ((k²/R + B)/J) ω_r (zero for K_ff of eq. 6).
Angles are measured from the pulse grid point just below θ_r(t_k), which is computed
before the scan, so pulse detection only ever compares small numbers.

**Pulses.** On each sub-step [τ₀, τ₀ + h] the angle is interpolated with the cubic
Hermite polynomial through θ and ω = dθ/dt at both ends (exact to O(h⁴), the order of the
integrator), and the crossing of the last grid angle n Δθ passed is found with Newton's
method on that cubic, starting from the linear interpolant. The stamp is optionally
quantised down to a multiple of ``timer_resolution_s`` (a free-running timer).

**Failure as data.** If ω falls below ``min_speed_fraction · ω_r`` at a sub-step end (stall
or reversal: the pulse counter assumes forward motion) or a state turns non-finite, the
scenario gets a :class:`~edcjax.status.Status` code and its whole state is frozen at the
last good sample; the rest of a vmapped batch is untouched.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .disturbances import Disturbance
from .motor import MotorParams
from .observer import ObserverPD
from .scenario import Scenario
from .status import Status

__all__ = [
    "TimeDrivenResult",
    "TimeDrivenSummary",
    "TimeDrivenTrace",
    "baseline_from_spec",
    "baseline_scenario",
    "simulate_timedriven",
]

_NEWTON_ITERATIONS = 3


class TimeDrivenTrace(eqx.Module):
    """Per-sample trace, arrays of shape (..., n_samples); row k is sample k = 1 … n.

    ``u_V`` is the voltage computed at t_k and held until t_{k+1}. The estimates are the
    observer's corrected values at t_k (the ones the PD used).
    """

    sample: jnp.ndarray
    t_s: jnp.ndarray
    position_error_rad: jnp.ndarray  # e_θ = θ_r − θ at t_k (true)
    omega_rad_s: jnp.ndarray
    u_V: jnp.ndarray
    estimated_position_error_rad: jnp.ndarray  # θ_r − θ̂
    estimated_omega_rad_s: jnp.ndarray
    pulse_count: jnp.ndarray  # n: pulses counted up to t_k (pulse 0 at t = 0)
    last_pulse_time_s: jnp.ndarray  # the (quantised) stamp of pulse n
    new_pulse: jnp.ndarray  # a pulse arrived in (t_{k−1}, t_k]


class TimeDrivenSummary(eqx.Module):
    """Per-scenario summary over the printing window (samples k > settle_samples).

    Attributes:
        deviation_rad: max |e_θ − mean(e_θ)| over the window (true position error at the
            sample instants): the print-quality metric (paper section 2).
        mean_position_error_rad: mean e_θ over the window (the constant offset).
        update_rate_Hz: control updates per second, 1/T_s.
        pulse_rate_Hz: encoder pulses time-stamped per second over the window.
        max_observer_error_rad: max |ê − e_θ| over the window.
        status: :class:`~edcjax.status.Status` code (0 = ok).
        failed_at_sample: first sample at which the scenario failed (-1 if it did not).
        n_window_samples: samples that entered the window statistics.
        u_min_V, u_max_V: extremes of the commanded voltage over the whole run.
    """

    deviation_rad: jnp.ndarray
    mean_position_error_rad: jnp.ndarray
    update_rate_Hz: jnp.ndarray
    pulse_rate_Hz: jnp.ndarray
    max_observer_error_rad: jnp.ndarray
    status: jnp.ndarray
    failed_at_sample: jnp.ndarray
    n_window_samples: jnp.ndarray
    u_min_V: jnp.ndarray
    u_max_V: jnp.ndarray


class TimeDrivenResult(eqx.Module):
    summary: TimeDrivenSummary
    trace: TimeDrivenTrace | None

    def summary_frame(self):
        """The summary as a pandas DataFrame (one row per scenario)."""
        import pandas as pd

        from .status import status_message

        cols = {
            name: np.atleast_1d(np.asarray(getattr(self.summary, name)))
            for name in TimeDrivenSummary.__dataclass_fields__
        }
        frame = pd.DataFrame(cols)
        frame["status_message"] = status_message(frame["status"].to_numpy())
        frame.index.name = "scenario"
        return frame

    def trace_frame(self, scenario: int | None = None):
        """The trace as a pandas DataFrame (one scenario)."""
        import pandas as pd

        if self.trace is None:
            raise ValueError("this result has no trace; simulate with trace=True")
        arrays = {
            name: np.asarray(getattr(self.trace, name))
            for name in TimeDrivenTrace.__dataclass_fields__
        }
        if arrays["sample"].ndim > 1:
            if scenario is None:
                raise ValueError("batched result: pass scenario=<index>")
            arrays = {k: v[scenario] for k, v in arrays.items()}
        return pd.DataFrame(arrays)


def _hermite_crossing(phi0, phi1, slope0, slope1, level):
    """s ∈ [0, 1] where the cubic Hermite p (p(0)=φ₀, p(1)=φ₁, p'(0)=m₀, p'(1)=m₁) hits level.

    Newton from the linear interpolant; the slopes are h·ω > 0, so p is close to linear.
    """
    span = phi1 - phi0
    s = jnp.clip((level - phi0) / jnp.where(span > 0, span, 1.0), 0.0, 1.0)
    for _ in range(_NEWTON_ITERATIONS):
        s2 = s * s
        s3 = s2 * s
        p = (
            (2 * s3 - 3 * s2 + 1) * phi0
            + (s3 - 2 * s2 + s) * slope0
            + (-2 * s3 + 3 * s2) * phi1
            + (s3 - s2) * slope1
        )
        dp = (6 * s2 - 6 * s) * (phi0 - phi1) + (3 * s2 - 4 * s + 1) * slope0 + (3 * s2 - 2 * s) * slope1
        s = jnp.clip(s - (p - level) / jnp.where(dp > 0, dp, 1.0), 0.0, 1.0)
    return s


def _simulate_one(
    sc: Scenario,
    n_samples: int,
    settle_samples: int,
    substeps: int,
    timer_resolution_s: float,
    trace: bool,
    min_speed_fraction: float,
):
    c: ObserverPD = sc.controller
    dtype = jnp.result_type(sc.initial_speed_rad_s)
    f = lambda x: jnp.asarray(x, dtype)
    S = substeps
    T = c.sample_period_s
    h = f(T / S)
    half, sixth = 0.5 * h, h / 6.0
    dth = f(2.0 * math.pi / sc.ppr)
    m = sc.motor
    wr = f(sc.reference.speed_rad_s)
    J = f(m.inertia_kgm2)
    c_damp = f(m.total_damping_Nms_per_rad) / J
    c_volt = f(m.voltage_to_torque_Nm_per_V) / J
    uff = f(sc.feedforward_gain_V_s_per_rad) * wr
    acc0 = c_volt * uff - c_damp * wr
    E, phi1, phi2, a_m, b_m = c.prediction_coefficients(dtype)
    c0_m = b_m * uff - a_m * wr
    L1, L2 = f(c.observer_position_gain), f(c.observer_velocity_gain_per_s)
    Kp, Kd = f(c.kp_V_per_rad), f(c.kd_V_s_per_rad)
    thr = min_speed_fraction * wr
    dist: Disturbance = sc.disturbance
    T_ = f(T)

    # The sample grid is known in advance: θ_r(t_k) = m_k Δθ + ρ_k, 0 ≤ ρ_k < Δθ.
    k = jnp.arange(n_samples, dtype=dtype)
    t_k = k * T_
    theta_rk = wr * t_k
    m_k = jnp.floor(theta_rk / dth)
    rho_k = theta_rk - m_k * dth
    q_k = jnp.mod(t_k, timer_resolution_s) if timer_resolution_s > 0 else jnp.zeros_like(t_k)
    xs = (m_k.astype(jnp.int32), rho_k, theta_rk, q_k)

    def accel(e, dw, g, tau, theta_rk):
        return g - c_damp * dw - dist.torque_Nm(theta_rk + wr * tau - e) / J

    def sample_interval(e, dw, du, n, x):
        """RK4 over [t_k, t_k + T_s]; returns the new state and the last pulse crossed."""
        m_k, rho_k, theta_rk, q_k = x
        g = acc0 + c_volt * du
        got = jnp.zeros((), bool)
        tau_p = jnp.zeros((), dtype)
        w_min = wr + dw
        for s in range(S):  # unrolled at trace time: S is static
            tau0 = s * h
            k1w = accel(e, dw, g, tau0, theta_rk)
            e2, w2 = e - half * dw, dw + half * k1w
            k2w = accel(e2, w2, g, tau0 + half, theta_rk)
            e3, w3 = e - half * w2, dw + half * k2w
            k3w = accel(e3, w3, g, tau0 + half, theta_rk)
            e4, w4 = e - h * w3, dw + h * k3w
            k4w = accel(e4, w4, g, tau0 + h, theta_rk)
            e_new = e - sixth * (dw + 2.0 * (w2 + w3) + w4)
            dw_new = dw + sixth * (k1w + 2.0 * (k2w + k3w) + k4w)
            # Angle past the grid point m_k Δθ at both ends of the sub-step.
            ph0 = rho_k + wr * tau0 - e
            ph1 = rho_k + wr * (tau0 + h) - e_new
            j = jnp.floor(ph1 / dth)
            idx = m_k + j.astype(jnp.int32)
            crossed = idx > n
            sl = _hermite_crossing(ph0, ph1, h * (wr + dw), h * (wr + dw_new), j * dth)
            tau_p = jnp.where(crossed, tau0 + sl * h, tau_p)
            n = jnp.where(crossed, idx, n)
            got = got | crossed
            w_min = jnp.minimum(w_min, wr + dw_new)
            e, dw = e_new, dw_new
        if timer_resolution_s > 0:
            # Stamp = floor(t / res)·res, written relative to t_k: q_k = t_k mod res.
            tau_p = jnp.floor((q_k + tau_p) / timer_resolution_s) * timer_resolution_s - q_k
        return e, dw, n, got, tau_p, w_min

    def observe_and_control(eh_pr, dwh_pr, n, age, m_k, rho_k):
        """Observer correction at the sample instant, then the PD, then the prediction."""
        # θ_r(t) − n Δθ with both measured from the grid point m_k Δθ below θ_r(t_k).
        ref_minus_pulse = rho_k - (n - m_k).astype(dtype) * dth
        y = ref_minus_pulse - (wr + dwh_pr) * age  # θ_r − θ_m, θ_m = nΔθ + ω̂⁻·age
        innov = eh_pr - y  # θ_m − θ̂⁻
        eh = eh_pr - L1 * innov
        dwh = dwh_pr + L2 * innov
        du = Kp * eh - Kd * dwh
        cm = b_m * du + c0_m
        return eh, dwh, du, eh - phi1 * dwh - phi2 * cm, E * dwh + phi1 * cm

    def step(carry, x):
        (e, dw, n, age, eh_pr, dwh_pr, du, eh, dwh, status, failed_at, kk,
         s_sum, s_max, s_min, count, obs_max, n_settle, u_min, u_max) = carry
        m_k, rho_k, _, _ = x
        kk = kk + 1
        e_n, dw_n, n_n, got, tau_p, w_min = sample_interval(e, dw, du, n, x)
        age_n = jnp.where(got, T_ - tau_p, age + T_)
        eh_n, dwh_n, du_n, eh_pr_n, dwh_pr_n = observe_and_control(
            eh_pr, dwh_pr, n_n, age_n, m_k, rho_k + wr * T_
        )
        finite = jnp.all(jnp.isfinite(jnp.stack([e_n, dw_n, eh_pr_n, dwh_pr_n, du_n, age_n])))
        still_ok = status == Status.OK
        good = still_ok & finite & (w_min > thr)
        status = jnp.where(
            still_ok & ~good, jnp.where(finite, Status.STALLED, Status.NONFINITE), status
        ).astype(status.dtype)
        failed_at = jnp.where(still_ok & ~good, kk, failed_at)
        keep = lambda new, old: jnp.where(good, new, old)
        e, dw, n, age = keep(e_n, e), keep(dw_n, dw), keep(n_n, n), keep(age_n, age)
        eh_pr, dwh_pr, du = keep(eh_pr_n, eh_pr), keep(dwh_pr_n, dwh_pr), keep(du_n, du)
        eh, dwh = keep(eh_n, eh), keep(dwh_n, dwh)

        in_window = good & (kk > settle_samples)
        s_sum = s_sum + jnp.where(in_window, e, 0.0)
        s_max = jnp.where(in_window, jnp.maximum(s_max, e), s_max)
        s_min = jnp.where(in_window, jnp.minimum(s_min, e), s_min)
        obs_max = jnp.where(in_window, jnp.maximum(obs_max, jnp.abs(eh - e)), obs_max)
        count = count + in_window.astype(count.dtype)
        n_settle = jnp.where(good & (kk == settle_samples), n, n_settle)
        u = uff + du
        u_min = jnp.where(good, jnp.minimum(u_min, u), u_min)
        u_max = jnp.where(good, jnp.maximum(u_max, u), u_max)
        carry = (e, dw, n, age, eh_pr, dwh_pr, du, eh, dwh, status, failed_at, kk,
                 s_sum, s_max, s_min, count, obs_max, n_settle, u_min, u_max)
        out = None
        if trace:
            out = (e, dw, u, eh, dwh, n, age, got & good)
        return carry, out

    zero = jnp.zeros((), dtype)
    i0 = jnp.zeros((), jnp.int32)
    # t_0 = 0: θ = 0 is pulse 0 (stamped at 0); the observer starts on the reference.
    eh0, dwh0, du0, eh_pr0, dwh_pr0 = observe_and_control(zero, zero, i0, zero, i0, zero)
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    carry0 = (
        zero, f(sc.initial_speed_rad_s) - wr, i0, zero, eh_pr0, dwh_pr0, du0, eh0, dwh0,
        jnp.asarray(Status.OK, jnp.int32), jnp.asarray(-1, jnp.int32), i0,
        zero, -big, big, i0, zero, i0, uff + du0, uff + du0,
    )
    carry, ys = jax.lax.scan(step, carry0, xs)
    (_, _, n_end, _, _, _, _, _, _, status, failed_at, _,
     s_sum, s_max, s_min, count, obs_max, n_settle, u_min, u_max) = carry

    cnt = count.astype(dtype)
    mean = s_sum / jnp.maximum(cnt, 1.0)
    has = count > 0
    summary = TimeDrivenSummary(
        deviation_rad=jnp.where(has, jnp.maximum(s_max - mean, mean - s_min), zero),
        mean_position_error_rad=jnp.where(has, mean, zero),
        update_rate_Hz=jnp.where(has, 1.0 / T_, zero),
        pulse_rate_Hz=jnp.where(has, (n_end - n_settle).astype(dtype) / (jnp.maximum(cnt, 1.0) * T_), zero),
        max_observer_error_rad=obs_max,
        status=status,
        failed_at_sample=failed_at,
        n_window_samples=count,
        u_min_V=u_min,
        u_max_V=u_max,
    )
    tr = None
    if trace:
        es, dws, us, ehs, dwhs, ns, ages, news = ys
        samples = jnp.arange(1, n_samples + 1, dtype=jnp.int32)
        t = samples.astype(dtype) * T_
        tr = TimeDrivenTrace(
            sample=samples,
            t_s=t,
            position_error_rad=es,
            omega_rad_s=wr + dws,
            u_V=us,
            estimated_position_error_rad=ehs,
            estimated_omega_rad_s=wr + dwhs,
            pulse_count=ns,
            last_pulse_time_s=t - ages,
            new_pulse=news,
        )
    return TimeDrivenResult(summary=summary, trace=tr)


@functools.partial(
    jax.jit,
    static_argnames=(
        "n_samples", "settle_samples", "substeps", "timer_resolution_s", "trace",
        "min_speed_fraction", "batched",
    ),
)
def _simulate_jit(scenario, *, n_samples, settle_samples, substeps, timer_resolution_s, trace,
                  min_speed_fraction, batched):
    fn = functools.partial(
        _simulate_one,
        n_samples=n_samples,
        settle_samples=settle_samples,
        substeps=substeps,
        timer_resolution_s=timer_resolution_s,
        trace=trace,
        min_speed_fraction=min_speed_fraction,
    )
    return jax.vmap(fn)(scenario) if batched else fn(scenario)


def simulate_timedriven(
    scenario: Scenario,
    *,
    n_samples: int,
    settle_samples: int = 0,
    substeps: int = 8,
    timer_resolution_s: float = 0.0,
    trace: bool = True,
    min_speed_fraction: float = 0.1,
) -> TimeDrivenResult:
    """Simulate the observer-based time-driven baseline (paper section 4) in the time domain.

    Args:
        scenario: a :class:`~edcjax.scenario.Scenario` whose ``controller`` is an
            :class:`~edcjax.observer.ObserverPD` (see :func:`baseline_scenario`), or a
            batch of them (leaves with a leading axis), which is vmapped. ``scenario.ppr``
            is the baseline's encoder resolution (12 in the paper).
        n_samples: sample periods to simulate (samples 1 … n after t_0 = 0).
        settle_samples: samples excluded from the summary statistics.
        substeps: RK4 sub-steps per sample period (default 8: h = 0.5 ms at 4 ms).
        timer_resolution_s: pulse time stamps are quantised down to multiples of this
            (0 = exact time stamps).
        trace: keep the per-sample trace.
        min_speed_fraction: stall threshold as a fraction of ω_r.

    Returns:
        :class:`TimeDrivenResult` with ``summary`` and (optionally) ``trace``.

    Example:
        >>> sc = baseline_scenario(388.0, disturbance=Disturbance.build(load_Nm=1e-3))
        >>> res = simulate_timedriven(sc, n_samples=1000, settle_samples=900)
        >>> round(float(res.summary.mean_position_error_rad), 4)
        0.0998

        (R/k) d / K_p alone would be 0.0865 rad: the observer has no load model, so under
        the load its speed estimate is biased by ≈ +0.11 rad/s and K_d adds to the offset
        (see :mod:`edcjax.observer`).
    """
    if not isinstance(scenario.controller, ObserverPD):
        raise ValueError(
            "simulate_timedriven needs scenario.controller to be an ObserverPD, got "
            f"{type(scenario.controller).__name__}"
        )
    if int(n_samples) < 1:
        raise ValueError(f"simulation.n_samples must be >= 1, got {n_samples}")
    if not 0 <= int(settle_samples) < int(n_samples):
        raise ValueError(f"simulation.settle_samples must be in [0, n_samples), got {settle_samples}")
    if int(substeps) < 1:
        raise ValueError(f"baseline.substeps must be >= 1, got {substeps}")
    if not (float(timer_resolution_s) >= 0 and math.isfinite(float(timer_resolution_s))):
        raise ValueError(f"baseline.timer_resolution_s must be >= 0, got {timer_resolution_s}")
    if not 0.0 < float(min_speed_fraction) < 1.0:
        raise ValueError(f"simulation.min_speed_fraction must be in (0, 1), got {min_speed_fraction}")
    if not scenario.controller.sample_period_s > 0:
        raise ValueError(
            f"baseline.sample_period_s must be > 0, got {scenario.controller.sample_period_s}"
        )
    batched = jnp.ndim(scenario.initial_speed_rad_s) > 0
    return _simulate_jit(
        scenario,
        n_samples=int(n_samples),
        settle_samples=int(settle_samples),
        substeps=int(substeps),
        timer_resolution_s=float(timer_resolution_s),
        trace=bool(trace),
        min_speed_fraction=float(min_speed_fraction),
        batched=bool(batched),
    )


def baseline_scenario(
    speed_rad_s: float,
    *,
    controller: ObserverPD | None = None,
    motor: MotorParams | None = None,
    disturbance: Disturbance | None = None,
    ppr: int = 12,
    feedforward_gain_V_s_per_rad: float | None = None,
    initial_speed_rad_s: float | None = None,
) -> Scenario:
    """A :class:`~edcjax.scenario.Scenario` for the baseline: ObserverPD, 12 PPR by default.

    The controller's ``model`` is the nominal motor it predicts with; ``motor`` is the
    plant (both default to the paper motor).
    """
    return Scenario.build(
        speed_rad_s=speed_rad_s,
        motor=motor,
        controller=ObserverPD() if controller is None else controller,
        disturbance=disturbance,
        ppr=ppr,
        feedforward_gain_V_s_per_rad=feedforward_gain_V_s_per_rad,
        initial_speed_rad_s=initial_speed_rad_s,
    )


_MOTOR_KEYS = ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm", "damping_Nms_per_rad")


def _motor_from(table: dict) -> MotorParams:
    default = MotorParams()
    return MotorParams(**{k: float(table.get(k, getattr(default, k))) for k in _MOTOR_KEYS})


def baseline_from_spec(spec: dict) -> tuple[Scenario, dict]:
    """Build a baseline scenario and the simulator keywords from a spec dict.

    The spec is the one :func:`edcjax.reference_timedriven.simulate_timedriven_reference`
    reads: tables ``motor``, ``reference``, ``disturbance`` (as for the event-driven
    simulator), ``baseline`` (``ppr``, ``sample_period_s``, ``substeps``,
    ``timer_resolution_s``, the four gains, optionally ``feedforward_gain_V_s_per_rad``
    and a ``model`` table of motor keys, default the ``motor`` table) and ``simulation``
    (``n_samples``, ``settle_samples``, ``initial_speed_rad_s``, ``min_speed_fraction``).

    Returns:
        (scenario, keywords for :func:`simulate_timedriven`).
    """
    plant = _motor_from(spec.get("motor", {}))
    speed = float(spec["reference"]["speed_rad_s"])
    bl = dict(spec.get("baseline", {}))
    model = _motor_from(bl.get("model", spec.get("motor", {})))
    default = ObserverPD()
    ctrl = ObserverPD(
        **{
            name: float(bl.get(name, getattr(default, name)))
            for name in default.tuning_parameters()
        },
        model=model,
        sample_period_s=float(bl.get("sample_period_s", default.sample_period_s)),
    )
    d = spec.get("disturbance", {})
    disturbance = Disturbance.build(
        load_Nm=float(d.get("load_Nm", 0.0)),
        sines=d.get("sine", ()),
        sheets=d.get("sheets", ()),
        speed_rad_s=speed,
    )
    sim = spec.get("simulation", {})
    sc = baseline_scenario(
        speed,
        controller=ctrl,
        motor=plant,
        disturbance=disturbance,
        ppr=int(bl.get("ppr", 12)),
        feedforward_gain_V_s_per_rad=bl.get("feedforward_gain_V_s_per_rad"),
        initial_speed_rad_s=sim.get("initial_speed_rad_s"),
    )
    kwargs = {
        "n_samples": int(sim["n_samples"]),
        "settle_samples": int(sim.get("settle_samples", 0)),
        "substeps": int(bl.get("substeps", 8)),
        "timer_resolution_s": float(bl.get("timer_resolution_s", 0.0)),
        "min_speed_fraction": float(sim.get("min_speed_fraction", 0.1)),
    }
    return sc, kwargs

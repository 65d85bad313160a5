"""Differentiating the loop (edcjax.tuning): gradients against finite differences, finite
gradients with divergent scenarios in the batch, tuning that generalises to held-out
scenarios, an analytically known worst case, and the tune/worstcase jobs' config errors.

Sizes are small (8-scenario batches, 48-pulse windows) so the module runs in well under
a minute on 2 cores; the jobs end to end are marked slow.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import (
    Disturbance,
    EventDriven,
    MotorParams,
    SaveAt,
    Scenario,
    Window,
    scenario_from_spec,
    simulate,
)
from edcjax import montecarlo as mc
from edcjax import tuning as T
from edcjax.config import ConfigError
from edcjax.controllers import hc2
from edcjax.linear import closed_loop
from edcjax.scenario import stack

CONFIG = {
    "montecarlo": {"n_scenarios": 64, "seed": 3, "controllers": ["Hc2", "baseline"], "progress": False},
    "reference": {"speed_rad_s": {"distribution": "uniform", "min": 200.0, "max": 500.0}},
    "motor": {"inertia_kgm2": {"distribution": "uniform", "pct": 10.0}},
    "disturbance": {
        "load_Nm": {"distribution": "uniform", "min": 0.0, "max": 2e-3},
        "spectrum": {"n_sines": 8, "component": [{"shape": "peak", "center_rad_per_rad": 8e-3,
                                                  "width_rad_per_rad": 2e-3, "rms_Nm": 3e-4}]},
        "sheets": [{"pages_per_min": 80.0,
                    "torque_Nm": {"distribution": "uniform", "min": 1e-3, "max": 3e-3},
                    "first_sheet_rad": {"distribution": "uniform", "min": 0.0, "max": 50.0},
                    "nip_length_rad": 100.0, "entry_width_rad": 6.3, "exit_width_rad": 6.3}],
    },
    "simulation": {"settle_s": 0.2, "print_s": 0.4},
}

# The implementation effects of experiments/tune_implementation.toml, on a short window.
IMPLEMENTATION = {
    **CONFIG,
    "montecarlo": {"n_scenarios": 32, "seed": 19, "controllers": ["Hc2"], "progress": False},
    "controller": {"type": "Hc2", "kp": 1.0, "kd": 12.0,
                   "delay_fraction": {"distribution": "uniform", "min": 0.0, "max": 0.6},
                   "voltage_limit_V": {"distribution": "uniform", "min": 12.0, "max": 24.0}},
}


@pytest.fixture(scope="module")
def space():
    return mc.MonteCarloSpace.from_config(CONFIG)


@pytest.fixture(scope="module")
def impl_space():
    return mc.MonteCarloSpace.from_config(IMPLEMENTATION)


@pytest.fixture(scope="module")
def objective(space):
    n, s = space.edc_window
    return T.Objective(n_updates=n, settle_updates=s)


def test_with_controller_keeps_each_rows_feedforward(space):
    """A controller without K_ff (hc2()) takes over every row but keeps the rows' own K_ff
    (the Monte Carlo sweep's nominal one): the loss sees the scenarios the sweep sees. An
    explicit K_ff replaces it."""
    sc = mc.scenarios(space, np.arange(4), "Hc2")
    out = T.with_controller(sc, hc2(1.5, 10.0))
    assert jax.tree.structure(out) == jax.tree.structure(sc)
    np.testing.assert_array_equal(np.asarray(out.controller.feedforward_gain_V_s_per_rad),
                                  np.asarray(sc.controller.feedforward_gain_V_s_per_rad))
    np.testing.assert_array_equal(np.asarray(out.controller.kp), np.full(4, 1.5))
    np.testing.assert_array_equal(np.asarray(out.controller.kd), np.full(4, 10.0))
    explicit = T.with_controller(sc, eqx.tree_at(lambda c: c.feedforward_gain_V_s_per_rad, hc2(),
                                                 0.03, is_leaf=lambda x: x is None))
    np.testing.assert_array_equal(np.asarray(explicit.controller.feedforward_gain_V_s_per_rad),
                                  np.full(4, 0.03))


def _controller_loss(family, sc, ctrl, paths, obj):
    return T.make_loss(T.Problem.on_controller(family, sc, ctrl, paths), paths, obj)


def test_gradient_matches_finite_differences(space, objective):
    """jax.grad of the full robust objective (CVaR of p-norms + ρ-penalty) vs central FD.

    h = 1e-5 in log-gain: the truncation error is O(h²·f''') ≈ 1e-10 relative, the
    rounding error O(eps·f/h) ≈ 1e-11, so rtol 1e-4 is comfortably met in float64.
    The ρ-penalty is made active (ρ_max = 0.9) so that its gradient is checked too.
    """
    sc = mc.scenarios(space, np.arange(8), "Hc2")
    obj = T.Objective(**{**objective.__dict__, "rho_max": 0.9, "effort_weight": 0.1, "gain_weight": 0.01})
    for family, names, ctrl in [
            ("Hc2", ["controller.kp", "controller.kd", "controller.gain_exponent"], hc2()),
            ("table", ["controller.kd_knots"], T.GainTablePD.from_pd(hc2(), (200.0, 350.0, 500.0)))]:
        L = _controller_loss(family, sc, ctrl, names, obj)
        z = {k: v + 0.05 for k, v in L.z_ref.items()}
        g = jax.jit(jax.grad(lambda z, L=L: L(z)[0]))(z)
        fd = T.finite_difference_gradient(jax.jit(lambda z, L=L: L(z)[0]), z, h=1e-5)
        for k in names:
            np.testing.assert_allclose(np.asarray(g[k]), fd[k], rtol=1e-4, atol=1e-12, err_msg=k)


@pytest.mark.slow  # ~20 s: compiling the time-driven loop and its adjoint
def test_baseline_gradient_matches_finite_differences(space):
    """The 4 ObserverPD gains, through simulate(TimeDriven) and the sampled-loop ρ."""
    from edcjax.observer import ObserverPD
    from edcjax.parameters import DEFAULT_VARIABLES

    sc = mc.scenarios(space, np.arange(2), "baseline")
    obj = T.Objective(n_updates=60, settle_updates=20, substeps=2, rho_max=0.8)
    L = _controller_loss("baseline", sc, ObserverPD(), DEFAULT_VARIABLES["baseline"], obj)
    g = jax.jit(jax.grad(lambda z: L(z)[0]))(L.z_ref)
    fd = T.finite_difference_gradient(jax.jit(lambda z: L(z)[0]), L.z_ref, h=1e-5)
    assert len(g) == 4
    for k in g:
        np.testing.assert_allclose(np.asarray(g[k]), fd[k], rtol=1e-4, atol=1e-12, err_msg=k)


def test_gradient_finite_with_divergent_scenario(space, objective):
    """One scenario of the batch stalls (a 100 N·m load, as montecarlo.inject_stall_load_Nm): the loss and gradient
    are finite
    and equal those of the batch without it (it is masked by a stop-gradient status mask
    and replaced by a healthy row before the differentiated pass)."""
    sc = mc.scenarios(space, np.arange(6), "Hc2")
    loads = sc.disturbance.load_Nm.at[2].set(100.0)
    bad = eqx.tree_at(lambda s: s.disturbance.load_Nm, sc, loads)
    keep = np.array([0, 1, 3, 4, 5])
    good = jax.tree.map(lambda x: x[keep], sc)
    st = np.asarray(simulate(bad, EventDriven(), Window.of(objective.n_updates),
                             saveat=SaveAt(trace=False)).summary.status)
    assert st[2] != 0 and np.all(st[keep] == 0)
    vals = []
    paths = ["controller.kp", "controller.kd"]
    for batch in (bad, good):
        L = _controller_loss("Hc2", batch, hc2(), paths, objective)
        (v, aux), g = jax.jit(jax.value_and_grad(L.fn, has_aux=True))(L.z_ref)
        assert np.isfinite(float(v)) and all(np.isfinite(np.asarray(x)).all() for x in g.values())
        vals.append((float(v), {k: float(x) for k, x in g.items()}, int(aux["n_failed"])))
    assert vals[0][2] == 1 and vals[1][2] == 0
    assert vals[0][0] == pytest.approx(vals[1][0], rel=1e-12)
    for k in paths:
        assert vals[0][1][k] == pytest.approx(vals[1][1][k], rel=1e-10)


def test_tuning_lowers_held_out_objective(space, objective):
    """Adam on 8 training scenarios (ids 0–7) lowers the objective on 16 held-out ones
    (ids 32–47, disjoint keys fold_in(key, i)); the ρ-penalty keeps the loop stable. The
    batches are built from the space by scenarios_from_values (the tune job's path)."""
    obj = T.Objective(**{**objective.__dict__, "gain_weight": 1e-3})
    paths = ["controller.kp", "controller.kd"]
    L = T.make_loss(T.Problem.on_space("Hc2", space, np.arange(8), paths), paths, obj)
    res = T.tune(L, steps=12, learning_rate=0.1)
    assert res.history["loss"].iloc[-1] < res.history["loss"].iloc[0]
    H = T.make_loss(T.Problem.on_space("Hc2", space, np.arange(32, 48), paths), paths, obj)
    before, after = float(H(H.z_ref)[0]), float(H(res.z)[0])
    assert after < before
    assert res.n_simulations == res.n_evaluations * 16


def test_space_problem_reproduces_the_sweeps_scenarios(space):
    """At the starting values, Problem.on_space builds exactly the sweep's scenarios
    (mc.scenarios): the decision variables replace the nominal leaves, nothing else."""
    paths = ["controller.kp", "controller.kd"]
    prob = T.Problem.on_space("Hc2", space, np.arange(6), paths)
    assert float(prob.initial["controller.kp"]) == 1.0 and float(prob.initial["controller.kd"]) == 12.0
    a = prob.build(prob.initial)
    b = mc.scenarios(space, np.arange(6), "Hc2")
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-15, atol=0)


def test_leaf_decision_variable_gradient_matches_finite_differences(impl_space):
    """Leaves of the scenario config as decision variables, through
    scenarios_from_values, on the implementation space (drawn delay fraction and voltage
    limit): K_d in a box (sigmoid transform) and the feed-forward gain K_ff (log).

    Central differences with h = 1e-5 in z. The loss is smooth in z except where a
    scenario's saturation pattern (|u| = voltage limit) changes, a measure-zero event;
    away from it the truncation error is O(h²·f''') ≈ 1e-10 relative and the rounding
    error O(eps·f/h) ≈ 1e-11, so rtol = 1e-4 (atol 1e-12 for an exactly-zero component)
    is a strict check of the traced path config leaf → builder → simulate → loss.
    """
    n, s = impl_space.edc_window
    obj = T.Objective(n_updates=n, settle_updates=s, rho_max=0.9, gain_weight=0.01)
    variables = [{"path": "controller.kd", "min": 4.0, "max": 40.0},
                 "controller.feedforward_gain_V_s_per_rad"]
    prob = T.Problem.on_space("Hc2", impl_space, np.arange(4), variables)
    L = T.make_loss(prob, variables, obj)
    assert [v.transform for v in L.parameterisation.variables] == ["box", "log"]
    z = {k: v + 0.05 for k, v in L.z_ref.items()}
    f = jax.jit(lambda z: L(z)[0])
    g = jax.jit(jax.grad(lambda z: L(z)[0]))(z)
    fd = T.finite_difference_gradient(f, z, h=1e-5)
    for k in z:
        assert abs(float(g[k])) > 0, k  # the leaf reaches the loss
        np.testing.assert_allclose(np.asarray(g[k]), fd[k], rtol=1e-4, atol=1e-12, err_msg=k)


def test_transforms_keep_decision_variables_feasible(space, objective):
    """Whatever z the optimiser reaches, a box leaf stays in [min, max] and a log leaf > 0;
    a tuning run with a huge step (lr = 20 in z, which would throw an untransformed K_d
    far out of range) keeps every iterate inside the box."""
    from edcjax.parameters import DecisionVariable

    P = T.Parameterisation.of("Hc2", [{"path": "controller.kd", "min": 4.0, "max": 40.0},
                                      "controller.kp"])
    for zval in (-1e3, -30.0, 0.0, 30.0, 1e3):
        v = P.values({"controller.kd": jnp.asarray(zval), "controller.kp": jnp.asarray(zval)})
        assert 4.0 <= float(v["controller.kd"]) <= 40.0
        assert float(v["controller.kp"]) >= 0.0
    v = P.values({"controller.kd": jnp.asarray(3.0), "controller.kp": jnp.asarray(3.0)})
    assert 4.0 < float(v["controller.kd"]) < 40.0 and float(v["controller.kp"]) > 0.0
    z = P.to_z({"controller.kd": 12.0, "controller.kp": 1.0})  # round trip z ↔ value
    back = P.values(z)
    assert float(back["controller.kd"]) == pytest.approx(12.0, rel=1e-12)
    assert float(back["controller.kp"]) == pytest.approx(1.0, rel=1e-12)
    with pytest.raises(ValueError, match="not inside"):
        P.to_z({"controller.kd": 50.0, "controller.kp": 1.0})
    assert P.variables[0] == DecisionVariable("controller.kd", "box", 4.0, 40.0)
    obj = T.Objective(**{**objective.__dict__, "gain_weight": 0.0})
    paths = [{"path": "controller.kd", "min": 4.0, "max": 40.0}]
    L = T.make_loss(T.Problem.on_space("Hc2", space, np.arange(2), paths), paths, obj)
    res = T.tune(L, steps=4, learning_rate=20.0)
    kd = res.history["controller.kd"].to_numpy()
    assert np.all((kd >= 4.0) & (kd <= 40.0)), kd
    assert np.ptp(kd) > 1.0  # it did move, far


def test_saturated_scenario_left_out_like_a_failure(impl_space):
    """A supply that cannot drive the reference (V_lim = 3 V, below K_ff·ω_r ≈ 6–15 V) keeps
    the voltage at its limit; with max_saturated_fraction = 0.5 that scenario is left out of
    the objective exactly like a failed one: value and gradient equal those of the batch
    without it (rel 1e-10, as for a divergent scenario), and aux counts it."""
    n, s = impl_space.edc_window
    obj = T.Objective(n_updates=n, settle_updates=s, max_saturated_fraction=0.5)
    paths = ["controller.kp", "controller.kd"]
    out = []
    for ids, vlim in ((np.array([0, 1, 2, 3]), [24.0, 24.0, 3.0, 24.0]), (np.array([0, 1, 3]), [24.0] * 3)):
        prob = T.Problem.on_space("Hc2", impl_space, ids, paths,
                                  fixed={"controller.voltage_limit_V": jnp.asarray(vlim)})
        L = T.make_loss(prob, paths, obj)
        (v, aux), g = jax.jit(jax.value_and_grad(L.fn, has_aux=True))(L.z_ref)
        out.append((float(v), {k: float(x) for k, x in g.items()}, int(aux["n_saturated"])))
    assert out[0][2] == 1 and out[1][2] == 0
    assert out[0][0] == pytest.approx(out[1][0], rel=1e-10)
    for k in paths:
        assert out[0][1][k] == pytest.approx(out[1][1][k], rel=1e-10)


def _sine_scenarios(freqs, phases, amp):
    return stack([Scenario.build(speed_rad_s=388.0, disturbance=Disturbance.build(
        sines=[dict(amplitude_Nm=amp, freq_rad_per_rad=f, phase_rad=p)])) for f, p in zip(freqs, phases)])


def test_worst_case_single_sinusoid_matches_linear_prediction():
    """Worst case of a single small sinusoid a·sin(νθ + φ), ν free in [0.006, 0.02] rad/rad,
    φ free, H_c2 at 388 rad/s on the paper motor.

    Analytic answer: for a = 1e-5 N·m the loop is linear to ~1e-7 relative, and in steady
    state e_θ is a sinusoid of amplitude a·|G(ν)|, G(z) = ω_r C_t (zI − A)⁻¹ B_d from the
    linearised closed loop (edcjax.linear.closed_loop, ZOH of d; at νΔθ ≤ 0.13 the ZOH
    differs from the continuous sine by < 0.3 %). Its maximum over the band is interior
    (a resonance, |G| ≈ 98.6 rad/N·m at ν ≈ 0.012 vs 92 at DC), independent of φ. The
    deviation max|e − mean e| over a 1000-pulse window (~12 periods) equals a·|G| up to
    the window's mean bias (~1 %). So the searched deviation must lie within 5 % of
    a·max_band|G|, and the found ν where |G| ≥ 0.98 max (the peak is flat: a 5 % band in
    ν is a < 1 % band in |G|, below what the metric resolves).
    """
    amp, lo_f, hi_f = 1e-5, 0.006, 0.02
    settle, n = 150, 1150
    f0 = jnp.array([0.007, 0.013, 0.019])
    base = _sine_scenarios(np.asarray(f0), [0.3, 1.0, 2.0], amp)

    def objective(x):
        sc = eqx.tree_at(lambda s: (s.disturbance.sines.freq_rad_per_rad, s.disturbance.sines.phase_rad),
                         base, (x["freq"], x["phase"]))
        res = simulate(sc, EventDriven(), Window.of(n, settle))
        e = res.trace.position_error_rad[:, settle:]
        return T.soft_peak(e - e.mean(axis=1, keepdims=True), p=16.0), res.summary.deviation_rad

    x0 = {"freq": f0[:, None], "phase": jnp.array([[0.3], [1.0], [2.0]])}
    lo = {"freq": jnp.full((3, 1), lo_f), "phase": jnp.zeros((3, 1))}
    hi = {"freq": jnp.full((3, 1), hi_f), "phase": jnp.full((3, 1), 2 * math.pi)}
    xb, best, hist, n_eval = T.projected_ascent(objective, x0, lo, hi, steps=40, learning_rate=0.05,
                                                periodic=("phase",))
    cl = closed_loop(MotorParams(), hc2(), 388.0)
    nu = np.linspace(lo_f, hi_f, 2001)
    G = np.array([abs(388.0 * cl.C_t @ np.linalg.solve(np.exp(1j * v * 2 * np.pi) * np.eye(cl.A.shape[0]) - cl.A,
                                                      cl.B_d)) for v in nu])
    analytic = amp * G.max()
    j = int(np.argmax(np.asarray(best)))
    found_nu = float(np.asarray(xb["freq"])[j, 0])
    assert float(np.max(best)) == pytest.approx(analytic, rel=0.05)
    assert np.interp(found_nu, nu, G) >= 0.98 * G.max()
    # every start climbed (or stayed at) its own deviation
    assert np.all(np.asarray(best) >= hist[0] - 1e-15)


def test_mc_worst_case_beats_monte_carlo(space):
    """Starting from the 2 worst of 24 MC samples, the search finds a worse valid scenario
    inside the box, and its simulate TOML re-runs to the same deviation."""
    import tomllib

    from edcjax.jobs import simulate as simjob

    res = T.mc_worst_case(space, np.arange(24), k=2, steps=8, learning_rate=0.1)
    assert res.worst_deviation_rad > res.mc_max_deviation_rad
    cfg = tomllib.loads(T.spec_to_toml(res.worst_spec))
    spec = simjob.validate(cfg)
    sc = scenario_from_spec(spec)
    sim = spec["simulation"]
    d = float(simulate(sc, EventDriven(substeps=sim["substeps"]),
                       Window.of(sim["n_pulses"], sim["settle_pulses"]),
                       saveat=SaveAt(trace=False)).summary.deviation_rad)
    assert d == pytest.approx(res.worst_deviation_rad, rel=1e-6)


def test_spec_to_toml_with_timing_reruns_to_the_same_numbers():
    """A written config (:func:`edcjax.tuning.spec_to_toml`, as worstcase writes its worst
    scenario) of a space with ``[controller.timing]`` (a drawn spread, fixed delay, tasks) and
    encoder faults re-runs, as ``kind = "simulate"``, to the same numbers: bit for bit (the same
    leaves, the same seeds, the same compiled loop), overrun and fault counts included."""
    import tomllib

    from edcjax.jobs import simulate as simjob

    cfg = {"montecarlo": {"n_scenarios": 4, "seed": 5, "controllers": ["Hc2"], "progress": False},
           "reference": {"speed_rad_s": {"distribution": "uniform", "min": 300.0, "max": 450.0}},
           "encoder": {"ppr": 2, "missed_pulses": [9], "spurious_pulse_probability": 0.05, "fault_seed": 4,
                       "pulse_check_window": [0.5, 1.5], "clock_drift_ppm": 30.0},
           "controller": {"timing": {"execution_time_s": 1e-4, "priority": 2, "seed": 11, "overrun": "queue",
                                     "execution_spread_s": {"distribution": "uniform", "min": 0.0, "max": 4e-3}}},
           "processor": {"tasks": [{"period_s": 1e-3, "priority": 0, "execution_time_s": {
               "distribution": "uniform", "min": 1e-5, "max": 2e-4}}]},
           "simulation": {"settle_s": 0.05, "print_s": 0.15}}
    space = mc.MonteCarloSpace.from_config(cfg)
    spec = T.worst_spec(space, 2, "Hc2", {"controller.timing.execution_spread_s": 3e-3})
    text = T.spec_to_toml(spec)
    assert "[controller.timing]" in text and "[[processor.tasks]]" in text and "missed_pulses = [9]" in text
    again = simjob.validate(tomllib.loads(text))

    def run(sp):
        sim = sp["simulation"]
        return simulate(scenario_from_spec(sp), EventDriven(substeps=sim["substeps"]),
                        Window.of(sim["n_pulses"], sim["settle_pulses"]), saveat=SaveAt(trace=False)).summary

    a, b = run(spec), run(again)
    assert int(a.overruns) > 0 or int(a.skipped_updates) > 0 or int(a.spurious_pulses) > 0  # the timing acts
    for name in ("deviation_rad", "mean_position_error_rad", "overruns", "skipped_updates", "spurious_pulses",
                 "mean_delay_s", "max_delay_s"):
        assert float(getattr(a, name)) == float(getattr(b, name)), name


def test_worstcase_stays_inside_the_support(impl_space):
    """The adversarial leaves (delay fraction, voltage limit, spectrum phases) stay inside
    their distributions' supports, even with a step (lr = 2 in support-normalised
    coordinates) that would throw them out: the found values and the exported spec lie in
    [0, 0.6] × [12, 24] V, phases in [0, 2π). The ascent does not lower any start's
    deviation (best-so-far tracking)."""
    res = T.mc_worst_case(impl_space, np.arange(16), k=2, steps=3, learning_rate=2.0,
                          search=["controller.delay_fraction", "controller.voltage_limit_V",
                                  "phase_rad"])
    assert set(res.variables) == {"controller.delay_fraction", "controller.voltage_limit_V",
                                  "disturbance.spectrum.phase_rad"}
    f = res.found_values
    assert 0.0 <= float(f["controller.delay_fraction"]) <= 0.6
    assert 12.0 <= float(f["controller.voltage_limit_V"]) <= 24.0
    ph = np.asarray(f["disturbance.spectrum.phase_rad"])
    assert ph.shape == (8,) and np.all((ph >= 0.0) & (ph < 2 * math.pi))
    for path in ("controller.delay_fraction", "controller.voltage_limit_V"):
        lo, hi = impl_space.variable(path).support
        col = res.table[f"{path} (found)"]
        assert np.all((col >= lo) & (col <= hi)), path
    c = res.worst_spec["controller"]
    assert c["delay_fraction"] == pytest.approx(float(f["controller.delay_fraction"]))
    assert c["voltage_limit_V"] == pytest.approx(float(f["controller.voltage_limit_V"]))
    assert np.all(res.table["found_deviation_rad"] >= res.table["mc_deviation_rad"] - 1e-15)


def test_projected_ascent_clips_to_the_box():
    """A linear objective pushes every coordinate out of its box: the iterates are clipped
    at the bounds (and a periodic one wraps into [lo, lo + 2π))."""
    x0 = {"a": jnp.array([[0.5]]), "p": jnp.array([[1.0]])}
    lo = {"a": jnp.array([[0.0]]), "p": jnp.array([[0.0]])}
    hi = {"a": jnp.array([[0.6]]), "p": jnp.array([[2 * math.pi]])}

    def objective(x):
        v = 10.0 * x["a"][:, 0] + x["p"][:, 0]
        return v, v

    xb, best, hist, n = T.projected_ascent(objective, x0, lo, hi, steps=5, learning_rate=0.5,
                                           periodic=("p",))
    assert float(xb["a"][0, 0]) == pytest.approx(0.6)
    assert 0.0 <= float(xb["p"][0, 0]) < 2 * math.pi
    assert n == 6


@pytest.mark.parametrize("patch, key", [
    ({"tuning": {"variables": {"Hc2": ["encoder.ppr"]}}}, "tuning.variables.Hc2[0]"),
    ({"tuning": {"variables": {"Hc2": []}}}, "tuning.variables.Hc2"),
    ({"tuning": {"variables": {"Hc2": ["controller.bogus"]}}}, "tuning.variables.Hc2[0]"),
    ({"tuning": {"variables": {"Hc2": ["baseline.kp_V_per_rad"]}}}, "tuning.variables.Hc2[0]"),
    ({"tuning": {"variables": {"Hc2": [{"path": "controller.kd", "min": 5.0}]}}}, "tuning.variables.Hc2[0]"),
    ({"tuning": {"variables": {"Hc2": [{"path": "controller.delay_fraction", "min": 0.0, "max": 2.0}]}}},
     "tuning.variables.Hc2[0]"),
    ({"tuning": {"variables": {"Hc2": ["motor.inertia_kgm2"]}}}, "tuning.variables.Hc2[0]"),  # drawn
    ({"tuning": {"variables": {"nope": ["controller.kp"]}}}, "tuning.variables.nope"),
    ({"tuning": {"learning_rate": 0.0}}, "tuning.learning_rate"),
    ({"tuning": {"bogus": 1}}, "tuning.bogus"),
])
def test_tune_config_errors(patch, key):
    from edcjax.jobs import tune

    cfg = {"kind": "tune", **CONFIG, "tuning": {"n_train": 4, "n_heldout": 4}}
    cfg["tuning"] = {**cfg["tuning"], **patch["tuning"]}
    with pytest.raises(ConfigError) as exc:
        tune.validate(cfg)
    assert str(exc.value).startswith(key)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("patch, key", [
    ({"learning_rate": -1.0}, "worstcase.learning_rate"),
    ({"search": ["phase_rad", "encoder.ppr"]}, "worstcase.search"),
    ({"search": []}, "worstcase.search"),
    ({"search": ["controller.kd"]}, "worstcase.search"),  # not drawn in CONFIG
    ({"typo": 1}, "worstcase.typo"),
])
def test_worstcase_config_errors(patch, key):
    from edcjax.jobs import worstcase

    cfg = {"kind": "worstcase", **CONFIG, "worstcase": patch}
    with pytest.raises(ConfigError) as exc:
        worstcase.validate(cfg)
    assert str(exc.value).startswith(key)


def test_worstcase_over_a_discrete_leaf_is_a_config_error_not_a_traceback():
    """A choice leaf cannot be ascended: refused at validation (exit 2, one line), before
    anything is compiled, rather than as a ValueError from the ascent."""
    from edcjax.jobs import worstcase

    cfg = {"kind": "worstcase", **json.loads(json.dumps(CONFIG)),
           "worstcase": {"search": ["controller.voltage_limit_V"]}}
    cfg.setdefault("controller", {})["voltage_limit_V"] = {"distribution": "choice", "values": [12.0, 24.0]}
    with pytest.raises(ConfigError, match=r"^worstcase\.search: 'controller\.voltage_limit_V' is drawn "
                                          r"from a 'choice' distribution"):
        worstcase.validate(cfg)


EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tuning", "worstcase"])
def test_jobs_end_to_end(tmp_path, name):
    from edcjax.config import load_toml
    from edcjax.jobs import tune, worstcase
    from edcjax.output import Output

    job = tune if name == "tuning" else worstcase
    cfg = job.validate(load_toml(EXPERIMENTS / f"{name}.toml"))
    out = Output(tmp_path, kind=cfg["kind"], config=cfg)
    job.run(cfg, out, fast=True)
    out.finish()
    assert (tmp_path / "report.md").is_file()
    assert any((tmp_path / "tables").glob("*.csv"))


def _run_cli(tmp_path, name):
    from edcjax.cli import main

    assert main(["run", str(EXPERIMENTS / f"{name}.toml"), "--out", str(tmp_path), "--fast", "--quiet"]) == 0
    assert (tmp_path / "report.md").is_file()


def test_tune_implementation_fast_runs_through_cli(tmp_path):
    """experiments/tune_implementation.toml --fast through `edcjax run`: tunes (K_p, K_d)
    on the drawn delay and voltage limit and reports start and tuned on held-out ids."""
    _run_cli(tmp_path, "tune_implementation")
    table = (tmp_path / "tables" / "comparison.csv").read_text()
    assert "Hc2 paper" in table and "Hc2 tuned" in table


@pytest.mark.slow
def test_worstcase_implementation_fast_runs_through_cli(tmp_path):
    """experiments/worstcase_implementation.toml --fast through `edcjax run`: writes a
    re-runnable worst_scenario.toml with the searched leaves inside their supports."""
    import tomllib

    _run_cli(tmp_path, "worstcase_implementation")
    spec = tomllib.loads((tmp_path / "worst_scenario.toml").read_text())
    assert spec["kind"] == "simulate"
    assert 0.0 <= spec["controller"]["delay_fraction"] <= 0.6
    assert 12.0 <= spec["controller"]["voltage_limit_V"] <= 24.0

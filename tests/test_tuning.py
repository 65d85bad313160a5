"""Differentiating the loop (edcjax.tuning): gradients against finite differences, finite
gradients with divergent scenarios in the batch, tuning that generalises to held-out
scenarios, an analytically known worst case, and the tune/worstcase jobs' config errors.

Sizes are small (8-scenario batches, 48-pulse windows) so the module runs in well under
a minute on 2 cores; the jobs end to end are marked slow.
"""

from __future__ import annotations

import math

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

TABLE = {
    "n_scenarios": 64, "seed": 3, "controllers": ["Hc2", "baseline"], "progress": False,
    "speed_rad_s": {"distribution": "uniform", "min": 200.0, "max": 500.0},
    "load_Nm": {"distribution": "uniform", "min": 0.0, "max": 2e-3},
    "simulation": {"settle_s": 0.2, "print_s": 0.4},
    "tolerance": {"inertia_kgm2": {"distribution": "uniform", "pct": 10.0}},
    "spectrum": {"n_sines": 8, "component": [{"shape": "peak", "center_rad_per_rad": 8e-3,
                                              "width_rad_per_rad": 2e-3, "rms_Nm": 3e-4}]},
    "sheets": {"pages_per_min": 80.0,
               "torque_Nm": {"distribution": "uniform", "min": 1e-3, "max": 3e-3},
               "first_sheet_rad": {"distribution": "uniform", "min": 0.0, "max": 50.0},
               "nip_length_rad": 100.0, "entry_width_rad": 6.3, "exit_width_rad": 6.3},
}


@pytest.fixture(scope="module")
def space():
    return mc.MonteCarloSpace.from_table(TABLE)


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


def test_gradient_matches_finite_differences(space, objective):
    """jax.grad of the full robust objective (CVaR of p-norms + ρ-penalty) vs central FD.

    h = 1e-5 in log-gain: the truncation error is O(h²·f''') ≈ 1e-10 relative, the
    rounding error O(eps·f/h) ≈ 1e-11, so rtol 1e-4 is comfortably met in float64.
    The ρ-penalty is made active (ρ_max = 0.9) so that its gradient is checked too.
    """
    sc = mc.scenarios(space, np.arange(8), "Hc2")
    obj = T.Objective(**{**objective.__dict__, "rho_max": 0.9, "effort_weight": 0.1, "gain_weight": 0.01})
    for family, names, ctrl in [("Hc2", ["kp", "kd", "gain_exponent"], hc2()),
                                ("table", ["kd_knots"], T.GainTablePD.from_pd(hc2(), (200.0, 350.0, 500.0)))]:
        L = T.make_loss(family, sc, ctrl, names, obj)
        z = {k: v + 0.05 for k, v in L.z_ref.items()}
        g = jax.jit(jax.grad(lambda z, L=L: L(z)[0]))(z)
        fd = T.finite_difference_gradient(jax.jit(lambda z, L=L: L(z)[0]), z, h=1e-5)
        for k in names:
            np.testing.assert_allclose(np.asarray(g[k]), fd[k], rtol=1e-4, atol=1e-12, err_msg=k)


@pytest.mark.slow  # ~20 s: compiling the time-driven loop and its adjoint
def test_baseline_gradient_matches_finite_differences(space):
    """The 4 ObserverPD gains, through simulate(TimeDriven) and the sampled-loop ρ."""
    from edcjax.observer import ObserverPD

    sc = mc.scenarios(space, np.arange(2), "baseline")
    obj = T.Objective(n_updates=60, settle_updates=20, substeps=2, rho_max=0.8)
    L = T.make_loss("baseline", sc, ObserverPD(), list(T.FAMILIES["baseline"]), obj)
    g = jax.jit(jax.grad(lambda z: L(z)[0]))(L.z_ref)
    fd = T.finite_difference_gradient(jax.jit(lambda z: L(z)[0]), L.z_ref, h=1e-5)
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
    for batch in (bad, good):
        L = T.make_loss("Hc2", batch, hc2(), ["kp", "kd"], objective)
        (v, aux), g = jax.jit(jax.value_and_grad(L.fn, has_aux=True))(L.z_ref)
        assert np.isfinite(float(v)) and all(np.isfinite(np.asarray(x)).all() for x in g.values())
        vals.append((float(v), {k: float(x) for k, x in g.items()}, int(aux["n_failed"])))
    assert vals[0][2] == 1 and vals[1][2] == 0
    assert vals[0][0] == pytest.approx(vals[1][0], rel=1e-12)
    for k in ("kp", "kd"):
        assert vals[0][1][k] == pytest.approx(vals[1][1][k], rel=1e-10)


def test_tuning_lowers_held_out_objective(space, objective):
    """Adam on 8 training scenarios (ids 0–7) lowers the objective on 16 held-out ones
    (ids 32–47, disjoint keys fold_in(key, i)); the ρ-penalty keeps the loop stable."""
    train = mc.scenarios(space, np.arange(8), "Hc2")
    held = mc.scenarios(space, np.arange(32, 48), "Hc2")
    obj = T.Objective(**{**objective.__dict__, "gain_weight": 1e-3})
    L = T.make_loss("Hc2", train, hc2(), ["kp", "kd"], obj)
    res = T.tune(L, steps=12, learning_rate=0.1)
    assert res.history["loss"].iloc[-1] < res.history["loss"].iloc[0]
    H = T.make_loss("Hc2", held, hc2(), ["kp", "kd"], obj)
    before, after = float(H(H.z_ref)[0]), float(H(res.z)[0])
    assert after < before
    assert res.n_simulations == res.n_evaluations * 16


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


@pytest.mark.parametrize("patch, key", [
    ({"tuning": {"parameters": {"Hc2": ["ppr"]}}}, "tuning.parameters.Hc2"),
    ({"tuning": {"parameters": {"Hc2": []}}}, "tuning.parameters.Hc2"),
    ({"tuning": {"learning_rate": 0.0}}, "tuning.learning_rate"),
    ({"tuning": {"bogus": 1}}, "tuning.bogus"),
])
def test_tune_config_errors(patch, key):
    from edcjax.jobs import tune

    cfg = {"kind": "tune", "montecarlo": dict(TABLE), "tuning": {"n_train": 4, "n_heldout": 4}}
    cfg["tuning"] = {**cfg["tuning"], **patch["tuning"]}
    with pytest.raises(ConfigError) as exc:
        tune.validate(cfg)
    assert str(exc.value).startswith(key)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("patch, key", [
    ({"learning_rate": -1.0}, "worstcase.learning_rate"),
    ({"search": ["amplitude_Nm", "ppr"]}, "worstcase.search"),
    ({"search": []}, "worstcase.search"),
    ({"typo": 1}, "worstcase.typo"),
])
def test_worstcase_config_errors(patch, key):
    from edcjax.jobs import worstcase

    cfg = {"kind": "worstcase", "montecarlo": dict(TABLE), "worstcase": patch}
    with pytest.raises(ConfigError) as exc:
        worstcase.validate(cfg)
    assert str(exc.value).startswith(key)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tuning", "worstcase"])
def test_jobs_end_to_end(tmp_path, name):
    from pathlib import Path

    from edcjax.config import load_toml
    from edcjax.jobs import tune, worstcase
    from edcjax.output import Output

    job = tune if name == "tuning" else worstcase
    cfg = job.validate(load_toml(Path(__file__).resolve().parents[1] / "experiments" / f"{name}.toml"))
    out = Output(tmp_path, kind=cfg["kind"], config=cfg)
    job.run(cfg, out, fast=True)
    out.finish()
    assert (tmp_path / "report.md").is_file()
    assert any((tmp_path / "tables").glob("*.csv"))

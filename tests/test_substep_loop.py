"""The looped sub-step form (S > SUBSTEP_UNROLL): the same values as the unrolled pulse body.

Above :data:`edcjax.adjoint.SUBSTEP_UNROLL` sub-steps each pulse is an inner scan over
sub-steps (:func:`edcjax.adjoint.rk4_pulse_loop`) with d(θ) evaluated inside it, so that the
program, and XLA's compile time, do not grow with S. ``EventDriven(substep_unroll=k)`` moves
the threshold, so both forms run on the same scenario at the same S: they compute the same
RK4 steps on the same stage angles and may differ by rounding only (the sinusoids are
rotated phasors in the loop, products of precomputed rotations in the stream). 1e-12
relative is far below any modelling difference (an RK4 step's error is ~1e-9 here) and far
above float64 rounding over a few hundred pulses (measured: below 1e-14).

The compile-time bound itself is a benchmark figure (benchmarks/suite.py, "compile time
against S"), not a timed test; here the program size is checked structurally: the number of
jaxpr equations is the same at S = 7 and S = 1,000.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import Disturbance, EventDriven, Scenario, Window, hc2, simulate
from edcjax.adjoint import SUBSTEP_UNROLL, rk4_pulse, rk4_pulse_loop

RTOL = 1e-12
P = 120


def _batch(n=3, seed=0, ppr=1, **build):
    rng = np.random.default_rng(seed)
    scs = []
    for _ in range(n):
        speed = float(rng.uniform(250, 450))
        d = Disturbance.build(
            load_Nm=float(rng.uniform(0, 2e-3)),
            sines=[dict(amplitude_Nm=float(rng.uniform(2e-4, 1e-3)), freq_rad_per_rad=8e-3,
                        phase_rad=float(rng.uniform(0, 6))),
                   dict(amplitude_Nm=float(rng.uniform(1e-4, 5e-4)), freq_rad_per_rad=0.5)],
            sheets=[dict(pages_per_min=80, torque_Nm=float(rng.uniform(1e-3, 3e-3)),
                         nip_length_rad=20.0, entry_width_rad=6.3, exit_width_rad=6.3,
                         first_sheet_rad=float(rng.uniform(0, 30)))],
            speed_rad_s=speed)
        scs.append(Scenario.build(speed_rad_s=speed, disturbance=d, ppr=ppr,
                                  initial_speed_rad_s=speed * float(rng.uniform(0.97, 1.03)),
                                  **build))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scs)


class _GridOnly(eqx.Module):
    """A disturbance without ``stream``: unrolled, simulate evaluates it on the stored grid;
    looped, it is evaluated with ``torque_Nm`` at each stage angle."""

    inner: Disturbance

    def torque_Nm(self, theta):
        return self.inner.torque_Nm(theta)

    def torque_on_grid_Nm(self, start, offsets):
        return self.inner.torque_on_grid_Nm(start, offsets)


# Each path's Scenario.build keywords (every scenario of the batch gets the same values).
PATHS = {
    "stream": {},
    "grid": {},
    "slots": {"slot_errors_rad": np.asarray([0.0, 2e-3, -1e-3, 1.5e-3])},
    "delay": {"delay_s": 2e-3},
    "inductance": {"inductance_H": 1e-2},
    "limit": {"voltage_limit_V": 13.0, "controller": hc2(realisation="state_space")},
}


def _scenario(path):
    batch = _batch(ppr=4 if path == "slots" else 1, **PATHS[path])
    if path == "grid":
        batch = eqx.tree_at(lambda s: s.disturbance, batch, _GridOnly(batch.disturbance))
    return batch


def _assert_same(r1, r2, rtol=RTOL):
    for name in ("t_s", "omega_rad_s", "u_V", "position_error_rad"):
        a, b = np.asarray(getattr(r1.trace, name)), np.asarray(getattr(r2.trace, name))
        scale = np.max(np.abs(a))
        assert np.max(np.abs(a - b)) <= rtol * scale, (name, float(np.max(np.abs(a - b))), scale)
    a, b = np.asarray(r1.summary.deviation_rad), np.asarray(r2.summary.deviation_rad)
    np.testing.assert_allclose(b, a, rtol=1e-9)  # a difference of nearly equal extremes
    np.testing.assert_array_equal(np.asarray(r1.summary.status), np.asarray(r2.summary.status))


# The delay path loops at any S (simulate): S = 3 keeps its unrolled compile short.
CASES = [(path, 3 if path == "delay" else SUBSTEP_UNROLL + 1) for path in PATHS] + [
    ("stream", SUBSTEP_UNROLL), ("slots", SUBSTEP_UNROLL)]


@pytest.mark.parametrize(("path", "S"), CASES)
def test_looped_equals_unrolled_to_rounding(path, S):
    """Just above the threshold (looped by default, unrolled by force) on every path, and at
    it (unrolled by default, looped by force); the delay path is looped at any S."""
    batch = _scenario(path)
    window = Window.of(P, 20)
    default = simulate(batch, EventDriven(substeps=S), window)
    looped_by_default = S > SUBSTEP_UNROLL or path == "delay"
    forced = simulate(batch, EventDriven(substeps=S, substep_unroll=S if looped_by_default else 0),
                      window)
    _assert_same(default, forced)


def test_looped_float32_path():
    """float32: the two forms agree to float32 rounding, and the looped one keeps the
    accuracy of the unrolled one against float64."""
    batch = _batch()
    S, window = SUBSTEP_UNROLL + 2, Window.of(P, 20)
    ref = simulate(batch, EventDriven(substeps=S), window).trace.position_error_rad
    r32 = [simulate(batch.astype(jnp.float32), EventDriven(substeps=S, substep_unroll=k),
                    window).trace.position_error_rad
           for k in (64, 0)]
    assert all(r.dtype == jnp.float32 for r in r32)
    scale = float(jnp.max(jnp.abs(ref)))
    err = [float(jnp.max(jnp.abs(r.astype(jnp.float64) - ref))) / scale for r in r32]
    assert err[1] <= max(4.0 * err[0], 1e-5), err
    assert float(jnp.max(jnp.abs(r32[0] - r32[1]))) <= 2e-5 * scale  # measured 8e-7


def test_large_substep_counts_run_and_converge():
    """S = 1,000 (looped) agrees with S = 64 to RK4 accuracy (measured 3e-11)."""
    batch = _batch(n=2)
    window = Window.of(60, 10)
    a = simulate(batch, EventDriven(substeps=64), window).trace.position_error_rad
    b = simulate(batch, EventDriven(substeps=1000), window).trace.position_error_rad
    assert float(jnp.max(jnp.abs(a - b))) <= 1e-9 * float(jnp.max(jnp.abs(a)))


def _n_eqns(jaxpr) -> int:
    """Equations of a jaxpr and of every jaxpr nested in its equations' parameters."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    n += _n_eqns(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    n += _n_eqns(sub)
    return n


@pytest.mark.parametrize("path", ["stream", "slots", "delay", "inductance"])
def test_program_size_does_not_grow_with_substeps(path):
    batch = _scenario(path)

    def size(S, grad=False, unroll=None):
        def f(inertia):
            b = eqx.tree_at(lambda s: s.plant.motor.inertia_kgm2, batch, inertia)
            res = simulate(b, EventDriven(substeps=S, substep_unroll=unroll), Window.of(50),
                           adjoint="discrete" if grad else "checkpoint")
            return jnp.sum(res.trace.position_error_rad ** 2)
        return _n_eqns(jax.make_jaxpr(jax.grad(f) if grad else f)(batch.motor.inertia_kgm2).jaxpr)

    assert size(SUBSTEP_UNROLL + 1) == size(1000)
    assert size(4, unroll=64) > size(3, unroll=64)  # unrolled, it grows (a sanity check)
    if path in ("stream", "slots"):
        assert size(SUBSTEP_UNROLL + 1, grad=True) == size(1000, grad=True)


def test_looped_gradients_jvp_and_pulse_map():
    """Forward mode through the looped path (adjoint="checkpoint"), and rk4_pulse_loop on
    its own against rk4_pulse on the same stage values."""
    sc = Scenario.build(speed_rad_s=388.0, disturbance=Disturbance.build(
        load_Nm=1e-3, sines=[dict(amplitude_Nm=5e-4, freq_rad_per_rad=8e-3)]))

    def f(speed, unroll):
        s = eqx.tree_at(lambda q: q.reference.speed_rad_s, sc, speed)
        res = simulate(s, EventDriven(substeps=8, substep_unroll=unroll), Window.of(30))
        return res.summary.mean_position_error_rad

    x, t = jnp.asarray(388.0), jnp.asarray(1.0)
    v0, d0 = jax.jvp(lambda v: f(v, 64), (x,), (t,))
    v1, d1 = jax.jvp(lambda v: f(v, 0), (x,), (t,))
    np.testing.assert_allclose(float(v1), float(v0), rtol=RTOL)
    np.testing.assert_allclose(float(d1), float(d0), rtol=1e-9)

    rng = np.random.default_rng(1)
    S = 5
    xd = jnp.asarray(rng.normal(0, 5, 2 * S + 1))
    args = (jnp.asarray(-3.0), jnp.asarray(0.5))
    rest = (jnp.asarray(100.0), jnp.asarray(45.0), jnp.asarray(0.3), jnp.asarray(0.02))
    ref = rk4_pulse(*args, tuple(xd), *rest)
    stages = ((), lambda st, j: (xd[j], st))
    for discrete in (False, True):
        out = rk4_pulse_loop(*args, stages, *rest, S, discrete=discrete)
        np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-14, atol=0)


# ----------------------------------------------------- the suite's compile-time figure (plumbing)
def _suite():
    import importlib.util
    import sys
    from pathlib import Path

    key = "edcjax_bench_suite"
    if key not in sys.modules:
        path = Path(__file__).resolve().parents[1] / "benchmarks" / "suite.py"
        spec = importlib.util.spec_from_file_location(key, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod
        spec.loader.exec_module(mod)
    return sys.modules[key]


def test_suite_compile_target_follows_the_sweep():
    """benchmarks/suite.py: the "compile ≤ 5 s for S ≤ 1000" row is the EDC loop's worst S of
    the compile sweep, judged only when the sweep ran; the Markdown has its table."""
    suite = _suite()

    def rec(S, edc, ok=True):
        progs = {p: {"total_s": edc * k, "cpu_s": edc * k, "trace_lower_s": 0.1,
                     "xla_compile_s": 0.1} for p, k in zip(suite.COMPILE_PROGRAMS, (1.0, 2.0, 1.5))}
        return {"ok": ok, "task": "compile", "substeps": S, "programs": progs, "substep_unroll": 6,
                "form": "unrolled" if S <= 6 else "looped"}

    res = {"compile_vs_substeps": [rec(1000, 2.5), rec(4, 3.0), rec(64, 2.0)], "runs": [],
           "suite": {"n_pulses": 600, "substeps": 6}}
    h = suite.headline_numbers(res)
    assert h["compile_substeps_max_s"] == 3.0 and "S = 4" in h["compile_substeps_note_S"]
    row = next(t for t in suite.evaluate_targets(h) if t["id"] == "compile_vs_substeps")
    assert row["met"] is True and row["threshold"] == 5.0
    res["compile_vs_substeps"].append(rec(256, 6.0))
    row = next(t for t in suite.evaluate_targets(suite.headline_numbers(res))
               if t["id"] == "compile_vs_substeps")
    assert row["met"] is False and row["value"] == 6.0
    assert [r["substeps"] for r in suite.compile_table(res)] == [4, 64, 256, 1000]
    # without a sweep there is no row; with a failed sweep it is "not measured"
    assert all(t["id"] != "compile_vs_substeps" for t in suite.evaluate_targets({}))
    res["compile_vs_substeps"] = [{"ok": False, "substeps": 64, "error": "boom"}]
    row = next(t for t in suite.evaluate_targets(suite.headline_numbers(res))
               if t["id"] == "compile_vs_substeps")
    assert row["met"] is None

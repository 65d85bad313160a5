"""The benchmark peers (benchmarks/peers.py) against the scipy reference and edcjax.simulate.

The peers are the numpy loop and the numba prange loop that the benchmarks compare edcjax
against; they share no code with edcjax.spatial. Each offers two RK4 forms (speed and
work–energy, see its docstring). The form that takes the same steps as :func:`edcjax.simulate`
must agree with it to rounding (1e-9 rad here; measured ~1e-14), and both forms must agree
with the independent scipy reference to the RK4 truncation error of 6 sub-steps per
revolution on the bench_core scenario set (1e-6 rad, the issue's tolerance). Which form
simulate runs is detected (with the cheap numpy peer), so the check holds whichever form
spatial.py uses; a simulate that matches neither form fails the suite.

benchmarks/ is not a package: the module is loaded from its file. numba compiles one kernel
per form and dtype (about 10 s each here); the default run compiles one.
"""

import importlib.util
import math
import sys
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import edcjax
from edcjax.reference import simulate_reference

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "peers.py"


def _load(name, path):
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


peers = _load("edcjax_bench_peers", _PATH)
# bench_core sets XLA_FLAGS only in main(), so importing it leaves the session alone.
random_specs = _load("edcjax_bench_core", _PATH.with_name("bench_core.py")).random_specs

PULSES, SUBSTEPS = 600, 6
SETTLE = PULSES // 6


def _max_diff(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


@pytest.fixture(scope="module")
def bench_set():
    """Three bench_core scenarios: peer inputs, simulate, the reference, simulate's form."""
    specs = random_specs(3, 7, PULSES, SUBSTEPS)
    batch = edcjax.stack([edcjax.scenario_from_spec(s) for s in specs])
    jx = edcjax.simulate(batch, edcjax.EventDriven(substeps=SUBSTEPS), edcjax.Window.of(PULSES, SETTLE))
    refs = [simulate_reference(s) for s in specs]
    assert all(r.status == 0 for r in refs)
    inputs = peers.peer_inputs(batch)
    pos_jax = np.asarray(jx.trace.position_error_rad)
    diffs = {form: _max_diff(peers.run_numpy(inputs, PULSES, SETTLE, SUBSTEPS, form=form)
                             ["position_error_rad"], pos_jax)
             for form in peers.FORMS}
    matching = [form for form, d in diffs.items() if d < 1e-9]
    assert len(matching) == 1, f"no peer form takes simulate's steps: max |Δe_θ| {diffs}"
    return {"inputs": inputs, "jax": jx, "refs": refs, "form": matching[0]}


def _check(out, jx, refs, *, same_steps):
    pos = out["position_error_rad"]
    assert pos.shape == (len(refs), PULSES)
    np.testing.assert_array_equal(out["status"], 0)
    np.testing.assert_array_equal(out["n_window_pulses"], PULSES - SETTLE)
    if same_steps:  # the same steps as edcjax.simulate: agreement to rounding
        np.testing.assert_allclose(pos, np.asarray(jx.trace.position_error_rad), rtol=0, atol=1e-9)
        np.testing.assert_allclose(out["deviation_rad"], np.asarray(jx.summary.deviation_rad),
                                   rtol=0, atol=1e-9)
        np.testing.assert_allclose(out["mean_position_error_rad"],
                                   np.asarray(jx.summary.mean_position_error_rad), rtol=0,
                                   atol=1e-9)
    # the independent scipy reference: the RK4 truncation error of 6 sub-steps per pulse
    for i, r in enumerate(refs):
        np.testing.assert_allclose(pos[i], r.position_error_rad, rtol=0, atol=1e-6)
        assert abs(out["deviation_rad"][i] - r.deviation_rad) < 1e-6
        assert abs(out["mean_position_error_rad"][i] - r.mean_position_error_rad) < 1e-6


def test_peer_inputs_are_plain_float64_arrays(bench_set):
    inputs = bench_set["inputs"]
    assert set(inputs) == set(peers.INPUT_KEYS)
    for key, value in inputs.items():
        assert isinstance(value, np.ndarray) and value.dtype == np.float64, key
        assert value.shape[0] == 3 and np.all(np.isfinite(value)), key
    assert inputs["b"].shape == (3, 2) and inputs["a"].shape == (3, 0)
    assert inputs["sine_amplitude_Nm"].shape == (3, 1)
    assert inputs["sheet_torque_Nm"].shape == (3, 1)
    b, _ = edcjax.hc2().coefficients(inputs["omega_r"][0])
    np.testing.assert_allclose(inputs["b"][0], np.asarray(b), rtol=1e-15)
    padded = peers.peer_inputs(edcjax.Scenario.build(speed_rad_s=388.0), n_sines=4, n_sheets=2)
    assert padded["sine_amplitude_Nm"].shape == (1, 4)
    assert padded["sheet_torque_Nm"].shape == (1, 2)
    assert not padded["sine_amplitude_Nm"].any() and not padded["sheet_torque_Nm"].any()


@pytest.mark.parametrize("form", ["speed", "energy"])
def test_numpy_peer_matches_reference_and_simulate(bench_set, form):
    inputs, jx, refs = bench_set["inputs"], bench_set["jax"], bench_set["refs"]
    same = form == bench_set["form"]
    _check(peers.run_numpy(inputs, PULSES, SETTLE, SUBSTEPS, form=form), jx, refs, same_steps=same)
    direct = peers.run_numpy(inputs, PULSES, SETTLE, SUBSTEPS, form=form, sines="direct",
                             trace=False)
    assert "position_error_rad" not in direct
    if same:
        np.testing.assert_allclose(direct["deviation_rad"], np.asarray(jx.summary.deviation_rad),
                                   rtol=0, atol=1e-9)


def test_numba_peer_matches_reference_and_simulate(bench_set):
    pytest.importorskip("numba")
    inputs, jx, refs, form = (bench_set[k] for k in ("inputs", "jax", "refs", "form"))
    _check(peers.run_numba(inputs, PULSES, SETTLE, SUBSTEPS, trace=True, form=form), jx, refs,
           same_steps=True)
    direct = peers.run_numba(inputs, PULSES, SETTLE, SUBSTEPS, form=form, sines="direct")
    assert "position_error_rad" not in direct
    np.testing.assert_allclose(direct["deviation_rad"], np.asarray(jx.summary.deviation_rad),
                               rtol=0, atol=1e-9)


@pytest.mark.slow
def test_numba_other_form_matches_numpy_and_reference(bench_set):
    """The form simulate does not run (a second compilation, so slow)."""
    pytest.importorskip("numba")
    inputs, refs = bench_set["inputs"], bench_set["refs"]
    form = next(f for f in peers.FORMS if f != bench_set["form"])
    out = peers.run_numba(inputs, PULSES, SETTLE, SUBSTEPS, trace=True, form=form)
    _check(out, bench_set["jax"], refs, same_steps=False)
    ref = peers.run_numpy(inputs, PULSES, SETTLE, SUBSTEPS, form=form)
    assert _max_diff(out["position_error_rad"], ref["position_error_rad"]) < 1e-12


def _generic_batch():
    """A tf controller with a pole, 2 PPR, two sines, cosine and linear edges, and a stall."""
    scs = []
    for i, speed in enumerate((380.0, 420.0, 460.0)):
        w = speed / 1000.0
        ctrl = edcjax.DiscreteTF.from_polynomials(
            [w * w * (1 + 12 * w), -w * w * 12 * w], [1.0, -0.1 * i, 0.02])
        pitch = speed * 60 / 80
        dist = edcjax.Disturbance.build(
            load_Nm=1e-3,
            sines=[{"amplitude_Nm": 4e-4, "freq_rad_per_rad": 8e-3, "phase_rad": 0.3 * i},
                   {"amplitude_Nm": 2e-4, "freq_cycles_per_rad": 0.05}],
            sheets=[{"pages_per_min": 80.0, "torque_Nm": 2e-3, "nip_length_rad": 0.4 * pitch,
                     "entry_width_rad": 8.0, "exit_width_rad": 7.0, "first_sheet_rad": 20.0 + i,
                     "edge_shape": "cosine"},
                    {"pages_per_min": 120.0, "torque_Nm": 1e-3, "nip_length_rad": 30.0,
                     "entry_width_rad": 9.0, "exit_width_rad": 10.0, "first_sheet_rad": 5.0,
                     "edge_shape": "linear"}],
            speed_rad_s=speed)
        scs.append(edcjax.Scenario.build(speed_rad_s=speed, controller=ctrl, disturbance=dist,
                                         ppr=2, initial_speed_rad_s=speed * 0.97))
    # scenario 1 stalls inside the window: its second train's first sheet (at 400 rad, pulse
    # ~127) carries a torque the motor cannot overcome
    scs[1] = eqx.tree_at(lambda s: (s.disturbance.sheets.torque_Nm,
                                    s.disturbance.sheets.first_sheet_rad),
                         scs[1], (jnp.asarray([2e-3, 2.0]), jnp.asarray([21.0, 400.0])))
    return edcjax.stack(scs)


@pytest.mark.parametrize("peer", ["numpy", "numba"])
def test_peers_generic_paths_match_simulate(bench_set, peer):
    if peer == "numba":
        pytest.importorskip("numba")
    n, settle, S = 300, 60, 4
    batch = _generic_batch()
    jx = edcjax.simulate(batch, edcjax.EventDriven(substeps=S), edcjax.Window.of(n, settle))
    inputs = peers.peer_inputs(batch)
    assert inputs["a"].shape == (3, 2) and inputs["pulse_distance_rad"][0] == math.pi
    run = peers.run_numpy if peer == "numpy" else peers.run_numba
    out = run(inputs, n, settle, S, trace=True, form=bench_set["form"])
    np.testing.assert_array_equal(out["status"], np.asarray(jx.summary.status))
    assert out["status"].tolist() == [0, 1, 0] and out["failed_at_pulse"][1] > settle
    np.testing.assert_array_equal(out["failed_at_pulse"], np.asarray(jx.summary.failed_at_update))
    np.testing.assert_array_equal(out["n_window_pulses"], np.asarray(jx.summary.n_window_updates))
    np.testing.assert_allclose(out["position_error_rad"], np.asarray(jx.trace.position_error_rad),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["deviation_rad"], np.asarray(jx.summary.deviation_rad),
                               rtol=0, atol=1e-9)


def test_peer_inputs_accepts_one_scenario():
    """An unbatched scenario becomes a batch of one."""
    sc = edcjax.Scenario.build(speed_rad_s=388.0, disturbance=edcjax.Disturbance.build(
        load_Nm=1e-3, sines=[{"amplitude_Nm": 5e-4, "freq_rad_per_rad": 8e-3}]))
    one = peers.peer_inputs(sc)
    stacked = peers.peer_inputs(edcjax.stack([sc]))
    assert one.keys() == stacked.keys()
    for key in one:
        assert one[key].shape[0] == 1, key
        np.testing.assert_array_equal(one[key], stacked[key])


def test_peer_inputs_refuse_unmodelled_effects():
    """The peers model the ideal loop; a scenario that carries a delay, a limit, an
    inductance, encoder errors or the state-space realisation is refused, not run without it."""
    for kw, name in (({"delay_s": 1e-4}, "actuator.delay_s"),
                     ({"voltage_limit_V": 24.0}, "actuator.voltage_limit_V"),
                     ({"inductance_H": 1e-3}, "plant.inductance_H"),
                     ({"timer_resolution_s": 1e-6}, "encoder.timer_resolution_s"),
                     ({"controller": edcjax.hc2(realisation="state_space")}, "controller.realisation")):
        with pytest.raises(ValueError, match=name):
            peers.peer_inputs(edcjax.Scenario.build(speed_rad_s=388.0, **kw))


def test_bad_arguments_raise(bench_set):
    inputs = bench_set["inputs"]
    with pytest.raises(ValueError, match="form"):
        peers.run_numpy(inputs, 10, 2, 2, form="momentum")
    with pytest.raises(ValueError, match="settle_pulses"):
        peers.run_numpy(inputs, 10, 10, 2)
    with pytest.raises(KeyError, match="peer_inputs"):
        peers.run_numpy({"omega_r": inputs["omega_r"]}, 10, 2, 2)


def test_run_numba_without_numba_raises_import_error(monkeypatch, bench_set):
    monkeypatch.setitem(sys.modules, "numba", None)
    with pytest.raises(ImportError, match="numba"):
        peers.run_numba(bench_set["inputs"], 10, 2, 2)


@pytest.mark.slow
def test_numba_float32_close_to_float64(bench_set):
    pytest.importorskip("numba")
    inputs, jx = bench_set["inputs"], bench_set["jax"]
    out = peers.run_numba(inputs, PULSES, SETTLE, SUBSTEPS, dtype="float32", trace=True,
                          form=bench_set["form"])
    assert out["deviation_rad"].dtype == np.float32
    np.testing.assert_allclose(out["deviation_rad"], np.asarray(jx.summary.deviation_rad),
                               rtol=0, atol=2e-5)

"""Encoder slot errors drawn per Monte Carlo scenario (``encoder.slot_errors`` and
``baseline.slot_errors = {distribution = "slot_errors", ...}``, docs/modelling.md §5).

Per-slot angular errors ε_j = rms·z_j + a·sin(2πj/PPR + φ), static for each encoder and
drawn per scenario id from tagged ``fold_in`` streams (one for the event-driven encoder, one
for the baseline's). The sweeps are tiny (9 scenarios, tens of pulses) but go through the
same code paths as a large one: generation, padding, chunk files, collection.
"""

from __future__ import annotations

import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

import numpy as np
import pandas as pd
import pytest

from edcjax import SaveAt, TimeDriven, Window, scenario_from_spec, simulate
from edcjax.builder import loop_from_spec, window_from_spec
from edcjax import montecarlo as mc
from edcjax.config import ConfigError
from edcjax.jobs import montecarlo as job
from edcjax.montecarlo import sweep

EPS, BEPS = "encoder.slot_errors_rad", "baseline.slot_errors_rad"

N = 9
SLOT = {"rms_rad": 0.005, "eccentricity_rad": 0.005, "eccentricity_phase_rad": "random"}
# 9 scenarios, H_c2 at 4 PPR (26 + 39 pulses at 400 rad/s, the highest speed) and the
# baseline at 12 PPR (25 + 38 samples), every random ingredient, slot errors on both encoders.
CONFIG = {
    "montecarlo": {"n_scenarios": N, "seed": 11, "chunk_size": N, "worst_k": 1,
                   "controllers": ["Hc2", "baseline"], "progress": False},
    "reference": {"speed_rad_s": {"distribution": "uniform", "min": 300.0, "max": 400.0}},
    "simulation": {"settle_s": 0.1, "print_s": 0.15, "substeps": 4},
    "encoder": {"ppr": 4},
    "baseline": {"substeps": 4},
    "motor": {"inertia_kgm2": {"distribution": "uniform", "pct": 10.0},
              "resistance_ohm": {"distribution": "uniform", "abs": 0.05}},
    "disturbance": {
        "load_Nm": {"distribution": "normal", "mean": 1.0e-3, "std": 3.0e-4},
        "spectrum": {"n_sines": 8, "component": [
            {"shape": "peak", "center_rad_per_rad": 8.0e-3, "width_rad_per_rad": 2.0e-3, "rms_Nm": 3.0e-4}]},
        "sheets": [{"pages_per_min": 80.0,
                    "torque_Nm": {"distribution": "uniform", "min": 1.0e-3, "max": 3.0e-3},
                    "first_sheet_rad": {"distribution": "uniform", "min": 0.0, "max": 20.0},
                    "nip_length_rad": 100.0, "entry_width_rad": 6.3, "exit_width_rad": 6.3}],
    },
}
KEEP = object()


def _config(slot=KEEP, **changes) -> dict:
    """CONFIG with the same slot-error generator on both encoders (``slot``: its keys, None:
    none, or a raw value for both), and dotted keys changed (``__`` for ``.``; None pops)."""
    cfg = json.loads(json.dumps(CONFIG))
    slot = SLOT if slot is KEEP else slot
    if slot is not None:
        gen = {"distribution": "slot_errors", **slot} if isinstance(slot, dict) else slot
        cfg["encoder"]["slot_errors"] = gen
        cfg["baseline"]["slot_errors"] = json.loads(json.dumps(gen))
    for key, value in changes.items():
        node = cfg
        *head, last = key.split("__")
        for k in head:
            node = node.setdefault(k, {})
        if value is None:
            node.pop(last, None)
        else:
            node[last] = value
    return cfg


def _space(slot=KEEP, **changes) -> mc.MonteCarloSpace:
    return mc.MonteCarloSpace.from_config(_config(slot, **changes))


def _deviation(space, controller, ids=None):
    ids = np.arange(N) if ids is None else ids
    return np.asarray(mc.rerun(space, ids, controller, trace=False).summary.deviation_rad)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The sweep with slot errors in one chunk: the table every other run must match."""
    space = _space()
    return space, mc.run_sweep(space, tmp_path_factory.mktemp("ref")).table


# --------------------------------------------------------------------------- draws
def test_draws_are_deterministic_by_id_and_differ_per_scenario_and_encoder():
    space = _space()
    ids = np.arange(N)
    p = mc.sample_parameters(space, ids)
    assert p[EPS].shape == (N, 4) and p[BEPS].shape == (N, 12)
    # The id alone fixes the draws: again, alone, or in a space of another size and chunking.
    again = mc.sample_parameters(space, ids)
    other = mc.sample_parameters(_space(montecarlo__n_scenarios=500, montecarlo__chunk_size=64), [3, 7])
    for key in (EPS, BEPS, "eccentricity_phase_rad"):
        np.testing.assert_array_equal(again[key], p[key])
        np.testing.assert_array_equal(other[key], p[key][[3, 7]])
    # Every scenario has its own encoders, and its own eccentricity phase.
    for key in (EPS, BEPS):
        rows = {tuple(r) for r in p[key]}
        assert len(rows) == N, key
    assert len(set(p["eccentricity_phase_rad"])) == N
    assert np.all((p["eccentricity_phase_rad"] >= 0) & (p["eccentricity_phase_rad"] < 2 * math.pi))
    # The two encoders draw from separate streams: with equal PPR they still differ.
    same = mc.sample_parameters(_space(encoder__ppr=12), ids)
    assert not np.any(same[EPS] == same[BEPS])
    np.testing.assert_array_equal(same[BEPS], p[BEPS])
    # The bound used by the validation holds (the normal part is truncated at ±3).
    bound = 3 * SLOT["rms_rad"] + SLOT["eccentricity_rad"]
    assert np.abs(p[BEPS]).max() <= bound
    # The realised columns are the statistics of the drawn ε.
    np.testing.assert_allclose(p["slot_error_rms_rad"], np.sqrt(np.mean(p[EPS] ** 2, axis=1)),
                               rtol=1e-14)
    np.testing.assert_allclose(p["baseline_slot_error_max_abs_rad"],
                               np.abs(p[BEPS]).max(axis=1), rtol=0)
    # The model: rms·z + a·sin(2πj/PPR + φ); with rms = 0 and a fixed φ only the sine is left.
    ecc = mc.sample_parameters(_space({"eccentricity_rad": 0.004, "eccentricity_phase_rad": 0.7}), ids)
    j = np.arange(12)
    np.testing.assert_allclose(ecc[BEPS],
                               np.broadcast_to(0.004 * np.sin(2 * np.pi * j / 12 + 0.7), (N, 12)),
                               rtol=0, atol=1e-15)
    assert np.all(ecc["eccentricity_phase_rad"] == 0.7)
    # Adding the encoder shifts no other parameter's stream.
    plain_space = _space(None)
    plain = mc.sample_parameters(plain_space, ids)
    for key in plain_space.parameter_columns:
        np.testing.assert_array_equal(plain[key], p[key], err_msg=key)
    np.testing.assert_array_equal(plain["disturbance.spectrum.phase_rad"], p["disturbance.spectrum.phase_rad"])


# --------------------------------------------------------------------------- physics
def test_one_ppr_deviation_is_unchanged_twelve_ppr_increases():
    """The paper's argument for 1 PPR, scenario by scenario (docs/modelling.md §5).

    1 PPR: the same slot every revolution, the error is a constant and drops out: the H_c2
    deviation of every scenario equals the one without slot errors to rounding, while the
    baseline's 12 PPR encoder in the same sweep changes its deviation. 12 PPR H_c2 (no
    disturbance, nominal plant, so only the encoder acts): the deviation rises from rounding
    level to the controller chasing the ±ε ripple.
    """
    one, one_clean = _space(encoder__ppr=1), _space(None, encoder__ppr=1)
    d1, d1_clean = _deviation(one, "Hc2"), _deviation(one_clean, "Hc2")
    assert np.abs(d1 - d1_clean).max() < 1e-9, (d1, d1_clean)
    assert d1_clean.min() > 1e-3  # a real disturbance response, not a trivial zero
    b, b_clean = _deviation(one, "baseline"), _deviation(one_clean, "baseline")
    assert np.abs(b - b_clean).max() > 1e-5, (b, b_clean)

    quiet = {"montecarlo__controllers": ["Hc2"], "disturbance": {"load_Nm": 0.0}, "motor": None,
             "encoder__ppr": 12, "simulation__substeps": 2}
    d12 = _deviation(_space(**quiet), "Hc2")
    d12_clean = _deviation(_space(None, **quiet), "Hc2")
    assert d12_clean.max() < 1e-12, d12_clean
    assert d12.min() > 1e-4 and np.median(d12) > 5e-4, d12


def test_baseline_gets_its_own_per_scenario_errors():
    """A batched time-driven scenario with (batch, PPR) slot errors: row i is scenario i's encoder."""
    space = _space()
    ids = np.arange(5)
    sc = mc.scenarios(space, ids, "baseline")
    eps = mc.sample_parameters(space, ids)[BEPS]
    np.testing.assert_array_equal(np.asarray(sc.encoder.slot_errors_rad), eps)
    loop, window = TimeDriven(substeps=4), mc.MonteCarloSpace.window(space, "baseline")
    kw = {"saveat": SaveAt(trace=False)}
    batch = simulate(sc, loop, window, **kw).summary
    for i in ids:
        one = jax.tree.map(lambda x, i=i: x[i], sc)
        alone = simulate(one, loop, window, **kw).summary
        assert float(alone.deviation_rad) == pytest.approx(float(batch.deviation_rad[i]), rel=1e-12, abs=1e-15)
        assert float(alone.mean_position_error_rad) == pytest.approx(
            float(batch.mean_position_error_rad[i]), rel=1e-12, abs=1e-15)
    # One shared encoder for every scenario is another result for every other scenario.
    shared_sc = eqx.tree_at(lambda s: s.encoder.slot_errors_rad, sc,
                            jnp.broadcast_to(jnp.asarray(eps[0]), eps.shape))
    shared = simulate(shared_sc, loop, window, **kw).summary
    assert float(shared.deviation_rad[0]) == pytest.approx(float(batch.deviation_rad[0]), rel=1e-12)
    assert np.all(np.asarray(shared.deviation_rad[1:]) != np.asarray(batch.deviation_rad[1:]))
    # The sweep's baseline is this batched call.
    np.testing.assert_allclose(_deviation(space, "baseline", ids), np.asarray(batch.deviation_rad),
                               rtol=1e-12, atol=1e-15)


def test_timedriven_rejects_misshapen_per_scenario_errors():
    space = _space()
    sc = mc.scenarios(space, np.arange(3), "baseline")
    loop, window = TimeDriven(substeps=4), Window.of(20, 5)

    def with_eps(s, eps):
        return eqx.tree_at(lambda s: s.encoder.slot_errors_rad, s, jnp.asarray(eps))

    with pytest.raises(ValueError, match=r"^scenario.encoder.slot_errors_rad has shape \(4, 12\), but the batch has 3"):
        simulate(with_eps(sc, np.zeros((4, 12))), loop, window)
    with pytest.raises(ValueError, match=r"^encoder.slot_errors_rad must have shape \(12,\) \(one per slot\)"):
        simulate(with_eps(jax.tree.map(lambda x: x[0], sc), np.zeros((1, 12))), loop, window)
    with pytest.raises(ValueError, match=r"^encoder.slot_errors_rad must be below Δθ/4"):
        simulate(with_eps(sc, np.full((3, 12), 0.2)), loop, window)


# --------------------------------------------------------------------------- the sweep
@pytest.mark.parametrize("chunk_size", [1, 7])
def test_rows_bit_identical_for_any_chunk_size(reference, chunk_size, tmp_path):
    _, ref = reference
    res = mc.run_sweep(_space(montecarlo__chunk_size=chunk_size), tmp_path)
    assert len(res.chunks_computed) == math.ceil(N / chunk_size)
    pd.testing.assert_frame_equal(res.table, ref, check_exact=True)


def test_table_columns_and_rerun_by_id(reference):
    space, ref = reference
    cols = list(ref.columns)
    # The new columns follow the parameter columns of the same space without slot errors;
    # nothing else moved.
    slot_cols = [*mc.SLOT_ERROR_COLUMNS["encoder"], *mc.SLOT_ERROR_COLUMNS["baseline"]]
    start = cols.index("injected") + 1
    assert cols[start:start + len(slot_cols)] == slot_cols
    plain = _space(None).parameter_columns
    assert cols[:3 + len(plain)] == ["id", "controller", "group", *plain]
    assert cols[start + len(slot_cols)] == "deviation_rad"
    p = mc.sample_parameters(space, np.arange(N))
    hc2 = ref[ref["controller"] == "Hc2"]
    np.testing.assert_array_equal(hc2["slot_error_rms_rad"].to_numpy(), p["slot_error_rms_rad"])
    assert (ref.groupby("id")["baseline_slot_error_rms_rad"].nunique() == 1).all()
    assert hc2["slot_error_rms_rad"].between(0.0, 0.02).all() and hc2["slot_error_rms_rad"].nunique() == N
    # One id re-run alone draws the same ε and gives the same row, to the bit.
    for name in space.controllers:
        for i in (0, 5):
            row = ref[(ref["id"] == i) & (ref["controller"] == name)].iloc[0]
            res = mc.rerun(space, i, name, trace=False)
            assert float(res.summary.deviation_rad) == row["deviation_rad"]
            assert float(res.summary.mean_position_error_rad) == row["mean_position_error_rad"]


def test_spec_leaves_slot_errors_out_but_they_reproduce_by_id(reference):
    """The scipy reference has no slot errors, so the spec has none; the spec's scenario plus
    the id's drawn ε gives the sweep's row."""
    space, ref = reference
    spec = mc.scenario_spec(space, 4)
    assert spec["encoder"] == {"ppr": 4}
    eps = mc.sample_parameters(space, [4])[EPS][0]
    sc = scenario_from_spec(spec)
    sc = eqx.tree_at(lambda s: s.encoder.slot_errors_rad, sc, jnp.asarray(eps), is_leaf=lambda x: x is None)
    res = simulate(sc, loop_from_spec(spec), window_from_spec(spec), saveat=SaveAt(trace=False))
    row = ref[(ref["id"] == 4) & (ref["controller"] == "Hc2")].iloc[0]
    assert abs(float(res.summary.deviation_rad) - row["deviation_rad"]) < 1e-12


def test_absent_or_zero_section_keeps_the_ideal_encoder_fast_path(monkeypatch):
    """No slot-error generator: no new columns, and the simulators are called without slot
    errors (the fast path). An all-zero generator only adds the columns."""
    calls = []
    real = sweep._simulate_core

    def spy(space, sc, controller, group, trace):
        calls.append(sc.encoder.slot_errors_rad is not None)
        return real(space, sc, controller, group, trace)

    # The chunk programs are traced (and the spy called) once per config: start empty.
    monkeypatch.setattr(sweep, "_PROGRAMS", {})
    monkeypatch.setattr(sweep, "_simulate_core", spy)
    plain = _space(None)
    assert not plain.slot_error_generators
    assert not any("slot" in c for c in plain.parameter_columns)
    zero = _space({"rms_rad": 0.0})
    slot_cols = (*mc.SLOT_ERROR_COLUMNS["encoder"], *mc.SLOT_ERROR_COLUMNS["baseline"])
    assert zero.parameter_columns[-len(slot_cols):] == slot_cols
    ids = np.arange(3)
    for name in ("Hc2", "baseline"):
        np.testing.assert_array_equal(_deviation(plain, name, ids), _deviation(zero, name, ids))
    assert calls == [False] * 4
    _deviation(_space(), "Hc2", ids)
    _deviation(_space(), "baseline", ids)
    assert calls[4:] == [True, True]


# --------------------------------------------------------------------------- config
BAD = {
    "negative rms": ({"rms_rad": -1e-3}, {}, "encoder.slot_errors.rms_rad: must be >= 0"),
    "negative eccentricity": ({"eccentricity_rad": -1e-3}, {},
                              "encoder.slot_errors.eccentricity_rad: must be >= 0"),
    "rms beyond a quarter pulse at 12 PPR": ({"rms_rad": 0.05}, {"encoder__ppr": 1},
                                             "baseline.slot_errors.rms_rad: errors up to 0.15 rad"),
    "eccentricity beyond a quarter pulse": ({"rms_rad": 0.001, "eccentricity_rad": 0.2}, {"encoder__ppr": 1},
                                            "baseline.slot_errors.eccentricity_rad: errors up to 0.203 rad"),
    "too large for the event-driven encoder": ({"rms_rad": 0.006},
                                               {"montecarlo__controllers": ["Hc2"], "encoder__ppr": 100},
                                               ("encoder.slot_errors.rms_rad: errors up to 0.018 rad "
                                                "(3 rms + eccentricity) are not below Δθ/4 = 0.015708 rad of "
                                                "the event-driven encoder (100 PPR)")),
    "bad phase": ({"eccentricity_rad": 0.001, "eccentricity_phase_rad": "randm"}, {},
                  "encoder.slot_errors.eccentricity_phase_rad: must be a number [rad] or \"random\""),
    "boolean phase": ({"eccentricity_phase_rad": True}, {},
                      "encoder.slot_errors.eccentricity_phase_rad: must be a number"),
    "rms as string": ({"rms_rad": "small"}, {}, "encoder.slot_errors.rms_rad: must be a number"),
    "unknown key": ({"slot_error_rms": 0.001}, {}, "encoder.slot_errors.slot_error_rms: unknown key"),
    "not a table": (0.001, {}, "encoder.slot_errors: must be {distribution = \"slot_errors\""),
    "baseline sub-steps too few": ({"rms_rad": 0.01}, {"baseline__substeps": 1},
                                   "baseline.substeps: 1 is too few with slot errors"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_encoder_config_is_one_line_config_error(case):
    slot, changes, expected = BAD[case]
    with pytest.raises(ConfigError) as err:
        job.validate({"kind": "montecarlo", **_config(slot, **changes)})
    msg = str(err.value)
    assert msg.startswith(expected), msg
    assert "\n" not in msg


def test_kinds_that_would_ignore_slot_errors_refuse_them():
    from edcjax.jobs import tune, worstcase

    for mod, kind in ((tune, "tune"), (worstcase, "worstcase")):
        with pytest.raises(ConfigError) as err:
            mod.validate({"kind": kind, **_config()})
        assert str(err.value).startswith("baseline.slot_errors: slot errors are simulated by kind = "
                                         '"montecarlo" only'), str(err.value)

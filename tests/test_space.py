"""The Monte Carlo space on the shared scenario schema: any numeric leaf a random variable.

What a space promises, checked without running a sweep (except one tiny one):
- draws are per leaf path: adding a random leaf leaves every other leaf's draws unchanged;
- today's sweeps keep their draws (the 0.1/0.2 stream names): values recorded with the
  code of commit 3a83620 on experiments/robustness.toml are reproduced to the bit;
- any numeric leaf can be drawn and reaches its Scenario leaf (controller.kd,
  motor.inductance_H, controller.voltage_limit_V, encoder.timer_resolution_s, the delay
  fractions, converted to seconds with the drawn speed);
- a structural list (encoder.ppr = [1, 2, 4]) makes groups, and a controller only gets the
  axes it reads;
- a support endpoint that the field's bounds refuse is a one-line error naming the leaf;
- a drawn leaf gets a column of the per-scenario table;
- scenarios_from_values is traceable (jax.grad flows into the Scenario's leaves).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import montecarlo as mc
from edcjax.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SPEED = "reference.speed_rad_s"

BASE = {
    "montecarlo": {"n_scenarios": 32, "seed": 5, "controllers": ["Hc2", "baseline"], "progress": False,
                   "worst_k": 1},
    "reference": {"speed_rad_s": {"distribution": "uniform", "min": 200.0, "max": 500.0}},
    "simulation": {"settle_s": 0.05, "print_s": 0.1},
    "baseline": {"substeps": 2},
    "motor": {"inertia_kgm2": {"distribution": "uniform", "pct": 10.0}},
    "disturbance": {"load_Nm": {"distribution": "uniform", "min": 0.0, "max": 1e-3}},
}


def _config(**tables) -> dict:
    """BASE with leaves set: ``_config(**{"controller.kd": rv})``."""
    from edcjax.config import parse_key_path

    cfg = json.loads(json.dumps(BASE))
    for path, value in tables.items():
        keys = parse_key_path(path)
        node = cfg
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return cfg


def _space(**tables) -> mc.MonteCarloSpace:
    return mc.MonteCarloSpace.from_config(_config(**tables))


# --------------------------------------------------------------------------- streams
def test_adding_a_random_leaf_does_not_change_the_other_draws():
    ids = np.arange(32)
    before = mc.sample_parameters(_space(), ids)
    after = mc.sample_parameters(_space(**{
        "controller.kd": {"distribution": "uniform", "pct": 10.0},
        "motor.resistance_ohm": {"distribution": "normal", "pct": 5.0},
        "encoder.slot_errors": {"distribution": "slot_errors", "rms_rad": 1e-3}}), ids)
    for key, value in before.items():
        np.testing.assert_array_equal(after[key], value, err_msg=key)
    assert after["controller.kd"].std() > 0 and after["motor.resistance_ohm"].std() > 0
    # The new leaf's draws are its own stream: independent of the leaves before it.
    assert not np.any(after["controller.kd"] / 12.0 == before["motor.inertia_kgm2"] / 1.83e-4)


def test_a_named_stream_ties_leaves_and_leaves_the_other_draws_alone():
    """One printer, one supply: ``stream = "supply_V"`` on both voltage limits draws them from
    the same stream, so each scenario's two limits are equal; without it they are
    independent; the other leaves' draws do not move either way."""
    ids = np.arange(32)
    rv = {"distribution": "uniform", "min": 12.0, "max": 24.0}
    free = mc.sample_parameters(_space(**{"controller.voltage_limit_V": rv,
                                          "baseline.voltage_limit_V": rv}), ids)
    tied_rv = dict(rv, stream="supply_V")
    tied = mc.sample_parameters(_space(**{"controller.voltage_limit_V": tied_rv,
                                          "baseline.voltage_limit_V": tied_rv}), ids)
    assert not np.any(free["controller.voltage_limit_V"] == free["baseline.voltage_limit_V"])
    np.testing.assert_array_equal(tied["controller.voltage_limit_V"], tied["baseline.voltage_limit_V"])
    assert tied["controller.voltage_limit_V"].std() > 1.0  # drawn, not a constant
    for key in (SPEED, "motor.inertia_kgm2", "disturbance.load_Nm"):
        np.testing.assert_array_equal(tied[key], free[key], err_msg=key)
    space = _space(**{"controller.voltage_limit_V": tied_rv})
    sc = mc.scenarios(space, ids[:4], "Hc2")
    np.testing.assert_array_equal(sc.actuator.voltage_limit_V, tied["controller.voltage_limit_V"][:4])
    with pytest.raises(ConfigError, match=r"^controller\.voltage_limit_V\.stream: "):
        mc.MonteCarloSpace.from_config(_config(**{"controller.voltage_limit_V": dict(rv, stream="")}))


# Drawn with the code of commit 3a83620 (experiments/robustness.toml of that commit, the
# [montecarlo.*] format), ids 0, 1, 7 and 9999: the draws the rewritten config must keep.
LEGACY = {
    SPEED: [473.09533207920924, 253.6760504118064, 372.4495943206829, 225.64206863212237],
    "motor.inertia_kgm2": [0.00017601615208773819, 0.00020230947653066304, 0.00019283859064828034,
                           0.00020015122962968902],
    "motor.torque_constant_Nm_per_A": [0.028740188510800613, 0.025660976750650478, 0.028277819577999352,
                                       0.028561848064641453],
    "disturbance.load_Nm": [0.0004999652945675228, 0.0019154671790305856, 0.0006281312631784961,
                            0.001689226146585833],
    "disturbance.sheets[0].torque_Nm": [0.0020350115258757576, 0.0026432359532919574,
                                        0.0018899716199075245, 0.0016127419835684886],
    "disturbance.sheets[0].first_sheet_rad": [65.0192480669861, 36.07557404382753, 91.17216622988065,
                                              26.850792570037306],
    "disturbance.spectrum.level_scale": [1.2317155068112318, 0.5915412851034467, 0.7341004905794468,
                                         1.3889730123778394],
    "spectrum_rms_Nm": [0.0003891248592739612, 0.00018688034537823998, 0.00023191779961365043,
                        0.00043880581594373755],
}
LEGACY_PHASES_ID0 = [5.524710390507896, 2.953456868804073, 1.6662845288903185]  # the first 3 sinusoids


def test_robustness_toml_reproduces_the_draws_of_3a83620():
    space = mc.load_space(ROOT / "experiments" / "robustness.toml")
    p = mc.sample_parameters(space, [0, 1, 7, 9999])
    for key, values in LEGACY.items():
        np.testing.assert_array_equal(p[key], np.asarray(values), err_msg=key)
    np.testing.assert_array_equal(p["disturbance.spectrum.phase_rad"][0, :3], LEGACY_PHASES_ID0)


# --------------------------------------------------------------------------- any leaf
def test_any_leaf_can_be_drawn_and_reaches_the_scenario_leaf():
    space = _space(**{
        "controller.kd": {"distribution": "normal", "mean": 12.0, "std": 1.0},
        "motor.inductance_H": {"distribution": "loguniform", "min": 5e-4, "max": 2e-3},
        "controller.voltage_limit_V": {"distribution": "uniform", "min": 12.0, "max": 24.0},
        "controller.delay_fraction": {"distribution": "uniform", "min": 0.0, "max": 0.6},
        "encoder.timer_resolution_s": {"distribution": "uniform", "min": 0.0, "max": 5e-5},
        "baseline.delay_fraction": {"distribution": "uniform", "min": 0.0, "max": 0.6},
        "baseline.voltage_limit_V": {"distribution": "choice", "values": [12.0, 24.0]},
        "baseline.kd_V_s_per_rad": {"distribution": "uniform", "pct": 5.0},
        # enough RK4 sub-steps for L/R down to 0.5 ms (the space refuses fewer)
        "simulation.substeps": 64, "baseline.substeps": 8,
    })
    ids = np.arange(16)
    p = mc.sample_parameters(space, ids)
    sc = mc.scenarios(space, ids, "Hc2")
    np.testing.assert_array_equal(sc.controller.kd, p["controller.kd"])
    np.testing.assert_array_equal(sc.plant.inductance_H, p["motor.inductance_H"])
    np.testing.assert_array_equal(sc.actuator.voltage_limit_V, p["controller.voltage_limit_V"])
    np.testing.assert_array_equal(sc.encoder.timer_resolution_s, p["encoder.timer_resolution_s"])
    # The delay fraction in seconds: f · 2π/(PPR · ω_r), with the drawn speed (1 PPR).
    np.testing.assert_allclose(sc.actuator.delay_s,
                               p["controller.delay_fraction"] * 2 * math.pi / p[SPEED], rtol=1e-15)
    b = mc.scenarios(space, ids, "baseline")
    np.testing.assert_allclose(b.actuator.delay_s, p["baseline.delay_fraction"] * 0.004, rtol=1e-15)
    np.testing.assert_array_equal(b.actuator.voltage_limit_V, p["baseline.voltage_limit_V"])
    assert set(np.unique(p["baseline.voltage_limit_V"])) == {12.0, 24.0}
    np.testing.assert_array_equal(b.controller.kd_V_s_per_rad, p["baseline.kd_V_s_per_rad"])
    # Each leaf stays in its support; the plant is drawn, the design is nominal.
    assert p["motor.inductance_H"].min() >= 5e-4 and p["motor.inductance_H"].max() <= 2e-3
    assert np.all(np.abs(p["controller.kd"] - 12.0) <= 3.0)
    kff = 0.028 + 3e-5 * 1.0 / 0.028
    np.testing.assert_allclose(sc.controller.feedforward_gain_V_s_per_rad, kff, rtol=1e-15)
    np.testing.assert_allclose(b.controller.model.inertia_kgm2, 1.83e-4, rtol=0)
    assert np.all(np.asarray(sc.motor.inertia_kgm2) != 1.83e-4)
    # Leaves not drawn are the nominal config's, and have no column.
    assert "controller.kp" not in p
    np.testing.assert_array_equal(sc.controller.kp, 1.0)


def test_scenarios_from_values_is_traceable():
    space = _space(**{"controller.voltage_limit_V": {"distribution": "uniform", "min": 12.0, "max": 24.0}})
    ids = np.arange(4)

    def loss(kd, limit):
        sc = mc.scenarios_from_values(space, ids, "Hc2", {"controller.kd": kd,
                                                           "controller.voltage_limit_V": limit})
        return jnp.sum(sc.controller.kd ** 2 + 3.0 * sc.actuator.voltage_limit_V)

    kd = jnp.linspace(10.0, 13.0, 4)
    g_kd, g_lim = jax.grad(loss, argnums=(0, 1))(kd, jnp.full(4, 20.0))
    np.testing.assert_allclose(g_kd, 2 * kd, rtol=1e-15)
    np.testing.assert_allclose(g_lim, 3.0, rtol=1e-15)
    # The leaves not given are the sweep's draws of those ids.
    sc = mc.scenarios_from_values(space, ids, "Hc2", {"controller.kd": kd})
    ref = mc.scenarios(space, ids, "Hc2")
    np.testing.assert_array_equal(sc.reference.speed_rad_s, ref.reference.speed_rad_s)
    np.testing.assert_array_equal(sc.actuator.voltage_limit_V, ref.actuator.voltage_limit_V)
    with pytest.raises(ValueError, match="not a leaf of this space's scenario spec"):
        mc.scenarios_from_values(space, ids, "Hc2", {"controller.kdd": kd})


# --------------------------------------------------------------------------- groups
def test_a_structural_list_makes_groups_and_a_controller_gets_only_its_axes():
    space = _space(**{"encoder.ppr": [1, 2, 4]})
    assert [g.values for g in space.groups] == [{"encoder.ppr": 1}, {"encoder.ppr": 2},
                                                {"encoder.ppr": 4}]
    assert space.row_keys == (("Hc2", 0), ("Hc2", 1), ("Hc2", 2), ("baseline", 0))
    assert space.axes_of("Hc2") == ("encoder.ppr",) and space.axes_of("baseline") == ()
    ids = np.arange(3)
    for g, ppr in enumerate((1, 2, 4)):
        assert mc.scenarios(space, ids, "Hc2", group=g).encoder.ppr == ppr
        # The event-driven window is a fixed angle: PPR times the pulses.
        assert space.windows(g)[0][0] == ppr * space.windows(0)[0][0] or ppr == 1
    assert mc.scenarios(space, ids, "baseline").encoder.ppr == 12
    with pytest.raises(ValueError, match="baseline does not run group 1"):
        mc.scenarios(space, ids, "baseline", group=1)
    # The draws of an id do not depend on its group.
    a, b = mc.sample_parameters(space, ids, 0), mc.sample_parameters(space, ids, 2)
    np.testing.assert_array_equal(a[SPEED], b[SPEED])
    # Two axes: the product, and each group validated on its own.
    two = _space(**{"encoder.ppr": [1, 2], "simulation.substeps": [2, 4]})
    assert len(two.groups) == 4 and two.row_keys[-1] == ("baseline", 0)
    # A list on a leaf that is not structural is an error of the schema (not a number).
    with pytest.raises(ConfigError, match=r"^controller.kd: "):
        _space(**{"controller.kd": [10.0, 12.0]})


@pytest.mark.slow
def test_a_sweep_with_groups_has_a_column_per_drawn_leaf(tmp_path):
    space = _space(**{"encoder.ppr": [1, 2], "montecarlo.n_scenarios": 6, "montecarlo.chunk_size": 4,
                      "controller.kd": {"distribution": "uniform", "pct": 10.0}})
    table = mc.run_sweep(space, tmp_path).table
    assert len(table) == 6 * 3
    for col in ("id", "controller", "group", "encoder.ppr", SPEED, "motor.inertia_kgm2",
                "disturbance.load_Nm", "controller.kd", "deviation_rad"):
        assert col in table.columns, col
    hc2 = table[table["controller"] == "Hc2"]
    assert sorted(hc2["encoder.ppr"].unique()) == [1.0, 2.0]
    assert table.loc[table["controller"] == "baseline", "encoder.ppr"].isna().all()
    np.testing.assert_array_equal(hc2[hc2["group"] == 0]["controller.kd"].to_numpy(),
                                  mc.sample_parameters(space, np.arange(6))["controller.kd"])
    agg = mc.aggregate(table)
    assert sorted(map(tuple, agg[agg["speed_bin"] == "all"][["controller", "group"]].to_numpy().tolist())) == [
        ("Hc2", 0), ("Hc2", 1), ("baseline", 0)]
    # A re-run of one (id, controller, group) is its row, to the bit.
    row = table[(table["id"] == 5) & (table["controller"] == "Hc2") & (table["group"] == 1)].iloc[0]
    assert float(mc.rerun(space, 5, "Hc2", group=1, trace=False).summary.deviation_rad) == row["deviation_rad"]


# --------------------------------------------------------------------------- bounds
BAD = {
    "inertia below 0": ({"motor.inertia_kgm2": {"distribution": "uniform", "abs": 2e-4}},
                        "motor.inertia_kgm2: the distribution reaches -1.7e-05, must be > 0"),
    "negative inductance": ({"motor.inductance_H": {"distribution": "normal", "mean": 1e-3, "std": 5e-4}},
                            "motor.inductance_H: the distribution reaches -0.0005, must be > 0"),
    "delay fraction reaching 1": ({"controller.delay_fraction": {"distribution": "uniform", "min": 0.5,
                                                                 "max": 1.2}},
                                  "controller.delay_fraction: the distribution reaches 1.2, must be < 1"),
    "negative timer resolution": ({"encoder.timer_resolution_s": {"distribution": "uniform", "min": -1e-6,
                                                                  "max": 1e-5}},
                                  "encoder.timer_resolution_s: the distribution reaches -1e-06, must be >= 0"),
    "negative limit": ({"controller.voltage_limit_V": {"distribution": "uniform", "min": -1.0, "max": 24.0}},
                       "controller.voltage_limit_V: the distribution reaches -1, must be > 0"),
    "empty range": ({"controller.kd": {"distribution": "uniform", "min": 13.0, "max": 11.0}},
                    "controller.kd.min: empty range"),
    "unknown distribution": ({"controller.kd": {"distribution": "gamma", "k": 2.0}},
                             "controller.kd.distribution: must be one of"),
    "a static leaf": ({"controller.error_time_unit_s": {"distribution": "uniform", "pct": 1.0}},
                      "controller.error_time_unit_s: cannot be drawn"),
    "not a leaf of the scenario": ({"simulation.settle_s": {"distribution": "uniform", "min": 0.1, "max": 0.2}},
                                   "simulation.settle_s: cannot be drawn"),
    "tolerance without a default": ({"reference.speed_rad_s": {"distribution": "uniform", "pct": 5.0}},
                                    "reference.speed_rad_s.nominal: is required"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_support_outside_the_bounds_is_a_one_line_error_naming_the_leaf(case):
    tables, expected = BAD[case]
    with pytest.raises(ConfigError) as err:
        mc.validate_space({"kind": "montecarlo", **_config(**tables)}, ("kind", "title", "montecarlo"))
    msg = str(err.value)
    assert msg.startswith(expected), msg
    assert "\n" not in msg


# --------------------------------------------------------------------------- delay + slots
def test_event_driven_delay_with_slot_errors_joins_both_limits():
    """The delayed split step over the true pulse intervals (slot errors), checked against
    the two paths it joins: ε = 0 gives the plain delayed loop, τ → 0 the plain slot-error
    loop (scenario of the acceptance: H_c2 at 4 PPR with a load and a sine)."""
    from edcjax import Disturbance, EventDriven, SaveAt, Scenario, Window, simulate

    dist = Disturbance.build(load_Nm=1e-3, sines=[{"amplitude_Nm": 3e-4, "freq_rad_per_rad": 8e-3}])
    eps = np.array([0.0, 2e-3, -1.5e-3, 1e-3])
    loop, window = EventDriven(substeps=4), Window.of(300, 100)

    def dev(**kw):
        sc = Scenario.build(speed_rad_s=350.0, ppr=4, disturbance=dist, **kw)
        return float(simulate(sc, loop, window, saveat=SaveAt(trace=False)).summary.deviation_rad)

    tau = 0.3 * 2 * math.pi / (4 * 350.0)
    both, delay_only = dev(delay_s=tau, slot_errors_rad=eps), dev(delay_s=tau)
    slots_only = dev(slot_errors_rad=eps)
    # ε = 0: the pulse intervals are Δθ up to rounding (1e-16 rel.), the same split step.
    assert abs(dev(delay_s=tau, slot_errors_rad=np.zeros(4)) - delay_only) < 1e-12
    # τ → 0: the time-domain part vanishes; what is left is the slot-error loop (the
    # difference is O(τ): 1e-9 s of delay moves the deviation by ~1e-9 of it).
    assert abs(dev(delay_s=1e-9, slot_errors_rad=eps) - slots_only) < 1e-8 * slots_only
    # Both effects act: the combination differs from each alone.
    assert abs(both - delay_only) > 1e-5 and abs(both - slots_only) > 1e-5


def test_a_drawn_inductance_too_stiff_for_the_substeps_is_refused_before_the_sweep():
    """With L drawn down to 0.5 mH, 1 PPR at 200 rad/s and 4 sub-steps, h·R/(L·ω/2) ≈ 63:
    the fixed-step RK4 would blow up and the sweep would report it as controller failures
    (over-speed within a few pulses). The space refuses it naming the key and the fix; the
    same space with enough sub-steps is accepted."""
    L = {"distribution": "uniform", "min": 0.5e-3, "max": 2e-3}
    cfg = _config(**{"motor.inductance_H": L, "simulation.substeps": 4})
    with pytest.raises(ConfigError, match=r"^simulation\.substeps: 4 is too few .* use substeps >= (\d+)"):
        mc.MonteCarloSpace.from_config(cfg)
    ok = _config(**{"motor.inductance_H": L, "simulation.substeps": 64, "baseline.substeps": 8})
    mc.MonteCarloSpace.from_config(ok)
    stiff_baseline = _config(**{"motor.inductance_H": L, "simulation.substeps": 64, "baseline.substeps": 1})
    with pytest.raises(ConfigError, match=r"^baseline\.substeps: 1 is too few"):
        mc.MonteCarloSpace.from_config(stiff_baseline)


@pytest.mark.parametrize("leaves, message", [
    # a typo is named first, with the closest key a config writes (an alias, not a field name)
    ({"controller.kd": {"distribution": "uniform", "min": 1.0, "mxa": 2.0}},
     r"^controller\.kd\.mxa: unknown key \(did you mean controller\.kd\.max\?\)"),
    ({"controller.kd": {"distribution": "uniform", "min": 1.0, "max": 20.0, "nominl": 3.0}},
     r"^controller\.kd\.nominl: unknown key \(did you mean controller\.kd\.nominal\?\)"),
    # the internal field of a tolerance is not a config key
    ({"controller.kd": {"pct": 10.0, "default_nominal": 50.0}}, r"^controller\.kd\.default_nominal: unknown key"),
    ({"controller.kd": {"distribution": "uniform", "min": 10.0, "max": 14.0, "nominal": 20.0}},
     r"^controller\.kd\.nominal: 20 lies outside the distribution's support \[10, 14\]"),
    ({"controller.kd": {"distrib": "uniform", "min": 1.0, "max": 2.0}},
     r"^controller\.kd: must be a number, got a table .*a random variable needs distribution"),
    ({"encoder.ppr": {"distribution": "choice", "values": [1, 2, 4]}},
     r"^encoder\.ppr: is structural .* give a list of values"),
    ({"controller.voltage_limit_V": {"distribution": "uniform", "min": 12.0, "max": 24.0, "stream": "s"},
      "baseline.voltage_limit_V": {"distribution": "normal", "mean": 18.0, "std": 1.0, "stream": "s"}},
     r"^baseline\.voltage_limit_V\.stream: 's' is also the stream of controller\.voltage_limit_V"),
    ({"simulation.window_speed_rad_s": 300.0}, r"^simulation\.window_speed_rad_s: unknown key .*montecarlo\.window"),
])
def test_a_wrong_random_variable_is_one_line_naming_the_key(leaves, message):
    with pytest.raises(ConfigError, match=message):
        mc.MonteCarloSpace.from_config(_config(**leaves))


def test_a_tolerance_without_distribution_is_uniform():
    """``kd = {pct = 10}``: a uniform tolerance around the key's default (12), as documented."""
    space = _space(**{"controller.kd": {"pct": 10.0}})
    kd = {v.path: v for v in space.variables}["controller.kd"]
    assert kd.rv["distribution"] == "uniform" and kd.support == pytest.approx((10.8, 13.2))

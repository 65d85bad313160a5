"""Speed profiles in the config (docs/startup.md §1, §5; issue 21): the ``[reference]`` profile
keys and ``schedule_on`` are validated with one-line errors naming the key, the builder makes
the right :class:`~edcjax.profiles.SpeedProfile`, the kinds that do not model a profile refuse
it, and the Monte Carlo space draws profile entries (its per-scenario table has the profile's
columns and a worst scenario written back as a config re-runs identically)."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
from edcjax.cli import main
from edcjax.config import (ConfigError, PROFILE_UNMODELLED_KINDS, refuse_unmodelled, validate_scenario_spec,
                           validate_simulation, window_sizes)
from edcjax.loops import EventDriven, Window
from edcjax.profiles import SpeedProfile
from edcjax.schema import profile as P

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"

PRINT_MODES = {"speeds_rad_s": [200.0, 388.0, 500.0], "hold_s": [0.5, 0.5], "ramp_s": [0.1, 0.1]}


def _spec(reference: dict, **tables) -> dict:
    cfg = {"reference": copy.deepcopy(reference), **copy.deepcopy(tables)}
    spec = validate_scenario_spec(cfg)
    spec["simulation"] = validate_simulation(cfg, spec) if "simulation" in cfg else {"n_pulses": 10}
    return spec


def _leaves(p: SpeedProfile):
    return (np.asarray(p.speeds_rad_s), np.asarray(p.ramp_start_rad), np.asarray(p.ramp_length_rad))


# --- good configs build the right SpeedProfile -------------------------------------------

def test_print_modes_in_seconds_build_print_modes():
    sc = scenario_from_spec(_spec(PRINT_MODES))
    want = SpeedProfile.print_modes(PRINT_MODES["speeds_rad_s"], hold_s=PRINT_MODES["hold_s"],
                                    ramp_s=PRINT_MODES["ramp_s"])
    assert isinstance(sc.reference, SpeedProfile) and sc.reference.shape == "linear"
    for got, exp in zip(_leaves(sc.reference), _leaves(want), strict=True):
        np.testing.assert_array_equal(got, exp)
    # Closed forms (docs/startup.md §1): a_1 = ω_0 h_0 = 100 rad, Θ_1 = (200 + 388)·0.1/2 =
    # 29.4 rad, a_2 = 100 + 29.4 + 388·0.5 = 323.4 rad; rounding only (1e-12 relative).
    np.testing.assert_allclose(np.asarray(sc.reference.ramp_start_rad), [100.0, 323.4], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(sc.reference.ramp_length_rad), [29.4, 44.4], rtol=1e-12)
    # K_a absent: R J / k of the motor (0.0065357 V·s²/rad, the paper motor), ω_0 the initial speed.
    assert float(sc.reference.acceleration_gain_V_s2_per_rad) == pytest.approx(1.0 * 1.83e-4 / 0.028, rel=1e-12)
    assert float(sc.plant.initial_speed_rad_s) == 200.0
    assert sc.controller.schedule_on == "reference"


@pytest.mark.parametrize("form", ["angles", "hold_s+ramp_rad", "ramp_start_rad+ramp_s"])
def test_every_form_of_the_same_profile_builds_it(form):
    """hold_s | ramp_start_rad × ramp_s | ramp_rad: the same trapezoids, to rounding."""
    ref = {"speeds_rad_s": PRINT_MODES["speeds_rad_s"],
           **({"ramp_start_rad": [100.0, 323.4]} if form != "hold_s+ramp_rad" else {"hold_s": [0.5, 0.5]}),
           **({"ramp_s": [0.1, 0.1]} if form == "ramp_start_rad+ramp_s" else {"ramp_rad": [29.4, 44.4]})}
    got = scenario_from_spec(_spec(ref)).reference
    want = scenario_from_spec(_spec(PRINT_MODES)).reference
    for g, w in zip(_leaves(got), _leaves(want), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12)


def test_s_curve_one_speed_gain_and_schedule():
    sc = scenario_from_spec(_spec({"speeds_rad_s": [200.0, 388.0], "ramp_s": [0.2], "shape": "s_curve",
                                   "acceleration_gain_V_s2_per_rad": 0.0},
                                  controller={"schedule_on": "measured"}))
    want = SpeedProfile.ramp(200.0, 388.0, duration_s=0.2, shape="s_curve")
    assert sc.reference.shape == "s_curve" and sc.controller.schedule_on == "measured"
    np.testing.assert_allclose(np.asarray(sc.reference.ramp_length_rad), np.asarray(want.ramp_length_rad),
                               rtol=1e-12)
    assert float(sc.reference.acceleration_gain_V_s2_per_rad) == 0.0
    one = scenario_from_spec(_spec({"speeds_rad_s": [300.0]})).reference
    assert one.n_ramps == 0 and float(one.speed_rad_s) == 300.0
    # The 0.4 form is untouched: a ConstantSpeed, no schedule_on in the spec.
    spec = _spec({"speed_rad_s": 388.0})
    assert spec["reference"] == {"speed_rad_s": 388.0} and "schedule_on" not in spec["controller"]
    assert type(scenario_from_spec(spec).reference).__name__ == "ConstantSpeed"


def test_schema_geometry_matches_the_jax_profile():
    """The schema's pure-Python geometry (windows, overlap checks) against edcjax.profiles:
    ramp lengths, t_r and θ_r of the linear and the S-curve forms. Tolerance 1e-9 relative:
    both are exact to rounding on the trapezoid; on the S-curve the two Gauss–Legendre rules
    (16 nodes here) agree far below it on a smooth integrand."""
    for shape in ("linear", "s_curve"):
        ref = validate_scenario_spec({"reference": {**PRINT_MODES, "shape": shape}})["reference"]
        prof = scenario_from_spec({"reference": ref, "simulation": {"n_pulses": 10}}).reference
        _, starts, lengths, _ = P.geometry(ref)
        np.testing.assert_allclose(lengths, np.asarray(prof.ramp_length_rad), rtol=1e-9)
        np.testing.assert_allclose(starts, np.asarray(prof.ramp_start_rad), rtol=1e-9)
        theta = np.array([50.0, 110.0, 129.4, 400.0, 1000.0])
        np.testing.assert_allclose([P.time_at(ref, x) for x in theta], np.asarray(prof.time_at(theta)), rtol=1e-9)
        t = np.array([0.3, 0.55, 1.2, 3.0])
        np.testing.assert_allclose([P.angle_at(ref, x) for x in t], np.asarray(prof.angle_at(t)), rtol=1e-9)


@pytest.mark.parametrize("shape", ["linear", "s_curve"])
def test_the_scipy_reference_reads_the_same_spec(shape):
    """edcjax.reference (scipy, its own code) reads the normalised profile spec to the same
    ramps as the builder (1e-9 relative: quad vs Gauss–Legendre on the S-curve's ∫ dx/ω)."""
    from edcjax.reference import reference_profile

    for ref in ({**PRINT_MODES, "shape": shape}, {"speeds_rad_s": [200.0, 388.0, 500.0], "shape": shape,
                                                 "ramp_start_rad": [100.0, 400.0], "ramp_s": [0.1, 0.1]}):
        spec = _spec(ref)
        rp, prof = reference_profile(spec), scenario_from_spec(spec).reference
        np.testing.assert_allclose(rp.starts, np.asarray(prof.ramp_start_rad), rtol=1e-9)
        np.testing.assert_allclose(rp.lengths, np.asarray(prof.ramp_length_rad), rtol=1e-9)
        assert rp.shape == prof.shape


def test_window_in_seconds_follows_the_profile():
    """validate_simulation's pulses (no JAX) are Window.from_seconds' (along the profile)."""
    cfg = {"reference": PRINT_MODES, "encoder": {"ppr": 2}, "simulation": {"settle_s": 0.6, "print_s": 1.0}}
    spec = validate_scenario_spec(cfg)
    sim = validate_simulation(cfg, spec)
    sc = scenario_from_spec({**spec, "simulation": sim})
    assert (sim["n_pulses"], sim["settle_pulses"]) == Window.from_seconds(1.0, 0.6).updates(EventDriven(), sc)
    # θ_r(0.6 s) = 100 + 29.4 + 388·(0.6 − 0.6) ... : settle pulses ⌈θ_r(0.6)/π⌉ at 2 PPR.
    assert sim["settle_pulses"] == math.ceil(P.angle_at(spec["reference"], 0.6) / math.pi - 1e-9)
    assert window_sizes(spec["reference"], print_s=1.0, settle_s=0.6, ppr=2) == (sim["n_pulses"],
                                                                                  sim["settle_pulses"])


def simulate_spec(spec):
    from edcjax.simulation import simulate

    return simulate(scenario_from_spec(spec), loop_from_spec(spec), window_from_spec(spec))


# --- bad keys: exit 2, one line naming the key -----------------------------------------

GOOD = (EXPERIMENTS / "edc_388.toml").read_text()


def _profile_config(reference: str, extra: str = "") -> str:
    """edc_388.toml with its [reference] replaced by ``reference`` (TOML lines)."""
    assert "speed_rad_s = 388.0" in GOOD
    return GOOD.replace("speed_rad_s = 388.0", reference) + extra


BAD = {
    "both speed forms": ("speed_rad_s = 388.0\nspeeds_rad_s = [388.0]",
                         "reference.speeds_rad_s: give either speed_rad_s"),
    "profile key without a profile": ("speed_rad_s = 388.0\nramp_s = [0.1]", "reference.ramp_s: is a key of a speed"),
    "ramp count": ("speeds_rad_s = [200.0, 388.0]\nramp_s = [0.1, 0.2]",
                   "reference.ramp_s: has 2 entries for the 1 ramp"),
    "hold count": ("speeds_rad_s = [200.0, 388.0, 500.0]\nhold_s = [0.1]\nramp_s = [0.1, 0.1]",
                   "reference.hold_s: has 1 entry for the 2 ramps"),
    "no ramp lengths": ("speeds_rad_s = [200.0, 388.0]", "reference.ramp_s: is required"),
    "both hold forms": ("speeds_rad_s = [200.0, 388.0]\nhold_s = [0.1]\nramp_start_rad = [0.0]\nramp_s = [0.1]",
                        "reference.ramp_start_rad: give either hold_s or ramp_start_rad"),
    "both ramp forms": ("speeds_rad_s = [200.0, 388.0]\nramp_s = [0.1]\nramp_rad = [10.0]",
                        "reference.ramp_rad: give either ramp_s or ramp_rad"),
    "negative ramp": ("speeds_rad_s = [200.0, 388.0]\nramp_s = [-0.1]", "reference.ramp_s[0]: must be > 0"),
    "zero ramp angle": ("speeds_rad_s = [200.0, 388.0]\nramp_rad = [0.0]", "reference.ramp_rad[0]: must be > 0"),
    "negative hold": ("speeds_rad_s = [200.0, 388.0]\nhold_s = [-1.0]\nramp_s = [0.1]",
                      "reference.hold_s[0]: must be >= 0"),
    "zero later speed": ("speeds_rad_s = [200.0, 0.0]\nramp_s = [0.1]", "reference.speeds_rad_s[1]: must be > 0"),
    "speed too high": ("speeds_rad_s = [200.0, 2e5]\nramp_s = [0.1]", "reference.speeds_rad_s[1]: must be <= 100000"),
    "standstill outside startup": ("speeds_rad_s = [0.0, 388.0]\nramp_s = [0.1]",
                                   "reference.speeds_rad_s[0]: must be > 0: the spatial loop divides by ω_r"),
    "overlapping ramps": ("speeds_rad_s = [200.0, 388.0, 500.0]\nramp_start_rad = [0.0, 20.0]\nramp_rad = [30.0, 10.0]",
                          "reference.ramp_start_rad[1]: ramp 2 starts at 20 rad, before ramp 1 ends at 30 rad"),
    "bad shape": ('speeds_rad_s = [200.0, 388.0]\nramp_s = [0.1]\nshape = "cubic"', "reference.shape: must be one of"),
    "speed as text": ('speeds_rad_s = [200.0, "fast"]\nramp_s = [0.1]', "reference.speeds_rad_s[1]: must be a number"),
    "negative K_a": ("speeds_rad_s = [200.0, 388.0]\nramp_s = [0.1]\nacceleration_gain_V_s2_per_rad = -1.0",
                     "reference.acceleration_gain_V_s2_per_rad: must be >= 0"),
    "K_a without a profile": ("speed_rad_s = 388.0\nacceleration_gain_V_s2_per_rad = 0.0",
                              "reference.acceleration_gain_V_s2_per_rad: is a key of a speed profile"),
    "empty profile": ("speeds_rad_s = []", "reference.speeds_rad_s: must have at least 1 item"),
    "neither speed": ("", "reference.speed_rad_s: is required (or reference.speeds_rad_s"),
}
"""case → ([reference] lines, the one-line error expected)."""

_EDITS = {  # cases that also edit another table of edc_388.toml
    "bad schedule_on": lambda t: t.replace('type = "Hc2"', 'type = "Hc2"\nschedule_on = "estimated"'),
    "delay fraction with a profile": lambda t: t.replace('type = "Hc2"', 'type = "Hc2"\ndelay_fraction = 0.1'),
    "delay beyond the top speed's period": lambda t: t.replace('type = "Hc2"', 'type = "Hc2"\ndelay_s = 0.005'),
    "clock drift with a profile": lambda t: t.replace("ppr = 1", "ppr = 1\nclock_drift_ppm = 10.0"),
}
BAD.update({
    "bad schedule_on": ("speeds_rad_s = [200.0, 388.0]\nramp_s = [0.1]", "controller.schedule_on: must be one of"),
    "delay fraction with a profile": ("speeds_rad_s = [200.0, 388.0]\nramp_s = [0.1]",
                                      "controller.delay_fraction: a fraction of the pulse period is ambiguous"),
    # 2π/3000 = 2.09 ms at the top speed: a 5 ms delay is too long there (not at 200 rad/s).
    "delay beyond the top speed's period": ("speeds_rad_s = [200.0, 3000.0]\nramp_s = [0.1]",
                                            "controller.delay_s: must be shorter than the pulse period"),
    "clock drift with a profile": ("speeds_rad_s = [200.0, 388.0]\nramp_s = [0.1]",
                                   "encoder.clock_drift_ppm: the controller's clock, timer wrap and pulse faults are "
                                   "not modelled with a speed profile"),
})


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_profile_keys_exit_2_with_one_line(case, tmp_path, capsys):
    reference, expected = BAD[case]
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(_EDITS.get(case, lambda t: t)(_profile_config(reference)))
    code = main(["run", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert expected in err, err
    assert not (tmp_path / "o").exists()


def test_baseline_schedule_on_is_validated_and_measured_refused():
    """[baseline] schedule_on: "reference" is the observer-based PD's (fixed gains, the
    reference's operating point); "measured" is not modelled, refused in one line."""
    from edcjax.config import validate_baseline

    spec = _spec(PRINT_MODES)
    bl = validate_baseline({"baseline": {"schedule_on": "reference"}}, spec)
    assert bl["schedule_on"] == "reference"
    assert "schedule_on" not in validate_baseline({}, spec)
    with pytest.raises(ConfigError, match=r'^baseline\.schedule_on: "measured" is not modelled'):
        validate_baseline({"baseline": {"schedule_on": "measured"}}, spec)
    with pytest.raises(ConfigError, match=r"^baseline\.schedule_on: must be one of"):
        validate_baseline({"baseline": {"schedule_on": "both"}}, spec)
    # The builder makes the baseline's scenario on the profile (the TimeDomain "sample" loop's).
    sc = scenario_from_spec({**spec, "baseline": bl}, "baseline")
    assert isinstance(sc.reference, SpeedProfile)
    with pytest.raises(ValueError, match=r"baseline\.schedule_on = 'measured'"):
        scenario_from_spec({**spec, "baseline": {**bl, "schedule_on": "measured"}}, "baseline")


def test_standstill_is_accepted_for_a_startup_config_only():
    ref = {"speeds_rad_s": [0.0, 388.0], "ramp_s": [0.3]}
    with pytest.raises(ConfigError, match=r"^reference\.speeds_rad_s\[0\]: must be > 0"):
        validate_scenario_spec({"reference": ref})
    spec = validate_scenario_spec({"kind": "startup", "reference": ref})
    assert spec["reference"]["speeds_rad_s"] == [0.0, 388.0]
    assert validate_scenario_spec({"reference": ref}, standstill=True) == spec
    for bad, where in (({"shape": "s_curve"}, r"^reference\.shape: \"s_curve\" cannot start from standstill"),
                       ({"hold_s": [0.5]}, r"^reference\.hold_s\[0\]: a hold at ω_0 = 0"),
                       ({"ramp_start_rad": [1.0]}, r"^reference\.ramp_start_rad\[0\]: the first ramp must start")):
        with pytest.raises(ConfigError, match=where):
            validate_scenario_spec({"reference": {**ref, **bad}}, standstill=True)


# --- the kinds that do not model a profile refuse it -----------------------------------

REFUSING = {"linear": "linear_paper", "delay-sweep": "delay_sweep", "pwm": "pwm", "encoder-errors": "encoder_errors",
            "compare": "paper_comparison", "cpu-load": "cpu_load", "timing": "timing"}


@pytest.mark.parametrize("kind", sorted(REFUSING))
def test_kinds_without_profiles_refuse_them(kind, tmp_path, capsys):
    assert set(REFUSING) == set(PROFILE_UNMODELLED_KINDS)
    config = tomllib.loads((EXPERIMENTS / f"{REFUSING[kind]}.toml").read_text())
    assert config["kind"] == kind
    cfg = tmp_path / "cfg.toml"
    cfg.write_text((EXPERIMENTS / f"{REFUSING[kind]}.toml").read_text())
    code = main(["run", str(cfg), "--out", str(tmp_path / "o"), "--set", "reference.speeds_rad_s=[200.0, 388.0]",
                 "--set", "reference.ramp_s=[0.1]"])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert f"reference.speeds_rad_s: kind {kind!r} does not model a speed profile" in err, err


def test_refuse_unmodelled_refuses_profiles_unless_the_kind_models_them():
    cfg = {"reference": {"speeds_rad_s": [200.0, 388.0], "hold_s": [0.0], "ramp_s": [0.1]}}
    with pytest.raises(ConfigError, match=r"^reference\.speeds_rad_s: kind 'x' does not model a speed profile"):
        refuse_unmodelled(cfg, "x")
    refuse_unmodelled(cfg, "x", profile=True)
    refuse_unmodelled({"reference": {"speed_rad_s": 388.0}}, "x")


# --- Monte Carlo, tune, worstcase ------------------------------------------------------

MC = {"kind": "montecarlo", "montecarlo": {"n_scenarios": 16, "chunk_size": 16, "worst_k": 0,
                                           "controllers": ["Hc2"], "progress": False},
      "reference": {"speeds_rad_s": [300.0, {"distribution": "uniform", "min": 360.0, "max": 420.0}],
                    "hold_s": [0.05], "ramp_s": [{"distribution": "uniform", "min": 0.03, "max": 0.08}]},
      "motor": {"inertia_kgm2": {"pct": 10.0}},
      "simulation": {"settle_s": 0.05, "print_s": 0.15}}


def _toml(config: dict) -> str:
    from edcjax.tuning import _toml_value

    lines = []
    for k, v in config.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {_toml_value(v)}")
    for table, body in config.items():
        if isinstance(body, dict):
            lines.append(f"[{table}]")
            for k, v in body.items():
                lines.append(f"{k} = {_inline(v)}")
    return "\n".join(lines) + "\n"


def _inline(v) -> str:
    from edcjax.tuning import _toml_value

    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_inline(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(_inline(x) for x in v) + "]"
    return _toml_value(v)


def _space_error(**changes) -> str:
    from edcjax.montecarlo.config import derive

    cfg = copy.deepcopy(MC)
    for table, body in changes.items():
        cfg[table] = {**cfg.get(table, {}), **body}
    with pytest.raises(ConfigError) as err:
        derive({k: v for k, v in cfg.items() if k != "kind"})
    return str(err.value)


def test_space_refusals_with_a_profile():
    assert _space_error(montecarlo={"controllers": ["Hc2", "baseline"]}).startswith(
        "montecarlo.controllers: 'baseline' with a speed profile")
    assert _space_error(montecarlo={"window_speed_rad_s": 400.0}).startswith(
        "montecarlo.window_speed_rad_s: not used with a speed profile")
    assert _space_error(reference={"hold_s": {"distribution": "uniform", "min": 0.0, "max": 0.1}}).startswith(
        "reference.hold_s: draw its entries (reference.hold_s[0] = {distribution = ...}")
    assert _space_error(reference={"ramp_s": [{"distribution": "uniform", "min": -0.1, "max": 0.3}]}) == (
        "reference.ramp_s[0]: the distribution reaches -0.1, must be > 0")
    # Ramps given by angles: the corner that brings them closest (Θ_1 at its top, a_2 at its
    # bottom) overlaps, although each end alone does not.
    msg = _space_error(reference={"speeds_rad_s": [300.0, 360.0, 400.0], "hold_s": None,
                                  "ramp_start_rad": [0.0, {"distribution": "uniform", "min": 20.0, "max": 100.0}],
                                  "ramp_s": None, "ramp_rad": [{"distribution": "uniform", "min": 10.0, "max": 30.0},
                                                               10.0]})
    assert msg.startswith("reference.ramp_start_rad[1]: ramp 2 starts at 20 rad, before ramp 1 ends at 30 rad"), msg


def test_space_draws_profile_entries():
    from edcjax import montecarlo as mc
    from edcjax.montecarlo.space import MAX_SPEED, SPEED

    space = mc.MonteCarloSpace({k: v for k, v in MC.items() if k != "kind"})
    assert {v.path for v in space.variables} == {"motor.inertia_kgm2", "reference.speeds_rad_s[1]",
                                                  "reference.ramp_s[0]"}
    for col in ("reference.speeds_rad_s[0]", "reference.speeds_rad_s[1]", "reference.hold_s[0]",
                "reference.ramp_s[0]", "reference.acceleration_gain_V_s2_per_rad", SPEED, MAX_SPEED):
        assert col in space.parameter_columns, col
    p = mc.sample_parameters(space, [0, 1, 2, 3])
    w1, T = np.asarray(p["reference.speeds_rad_s[1]"]), np.asarray(p["reference.ramp_s[0]"])
    assert np.all((w1 >= 360.0) & (w1 <= 420.0)) and np.all((T >= 0.03) & (T <= 0.08))
    np.testing.assert_array_equal(np.asarray(p[SPEED]), w1)  # the final speed
    sc = mc.scenarios(space, [0, 1, 2, 3])
    assert isinstance(sc.reference, SpeedProfile)
    np.testing.assert_array_equal(np.asarray(sc.reference.speeds_rad_s)[:, 1], w1)
    # Θ_1 = (ω_0 + ω_1)·T_1/2 of each scenario's draws; K_a the NOMINAL motor's R J / k.
    np.testing.assert_allclose(np.asarray(sc.reference.ramp_length_rad)[:, 0], 0.5 * (300.0 + w1) * T, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(sc.reference.acceleration_gain_V_s2_per_rad), 1.83e-4 / 0.028,
                               rtol=1e-12)
    spec = mc.scenario_spec(space, 2)
    assert "speed_rad_s" not in spec["reference"]
    assert spec["reference"]["speeds_rad_s"][1] == float(w1[2]) and spec["reference"]["ramp_s"][0] == float(T[2])


def test_montecarlo_job_with_a_profile_runs_and_its_worst_scenario_reruns(tmp_path):
    """A small sweep through `edcjax run`: the per-scenario table has the profile's columns,
    and the worst scenario, written back as a `simulate` config (spec_to_toml), re-runs to
    the same deviation (1e-12 relative: the same program on the same leaves; the sweep's
    batch and a single run may differ in the last bits)."""
    import pandas as pd

    from edcjax import montecarlo as mc
    from edcjax.tuning import spec_to_toml

    cfg = tmp_path / "mc.toml"
    cfg.write_text(_toml(MC))
    out = tmp_path / "o"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    table = pd.read_parquet(out / "tables" / "scenarios.parquet")
    for col in ("reference.speed_rad_s", "reference.speeds_rad_s[1]", "reference.ramp_s[0]", "reference.hold_s[0]"):
        assert col in table.columns, col
    assert (table["status"] == 0).all()
    np.testing.assert_array_equal(table["reference.speed_rad_s"], table["reference.speeds_rad_s[1]"])
    worst = table.loc[table["deviation_rad"].idxmax()]
    space = mc.MonteCarloSpace({k: v for k, v in MC.items() if k != "kind"})
    text = spec_to_toml(mc.scenario_spec(space, int(worst["id"])), title="worst")
    assert "speeds_rad_s = [300.0, " in text and "speed_rad_s =" not in text.replace("speeds_rad_s", "")
    rerun = tomllib.loads(text)
    spec = validate_scenario_spec(rerun)
    spec["simulation"] = validate_simulation(rerun, spec)
    res = simulate_spec(spec)
    assert float(res.summary.deviation_rad) == pytest.approx(float(worst["deviation_rad"]), rel=1e-12)


TUNE = {**{k: v for k, v in MC.items() if k != "kind"}, "kind": "tune",
        "montecarlo": {"n_scenarios": 8, "controllers": ["Hc2"], "progress": False},
        "simulation": {"settle_s": 0.02, "print_s": 0.08},
        "tuning": {"n_train": 2, "n_heldout": 2, "steps": 1, "variables": {"Hc2": ["controller.kd"]},
                   # one speed of the stability penalty: the loss compiles in a third of the time
                   "objective": {"stability_speeds_rad_s": [388.0]}}}


def test_tune_validates_with_a_profile_and_refuses_the_baseline_family():
    from edcjax.jobs import tune

    cfg = tune.validate(copy.deepcopy(TUNE))
    assert [v["path"] for v in cfg["tuning"]["variables"]["Hc2"]] == ["controller.kd"]
    bad = copy.deepcopy(TUNE)
    bad["tuning"]["variables"] = {"baseline": ["baseline.kp_V_per_rad"]}
    with pytest.raises(ConfigError, match=r"^tuning\.variables\.baseline: the time-driven baseline does not model"):
        tune.validate(bad)
    bad["tuning"].pop("variables")
    with pytest.raises(ConfigError, match=r"^tuning\.variables: the time-driven baseline does not model"):
        tune.validate(bad)


def _tune_loss():
    from edcjax import montecarlo as mc
    from edcjax import tuning as T
    from edcjax.builder import motor_from_table
    from edcjax.jobs import tune
    from edcjax.parameters import DecisionVariable

    cfg = tune.validate(copy.deepcopy(TUNE))
    space = mc.MonteCarloSpace(cfg["space"])
    variables = [DecisionVariable(**v) for v in cfg["tuning"]["variables"]["Hc2"]]
    obj = tune._objective(space, cfg["tuning"]["objective"], "Hc2")
    problem = T.Problem.on_space("Hc2", space, np.arange(2), [v.path for v in variables])
    assert isinstance(problem.build({"controller.kd": jax.numpy.asarray(12.0)}).reference, SpeedProfile)
    return T.make_loss(problem, variables, obj, nominal_motor=motor_from_table(space.nominal_spec["motor"]))


def test_tune_loss_over_kd_with_a_profile_evaluates():
    """The tune's loss (edcjax.tuning.make_loss on the space's scenarios, drawn profiles) at
    the paper's K_d: finite (the gradient: the slow test below)."""
    loss = _tune_loss()
    assert np.isfinite(float(jax.jit(lambda z: loss(z)[0])(loss.z_ref)))


@pytest.mark.slow
def test_tune_loss_over_kd_with_a_profile_has_a_gradient():
    loss = _tune_loss()
    value, grad = jax.jit(jax.value_and_grad(lambda z: loss(z)[0]))(loss.z_ref)
    g = np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(grad)])
    assert np.isfinite(float(value)) and np.all(np.isfinite(g)) and np.any(g != 0)


@pytest.mark.slow
def test_tune_job_over_kd_with_a_profile_runs(tmp_path):
    cfg = tmp_path / "tune.toml"
    text = _toml({k: v for k, v in TUNE.items() if k != "tuning"})
    text += ("[tuning]\nn_train = 2\nn_heldout = 2\nsteps = 1\n[tuning.variables]\nHc2 = [\"controller.kd\"]\n"
             "[tuning.objective]\nstability_speeds_rad_s = [388.0]\n")
    cfg.write_text(text)
    assert main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 0


def test_worstcase_refuses_searching_profile_entries():
    from edcjax.jobs import worstcase

    cfg = {**{k: v for k, v in MC.items() if k != "kind"}, "kind": "worstcase",
           "worstcase": {"n_mc": 8, "k": 1, "search": ["reference.ramp_s[0]"]}}
    with pytest.raises(ConfigError, match=r"^worstcase\.search: 'reference\.ramp_s\[0\]': a speed profile's entries"):
        worstcase.validate(cfg)
    cfg["worstcase"]["search"] = ["motor"]
    assert worstcase.validate(cfg)["worstcase"]["search"] == ["motor"]

"""The declarative schema of the scenario tables (edcjax.schema.scenario) and the validation
built on it (edcjax.config): dotted-key errors, did-you-mean, paper defaults, cross-field
checks, and the spec dicts of the existing experiments unchanged.

The "unchanged" reference is the validation before the schema (commit 3a83620,
hand-written validation code): its outputs for ``experiments/edc_388.toml`` and
``experiments/paper_comparison.toml`` are recorded below as explicit dicts, and where git
and that commit are at hand the old module itself is run on every experiment config too.
"""

from __future__ import annotations

import copy
import importlib.util
import math
import subprocess
import sys
import typing
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from physical_strategies import log_uniform

from edcjax.config import (ConfigError, check_top_level, load_toml, validate_baseline,
                           validate_baseline_experiment, validate_limits, validate_scenario_spec,
                           validate_simulation, validate_top_level)
from edcjax.schema import scenario as S

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"
OLD_COMMIT = "3a83620"

# --- the pre-schema outputs, recorded (validate_* of commit 3a83620) -------------------

_MOTOR = {"inertia_kgm2": 0.000183, "torque_constant_Nm_per_A": 0.028, "resistance_ohm": 1.0,
          "damping_Nms_per_rad": 3e-05}
_SCENARIO_388 = {
    "motor": _MOTOR,
    "encoder": {"ppr": 1},
    "reference": {"speed_rad_s": 388.0},
    "controller": {"type": "Hc2", "error_time_unit_s": 0.001, "schedule_speed_unit_rad_s": 1000.0,
                   "sign": -1.0, "kp": 1.0, "kd": 12.0, "delay_s": 0.0, "realisation": "direct"},
    "disturbance": {"load_Nm": 0.001,
                    "sine": [{"amplitude_Nm": 0.0005, "freq_rad_per_rad": 0.008, "phase_rad": 0.3}],
                    "sheets": [{"pages_per_min": 80.0, "torque_Nm": 0.002, "nip_length_rad": 150.0,
                                "entry_width_rad": 6.3, "exit_width_rad": 6.3, "first_sheet_rad": 20.0,
                                "edge_shape": "quintic"}]},
}
OLD_SPEC = {"edc_388.toml": _SCENARIO_388, "paper_comparison.toml": _SCENARIO_388}
OLD_SIMULATION = {"n_pulses": 433, "settle_pulses": 124, "substeps": 16, "min_speed_fraction": 0.1,
                  "max_speed_fraction": 3.0, "dtype": "float64"}
OLD_BASELINE = {"ppr": 12, "sample_period_s": 0.004, "substeps": 8, "timer_resolution_s": 0.0,
                "observer_position_gain": 0.27254828281768306,
                "observer_velocity_gain_per_s": 11.068241029871364,
                "kp_V_per_rad": 0.41266907668305625, "kd_V_s_per_rad": 0.04397471319780364}


@pytest.mark.parametrize("name", sorted(OLD_SPEC))
def test_spec_dicts_of_the_paper_configs_are_unchanged(name):
    """Exactly equal (same keys, same floats): the builder and the scipy references read them."""
    config = load_toml(EXP / name)
    spec = validate_scenario_spec(config)
    assert spec == OLD_SPEC[name]
    assert validate_simulation(config, spec) == OLD_SIMULATION
    if name == "paper_comparison.toml":
        assert validate_baseline(config, spec) == OLD_BASELINE


def _old_module(path: str, name: str, package: str):
    """``path`` of commit 3a83620 executed as the module ``package.name``, or None."""
    try:
        source = subprocess.run(["git", "show", f"{OLD_COMMIT}:{path}"], cwd=ROOT,
                                capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if source.returncode != 0:
        return None
    spec = importlib.util.spec_from_loader(f"{package}.{name}", loader=None)
    module = importlib.util.module_from_spec(spec)
    module.__package__ = package
    sys.modules[f"{package}.{name}"] = module
    exec(compile(source.stdout, f"{OLD_COMMIT}:{path}", "exec"), module.__dict__)
    return module


def _old_config_module():
    """edcjax/config.py of commit 3a83620, with the measured module of the same commit (the
    two read each other), in a package of their own whose other imports (observer_design,
    disturbances) resolve to today's modules; or None without git/the commit."""
    import types

    import edcjax.disturbances
    import edcjax.observer_design

    package = "edcjax._before_schema"
    pkg = types.ModuleType(package)
    pkg.__path__ = []
    sys.modules[package] = pkg
    sys.modules[f"{package}.observer_design"] = edcjax.observer_design
    sys.modules[f"{package}.disturbances"] = edcjax.disturbances
    config = _old_module("edcjax/config.py", "config", package)
    if config is None or _old_module("edcjax/measured.py", "measured", package) is None:
        return None
    return config


OLD = _old_config_module()
needs_old = pytest.mark.skipif(OLD is None, reason=f"git or commit {OLD_COMMIT} not available")
# The kinds whose scenario tables are plain numbers (the sweeps' may hold random variables,
# which the old validate_scenario_spec never saw: their tables were under [montecarlo]).
SCENARIO_CONFIGS = sorted(p.name for p in EXP.glob("*.toml")
                          if "reference" in load_toml(p)
                          and load_toml(p).get("kind") not in ("pwm", "montecarlo", "tune", "worstcase",
                                                               # 0.4's timing tables postdate the old checker
                                                               "timing",
                                                               # and 0.5's speed profiles (issue 21)
                                                               "startup", "speed-profile"))


@needs_old
def test_the_recorded_dicts_are_the_old_modules():
    for name, spec in OLD_SPEC.items():
        assert OLD.validate_scenario_spec(load_toml(EXP / name)) == spec
    config = load_toml(EXP / "paper_comparison.toml")
    assert OLD.validate_baseline(config, OLD.validate_scenario_spec(config)) == OLD_BASELINE


@needs_old
@pytest.mark.parametrize("name", SCENARIO_CONFIGS)
def test_every_experiment_spec_is_the_old_one(name):
    """Every experiment with scenario tables (pwm's inductance was refused by the old
    validate_scenario_spec: it is compared through validate_baseline_experiment below)."""
    config = load_toml(EXP / name)
    assert validate_scenario_spec(copy.deepcopy(config)) == OLD.validate_scenario_spec(copy.deepcopy(config))


@needs_old
@pytest.mark.parametrize("name, extra", [("pwm.toml", ("pwm",)),
                                         ("encoder_errors.toml", ("encoder_errors", "controller"))])
def test_baseline_experiments_are_the_old_ones(name, extra):
    config = load_toml(EXP / name)
    kind = config["kind"]
    assert (validate_baseline_experiment(copy.deepcopy(config), kind, extra)
            == OLD.validate_baseline_experiment(copy.deepcopy(config), kind, extra))


@needs_old
@settings(max_examples=60, deadline=None)
@given(speed=log_uniform(50.0, 2000.0), ppr=st.sampled_from([1, 2, 4, 12, 100]),
       kind=st.sampled_from(["Hc1", "Hc2"]), kp=st.floats(0.1, 10.0), kd=st.floats(0.0, 50.0),
       delay=st.floats(0.0, 0.99), load=st.floats(-2e-3, 2e-3), ppm=st.floats(10.0, 120.0),
       n=st.integers(1, 5000), settle=st.floats(0.0, 0.99))
def test_valid_configs_give_the_old_spec(speed, ppr, kind, kp, kd, delay, load, ppm, n, settle):
    """Over physically meaningful configs (speeds 50–2000 rad/s, 1–100 PPR, a delay up to
    0.99 of the pulse period, sheets whose pitch holds the nip), the new validation returns
    exactly the old dicts."""
    period = 2 * math.pi / (ppr * speed)
    pitch = speed * 60.0 / ppm
    config = {"motor": {"inertia_kgm2": 2e-4}, "encoder": {"ppr": ppr},
              "reference": {"speed_rad_s": speed},
              "controller": {"type": kind, "kp": kp, "kd": kd, "delay_s": delay * period},
              "disturbance": {"load_Nm": load,
                              "sine": [{"amplitude_Nm": 1e-4, "freq_cycles_per_rad": 1e-3}],
                              "sheets": [{"pages_per_min": ppm, "torque_Nm": 1e-3,
                                          "nip_length_rad": 0.5 * pitch, "entry_width_rad": 0.1 * pitch,
                                          "exit_width_rad": 0.1 * pitch}]},
              "simulation": {"n_pulses": n, "settle_pulses": int(settle * n)}}
    spec = validate_scenario_spec(copy.deepcopy(config))
    assert spec == OLD.validate_scenario_spec(copy.deepcopy(config))
    assert validate_simulation(config, spec) == OLD.validate_simulation(config, spec)


# --- every out-of-range value names its dotted key ------------------------------------

def _base_config() -> dict:
    config = load_toml(EXP / "paper_comparison.toml")
    config["simulation"] = {"n_pulses": 100}
    return config


def _number_type(annotation) -> type | None:
    """float or int for a (possibly optional) numeric field, else None."""
    args = typing.get_args(annotation) or (annotation,)
    found = [a for a in args if a in (float, int)]
    return found[0] if found else None


def _bounded_fields():
    """(table key, dotted prefix, field, op, bound, is_int) of every bounded numeric field."""
    where = {"motor": "motor", "encoder": "encoder", "reference": "reference",
             "controller": "controller", "baseline": "baseline", "disturbance": "disturbance",
             "disturbance.sine": "disturbance.sine[0]", "disturbance.sheets": "disturbance.sheets[0]",
             "simulation": "simulation", "limits": "limits", "controller.timing": "controller.timing",
             "baseline.timing": "baseline.timing", "processor": "processor",
             "processor.tasks": "processor.tasks[0]"}
    out = []
    for table, model in S.TABLES.items():
        for field, info in model.model_fields.items():
            kind = _number_type(info.annotation)
            if kind is None:
                continue
            is_int = kind is int
            for meta in info.metadata:
                for op in ("gt", "ge", "lt", "le"):
                    bound = getattr(meta, op, None)
                    if bound is not None:
                        out.append((table, where[table], field, op, float(bound), is_int))
    return out


BOUNDED = _bounded_fields()


def _violation(op: str, bound: float, is_int: bool):
    """Values just or far beyond a bound, never subnormal: 1e-9 to 1e6 relative beyond (or
    1e-12 to 1e6 absolute below a bound at 0)."""
    if is_int:
        if op in ("gt", "ge"):
            edge = int(bound) if op == "gt" else int(bound) - 1
            return st.integers(edge - 10**6, edge)
        edge = int(bound) if op == "lt" else int(bound) + 1
        return st.integers(edge, edge + 10**6)
    step = log_uniform(1e-9, 1e6)
    if op in ("gt", "ge"):
        if bound == 0.0:
            below = log_uniform(1e-12, 1e6).map(lambda d: -d)
            return st.one_of(st.just(0.0), below) if op == "gt" else below
        return step.map(lambda d: bound - d * abs(bound)) if op == "ge" else st.one_of(
            st.just(bound), step.map(lambda d: bound - d * abs(bound)))
    above = step.map(lambda d: bound + d * max(abs(bound), 1.0))
    return st.one_of(st.just(bound), above) if op == "lt" else above


def _set(config: dict, table: str, field: str, value) -> None:
    if table == "disturbance.sine":
        config["disturbance"]["sine"][0][field] = value
    elif table == "disturbance.sheets":
        config["disturbance"]["sheets"][0][field] = value
    elif table == "disturbance" and field.startswith("measured_"):
        config["disturbance"] = {"measured_csv": "x.csv", field: value}
    elif table in ("controller.timing", "baseline.timing"):
        config.setdefault(table.split(".")[0], {}).setdefault("timing", {})[field] = value
    elif table == "processor.tasks":
        task = {"period_s": 1e-3, "execution_time_s": 1e-5, "priority": 0}
        config.setdefault("processor", {})["tasks"] = [{**task, field: value}]
    else:
        config.setdefault(table, {})[field] = value


def _validate_all(config: dict) -> None:
    validate_limits(config)
    spec = validate_scenario_spec(config)
    validate_baseline(config, spec)
    validate_simulation(config, spec)


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_out_of_range_values_name_the_dotted_key(data):
    table, prefix, field, op, bound, is_int = data.draw(st.sampled_from(BOUNDED))
    value = data.draw(_violation(op, bound, is_int))
    config = _base_config()
    _set(config, table, field, value)
    with pytest.raises(ConfigError) as err:
        _validate_all(config)
    sign = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}[op]
    msg = str(err.value)
    assert msg.startswith(f"{prefix}.{field}: must be {sign} "), (table, field, value, msg)
    assert "\n" not in msg and err.value.key == f"{prefix}.{field}"


@pytest.mark.parametrize("table, prefix, field", sorted({(t, p, f) for t, p, f, *_ in BOUNDED}))
@pytest.mark.parametrize("value, what", [(True, "must be a"), ("1.0", "must be a"), (math.inf, "must be")])
def test_wrong_types_name_the_dotted_key(table, prefix, field, value, what):
    config = _base_config()
    _set(config, table, field, value)
    with pytest.raises(ConfigError) as err:
        _validate_all(config)
    assert str(err.value).startswith(f"{prefix}.{field}: {what}"), str(err.value)


@pytest.mark.parametrize("where, typo, suggestion", [
    ("motor", "inertia", "motor.inertia_kgm2"),
    ("encoder", "pprs", "encoder.ppr"),
    ("controller", "delay_fractions", "controller.delay_fraction"),
    ("controller", "voltage_limit", "controller.voltage_limit_V"),
    ("baseline", "sample_period", "baseline.sample_period_s"),
    ("disturbance", "load", "disturbance.load_Nm"),
    ("disturbance.sheets", "torque", "disturbance.sheets[0].torque_Nm"),
    ("disturbance.sine", "phase", "disturbance.sine[0].phase_rad"),
    ("simulation", "print", "simulation.print_s"),
    ("limits", "max_step", "limits.max_steps"),
])
def test_unknown_keys_suggest_the_closest(where, typo, suggestion):
    config = _base_config()
    _set(config, where, typo, 1.0)
    with pytest.raises(ConfigError) as err:
        _validate_all(config)
    dotted = suggestion.rsplit(".", 1)[0] + "." + typo
    assert str(err.value) == f"{dotted}: unknown key (did you mean {suggestion}?)"


def test_top_level_checks():
    config = {"kind": "simulate", "title": "t", "seed": 3, "motor": {}, "reference": {}}
    assert validate_top_level(config, "simulate") == {"kind": "simulate", "title": "t", "seed": 3}
    assert validate_top_level({"kind": "compare"}, "compare")["title"] == ""
    cases = [
        ({"kind": "simulate", "motr": {}}, "simulate", (), "motr: unknown key (did you mean motor?)"),
        ({"kind": "simulate", "baseline": {}}, "simulate", (), "baseline: unknown key"),
        ({"title": "x"}, "simulate", (), "kind: is required"),
        ({"kind": "linear"}, "simulate", (), "kind: must be one of ['simulate'], got 'linear'"),
        ({"kind": "simulate", "title": ["a"]}, "simulate", (), "title: must be a string"),
        ({"kind": "simulate", "seed": -1}, "simulate", (), "seed: must be >= 0"),
        ({"kind": "simulate", "seed": 2**32}, "simulate", (), "seed: must be <= 4294967295"),
        ({"kind": "simulate", "seed": 1.5}, "simulate", (), "seed: must be an integer"),
        ({"kind": "tune", "tunning": {}}, "tune", ("tuning",), "tunning: unknown key (did you mean tuning?)"),
    ]
    for config, kind, extra, text in cases:
        with pytest.raises(ConfigError) as err:
            validate_top_level(config, kind, extra)
        assert str(err.value).startswith(text), (config, str(err.value))
    with pytest.raises(ConfigError, match=r"^seed: unknown key"):
        validate_top_level({"kind": "compare", "seed": 1}, "compare", seed=False)
    assert validate_top_level({"kind": "compare", "baseline": {}}, "compare", ("baseline",))["seed"] is None
    # the older form: the caller lists every key; seed only where listed
    assert check_top_level({"kind": "simulate", "title": "x"}, ("kind", "title")) == "x"
    with pytest.raises(ConfigError, match=r"^seed: unknown key"):
        check_top_level({"kind": "simulate", "seed": 1}, ("kind", "title"))


# --- defaults are the paper's ----------------------------------------------------------

def test_defaults_are_the_paper_values():
    """Motor of eq. (1) (data sheet), H_c2 with K_p = 1, K_d = 12 (section 3), the 1 PPR
    encoder, the baseline at 12 PPR and 250 Hz (section 4); its gains designed by pole
    placement are those paper_comparison.toml writes out (to the last digit)."""
    spec = validate_scenario_spec({"reference": {"speed_rad_s": 388.0}})
    assert spec["motor"] == _MOTOR
    assert spec["encoder"] == {"ppr": 1}
    assert spec["controller"] == {"type": "Hc2", "error_time_unit_s": 1e-3, "schedule_speed_unit_rad_s": 1000.0,
                                  "sign": -1.0, "kp": 1.0, "kd": 12.0, "delay_s": 0.0, "realisation": "direct"}
    assert spec["disturbance"] == {"load_Nm": 0.0, "sine": [], "sheets": []}
    assert validate_baseline({}, spec) == OLD_BASELINE
    assert validate_limits({}) == {"max_steps": 2e10, "max_trace_GiB": 2.0}
    sheet = S.Sheet(pages_per_min=80.0, torque_Nm=1e-3, nip_length_rad=150.0)
    assert sheet.entry_width_rad == sheet.exit_width_rad == 2 * math.pi
    assert sheet.edge_shape == "quintic" and sheet.first_sheet_rad == 0.0


def test_every_field_declares_unit_and_description():
    for name, model in S.TABLES.items():
        for field, info in model.model_fields.items():
            assert info.description and "\n" not in info.description, f"{name}.{field}"
            if _number_type(info.annotation) is not None:
                assert (info.json_schema_extra or {}).get("unit"), f"{name}.{field} has no unit"


# --- checks between keys ---------------------------------------------------------------

def _spec_error(config: dict) -> str:
    with pytest.raises(ConfigError) as err:
        validate_scenario_spec(config)
    assert "\n" not in str(err.value)
    return str(err.value)


def test_delay_checks_and_the_delay_fraction():
    base = {"reference": {"speed_rad_s": 400.0}, "encoder": {"ppr": 2}}
    period = 2 * math.pi / (2 * 400.0)
    assert _spec_error({**base, "controller": {"delay_s": period}}).startswith(
        "controller.delay_s: must be shorter than the pulse period 2π/(ppr·speed) = 0.00785398 s")
    assert _spec_error({**base, "controller": {"delay_s": 1e-4, "delay_fraction": 0.1}}) == (
        "controller.delay_fraction: give either delay_s or delay_fraction, not both")
    assert _spec_error({**base, "controller": {"delay_fraction": 1.0}}).startswith(
        "controller.delay_fraction: must be < 1")
    ctrl = validate_scenario_spec({**base, "controller": {"delay_fraction": 0.25, "voltage_limit_V": 12}})["controller"]
    assert ctrl["delay_fraction"] == 0.25 and ctrl["delay_s"] == pytest.approx(0.25 * period, rel=1e-15)
    assert ctrl["voltage_limit_V"] == 12.0 and isinstance(ctrl["voltage_limit_V"], float)
    assert validate_scenario_spec({**base, "controller": {"delay_s": 0.999 * period}})["controller"]["delay_s"] \
        == 0.999 * period


def test_encoder_timer_and_inductance():
    base = {"reference": {"speed_rad_s": 400.0}}
    period = 2 * math.pi / 400.0
    spec = validate_scenario_spec({**base, "encoder": {"timer_resolution_s": 1e-5},
                                   "motor": {"inductance_H": 1e-3}})
    assert spec["encoder"] == {"ppr": 1, "timer_resolution_s": 1e-5}
    assert spec["motor"]["inductance_H"] == 1e-3
    assert _spec_error({**base, "encoder": {"timer_resolution_s": period}}).startswith(
        "encoder.timer_resolution_s: must be shorter than the pulse period")
    assert _spec_error({**base, "motor": {"inductance_H": 0.0}}).startswith("motor.inductance_H: must be > 0")


def test_controller_forms():
    base = {"reference": {"speed_rad_s": 400.0}}
    assert _spec_error({**base, "controller": {"type": "tf", "num": [1.0]}}) == "controller.den: is required"
    assert _spec_error({**base, "controller": {"type": "tf", "num": [1.0, 0.0], "den": [1.0]}}) \
        .startswith("controller.num: improper (non-causal) controller: deg num = 1 > deg den = 0")
    assert _spec_error({**base, "controller": {"type": "tf", "num": [1.0], "den": [0.0]}}) == (
        "controller.den: must have a non-zero coefficient")
    assert _spec_error({**base, "controller": {"type": "tf", "num": [1.0], "den": [1.0], "kd": 3.0}}) == (
        'controller.kd: is not used by type = "tf" (give num and den)')
    assert _spec_error({**base, "controller": {"num": [1.0]}}) == (
        "controller.num: is used by type = \"tf\" only, not 'Hc2'")
    assert _spec_error({**base, "controller": {"sign": 0.5}}) == "controller.sign: must be -1 or +1, got 0.5"
    assert _spec_error({**base, "controller": {"type": "tf", "num": [], "den": [1.0]}}).startswith(
        "controller.num: must")
    tf = validate_scenario_spec({**base, "controller": {"type": "tf", "num": [0, 0, 2], "den": [0, 1, -0.5]}})
    assert tf["controller"]["num"] == [2.0] and tf["controller"]["den"] == [1.0, -0.5]
    assert "kp" not in tf["controller"]


def test_sheet_geometry_and_sines():
    base = {"reference": {"speed_rad_s": 388.0}}
    sheet = {"pages_per_min": 80.0, "torque_Nm": 1e-3, "nip_length_rad": 150.0}
    assert _spec_error({**base, "disturbance": {"sheets": [sheet, {**sheet, "nip_length_rad": 285.0}]}}).startswith(
        "disturbance.sheets[1].nip_length_rad: nip_length_rad + (entry_width_rad + exit_width_rad)/2 = 291.3 "
        "is not below the sheet pitch 291 rad")
    assert _spec_error({**base, "disturbance": {"sheets": [{**sheet, "nip_length_rad": 5.0}]}}).startswith(
        "disturbance.sheets[0].entry_width_rad: (entry_width_rad + exit_width_rad)/2 = 6.283 exceeds")
    assert _spec_error({**base, "disturbance": {"sine": [{"amplitude_Nm": 1e-3}]}}) == (
        "disturbance.sine[0].freq_rad_per_rad: give exactly one of freq_rad_per_rad or freq_cycles_per_rad")
    assert _spec_error({**base, "disturbance": {"sine": [{"amplitude_Nm": 1e-3, "freq_rad_per_rad": 1.0,
                                                          "freq_cycles_per_rad": 1.0}]}}).startswith(
        "disturbance.sine[0].freq_rad_per_rad: give exactly one")
    assert _spec_error({**base, "disturbance": {"sheets": [{**sheet, "edge_shape": "square"}]}}).startswith(
        "disturbance.sheets[0].edge_shape: must be one of")
    assert _spec_error({**base, "disturbance": {"sheets": 3}}).startswith("disturbance.sheets: must be a list")
    assert _spec_error({**base, "disturbance": {"measured_n_sines": 3}}) == (
        "disturbance.measured_n_sines: needs disturbance.measured_csv (the CSV it describes)")
    one = validate_scenario_spec({**base, "disturbance": {"sine": {"amplitude_Nm": 1e-3, "freq_rad_per_rad": 2.0}}})
    assert one["disturbance"]["sine"] == [{"amplitude_Nm": 1e-3, "freq_rad_per_rad": 2.0, "phase_rad": 0.0}]


def test_measured_disturbance_goes_through_the_measured_module():
    config = load_toml(EXP / "measured_disturbance.toml")
    dist = validate_scenario_spec(config)["disturbance"]
    assert dist["measured"]["n_sines"] == len(dist["sine"]) >= 1
    with pytest.raises(ConfigError, match=r"^disturbance.load_Nm: cannot be given with measured_csv"):
        validate_scenario_spec({**config, "disturbance": {**config["disturbance"], "load_Nm": 1e-3}})


def test_baseline_checks():
    spec = validate_scenario_spec({"reference": {"speed_rad_s": 388.0}})

    def error(table):
        with pytest.raises(ConfigError) as err:
            validate_baseline({"baseline": table}, spec)
        return str(err.value)

    assert error({"sample_period_s": 1e-6}) == "baseline.sample_period_s: must be >= 1e-05, got 1e-06"
    assert error({"timer_resolution_s": 0.004}) == "baseline.timer_resolution_s: must be < 0.004, got 0.004"
    assert error({"delay_s": 0.004}).startswith("baseline.delay_s: must be shorter than the sample period")
    assert error({"delay_s": 1e-3, "delay_fraction": 0.1}).startswith("baseline.delay_fraction: give either")
    assert error({"observer_velocity_gain_per_s": 5000.0}).startswith(
        "baseline.observer_velocity_gain_per_s: observer unstable at sample_period_s = 0.004")
    assert error({"kd_V_s_per_rad": 10.0}).startswith("baseline.kd_V_s_per_rad: the PD does not stabilise")
    bl = validate_baseline({"baseline": {"delay_fraction": 0.5, "voltage_limit_V": 24.0, "pwm_substeps": 4,
                                         "realisation": "state_space"}}, spec)
    assert bl["delay_s"] == 0.002 and bl["delay_fraction"] == 0.5 and bl["voltage_limit_V"] == 24.0
    assert bl["pwm_substeps"] == 4 and bl["realisation"] == "state_space"


def test_simulation_forms():
    spec = validate_scenario_spec({"reference": {"speed_rad_s": 388.0}})

    def error(table):
        with pytest.raises(ConfigError) as err:
            validate_simulation({"simulation": table}, spec)
        return str(err.value)

    assert error({}) == "simulation.n_pulses: is required"
    assert error({"settle_s": 1.0}) == "simulation.print_s: is required"
    assert error({"print_s": 1.0, "n_pulses": 10}) == (
        "simulation.print_s: give either print_s/settle_s or n_pulses/settle_pulses, not both")
    assert error({"n_pulses": 10, "settle_pulses": 10}) == "simulation.settle_pulses: must be < n_pulses = 10, got 10"
    assert error({"n_pulses": 10, "window_speed_rad_s": 300.0}).startswith("simulation.window_speed_rad_s: unknown key")
    assert error({"print_s": 1e9}).startswith("simulation.print_s: makes the run too large")
    out = validate_simulation({"simulation": {"print_s": 1.0, "initial_speed_rad_s": 300}}, spec)
    assert out["n_pulses"] == math.ceil(388.0 / (2 * math.pi)) and out["settle_pulses"] == 0
    assert out["initial_speed_rad_s"] == 300.0


def test_baseline_experiment_refuses_the_pulse_window():
    config = load_toml(EXP / "encoder_errors.toml")
    config["simulation"] = {"print_s": 1.0, "n_pulses": 3}
    with pytest.raises(ConfigError, match=r"^simulation.print_s: give either"):
        validate_baseline_experiment(config, "encoder-errors", ("encoder_errors",))
    config["simulation"] = {"print_s": 1.0, "substeps": 3}
    with pytest.raises(ConfigError, match=r"^simulation.substeps: unknown key"):
        validate_baseline_experiment(config, "encoder-errors", ("encoder_errors",))


def test_validation_imports_no_jax():
    """The CLI validates before importing JAX: the schema and config modules must not."""
    code = ("import sys; import edcjax.config, edcjax.schema.scenario, edcjax.schema.reference;"
            "edcjax.schema.reference.render();"
            "c = edcjax.config.load_toml('experiments/paper_comparison.toml');"
            "s = edcjax.config.validate_scenario_spec(c); edcjax.config.validate_baseline(c, s);"
            "print(any(m == 'jax' or m.startswith('jax.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_leaf_declarations_for_the_sweeps():
    """What a random variable on a leaf needs: its unit, default (the nominal of a tolerance)
    and bounds (its support must stay inside), through entries of arrays too."""
    inertia = S.leaf("motor.inertia_kgm2")
    assert (inertia.unit, inertia.default, inertia.bounds, inertia.integer) == ("kg·m²", 1.83e-4, {"gt": 0}, False)
    assert inertia.violation(-1e-5) == "must be > 0" and inertia.violation(1e-4) is None
    frac = S.leaf("controller.delay_fraction")
    assert frac.default is None and frac.violation(1.0) == "must be < 1" and frac.violation(0.6) is None
    assert S.leaf("disturbance.sheets[3].first_sheet_rad").violation(-1.0) == "must be >= 0"
    assert S.leaf("reference.speed_rad_s").default is ...
    assert S.leaf("encoder.ppr").integer and S.leaf("baseline.timer_resolution_s").default == 0.0
    for bad in ("motor.inertia", "controller.type", "nothing.x", "disturbance.sheets"):
        with pytest.raises(ConfigError, match=f"^{bad.replace('.', '[.]')}: is not a numeric key"):
            S.leaf(bad)

"""Tests of edcjax.cpuload: rates, a hand-computed load, monotonicity, validation."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from edcjax.cpuload import (
    EventCost,
    EventDrivenSpec,
    ProcessorModel,
    TimeDrivenBaselineSpec,
    assumptions,
    baseline_controller_op_counts,
    baseline_load,
    cpu_load,
    edc_load,
    factor_five_conditions,
    factor_sensitivity,
    load_table,
    observer_op_counts,
    pulse_rate_Hz,
    value_for_ratio,
)
from edcjax.realisation import OpCounts

COLUMNS = [
    "speed_rad_s",
    "edc_rate_Hz",
    "edc_load_pct",
    "baseline_update_rate_Hz",
    "baseline_interrupt_rate_Hz",
    "baseline_load_pct",
    "ratio",
]


def test_rates_at_388():
    # 388 / (2π) = 61.7521 pulses/s at 1 PPR; 12 PPR → 741.03 /s
    assert pulse_rate_Hz(388.0) == pytest.approx(61.75, abs=0.005)
    assert pulse_rate_Hz(388.0, 12) == pytest.approx(741.0, abs=0.05)
    t = load_table([388.0])
    assert list(t.columns) == COLUMNS
    row = t.iloc[0]
    assert row.edc_rate_Hz == pytest.approx(388.0 / (2 * math.pi), rel=1e-15)
    assert row.baseline_update_rate_Hz == pytest.approx(250.0)
    assert row.baseline_interrupt_rate_Hz == pytest.approx(12 * 388.0 / (2 * math.pi), rel=1e-15)
    # the update rates alone: 250 / 61.75 = 4.05, not 5
    assert row.baseline_update_rate_Hz / row.edc_rate_Hz == pytest.approx(4.048, abs=1e-3)


def test_op_counts_of_the_designs():
    assert observer_op_counts() == OpCounts(
        mul_before=4, add_before=6, div_before=1, mul_after=4, add_after=3
    )
    o = observer_op_counts("estimate")
    assert (o.mul_total, o.add_total, o.div_total) == (8, 8, 0)
    c = baseline_controller_op_counts()
    assert (c.mul_total, c.add_total) == (2, 5)
    e = EventDrivenSpec().pulse_cost().ops
    assert (e.mul_total, e.add_total, e.div_total, e.moves_total) == (2, 4, 0, 1)


def test_hand_computed_case():
    p = ProcessorModel(
        clock_Hz=1e6,
        cycles_per_add=1,
        cycles_per_mul=2,
        cycles_per_div=10,
        cycles_per_move=1,
        cycles_per_interrupt=10,
        cycles_per_timestamp_read=1,
        cycles_per_output_write=1,
        cycles_per_update_overhead=0,
    )
    w = 2 * math.pi * 100.0  # 100 rev/s
    # Event-driven, 100 pulses/s. Per pulse: adds 1 (PD) + 2 (error) + 1 (ff) = 4 → 4;
    # mults 2 → 4; moves 1 → 1; interrupt 10; time stamp 1; output 1  → 21 cycles.
    # 100 · 21 = 2100 cycles/s / 1e6 = 0.21 %.
    assert EventDrivenSpec().pulse_cost().cycles(p) == 21
    assert edc_load(w, processor=p) == pytest.approx(0.0021, rel=1e-12)
    # Baseline, 250 samples/s. Per sample: observer 8 mul (16) + 9 add (9) + 1 div (10) = 35;
    # PD 2 mul (4) + 5 add (5) = 9; interrupt 10; time stamp 1; output 1 → 56 cycles;
    # 250 · 56 = 14000. Pulses 12 · 100 = 1200/s, each interrupt 10 + stamp 1 + add 1 +
    # move 1 = 13 → 15600. Total 29600 cycles/s → 2.96 %.
    assert TimeDrivenBaselineSpec().sample_cost().cycles(p) == 56
    assert TimeDrivenBaselineSpec().pulse_cost().cycles(p) == 13
    assert baseline_load(w, processor=p) == pytest.approx(0.0296, rel=1e-12)
    row = load_table(w, processor=p).iloc[0]
    assert row.edc_load_pct == pytest.approx(0.21, rel=1e-12)
    assert row.baseline_load_pct == pytest.approx(2.96, rel=1e-12)
    assert row.ratio == pytest.approx(2.96 / 0.21, rel=1e-12)  # 14.095238…


def test_ratio_decomposition():
    """ratio = (f_s/f_e)·C_s/C_e + (PPR_b/PPR_e)·C_p/C_e."""
    p, e, b = ProcessorModel(), EventDrivenSpec(), TimeDrivenBaselineSpec()
    ce, cs, cp = e.pulse_cost().cycles(p), b.sample_cost().cycles(p), b.pulse_cost().cycles(p)
    fe = 388.0 / (2 * math.pi)
    expected = (250.0 / fe) * cs / ce + 12.0 * cp / ce
    assert load_table([388.0]).ratio.iloc[0] == pytest.approx(expected, rel=1e-12)


def test_ratio_monotonic_in_interrupt_cost():
    costs = np.linspace(0.0, 2000.0, 41)
    df = factor_sensitivity(388.0, {"processor.cycles_per_interrupt": list(costs)})
    r = df.ratio.to_numpy()
    assert np.all(np.diff(r) > 0)  # defaults: ratio < 16.05, so it rises with interrupt cost
    # As interrupts dominate every event, ratio → (250 + 741.03) / 61.75 = 16.05.
    limit = (250.0 + 12 * 388.0 / (2 * math.pi)) / (388.0 / (2 * math.pi))
    assert r[-1] < limit
    huge = factor_sensitivity(388.0, {"processor.cycles_per_interrupt": [1e9]}).ratio.iloc[0]
    assert huge == pytest.approx(limit, rel=1e-5)
    # with software float the arithmetic dominates, the ratio is above the limit and falls
    rf = factor_sensitivity(
        388.0,
        {"processor.cycles_per_interrupt": list(costs)},
        processor=ProcessorModel.software_float(),
    ).ratio.to_numpy()
    assert np.all(np.diff(rf) < 0) and rf[-1] > limit


def test_ratio_tends_to_update_rate_ratio_with_common_overhead():
    b = TimeDrivenBaselineSpec(hardware_capture=True)
    r = factor_sensitivity(
        388.0, {"processor.cycles_per_update_overhead": [1e9]}, baseline=b
    ).ratio.iloc[0]
    assert r == pytest.approx(250.0 / (388.0 / (2 * math.pi)), rel=1e-5)


def test_value_for_ratio_reproduces_five():
    v = value_for_ratio("processor.cycles_per_update_overhead", 5.0)
    assert 0 < v < 1e5
    t = load_table([388.0], processor=ProcessorModel(cycles_per_update_overhead=v))
    assert t.ratio.iloc[0] == pytest.approx(5.0, rel=1e-9)
    # unreachable target → NaN (ratio never falls below 4.05 + 12·C_p/C_e-ish with pulses)
    assert math.isnan(value_for_ratio("processor.cycles_per_div", 5.0))


def test_factor_five_conditions_table():
    df = factor_five_conditions()
    assert {"scenario", "ratio_at_defaults", "factor", "value_for_ratio", "target_ratio"} <= set(
        df.columns
    )
    defaults = df[df.scenario == "defaults"]
    assert defaults.ratio_at_defaults.iloc[0] == pytest.approx(load_table([388.0]).ratio.iloc[0])


def test_sensitivity_table_and_defaults():
    df = factor_sensitivity()
    assert list(df.columns) == [
        "factor",
        "value",
        "ratio",
        "edc_load_pct",
        "baseline_load_pct",
        "is_default",
    ]
    base = load_table([388.0]).ratio.iloc[0]
    for factor, grp in df.groupby("factor"):
        d = grp[grp.is_default]
        assert len(d) == 1, factor
        assert d.ratio.iloc[0] == pytest.approx(base, rel=1e-12), factor
    # baseline-only costs raise the ratio
    for factor in ("processor.cycles_per_div", "baseline.observer_cost_scale"):
        r = df[df.factor == factor].ratio.to_numpy()
        assert np.all(np.diff(r) > 0), factor


def test_options_move_the_loads():
    t0 = load_table([388.0]).iloc[0]
    t1 = load_table([388.0], edc=EventDrivenSpec(schedule_online=True)).iloc[0]
    assert t1.edc_load_pct > t0.edc_load_pct and t1.baseline_load_pct == t0.baseline_load_pct
    t2 = load_table([388.0], baseline=TimeDrivenBaselineSpec(hardware_capture=True)).iloc[0]
    assert t2.baseline_interrupt_rate_Hz == 0.0 and t2.baseline_load_pct < t0.baseline_load_pct


def test_speed_sweep_and_zero_speed():
    t = load_table([0.0, 200.0, 388.0, 500.0])
    assert isinstance(t, pd.DataFrame) and len(t) == 4
    assert t.ratio.iloc[0] == math.inf
    assert np.all(np.diff(t.ratio.iloc[1:]) < 0)  # faster → more EDC updates → lower ratio
    np.testing.assert_allclose(t.edc_rate_Hz, t.speed_rad_s / (2 * math.pi))


def test_assumptions_text():
    lines = assumptions()
    assert all(isinstance(s, str) and "\n" not in s for s in lines)
    text = " ".join(lines)
    assert "ASSUMED" in text and "4.05" in text and "factor 5" in text


@pytest.mark.parametrize(
    "make,field",
    [
        (lambda: ProcessorModel(clock_Hz=-20e6), "clock_Hz"),
        (lambda: ProcessorModel(clock_Hz=0.0), "clock_Hz"),
        (lambda: ProcessorModel(cycles_per_mul=-1), "cycles_per_mul"),
        (lambda: ProcessorModel(cycles_per_interrupt=float("nan")), "cycles_per_interrupt"),
        (lambda: ProcessorModel(arithmetic="bcd"), "arithmetic"),
        (lambda: TimeDrivenBaselineSpec(Ts_s=-4e-3), "Ts_s"),
        (lambda: TimeDrivenBaselineSpec(ppr=0), "ppr"),
        (lambda: EventDrivenSpec(ppr=-1), "ppr"),
        (lambda: EventCost(interrupts=-1), "interrupts"),
        (lambda: cpu_load([("edc_pulse", -61.75, EventCost(interrupts=1))]), "rate"),
        (lambda: load_table([-388.0]), "speed_rad_s"),
        (lambda: pulse_rate_Hz(388.0, ppr=0), "ppr"),
        (lambda: factor_sensitivity(388.0, {"nowhere.x": [1]}), "factor"),
    ],
)
def test_bad_input_raises_one_line(make, field):
    with pytest.raises(ValueError, match=field) as info:
        make()
    assert "\n" not in str(info.value)

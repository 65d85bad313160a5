"""CPU-load model: Σ over event types of event rate × cost per event / clock (docs/modelling.md §5).

    load = Σ_e  rate_e [1/s] · cycles_e [cycles] / clock_Hz [cycles/s]

Two controllers are compared at a motor speed ω [rad/s]:

- **Event-driven** (paper §3, eqs. 4, 8, 9), 1 PPR: one pulse interrupt per encoder
  pulse, rate PPR·ω/(2π) (61.75 /s at 388 rad/s). Each pulse costs the interrupt, one
  time-stamp read, the error e_t = t_r − t_m, one control update (operation counts from
  :mod:`edcjax.realisation`, default the direct form of H_c1/H_c2: 2 mult, 1 add), the
  feed-forward addition, the output write and, optionally, H_c2's gain scheduling
  computed online.
- **Time-driven observer-based baseline** (paper §4), 12 PPR, T_s = 4 ms: a 250 Hz
  sample interrupt running an observer plus a PD on the estimate, and a time-stamping
  interrupt for each of 12·ω/(2π) encoder pulses (741 /s at 388 rad/s). The paper does
  not describe the observer; :func:`observer_op_counts` counts a documented 2-state
  Luenberger observer that uses the pulse time stamps.

**The paper's "factor 5".** Update rates alone give 250/61.75 = 4.05 (4.03 with the
paper's "approximately 62 Hz"), not 5. Writing C_e, C_s and C_p for the cycles of one
event-driven update, one baseline sample and one baseline pulse interrupt::

    ratio = (f_s / f_e) · (C_s / C_e) + (PPR_b / PPR_e) · (C_p / C_e)
          = 4.05 · C_s/C_e + 12 · C_p/C_e                 (at 388 rad/s)

Every cost only the baseline pays (observer arithmetic, pulse interrupts) pushes the
ratio above 4.05; costs common to every control update pull it back towards 4.05.
A factor of 5 needs 4.05·C_s/C_e + 12·C_p/C_e = 5. Because an event-driven update is
itself a pulse interrupt with a time-stamp read, C_p is a sizeable fraction of C_e (half
of it with the defaults), so the pulse interrupts alone already give more than 5. The
factor 5 therefore appears only (a) if the 12 PPR pulses are counted and time-stamped
by a hardware capture unit without a CPU interrupt (C_p ≈ 0), **and** (b) if the
baseline sample costs only ≈ 1.23× an event-driven update, i.e. both are dominated by
a common per-update cost (set-point generation, supervision, software-float I/O
scaling...) that dwarfs the observer. Or, without hardware capture, if that common cost
is ≈ 1000 cycles per update (with the default processor). With the default processor,
hardware capture together with H_c2's gains computed online from the measured pulse
interval (one division per pulse) gives 4.99 — an agreement that rests entirely on the
assumed cycle costs. :func:`factor_five_conditions` computes such values;
:func:`factor_sensitivity` tabulates the ratio against each assumption. With all
defaults the model gives a ratio of ≈ 14.5 at 388 rad/s, not 5.
All processor numbers below are ASSUMPTIONS for a low-cost 16-bit microcontroller, not
measurements; the paper gives none.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:  # pandas is imported where a table is built (validation needs none)
    import pandas as pd

from .realisation import (ControllerTF, DirectForm, OpCounts, StateSpaceForm, hc1_tf, hc2_tf,
                          hc2_schedule_op_counts, lecture_pid_state_space, lecture_pid_tf,
                          lincomb_op_counts)

__all__ = [
    "EventCost",
    "EventDrivenSpec",
    "ProcessorModel",
    "TimeDrivenBaselineSpec",
    "assumptions",
    "baseline_controller_op_counts",
    "baseline_load",
    "baseline_spec",
    "cpu_load",
    "edc_load",
    "edc_spec",
    "event_cost_table",
    "factor_five_conditions",
    "factor_sensitivity",
    "load_table",
    "observer_op_counts",
    "operation_counts_table",
    "processor_model",
    "pulse_rate_Hz",
    "value_for_ratio",
]


def _check_nonneg(owner: str, name: str, value, positive: bool = False) -> None:
    v = float(value)
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        kind = "positive" if positive else "non-negative"
        raise ValueError(f"{owner}.{name} must be finite and {kind}, got {value!r}")


# --------------------------------------------------------------------------- processor


@dataclass(frozen=True)
class ProcessorModel:
    """Cycle costs of a low-cost embedded CPU. Every default is an ASSUMPTION.

    The defaults describe a 16-bit microcontroller at 20 MHz (the class of part the paper
    calls "low-cost processors ... shared with many other tasks") running the controller
    in fixed point (Q15/Q31 arithmetic with a hardware 16×16→32 multiplier):

    - ``clock_Hz = 20e6``: CPU clock [cycles/s].
    - ``cycles_per_add = 2``: one addition/subtraction term incl. operand load [cycles].
    - ``cycles_per_mul = 6``: one coefficient×variable product incl. the Q-format shift.
    - ``cycles_per_div = 40``: one 32/16 division (iterative, hardware-assisted).
    - ``cycles_per_move = 2``: one copy of a state variable (load + store), e.g. a
      delay-line shift of the direct form.
    - ``cycles_per_interrupt = 40``: interrupt entry + exit (vectoring, saving and
      restoring ~8 registers, return from interrupt).
    - ``cycles_per_timestamp_read = 4``: reading a timer/capture register and storing it.
    - ``cycles_per_output_write = 10``: saturation check and PWM compare-register write.
    - ``cycles_per_update_overhead = 20``: function call/return and bookkeeping common
      to every control update of either controller.

    ``arithmetic`` is a label ("fixed" or "float"); :meth:`software_float` gives a
    preset for software floating point on an FPU-less part (also an assumption).
    """

    clock_Hz: float = 20e6
    arithmetic: Literal["fixed", "float"] = "fixed"
    cycles_per_add: float = 2.0
    cycles_per_mul: float = 6.0
    cycles_per_div: float = 40.0
    cycles_per_move: float = 2.0
    cycles_per_interrupt: float = 40.0
    cycles_per_timestamp_read: float = 4.0
    cycles_per_output_write: float = 10.0
    cycles_per_update_overhead: float = 20.0

    def __post_init__(self):
        if self.arithmetic not in ("fixed", "float"):
            raise ValueError(
                f"ProcessorModel.arithmetic must be 'fixed' or 'float', got {self.arithmetic!r}"
            )
        for f in dataclasses.fields(self):
            if f.name == "arithmetic":
                continue
            _check_nonneg(
                "ProcessorModel", f.name, getattr(self, f.name), positive=f.name == "clock_Hz"
            )

    @classmethod
    def fixed_point(cls, **overrides) -> ProcessorModel:
        """The default fixed-point model (see the class docstring)."""
        return cls(**overrides)

    @classmethod
    def software_float(cls, **overrides) -> ProcessorModel:
        """ASSUMED software floating point (IEEE single, no FPU) on the same 20 MHz part:
        add 100, mul 150, div 400 cycles (typical library figures for 16-bit MCUs)."""
        kw = {
            "arithmetic": "float",
            "cycles_per_add": 100.0,
            "cycles_per_mul": 150.0,
            "cycles_per_div": 400.0,
        }
        kw.update(overrides)
        return cls(**kw)

    def op_cycles(self, ops: OpCounts) -> float:
        """Cycles of the arithmetic and moves in ``ops`` (before + after the write)."""
        return (
            ops.mul_total * self.cycles_per_mul
            + ops.add_total * self.cycles_per_add
            + ops.div_total * self.cycles_per_div
            + ops.moves_total * self.cycles_per_move
        )


@dataclass(frozen=True)
class EventCost:
    """What one event costs: arithmetic plus fixed per-event items (counts, not cycles).

    ``weighted_ops`` are extra (weight, OpCounts) pairs charged weight × their cycles
    (used to scale the baseline observer's cost in sensitivity studies).
    """

    ops: OpCounts = field(default_factory=OpCounts)
    interrupts: int = 0
    timestamp_reads: int = 0
    output_writes: int = 0
    updates: int = 0
    weighted_ops: tuple[tuple[float, OpCounts], ...] = ()

    def __post_init__(self):
        for name in ("interrupts", "timestamp_reads", "output_writes", "updates"):
            _check_nonneg("EventCost", name, getattr(self, name))
        for w, _ in self.weighted_ops:
            _check_nonneg("EventCost", "weighted_ops weight", w)

    def cycles(self, processor: ProcessorModel) -> float:
        p = processor
        return (
            p.op_cycles(self.ops)
            + self.interrupts * p.cycles_per_interrupt
            + self.timestamp_reads * p.cycles_per_timestamp_read
            + self.output_writes * p.cycles_per_output_write
            + self.updates * p.cycles_per_update_overhead
            + sum(w * p.op_cycles(ops) for w, ops in self.weighted_ops)
        )


# --------------------------------------------------------------------------- op counts


def observer_op_counts(extrapolate_with: Literal["measured", "estimate"] = "measured") -> OpCounts:
    """Operation count of the baseline's observer, one 250 Hz sample (our design; the
    paper does not describe it, docs/modelling.md §4).

    A 2-state (θ, ω) Luenberger observer on the ZOH-discretised motor (1) with T_s fixed
    (Φ, Γ constant), whose measurement is the position at the sample instant,
    extrapolated from the last 12 PPR pulse's time stamp. Its two gains L1, L2 and the
    PD's Kp, Kd are the baseline's four tuning parameters. Per sample::

        before the output write (the estimate is needed for u):
          dt_p   = t_last - t_prev;              // 0 mult 1 add          (measured only)
          w_m    = c_dth / dt_p;                 // 1 div                 (measured only)
          th_p   = c_dth*count;                  // 1 mult
          th_m   = th_p + w_m*(t_now - t_last);  // 1 mult 2 add (w_pr instead of w_m
                                                 //   when extrapolate_with="estimate")
          e_o    = th_m - th_pr;                 // 1 add
          th_hat = th_pr + L1*e_o;               // 1 mult 1 add
          w_hat  = w_pr + L2*e_o;                // 1 mult 1 add
        after the write (the prediction uses the u just written):
          th_pr  = th_hat + phi12*w_hat + gam1*u;  // 2 mult 2 add
          w_pr   = phi22*w_hat + gam2*u;           // 2 mult 1 add

    ``"measured"``: 8 mult, 9 add, 1 div; ``"estimate"``: 8 mult, 8 add, 0 div.
    The additions of a parenthesised difference ``(t_now - t_last)`` count as the
    lecture's binary operators.
    """
    if extrapolate_with not in ("measured", "estimate"):
        raise ValueError(
            f"observer_op_counts extrapolate_with must be 'measured' or 'estimate', got {extrapolate_with!r}"
        )
    # Each statement as (coefficients of its terms, products of two variables, divisions).
    # Generic constants (c_dth, L1, L2, phi12, gam1, phi22, gam2) are neither 0 nor ±1.
    before = []
    if extrapolate_with == "measured":
        before += [([1.0, -1.0], 0, 0), ([], 0, 1)]  # dt_p = t_last - t_prev; w_m = c_dth/dt_p
    before += [
        ([2.0], 0, 0),  # th_p = c_dth*count
        ([1.0, 1.0, -1.0], 1, 0),  # th_m = th_p + w*t_now - w*t_last → as th_p + w*(t_now - t_last)
        ([1.0, -1.0], 0, 0),  # e_o = th_m - th_pr
        ([1.0, 2.0], 0, 0),  # th_hat = th_pr + L1*e_o
        ([1.0, 2.0], 0, 0),  # w_hat = w_pr + L2*e_o
    ]
    after = [
        ([1.0, 2.0, 2.0], 0, 0),  # th_pr = th_hat + phi12*w_hat + gam1*u
        ([2.0, 2.0], 0, 0),  # w_pr = phi22*w_hat + gam2*u
    ]

    def total(statements):
        mul = add = div = 0
        for coefs, var_products, divs in statements:
            m, a = lincomb_op_counts(coefs) if coefs else (0, 0)
            mul, add, div = mul + m + var_products, add + a, div + divs
        return mul, add, div

    mb, ab, db = total(before)
    ma, aa, da = total(after)
    return OpCounts(
        mul_before=mb, add_before=ab, div_before=db, mul_after=ma, add_after=aa, div_after=da
    )


def baseline_controller_op_counts() -> OpCounts:
    """PD on the observer estimate plus feed-forward, one sample (our design)::

        e_th = th_r - th_hat;                    // 1 add
        e_w  = w_r - w_hat;                      // 1 add
        u    = u_ff + Kp*e_th + Kd*e_w;          // 2 mult 2 add   → write u
        th_r = th_r + c_wrTs;                    // 1 add (after the write)

    → 2 mult, 4 add before the write, 1 add after.
    """
    return OpCounts(mul_before=2, add_before=4, add_after=1)


def _default_edc_controller_ops() -> OpCounts:
    return DirectForm(hc1_tf()).op_counts()


@dataclass(frozen=True)
class EventDrivenSpec:
    """The event-driven controller's per-pulse work (paper §3; docs/modelling.md §5).

    - ``ppr``: encoder pulses per revolution (1).
    - ``controller_ops``: one control update, default the direct form of H_c1 (eq. 8)
      ``u = -13*e + 12*e1`` → 2 mult, 1 add, 1 move. H_c2 (eq. 9) has the same structure.
    - ``error_ops``: ``e = t_r - t_m`` (1 add, before) and ``t_r = t_r + c_dt`` for the
      next pulse (1 add, after): e_t of eq. (4), in timer ticks with the ms scaling
      folded into the gains.
    - ``feedforward_ops``: ``u = u_ff + u_fb`` (1 add; u_ff = K_ff ω_r is constant).
    - ``schedule_online``: compute H_c2's coefficients at every pulse
      (:func:`edcjax.realisation.hc2_schedule_op_counts`) from the ``schedule_speed``
      ("reference": constant ω_r, or "measured": last pulse interval, one division).
      With a constant reference they can be precomputed once (False, default).
    """

    ppr: int = 1
    controller_ops: OpCounts = field(default_factory=_default_edc_controller_ops)
    error_ops: OpCounts = field(default_factory=lambda: OpCounts(add_before=1, add_after=1))
    feedforward_ops: OpCounts = field(default_factory=lambda: OpCounts(add_before=1))
    schedule_online: bool = False
    schedule_speed: Literal["reference", "measured"] = "measured"

    def __post_init__(self):
        if int(self.ppr) != self.ppr or self.ppr < 1:
            raise ValueError(f"EventDrivenSpec.ppr must be a positive integer, got {self.ppr!r}")
        if self.schedule_speed not in ("reference", "measured"):
            raise ValueError(
                f"EventDrivenSpec.schedule_speed must be 'reference' or 'measured', got {self.schedule_speed!r}"
            )

    def pulse_cost(self) -> EventCost:
        ops = self.controller_ops + self.error_ops + self.feedforward_ops
        if self.schedule_online:
            ops = ops + hc2_schedule_op_counts(self.schedule_speed, placement="after")
        return EventCost(ops=ops, interrupts=1, timestamp_reads=1, output_writes=1, updates=1)

    def events(self, speed_rad_s: float) -> list[tuple[str, float, EventCost]]:
        """[(name, rate [1/s], cost)] at one speed."""
        return [("edc_pulse", float(pulse_rate_Hz(speed_rad_s, self.ppr)), self.pulse_cost())]


@dataclass(frozen=True)
class TimeDrivenBaselineSpec:
    """The observer-based time-driven baseline (paper §4; docs/modelling.md §4–5).

    - ``Ts_s``: sample period [s] (4 ms → 250 Hz).
    - ``ppr``: encoder pulses per revolution (12).
    - ``observer_ops``: :func:`observer_op_counts` (8 mult, 9 add, 1 div), charged
      ``observer_cost_scale`` times (1.0; a knob for sensitivity studies).
    - ``controller_ops``: :func:`baseline_controller_op_counts` (2 mult, 5 add).
    - each sample: one timer interrupt, one read of the free-running timer (t_now),
      one output write, one update overhead.
    - each encoder pulse: one interrupt, one capture read (t_last), ``pulse_ops``
      ``t_prev = t_last`` (1 move) and ``count = count + 1`` (1 add).
    - ``hardware_capture``: if True the pulses are counted and time-stamped by timer
      hardware without interrupting the CPU, so pulses cost nothing (an optimistic
      assumption: most low-cost parts keep only the last capture).
    """

    Ts_s: float = 4e-3
    ppr: int = 12
    observer_ops: OpCounts = field(default_factory=observer_op_counts)
    observer_cost_scale: float = 1.0
    controller_ops: OpCounts = field(default_factory=baseline_controller_op_counts)
    pulse_ops: OpCounts = field(default_factory=lambda: OpCounts(add_after=1, moves_after=1))
    hardware_capture: bool = False

    def __post_init__(self):
        _check_nonneg("TimeDrivenBaselineSpec", "Ts_s", self.Ts_s, positive=True)
        _check_nonneg("TimeDrivenBaselineSpec", "observer_cost_scale", self.observer_cost_scale)
        if int(self.ppr) != self.ppr or self.ppr < 1:
            raise ValueError(
                f"TimeDrivenBaselineSpec.ppr must be a positive integer, got {self.ppr!r}"
            )

    @property
    def update_rate_Hz(self) -> float:
        return 1.0 / self.Ts_s

    def sample_cost(self) -> EventCost:
        return EventCost(
            ops=self.controller_ops,
            weighted_ops=((self.observer_cost_scale, self.observer_ops),),
            interrupts=1,
            timestamp_reads=1,
            output_writes=1,
            updates=1,
        )

    def pulse_cost(self) -> EventCost:
        if self.hardware_capture:
            return EventCost()
        return EventCost(ops=self.pulse_ops, interrupts=1, timestamp_reads=1)

    def events(self, speed_rad_s: float) -> list[tuple[str, float, EventCost]]:
        return [
            ("baseline_sample", self.update_rate_Hz, self.sample_cost()),
            ("baseline_pulse", float(pulse_rate_Hz(speed_rad_s, self.ppr)), self.pulse_cost()),
        ]


# --------------------------------------------------------------------------- loads


def pulse_rate_Hz(speed_rad_s, ppr: int = 1):
    """Encoder pulse rate PPR·ω/(2π) [1/s]; 388 rad/s, 1 PPR → 61.75 /s (docs/modelling.md §2)."""
    if int(ppr) != ppr or ppr < 1:
        raise ValueError(f"ppr must be a positive integer, got {ppr!r}")
    w = np.asarray(speed_rad_s, dtype=np.float64)
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(
            "speed_rad_s must be finite and non-negative (the motor does not reverse, eq. 2)"
        )
    return ppr * w / (2.0 * np.pi)


def cpu_load(events, processor: ProcessorModel | None = None) -> float:
    """Load fraction Σ rate_e · cycles_e / clock_Hz for ``events`` = [(name, rate, cost)]."""
    p = ProcessorModel() if processor is None else processor
    total = 0.0
    for name, rate, cost in events:
        if not math.isfinite(rate) or rate < 0:
            raise ValueError(
                f"event rate of {name!r} must be finite and non-negative [1/s], got {rate!r}"
            )
        total += rate * cost.cycles(p)
    return total / p.clock_Hz


def edc_load(
    speed_rad_s: float, edc: EventDrivenSpec | None = None, processor: ProcessorModel | None = None
) -> float:
    """Event-driven controller load fraction at one speed."""
    edc = EventDrivenSpec() if edc is None else edc
    return cpu_load(edc.events(speed_rad_s), processor)


def baseline_load(
    speed_rad_s: float,
    baseline: TimeDrivenBaselineSpec | None = None,
    processor: ProcessorModel | None = None,
) -> float:
    """Observer-based baseline load fraction at one speed."""
    baseline = TimeDrivenBaselineSpec() if baseline is None else baseline
    return cpu_load(baseline.events(speed_rad_s), processor)


def load_table(
    speeds_rad_s,
    edc: EventDrivenSpec | None = None,
    baseline: TimeDrivenBaselineSpec | None = None,
    processor: ProcessorModel | None = None,
) -> pd.DataFrame:
    """CPU loads of both controllers against speed.

    Columns: speed_rad_s, edc_rate_Hz (pulse interrupts = control updates),
    edc_load_pct, baseline_update_rate_Hz (1/T_s), baseline_interrupt_rate_Hz (12 PPR
    time-stamping interrupts; the sample interrupt is not included; 0 with
    ``hardware_capture``), baseline_load_pct, ratio (= baseline / edc load; inf at 0 rad/s).
    """
    edc = EventDrivenSpec() if edc is None else edc
    baseline = TimeDrivenBaselineSpec() if baseline is None else baseline
    processor = ProcessorModel() if processor is None else processor
    speeds = np.atleast_1d(np.asarray(speeds_rad_s, dtype=np.float64))
    if speeds.ndim != 1:
        raise ValueError("speed_rad_s must be a scalar or a 1-D sequence")
    pulse_rate_Hz(speeds)  # validates
    rows = []
    for w in speeds:
        le = edc_load(w, edc, processor)
        lb = baseline_load(w, baseline, processor)
        rows.append(
            {
                "speed_rad_s": w,
                "edc_rate_Hz": float(pulse_rate_Hz(w, edc.ppr)),
                "edc_load_pct": 100.0 * le,
                "baseline_update_rate_Hz": baseline.update_rate_Hz,
                "baseline_interrupt_rate_Hz": 0.0
                if baseline.hardware_capture
                else float(pulse_rate_Hz(w, baseline.ppr)),
                "baseline_load_pct": 100.0 * lb,
                "ratio": lb / le if le > 0 else math.inf,
            }
        )
    import pandas as pd  # here: validation imports this module and needs no pandas

    return pd.DataFrame(rows)


def assumptions(
    edc: EventDrivenSpec | None = None,
    baseline: TimeDrivenBaselineSpec | None = None,
    processor: ProcessorModel | None = None,
) -> list[str]:
    """The model's assumptions as text lines (for reports), with the numbers in use."""
    edc = EventDrivenSpec() if edc is None else edc
    baseline = TimeDrivenBaselineSpec() if baseline is None else baseline
    p = ProcessorModel() if processor is None else processor
    ce, cs, cp = (
        edc.pulse_cost().cycles(p),
        baseline.sample_cost().cycles(p),
        baseline.pulse_cost().cycles(p),
    )
    o, c = baseline.observer_ops, baseline.controller_ops
    schedule = (
        f"computed online from the {edc.schedule_speed} speed"
        if edc.schedule_online
        else "precomputed (constant reference speed)"
    )
    return [
        "CPU load = sum over event types of rate [1/s] x cycles per event / clock [Hz]; "
        "no caching, pipeline or bus effects.",
        (
            f"Processor (ASSUMED, not measured): {p.arithmetic} point at {p.clock_Hz:g} Hz; add {p.cycles_per_add:g}, "
            f"mul {p.cycles_per_mul:g}, div {p.cycles_per_div:g}, move {p.cycles_per_move:g}, interrupt entry+exit "
            f"{p.cycles_per_interrupt:g}, time-stamp read {p.cycles_per_timestamp_read:g}, output write "
            f"{p.cycles_per_output_write:g}, per-update overhead {p.cycles_per_update_overhead:g} cycles."
        ),
        (
            "Operation counts follow lecture 6.3.9-6.3.10: a 0 coefficient costs nothing, +-1 costs no multiplication, "
            "one addition per binary + or -; state copies are charged as moves."
        ),
        (
            f"Event-driven ({edc.ppr} PPR): one interrupt + time-stamp read + error t_r - t_m + control update "
            f"({edc.controller_ops.mul_total} mult, {edc.controller_ops.add_total} add) + feed-forward add + output "
            f"write per pulse, rate PPR*w/(2 pi); H_c2 gains {schedule}: "
            f"{ce:g} cycles per pulse."
        ),
        f"Baseline: {baseline.update_rate_Hz:g} Hz sample interrupt with a 2-state Luenberger observer on "
        f"time-stamped {baseline.ppr} PPR pulses ({o.mul_total} mult, {o.add_total} add, {o.div_total} div) and a PD "
        f"on the estimate ({c.mul_total} mult, {c.add_total} add): {cs:g} cycles per sample; "
        + (
            "pulses counted and time-stamped by hardware capture (no CPU cost)."
            if baseline.hardware_capture
            else f"one time-stamping interrupt per encoder pulse, rate {baseline.ppr}*w/(2 pi): "
            f"{cp:g} cycles per pulse."
        ),
        (
            "The paper gives no processor data and does not describe its observer; "
            "its 'factor 5' cannot be derived from "
            "it. Update rates alone give 250/61.75 = 4.05 at 388 rad/s; ratio = 4.05*C_s/C_e + 12*C_p/C_e."
        ),
    ]


# --------------------------------------------------------------------------- sensitivity


def _with(obj, name: str, value):
    return dataclasses.replace(obj, **{name: value})


def _ratio_with(
    factor: str, value, speed_rad_s, edc, baseline, processor
) -> tuple[float, float, float]:
    where, _, name = factor.partition(".")
    objs = {"edc": edc, "baseline": baseline, "processor": processor}
    if where not in objs or not name:
        raise ValueError(
            f"factor must be 'processor.<field>', 'edc.<field>' or 'baseline.<field>', got {factor!r}"
        )
    if factor == "processor.preset":
        if value not in ("fixed", "float"):
            raise ValueError(f"processor.preset must be 'fixed' or 'float', got {value!r}")
        objs["processor"] = (
            ProcessorModel.software_float() if value == "float" else ProcessorModel.fixed_point()
        )
    else:
        objs[where] = _with(objs[where], name, value)
    le = edc_load(speed_rad_s, objs["edc"], objs["processor"])
    lb = baseline_load(speed_rad_s, objs["baseline"], objs["processor"])
    return (lb / le if le > 0 else math.inf), 100 * le, 100 * lb


DEFAULT_FACTORS: dict[str, list] = {
    "processor.cycles_per_interrupt": [0.0, 10.0, 20.0, 40.0, 80.0, 160.0],
    "processor.cycles_per_div": [0.0, 20.0, 40.0, 100.0, 400.0],
    "processor.cycles_per_mul": [1.0, 2.0, 6.0, 20.0, 150.0],
    "processor.cycles_per_update_overhead": [0.0, 20.0, 100.0, 500.0, 1000.0, 5000.0],
    "processor.preset": ["fixed", "float"],
    "baseline.observer_cost_scale": [0.0, 0.5, 1.0, 2.0, 4.0],
    "baseline.hardware_capture": [False, True],
    "baseline.Ts_s": [2e-3, 4e-3, 8e-3],
    "edc.schedule_online": [False, True],
}
"""Factors swept by :func:`factor_sensitivity`: 'where.field' → values. ``processor.preset``
switches between the fixed- and float-point presets (a pseudo-field)."""


def factor_sensitivity(
    speed_rad_s: float = 388.0,
    factors: dict[str, list] | None = None,
    edc: EventDrivenSpec | None = None,
    baseline: TimeDrivenBaselineSpec | None = None,
    processor: ProcessorModel | None = None,
) -> pd.DataFrame:
    """One-at-a-time sweep of the assumptions around the given (default) model.

    Returns columns factor, value, ratio, edc_load_pct, baseline_load_pct, is_default.
    ``factors`` maps 'processor.<field>' / 'edc.<field>' / 'baseline.<field>' (plus the
    pseudo-field 'processor.preset': "fixed"/"float") to values; default
    :data:`DEFAULT_FACTORS`. ``is_default`` marks the value currently in the model.
    """
    edc = EventDrivenSpec() if edc is None else edc
    baseline = TimeDrivenBaselineSpec() if baseline is None else baseline
    processor = ProcessorModel() if processor is None else processor
    factors = DEFAULT_FACTORS if factors is None else factors
    objs = {"edc": edc, "baseline": baseline, "processor": processor}
    rows = []
    for factor, values in factors.items():
        where, _, name = factor.partition(".")
        for v in values:
            ratio, le, lb = _ratio_with(factor, v, speed_rad_s, edc, baseline, processor)
            if factor == "processor.preset":
                current = processor.arithmetic
            else:
                current = getattr(objs.get(where), name, None)
            rows.append(
                {
                    "factor": factor,
                    "value": v,
                    "ratio": ratio,
                    "edc_load_pct": le,
                    "baseline_load_pct": lb,
                    "is_default": bool(v == current),
                }
            )
    import pandas as pd  # here: validation imports this module and needs no pandas

    return pd.DataFrame(rows)


def value_for_ratio(
    factor: str,
    target_ratio: float = 5.0,
    speed_rad_s: float = 388.0,
    bounds: tuple[float, float] = (0.0, 1e6),
    edc: EventDrivenSpec | None = None,
    baseline: TimeDrivenBaselineSpec | None = None,
    processor: ProcessorModel | None = None,
) -> float:
    """The value of one numeric factor (all others as given) at which the load ratio equals
    ``target_ratio``; NaN if the target is not reached within ``bounds``."""
    edc = EventDrivenSpec() if edc is None else edc
    baseline = TimeDrivenBaselineSpec() if baseline is None else baseline
    processor = ProcessorModel() if processor is None else processor

    def f(v):
        return (
            _ratio_with(factor, float(v), speed_rad_s, edc, baseline, processor)[0] - target_ratio
        )

    lo, hi = bounds
    flo, fhi = f(lo), f(hi)
    if flo == 0:
        return float(lo)
    if not (np.isfinite(flo) and np.isfinite(fhi)) or flo * fhi > 0:
        return math.nan
    import scipy.optimize

    return float(scipy.optimize.brentq(f, lo, hi, xtol=1e-9, rtol=1e-12))


FACTOR_FIVE_SCENARIOS: tuple[tuple[str, EventDrivenSpec, TimeDrivenBaselineSpec], ...] = (
    ("defaults", EventDrivenSpec(), TimeDrivenBaselineSpec()),
    ("hardware capture", EventDrivenSpec(), TimeDrivenBaselineSpec(hardware_capture=True)),
    (
        "hardware capture + H_c2 scheduled online (measured speed)",
        EventDrivenSpec(schedule_online=True, schedule_speed="measured"),
        TimeDrivenBaselineSpec(hardware_capture=True),
    ),
)
"""Scenarios of :func:`factor_five_conditions`: (name, edc, baseline)."""


def factor_five_conditions(
    speed_rad_s: float = 388.0,
    target_ratio: float = 5.0,
    processor: ProcessorModel | None = None,
    scenarios=FACTOR_FIVE_SCENARIOS,
) -> pd.DataFrame:
    """Under which assumptions the model reproduces the paper's factor 5 (paper §5).

    For each scenario (name, edc, baseline) and each single factor: ``ratio_at_defaults``
    (the scenario's ratio with the processor as given) and ``value_for_ratio``, the
    factor's value at which the ratio equals ``target_ratio`` with everything else
    unchanged (NaN: not reachable within the search bounds).
    """
    processor = ProcessorModel() if processor is None else processor
    rows = []
    for scenario, edc, baseline in scenarios:
        r0 = _ratio_with(
            "processor.clock_Hz", processor.clock_Hz, speed_rad_s, edc, baseline, processor
        )[0]
        for factor, bounds in (
            ("processor.cycles_per_update_overhead", (0.0, 1e7)),
            ("processor.cycles_per_interrupt", (0.0, 1e7)),
            ("processor.cycles_per_div", (0.0, 1e7)),
            ("baseline.observer_cost_scale", (0.0, 1e3)),
        ):
            v = value_for_ratio(factor, target_ratio, speed_rad_s, bounds, edc, baseline, processor)
            rows.append(
                {
                    "scenario": scenario,
                    "ratio_at_defaults": r0,
                    "factor": factor,
                    "value_for_ratio": v,
                    "target_ratio": target_ratio,
                }
            )
    import pandas as pd  # here: validation imports this module and needs no pandas

    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- from config tables


def processor_model(pcfg: dict) -> ProcessorModel:
    """The :class:`ProcessorModel` of a validated ``[processor]`` table (``kind = "cpu-load"``;
    its ``preset`` only chose the defaults)."""
    return ProcessorModel(**{k: v for k, v in pcfg.items() if k != "preset"})


def _edc_tf(edc: dict, speed_rad_s: float) -> ControllerTF:
    if edc["controller"] == "Hc1":
        return hc1_tf(edc["kp"], edc["kd"])
    return hc2_tf(speed_rad_s, edc["kp"], edc["kd"])


def _realised_ops(tf: ControllerTF, realisation: str) -> OpCounts:
    if realisation == "direct":
        return DirectForm(tf).op_counts()
    return StateSpaceForm.from_tf(tf).op_counts()


def edc_spec(edc: dict, speed_rad_s: float = 388.0) -> EventDrivenSpec:
    """:class:`EventDrivenSpec` of a validated ``[cpu_load.edc]`` table.

    The control-update operation count comes from the realisation of H_c1 (eq. 8) or H_c2
    (eq. 9, at ``speed_rad_s``; its coefficients are never 0 or ±1, so the count does not
    depend on the speed) in the table's ``realisation`` (direct or state-space form).
    """
    ops = _realised_ops(_edc_tf(edc, speed_rad_s), edc["realisation"])
    return EventDrivenSpec(ppr=edc["ppr"], controller_ops=ops,
                           schedule_online=edc["schedule_online"],
                           schedule_speed=edc["schedule_speed"])


def baseline_spec(bl: dict) -> TimeDrivenBaselineSpec:
    """:class:`TimeDrivenBaselineSpec` of a validated ``[cpu_load.baseline]`` table."""
    return TimeDrivenBaselineSpec(
        Ts_s=bl["sample_period_s"], ppr=bl["ppr"],
        observer_ops=observer_op_counts(bl["observer_extrapolate_with"]),
        observer_cost_scale=bl["observer_cost_scale"],
        hardware_capture=bl["hardware_capture"],
    )


# --------------------------------------------------------------------------- tables


def _ops_row(name: str, realisation: str, ops: OpCounts, source: str) -> dict:
    return {
        "controller": name, "realisation": realisation,
        "mul_before": ops.mul_before, "add_before": ops.add_before, "div_before": ops.div_before,
        "mul_after": ops.mul_after, "add_after": ops.add_after, "div_after": ops.div_after,
        "moves": ops.moves_total, "mul_total": ops.mul_total, "add_total": ops.add_total,
        "div_total": ops.div_total, "source": source,
    }


def operation_counts_table(kp: float = 1.0, kd: float = 12.0,
                           speed_rad_s: float = 388.0) -> pd.DataFrame:
    """Operation counts before/after the output write (lecture 6.3.9–6.3.10), computed by
    the realisations of :mod:`edcjax.realisation` (never typed in).

    Rows: the lecture's PID (6.3.8) in direct form (6.3.9) and in its printed state-space
    form (6.3.10, improved version of 6.3.5); H_c1 (eq. 8) and H_c2 (eq. 9, scheduled at
    ``speed_rad_s``) with gains ``kp``, ``kd`` in direct and state-space form; the
    baseline's observer and PD (:func:`observer_op_counts`,
    :func:`baseline_controller_op_counts`, our design).

    Example:
        >>> t = operation_counts_table()
        >>> hc1_rows = t[t["controller"].str.startswith("H_c1")]
        >>> hc1_rows[["realisation", "mul_before"]].values.tolist()
        [['direct', 2], ['state_space', 1]]
    """
    rows = [
        _ops_row("lecture PID (6.3.8)", "direct", DirectForm(lecture_pid_tf()).op_counts(),
                 "DirectForm(lecture_pid_tf())"),
        _ops_row("lecture PID (6.3.8)", "state_space", lecture_pid_state_space().op_counts(),
                 "lecture_pid_state_space() (matrices of 6.3.10)"),
        _ops_row("lecture PID (6.3.8)", "state_space_from_tf",
                 StateSpaceForm.from_tf(lecture_pid_tf()).op_counts(),
                 "StateSpaceForm.from_tf(lecture_pid_tf()) (observable form)"),
    ]
    for name, tf in (("H_c1 (eq. 8)", hc1_tf(kp, kd)),
                     (f"H_c2 (eq. 9) at {speed_rad_s:g} rad/s", hc2_tf(speed_rad_s, kp, kd))):
        rows.append(_ops_row(name, "direct", DirectForm(tf).op_counts(), "DirectForm"))
        rows.append(_ops_row(name, "state_space", StateSpaceForm.from_tf(tf).op_counts(),
                             "StateSpaceForm.from_tf (improved, 6.3.5)"))
    rows.append(_ops_row("baseline observer (measured speed)", "ours",
                         observer_op_counts("measured"), "cpuload.observer_op_counts"))
    rows.append(_ops_row("baseline observer (estimated speed)", "ours",
                         observer_op_counts("estimate"), "cpuload.observer_op_counts"))
    rows.append(_ops_row("baseline PD + feed-forward", "ours", baseline_controller_op_counts(),
                         "cpuload.baseline_controller_op_counts"))
    import pandas as pd  # here: validation imports this module and needs no pandas

    return pd.DataFrame(rows)


def event_cost_table(events, processor: ProcessorModel) -> pd.DataFrame:
    """The cost of each event in ``events`` = [(name, rate [1/s], :class:`EventCost`)]
    under ``processor``: operation counts (the weighted ones, e.g. the scaled observer,
    included), fixed per-event items, cycles per event and per second, and the load [%]."""
    rows = []
    p = processor
    for name, rate, cost in events:
        extra = sum(w * p.op_cycles(o) for w, o in cost.weighted_ops)
        rows.append({
            "event": name, "rate_Hz": rate,
            "mul": cost.ops.mul_total + sum(w * o.mul_total for w, o in cost.weighted_ops),
            "add": cost.ops.add_total + sum(w * o.add_total for w, o in cost.weighted_ops),
            "div": cost.ops.div_total + sum(w * o.div_total for w, o in cost.weighted_ops),
            "moves": cost.ops.moves_total + sum(w * o.moves_total for w, o in cost.weighted_ops),
            "interrupts": cost.interrupts, "timestamp_reads": cost.timestamp_reads,
            "output_writes": cost.output_writes, "updates": cost.updates,
            "arithmetic_cycles": p.op_cycles(cost.ops) + extra,
            "cycles_per_event": cost.cycles(p),
            "cycles_per_s": rate * cost.cycles(p),
            "load_pct": 100.0 * rate * cost.cycles(p) / p.clock_Hz,
        })
    import pandas as pd  # here: validation imports this module and needs no pandas

    return pd.DataFrame(rows)

"""``kind = "startup"``: start-up from standstill to the printing speed (issue 21;
docs/startup.md §4), the part of the printer's run the paper leaves out.

The paper shows the position error "after start-up" at 388 rad/s. This kind simulates the
start-up itself: θ = 0, ω = 0, i = 0, u = 0 at t = 0, the reference a speed profile from
standstill (``[reference] speeds_rad_s = [0, ω_*]``, ``ramp_s``: docs/startup.md §1, §5),
under the supply's voltage limit (``controller.voltage_limit_V`` and
``baseline.voltage_limit_V``, required), with :func:`edcjax.startup.startup`:

- **H_c2** (``"Hc2"``, eq. 9, 1 PPR): the event-driven controller in the diffrax time-domain
  loop (:class:`edcjax.loops.TimeDomain`, ``update = "pulse"``: an ``Event`` at every encoder
  pulse) until the hand-over (first pulse with ω ≥ ``handover_fraction`` · ω_*), then the
  spatial scan (:class:`edcjax.loops.EventDriven`) for the rest of the run, one trace
  (docs/startup.md §4).
- **the observer-based baseline** (``"baseline"``, paper §4: 12 PPR, 250 Hz): the same start-up
  in the time-domain loop with ``update = "sample"`` (the observer PD steps at every sample,
  the pulses are events in between) for the whole run (no hand-over: docs/startup.md §4).

Both run both strategies of ``startup.strategies`` (docs/startup.md §4): ``"edc"``, the
controller from the first pulse, tracking the profile from standstill; ``"ramp"``, an
open-loop voltage ramp (``ramp_V_per_s``) until pulse ``open_loop_pulses``, then the
controller on a ramp re-anchored there. The job writes:

1. **Metrics** (table ``metrics``; the traces in ``tables/traces.parquet``): per controller and
   strategy the StartupMetrics of docs/startup.md §4: the time to ±1 % of ω_*
   (``time_to_band_s``: the first pulse after which every later pulse is inside the band),
   the overshoot, the peak current and voltage, the position error e_θ (eq. 5) at the start
   of printing (t_print = the time the reference reaches ω_*, plus ``settle_s``) and the
   deviation max |e_θ − mean| over the printing window (``print_s`` long) after it; the
   hand-over pulse (``StartupResult.handover_pulse``, the last time-domain pulse; the spatial
   rows start at the next) and its time (H_c2), the pulses simulated, the status and the
   wall time. ``time_to_band_s`` depends on the window: the run ends with it, and ω may still
   drift at its end.
2. **Traces** (figures ``startup_speed_error``, style of the paper's figs 6–7; ``startup_drive``):
   the speed ω and the reference ω_r, the position error e_θ over the whole run and over
   the printing window (± the 0.25 rad spec about its mean), voltage and current, against
   time, H_c2 and the baseline side by side per strategy; the hand-over and the start of
   printing marked.
3. **Motor tolerances** (tables ``tolerance_metrics``, ``tolerance_events``, parquet
   ``tolerance_scenarios``; figure ``tolerance_distribution``): ``tolerance_batch`` motors
   drawn uniformly within ± ``tolerance_*_pct`` of the data sheet (J, k, R; seed
   ``tolerance_seed``), each controller of ``tolerance_controllers`` and strategy as ONE
   vmapped :func:`~edcjax.startup.startup` call over the batch (every scenario has its own
   pulse count; the loop's fixed-length scan masks the iterations after each one's end).
   The batch's scenario 0 is the nominal motor: its row is the nominal run of item 1 (one
   compilation for both) and is left out of the distribution.
   The controller stays the nominal one: K_ff and the acceleration gain K_a = R J / k of the
   feed-forward (docs/startup.md §1) are the data sheet's, the plant is the drawn motor.
   The metrics' distribution (quantiles), the per-scenario pulse counts and the measured
   throughput (scenarios per second, first call with compilation and a second call).

Config (the scenario tables as for ``kind = "compare"``; unknown keys are rejected)::

    kind = "startup"
    [motor] [encoder] [controller] [disturbance] [baseline]
    [reference]      # speeds_rad_s = [0.0, 388.0], ramp_s = [...], shape (docs/startup.md §5)
    [simulation]     # substeps, dtype (the spatial scan after the hand-over); no window keys
    [startup]        # StartupTable below: docs/startup.md §5 plus the kind's own keys

``--fast`` runs ``fast_print_s`` of printing, ``fast_tolerance_batch`` motors and the strategies
of ``fast_strategies`` (default the first of ``strategies``): every controller and strategy is
one compilation of the start-up (tens of seconds on a loaded 2-core CPU), the runs themselves
take milliseconds.
"""

from __future__ import annotations

import math
import time
from typing import Literal

import numpy as np

from ..config import (ConfigError, check_budget, validate_baseline, validate_scenario_spec,
                      validate_top_level)
from ..schema import Table, key, option, quantity
from ..schema import validate as validate_table
from .common import check_nonempty

__all__ = ["CONTROLLERS", "CONTROLLER_LABEL", "STRATEGIES", "StartupTable", "draw_motors", "run",
           "startup_kwargs", "validate"]

CONTROLLERS = ("Hc2", "baseline")
CONTROLLER_LABEL = {"Hc2": "event-driven H_c2 (1 PPR)", "baseline": "observer-based PD (12 PPR, 250 Hz)"}
STRATEGIES = ("edc", "ramp")
STRATEGY_LABEL = {"edc": "controller from the first pulse", "ramp": "open-loop voltage ramp, then the controller"}

METRICS = ("time_to_band_s", "overshoot_pct", "peak_current_A", "peak_voltage_V", "print_position_error_rad",
           "print_deviation_rad")
"""The StartupMetrics fields of docs/startup.md §4, in the order of the tables."""

TOLERANCE_FIELDS = {"inertia_kgm2": "tolerance_inertia_pct",
                    "torque_constant_Nm_per_A": "tolerance_torque_constant_pct",
                    "resistance_ohm": "tolerance_resistance_pct"}
"""Motor parameter → the [startup] key of its ± tolerance (percent of the data sheet)."""

SPEC_DEVIATION_RAD = 0.25  # paper §2


class StartupTable(Table):
    """``[startup]``: the start-up (docs/startup.md §4, §5) and the kind's runs."""

    strategy: Literal["edc", "ramp"] | None = option(
        None, description='docs/startup.md §5: one strategy (the scipy reference reads it); the kind runs '
                          '`strategies` (exclusive with it)')
    strategies: list[Literal["edc", "ramp"]] | None = option(
        None, description='strategies compared: "edc" (the controller from the first pulse) and/or "ramp" '
                          '(open-loop voltage ramp first); default both')
    first_pulse_fraction: float = quantity(1.0, unit="1", gt=0, le=1,
                                           description="the first pulse after this fraction of a pulse distance")
    speed_estimate: Literal["accel", "period"] = option(
        "accel", description='ω̂ from the pulse stamps: "accel" (parabola through 3 pulses) or "period"')
    ramp_V_per_s: float = quantity(200.0, unit="V/s", gt=0, description='open-loop voltage ramp ("ramp" only)')
    open_loop_pulses: int = quantity(2, unit="pulses", ge=2, le=1000,
                                     description='pulses of the open-loop ramp ("ramp" only; the estimate needs 2)')
    handover_fraction: float = quantity(
        0.5, unit="1", gt=0, allow_inf_nan=True,
        description="hand-over to the spatial scan at ω ≥ this · ω_* (inf: none, the whole run in time)")
    settle_s: float = quantity(0.2, unit="s", ge=0,
                               description="printing starts this long after the reference reaches ω_*")
    solver: Literal["tsit5", "dopri5", "kvaerno5"] = option("tsit5", description="diffrax solver of the time domain")
    rtol: float = quantity(1e-10, unit="1", gt=0, lt=1, description="the adaptive step's relative tolerance")
    atol: float = quantity(1e-12, unit="1", gt=0, description="the adaptive step's absolute tolerance")
    print_s: float = quantity(1.0, unit="s", gt=0, le=60, description="printing window after t_print")
    controllers: list[Literal["Hc2", "baseline"]] = option(
        default_factory=lambda: list(CONTROLLERS),
        description='"Hc2" (event-driven, [controller]) and/or "baseline" (observer PD, [baseline]), side by side')
    tolerance_controllers: list[Literal["Hc2", "baseline"]] = option(
        default_factory=lambda: ["Hc2"],
        description="controllers of the Monte Carlo over motor tolerances (a subset of controllers; [] none)")
    tolerance_batch: int = quantity(64, unit="1", ge=2, le=100_000,
                                    description="motors drawn, one vmapped start-up per controller and strategy")
    tolerance_seed: int = quantity(0, unit="1", ge=0, description="seed of the motor draws")
    tolerance_inertia_pct: float = quantity(10.0, unit="%", ge=0, lt=100, description="± tolerance of J (uniform)")
    tolerance_torque_constant_pct: float = quantity(5.0, unit="%", ge=0, lt=100,
                                                    description="± tolerance of k (uniform)")
    tolerance_resistance_pct: float = quantity(10.0, unit="%", ge=0, lt=100, description="± tolerance of R (uniform)")
    fast_print_s: float = quantity(0.3, unit="s", gt=0, description="printing window under --fast")
    fast_tolerance_batch: int = quantity(8, unit="1", ge=2, description="motors drawn under --fast")
    fast_strategies: list[Literal["edc", "ramp"]] | None = option(
        None, description="strategies under --fast (default: the first of strategies; each is a compilation)")

    def check(self, prefix: str) -> None:
        if self.strategy is not None and self.strategies is not None:
            raise ConfigError(key(prefix, "strategies"), "give strategy (one) or strategies (a list), not both")
        check_nonempty(self.strategies, prefix, "strategies")
        check_nonempty(self.controllers, prefix, "controllers")
        check_nonempty(self.fast_strategies, prefix, "fast_strategies")
        for name in ("strategies", "controllers", "tolerance_controllers", "fast_strategies"):
            values = getattr(self, name) or []
            if len(set(values)) != len(values):
                raise ConfigError(key(prefix, name), f"must not repeat an entry, got {values!r}")
        for v in self.fast_strategies or []:
            if v not in self.strategy_list():
                raise ConfigError(key(prefix, "fast_strategies"), f"{v!r} is not in startup.strategies "
                                                                  f"{self.strategy_list()!r}")
        for c in self.tolerance_controllers:
            if c not in self.controllers:
                raise ConfigError(key(prefix, "tolerance_controllers"),
                                  f"{c!r} is not in startup.controllers {self.controllers!r}")
        if not (self.handover_fraction > 0 and not math.isnan(self.handover_fraction)):
            raise ConfigError(key(prefix, "handover_fraction"), f"must be > 0 or inf, got {self.handover_fraction}")
        if math.isfinite(self.handover_fraction) and self.handover_fraction >= 1.01:
            raise ConfigError(key(prefix, "handover_fraction"),
                              f"must be below 1.01 (a fraction of ω_*; inf: no hand-over), got "
                              f"{self.handover_fraction}")

    def strategy_list(self) -> list[str]:
        if self.strategies is not None:
            return list(self.strategies)
        return [self.strategy] if self.strategy is not None else list(STRATEGIES)


def startup_kwargs(table: dict, strategy: str, *, handover: bool = True) -> dict:
    """The :class:`edcjax.startup.StartUp` fields of a normalised ``[startup]`` table for
    ``strategy`` (``handover=False``: ``handover_fraction = inf``, the baseline's whole run
    in the time domain, docs/startup.md §4)."""
    return {"strategy": strategy, "first_pulse_fraction": float(table["first_pulse_fraction"]),
            "speed_estimate": str(table["speed_estimate"]), "ramp_V_per_s": float(table["ramp_V_per_s"]),
            "open_loop_pulses": int(table["open_loop_pulses"]),
            "handover_fraction": float(table["handover_fraction"]) if handover else math.inf,
            "settle_s": float(table["settle_s"])}


def _profile_times(ref: dict) -> tuple[float, float]:
    """(ω_*, the time the reference reaches ω_*) of a normalised profile ``[reference]``
    (the end of its last ramp, by the schema's exact t_r(θ): docs/startup.md §1)."""
    from ..schema import profile

    speeds, starts, lengths, _ = profile.geometry(ref)
    end = float(starts[-1]) + float(lengths[-1]) if len(starts) else 0.0
    return float(speeds[-1]), float(profile.time_at(ref, end))


def validate(config: dict) -> dict:
    """Check a ``kind = "startup"`` config; return it normalised (before anything is compiled).

    Raises :class:`ConfigError` (one line, naming the dotted key) on any problem.
    """
    title = validate_top_level(config, "startup", ("startup", "baseline"), title_default=None)["title"]
    t = validate_table(StartupTable, config.get("startup"), "startup")
    sim = config.get("simulation") or {}
    for name in ("print_s", "settle_s", "n_pulses", "settle_pulses", "initial_speed_rad_s"):
        if name in sim:
            raise ConfigError(f"simulation.{name}", "unknown key for kind 'startup' (the window is "
                                                    "startup.settle_s and startup.print_s; the start is standstill)")
    spec = validate_scenario_spec(config, standstill=True)
    ref = spec["reference"]
    speeds = ref.get("speeds_rad_s")
    if speeds is None:
        raise ConfigError("reference.speeds_rad_s", "is required for a start-up: a profile from standstill, "
                                                    "e.g. [0.0, 388.0] with ramp_s = [0.3] (docs/startup.md §4)")
    if float(speeds[0]) != 0.0:
        raise ConfigError("reference.speeds_rad_s", f"a start-up begins at standstill: the first speed must be "
                                                    f"0, got {speeds[0]}")
    ctrls = list(t.controllers)
    if "Hc2" in ctrls and spec["controller"].get("voltage_limit_V") is None:
        raise ConfigError("controller.voltage_limit_V", "is required: a start-up runs under the supply's "
                                                        "limit (docs/startup.md §4)")
    if spec["controller"].get("type", "Hc2") != "Hc2" and "Hc2" in ctrls:
        raise ConfigError("controller.type", f"kind 'startup' runs H_c2 (\"Hc2\"), got "
                                             f"{spec['controller'].get('type')!r}")
    baseline = None
    if "baseline" in ctrls:
        baseline = validate_baseline(config, spec)
        if baseline.get("voltage_limit_V") is None:
            raise ConfigError("baseline.voltage_limit_V", "is required: a start-up runs under the supply's "
                                                          "limit (docs/startup.md §4)")
    elif config.get("baseline") is not None:
        raise ConfigError("baseline", "given, but startup.controllers has no 'baseline'")
    from ..schema.scenario import Simulation

    s = validate_table(Simulation, config.get("simulation"), "simulation")
    w_star, t_ramp = _profile_times(ref)
    # Budget: every run to t_print + print_s (pulses at ω_* at most), the spatial scan's
    # sub-steps for H_c2; the baseline's pulses (its PPR) and samples in the time domain.
    t_end = t_ramp + t.settle_s + t.print_s
    batch = len(t.strategy_list()) * (len(ctrls) + t.tolerance_batch * len(t.tolerance_controllers))
    pulses = w_star * t_end / (2 * math.pi) * int(spec["encoder"]["ppr"])
    check_budget("startup.tolerance_batch", steps=pulses, batch=batch, substeps=s.substeps,
                 trace_steps=pulses, trace_batch=batch, what=f"pulses up to {t_end:.3g} s at {w_star:g} rad/s")
    out = {"kind": "startup", "spec": spec, "baseline": baseline,
           "startup": {**t.model_dump(), "strategies": t.strategy_list()},
           "simulation": {"substeps": s.substeps, "dtype": s.dtype, "min_speed_fraction": s.min_speed_fraction,
                          "max_speed_fraction": s.max_speed_fraction},
           "target_speed_rad_s": w_star, "reference_ramp_end_s": t_ramp}
    if title is not None:
        out["title"] = title
    return out


def draw_motors(nominal: dict, table: dict, n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` motors uniformly within ± the tolerances of ``table`` about ``nominal`` (J, k, R;
    B at its nominal value): {name: array (n,)}. numpy's default_rng(seed), one draw per
    parameter in the order of :data:`TOLERANCE_FIELDS` (reproducible from the seed)."""
    rng = np.random.default_rng(int(seed))
    out = {}
    for name, tol_key in TOLERANCE_FIELDS.items():
        pct = float(table[tol_key]) / 100.0
        out[name] = float(nominal[name]) * (1.0 + pct * rng.uniform(-1.0, 1.0, int(n)))
    return out


# --------------------------------------------------------------------------- running
class _Runs:
    """Builds the scenarios and loops of the study and runs :func:`edcjax.startup.startup`."""

    def __init__(self, cfg: dict, fast: bool):
        self.cfg, self.fast = cfg, fast
        t = cfg["startup"]
        self.t = t
        self.print_s = min(t["print_s"], t["fast_print_s"]) if fast else t["print_s"]
        self.batch = min(t["tolerance_batch"], t["fast_tolerance_batch"]) if fast else t["tolerance_batch"]

    def spec(self, which: str) -> dict:
        import copy

        spec = copy.deepcopy(self.cfg["spec"])
        if which == "baseline":
            bl = dict(self.cfg["baseline"])
            kff = spec["controller"].get("feedforward_gain_V_s_per_rad")
            if kff is not None:  # both controllers share u_ff (eq. 6)
                bl["feedforward_gain_V_s_per_rad"] = kff
            spec["baseline"] = bl
        spec["simulation"] = dict(self.cfg["simulation"])
        return spec

    def scenario(self, which: str):
        from ..builder import scenario_from_spec

        dtype = "float32" if self.cfg["simulation"]["dtype"] == "float32" else None
        return scenario_from_spec(self.spec(which), "baseline" if which == "baseline" else "edc", dtype=dtype)

    def loops(self, which: str):
        """(the time-domain loop, the spatial loop after the hand-over or None)."""
        from ..loops import EventDriven, TimeDomain

        t, sim = self.t, self.cfg["simulation"]
        common = {"solver": t["solver"], "rtol": float(t["rtol"]), "atol": float(t["atol"]),
                  "min_speed_fraction": sim["min_speed_fraction"], "max_speed_fraction": sim["max_speed_fraction"]}
        if which == "baseline":
            return TimeDomain(update="sample", sample_period_s=float(self.cfg["baseline"]["sample_period_s"]),
                              **common), None
        return (TimeDomain(update="pulse", **common),
                EventDriven(substeps=int(sim["substeps"]), min_speed_fraction=sim["min_speed_fraction"],
                            max_speed_fraction=sim["max_speed_fraction"]))

    def startup(self, which: str, strategy: str):
        from ..startup import StartUp

        return StartUp(**startup_kwargs(self.t, strategy, handover=which != "baseline"))

    def run(self, which: str, strategy: str, sc=None):
        """One start-up (``sc``: the nominal scenario, or a batch); (result, wall seconds)."""
        import jax

        from ..startup import startup

        sc = self.scenario(which) if sc is None else sc
        loop, spatial = self.loops(which)
        t0 = time.perf_counter()
        res = startup(sc, self.startup(which, strategy), loop, print_s=self.print_s, spatial_loop=spatial)
        jax.block_until_ready(jax.tree.leaves(res))
        return res, time.perf_counter() - t0

    def batch_scenario(self, which: str):
        """The nominal scenario stacked ``batch + 1`` times, the plant's motor the nominal one
        (scenario 0) and then the ``batch`` drawn ones (the controller's K_ff and K_a stay
        nominal: module docstring, item 3); (the batch, {parameter: values (batch + 1,)})."""
        import equinox as eqx
        import jax.numpy as jnp

        from ..scenario import stack

        sc = self.scenario(which)
        nominal = self.cfg["spec"]["motor"]
        drawn = draw_motors(nominal, self.t, self.batch, self.t["tolerance_seed"])
        motors = {k: np.concatenate([[float(nominal[k])], v]) for k, v in drawn.items()}
        big = stack([sc] * (self.batch + 1))
        dtype = jnp.asarray(sc.plant.motor.inertia_kgm2).dtype
        big = eqx.tree_at(lambda s: (s.plant.motor.inertia_kgm2, s.plant.motor.torque_constant_Nm_per_A,
                                     s.plant.motor.resistance_ohm), big,
                          tuple(jnp.asarray(motors[k], dtype) for k in TOLERANCE_FIELDS))
        return big, motors


def _metrics_row(metrics, i: int | None = None) -> dict:
    """The StartupMetrics fields (scenario ``i`` of a batch) as floats."""
    row = {}
    for name in METRICS:
        v = np.asarray(getattr(metrics, name), dtype=float)
        row[name] = float(v if i is None else v.reshape(-1)[i])
    return row


TRACE_FIELDS = ("pulse", "phase", "t_s", "theta_rad", "omega_rad_s", "current_before_A", "current_after_A",
                "u_before_V", "u_V", "position_error_rad", "reference_speed_rad_s")
"""The :class:`edcjax.startup.StartupTrace` columns the tables and figures read."""


def trace_frame(res, i: int | None = None):
    """The start-up's one trace (scenario ``i`` of a batch) as a DataFrame of its valid rows
    (the pulses of that run; a batch pads every scenario to one length, ``trace.valid``)."""
    import pandas as pd

    tr = res.trace
    cols = {}
    for name in TRACE_FIELDS + ("valid",):
        v = getattr(tr, name, None)
        if v is None:
            continue
        v = np.asarray(v)
        if i is not None:
            v = v.reshape(-1, v.shape[-1])[i]
        cols[name] = v
    valid = cols.pop("valid", None)
    frame = pd.DataFrame(cols)
    if valid is not None:
        frame = frame[np.asarray(valid, bool)]
    return frame.reset_index(drop=True)


def _handover(res, frame, i: int | None = None) -> tuple[float, int]:
    """(time, pulse) of the hand-over, one definition with :attr:`StartupResult.handover_pulse`
    (docs/startup.md §4): the pulse k_h at which the spatial loop took over, i.e. the LAST
    time-domain pulse (the spatial rows are k_h + 1, …), and its time t_(k_h); (NaN, -1)
    without a hand-over (``handover_pulse < 1``: none, or the time domain failed).

    A result without ``handover_pulse`` (not a StartupResult) falls back on the trace: the
    last row before the first spatial-phase (2) row."""
    k_h = getattr(res, "handover_pulse", None)
    if k_h is not None:
        k = int(np.asarray(k_h).reshape(-1)[0 if i is None else i])
        if k < 1:
            return math.nan, -1
        if "pulse" in frame:
            at = np.nonzero(frame["pulse"].to_numpy() == k)[0]
            return (float(frame["t_s"].iloc[int(at[0])]) if len(at) else math.nan), k
        return math.nan, k
    if "phase" not in frame:
        return math.nan, -1
    idx = np.nonzero(frame["phase"].to_numpy() == 2)[0]
    if not len(idx) or idx[0] < 1:
        return math.nan, -1
    j = int(idx[0]) - 1
    return float(frame["t_s"].iloc[j]), int(frame["pulse"].iloc[j]) if "pulse" in frame else j


def _print_start_s(res, frame, strategy: str, cfg: dict, i: int | None = None) -> float:
    """t_print of docs/startup.md §4 (the time the reference reaches ω_*, plus settle_s): the
    metrics' own if they carry it, else read off the trace's reference speed, else (strategy
    "edc", the profile unanchored) the profile's ramp end plus settle_s."""
    from ..plots_startup import print_start_s

    own = getattr(res.metrics, "print_start_s", None)
    if own is not None:
        return float(np.asarray(own, dtype=float).reshape(-1)[0 if i is None else i])
    settle = float(cfg["startup"]["settle_s"])
    v = print_start_s(frame, cfg["target_speed_rad_s"], settle)
    if math.isnan(v) and strategy == "edc":
        v = cfg["reference_ramp_end_s"] + settle
    return v


def _status(res, i: int | None = None) -> int:
    s = getattr(res, "status", None)
    if s is None:
        s = getattr(getattr(res, "summary", None), "status", None)
    if s is None:
        return 0
    s = np.asarray(s).reshape(-1)
    return int(s[0 if i is None else i])


def _covered(res, i: int | None = None) -> bool:
    """The run's rows reached the end of its window (StartupResult.window_covered)."""
    v = getattr(res, "window_covered", None)
    return True if v is None else bool(np.asarray(v).reshape(-1)[0 if i is None else i])


def _quantiles(frame, cols):
    import pandas as pd

    rows = []
    for c in cols:
        v = frame[c].to_numpy(dtype=float)
        ok = v[np.isfinite(v)]

        def q(p, ok=ok):
            return float(np.quantile(ok, p)) if len(ok) else math.nan

        rows.append({"metric": c, "n_finite": int(len(ok)), "n": int(len(v)), "min": q(0.0), "q05": q(0.05),
                     "median": q(0.5), "q95": q(0.95), "max": q(1.0),
                     "mean": float(np.mean(ok)) if len(ok) else math.nan})
    return pd.DataFrame(rows)


def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Run the three items of the module docstring and write their tables and figures."""
    import jax
    import pandas as pd

    if cfg["simulation"]["dtype"] == "float64" and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)  # the CLI does this; direct callers may not
    from .. import plots_startup as ps
    from ..progress import track

    t0 = time.perf_counter()
    runs = _Runs(cfg, fast)
    t = cfg["startup"]
    ctrls, strategies = list(t["controllers"]), list(t["strategies"])
    if fast:
        strategies = list(t["fast_strategies"] or strategies[:1])
    w_star = cfg["target_speed_rad_s"]
    spec = cfg["spec"]
    limit = spec["controller"].get("voltage_limit_V")

    # 1. the nominal runs, both controllers and strategies; 2. the batch over motor
    # tolerances, one vmapped call per controller and strategy of tolerance_controllers,
    # with the nominal motor as its scenario 0 (one compilation serves both; row 0 is the
    # nominal run, excluded from the distribution).
    rows, traces = [], {}
    scen_rows, ev_rows = [], []
    for c, s in track([(c, s) for c in ctrls for s in strategies], "startup: runs", unit="run",
                      label=lambda cs: f"{cs[0]} {cs[1]}"):
        if c in t["tolerance_controllers"]:
            big, motors = runs.batch_scenario(c)
            res, wall = runs.run(c, s, big)
            res2, wall_second = runs.run(c, s, big)  # compiled: the throughput
            del res2
            n_pulses = []
            for i in range(runs.batch + 1):
                fr = trace_frame(res, i)
                t_h, k_h = _handover(res, fr, i)
                n_pulses.append(len(fr))
                scen_rows.append({"controller": c, "strategy": s, "scenario": i, "nominal": i == 0,
                                  **{k: float(v[i]) for k, v in motors.items()}, **_metrics_row(res.metrics, i),
                                  "handover_time_s": t_h, "handover_pulse": k_h, "n_pulses": len(fr),
                                  "status": _status(res, i), "window_covered": _covered(res, i)})
            ev_rows.append({"controller": c, "strategy": s, "batch": runs.batch + 1,
                            "pulses_min": int(min(n_pulses)), "pulses_max": int(max(n_pulses)),
                            "pulses_mean": float(np.mean(n_pulses)), "first_call_s": wall,
                            "compiled_call_s": wall_second,
                            "throughput_scenarios_per_s": (runs.batch + 1) / wall_second})
            idx = 0
        else:
            res, wall = runs.run(c, s)
            idx = None
        fr = trace_frame(res, idx)
        t_h, k_h = _handover(res, fr, idx)
        rows.append({"controller": c, "strategy": s, **_metrics_row(res.metrics, idx),
                     "print_start_s": _print_start_s(res, fr, s, cfg, idx), "handover_time_s": t_h,
                     "handover_pulse": k_h, "n_pulses": int(len(fr)), "status": _status(res, idx),
                     "window_covered": _covered(res, idx), "wall_s": wall})
        traces[(c, s)] = fr
    metrics = pd.DataFrame(rows)
    tol_rows = []
    scen = pd.DataFrame(scen_rows)
    drawn = scen[~scen["nominal"]] if len(scen) else scen
    for (c, s), g in (drawn.groupby(["controller", "strategy"]) if len(drawn) else []):
        q = _quantiles(g, METRICS + ("handover_time_s",))
        q.insert(0, "strategy", s)
        q.insert(0, "controller", c)
        tol_rows.append(q)
    tol = pd.concat(tol_rows, ignore_index=True) if tol_rows else pd.DataFrame()
    events = pd.DataFrame(ev_rows)

    # ---- the report
    ref = spec["reference"]
    bl = cfg.get("baseline") or {}
    out.text(
        "## Start-up from standstill (issue 21; docs/startup.md §4)\n\n"
        f"From θ = 0, ω = 0, i = 0 to ω_* = {w_star:g} rad/s: the reference ramps from standstill in "
        f"{cfg['reference_ramp_end_s']:.3g} s ({ref.get('shape', 'linear')}), under a {limit:g} V supply limit; "
        f"printing starts {t['settle_s']:g} s after the reference reaches ω_* and lasts {runs.print_s:g} s"
        f"{' (shortened by --fast)' if fast else ''}. "
        + ("H_c2 (eq. 9, 1 PPR) runs in the diffrax time-domain loop (an event at every pulse, "
           f"{t['solver']}, rtol {t['rtol']:g}) until the first pulse at ω ≥ {t['handover_fraction']:g} ω_*, then in "
           "the spatial scan, one trace. " if "Hc2" in ctrls else "")
        + (f"The observer-based baseline ({bl.get('ppr', 12)} PPR, {1 / bl.get('sample_period_s', 4e-3):.4g} Hz) "
           "runs the whole start-up in the time-domain loop (sample updates). " if "baseline" in ctrls else "")
        + "Strategies: " + "; ".join(f"`{s}`: {STRATEGY_LABEL[s]}" for s in strategies)
        + f" (speed estimate `{t['speed_estimate']}`, first pulse after {t['first_pulse_fraction']:g} of a "
        "pulse distance).")
    out.table("metrics", metrics,
              "Start-up metrics (docs/startup.md §4): time_to_band_s = the first pulse time after which "
              "|ω − ω_*| ≤ 1 % ω_* at every later pulse of the run (NaN: never); it depends on the window: "
              "the run ends with the printing window, ω may still drift at its end, and a longer print_s can "
              "move it later (or to NaN); overshoot_pct = 100 (max ω − ω_*)/ω_*; "
              "peak_current_A / peak_voltage_V = max |i| and |u| over the run; print_position_error_rad = e_θ "
              "at the first pulse at or after the start of printing; print_deviation_rad = max |e_θ − mean| "
              f"over the printing window (spec {SPEC_DEVIATION_RAD:g} rad); handover_pulse = "
              "StartupResult.handover_pulse, the last pulse of the time-domain loop (the spatial scan's rows "
              "start at the next pulse), handover_time_s = that pulse's time (H_c2; -1 / NaN: no hand-over); "
              "n_pulses = trace rows (encoder pulses: 1 PPR for H_c2, 12 PPR for the baseline); "
              "window_covered: the rows reach the end of the printing window; wall_s includes compilation (and, "
              "for a controller of the tolerance batch, the batch: its run is the batch's scenario 0). Each "
              "controller's e_θ is read at its own encoder's pulses.")
    _parquet(out, "traces", pd.concat([fr.assign(controller=c, strategy=s) for (c, s), fr in traces.items()],
                                      ignore_index=True))
    out.figure("startup_speed_error", ps.speed_error_plot(traces, CONTROLLER_LABEL, w_star, SPEC_DEVIATION_RAD,
                                                          metrics),
               "Start-up in the style of the paper's figs 6–7, per strategy (columns): the speed ω and the "
               "reference ω_r (dashed) against time; the position error e_θ = θ_r − θ (eq. 5) over the whole "
               "run; and over the printing window with the ± spec band about its mean. Dotted: the hand-over "
               "to the spatial scan (H_c2; at handover_time_s, the last time-domain pulse); "
               "dash-dot: the start of printing. The first point of each line is the rest "
               "state at t = 0, the others are the encoder's pulses.")
    out.figure("startup_drive", ps.drive_plot(traces, CONTROLLER_LABEL, limit),
               "Voltage u and armature current i against time during the start-up, per strategy: at every pulse "
               "the value just before and just after the update, joined by lines (the current evolves between "
               "the pulses, and the table's peak_current_A is taken over every solver segment, its dense output "
               "included, docs/startup.md §4, so it can lie above the plotted points); before the first "
               "pulse the voltage is the feed-forward K_a a_r(0) (edc) or the open-loop ramp; dashed: the "
               "supply limit.")
    if len(scen):
        out.text(f"### Motor tolerances\n\n{runs.batch} motors drawn uniformly within ±"
                 f"{t['tolerance_inertia_pct']:g} % (J), ±{t['tolerance_torque_constant_pct']:g} % (k), "
                 f"±{t['tolerance_resistance_pct']:g} % (R) of the data sheet (seed {t['tolerance_seed']}); the "
                 "controller is the nominal one (K_ff, K_a of the data sheet). Each controller and strategy is "
                 "one vmapped start-up call over the batch; every scenario has its own pulse count "
                 "(tolerance_events).")
        out.table("tolerance_metrics", tol,
                  "Distribution of the start-up metrics over the motor batch (quantiles over the finite values; "
                  "n_finite < n: NaN metrics, e.g. never inside the ±1 % band).")
        out.table("tolerance_events", events,
                  "The vmapped batches: pulses per scenario (min/mean/max: each scenario's own event count, "
                  "handled under vmap by masking), the wall time of the first call (with compilation) and "
                  "of a second (compiled) call, and the throughput of the compiled call.")
        _parquet(out, "tolerance_scenarios", scen)
        out.figure("tolerance_distribution", ps.tolerance_plot(drawn, METRICS, CONTROLLER_LABEL, SPEC_DEVIATION_RAD),
                   "Start-up metrics over the motor tolerances: one histogram per metric, per controller and "
                   "strategy.")
    for _, r in metrics.iterrows():
        for m in METRICS + ("handover_time_s",):
            out.value(f"{r['controller']}.{r['strategy']}.{m}", float(r[m]))
    for _, r in events.iterrows():
        out.value(f"tolerance.{r['controller']}.{r['strategy']}.throughput_scenarios_per_s",
                  float(r["throughput_scenarios_per_s"]))
    out.value("wall_s", time.perf_counter() - t0)
    out.text(_headline(metrics, tol, events, w_star))


def _parquet(out, name: str, frame) -> None:
    import io

    from ..output import atomic_write_bytes

    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    atomic_write_bytes(out.root / "tables" / f"{name}.parquet", buf.getvalue())


def _fmt_ms(x: float) -> str:
    return "never" if not math.isfinite(x) else f"{1e3 * x:.4g} ms"


def _headline(metrics, tol, events, w_star) -> str:
    """The section's closing paragraph, read from the tables."""
    lines = ["### Headline numbers", ""]
    for _, r in metrics.iterrows():
        lines.append(f"- {CONTROLLER_LABEL[r['controller']]}, `{r['strategy']}`: within ±1 % of {w_star:g} rad/s "
                     f"after {_fmt_ms(r['time_to_band_s'])}, overshoot {r['overshoot_pct']:.3g} %, peak current "
                     f"{r['peak_current_A']:.3g} A, peak voltage {r['peak_voltage_V']:.3g} V; e_θ at the start of "
                     f"printing {r['print_position_error_rad']:.4g} rad, deviation over printing "
                     f"{r['print_deviation_rad']:.4g} rad (spec {SPEC_DEVIATION_RAD:g})"
                     + (f"; hand-over at {_fmt_ms(r['handover_time_s'])}" if math.isfinite(r["handover_time_s"])
                        else "") + ("" if r["status"] == 0 else f"; **status {int(r['status'])}**") + ".")
    if len(tol):
        for (c, s), g in tol.groupby(["controller", "strategy"]):
            d = g[g["metric"] == "print_deviation_rad"].iloc[0]
            b = g[g["metric"] == "time_to_band_s"].iloc[0]
            lines.append(f"- Motor tolerances, {CONTROLLER_LABEL[c]}, `{s}`: deviation {d['min']:.4g}–{d['max']:.4g} "
                         f"rad (median {d['median']:.4g}), time to ±1 % {_fmt_ms(b['min'])}–{_fmt_ms(b['max'])} "
                         f"({int(b['n_finite'])} of {int(b['n'])} reach the band).")
    for _, r in events.iterrows():
        lines.append(f"- Vmapped batch {r['controller']} `{r['strategy']}`: {int(r['batch'])} start-ups in "
                     f"{r['compiled_call_s']:.3g} s compiled ({r['throughput_scenarios_per_s']:.3g} scenarios/s; "
                     f"first call {r['first_call_s']:.3g} s), {r['pulses_min']}–{r['pulses_max']} pulses each.")
    return "\n".join(lines)

"""Monte Carlo robustness analysis: scenario spaces, sampling on the device, sharded sweeps.

A **scenario space** is a config's shared scenario tables (``[motor]``, ``[encoder]``,
``[reference]``, ``[controller]``, ``[baseline]``, ``[disturbance]``, ``[simulation]``) in
which any numeric leaf may be a random variable (``{distribution = ...}``, or a ``pct``/
``abs`` tolerance around a nominal; :mod:`edcjax.schema.variables`), the structural
leaves (:data:`STRUCTURAL`: PPR, sub-steps, the spectrum's number of sines) may be lists
(each value a grid axis and its own compiled group), and the generators (a random
spectrum ``[disturbance.spectrum]``, slot errors ``encoder.slot_errors``) are random
variables of the same kind; plus the sweep's own ``[montecarlo]`` table. Every scenario
id is run with every controller of ``montecarlo.controllers`` (H_c1, H_c2 and the
observer-based baseline) in every group it reads, on the *same* plant and disturbance (a
paired comparison). Each controller's feed-forward K_ff (eq. 6) and the baseline's
observer model use the **nominal** motor (every random leaf at its nominal); the plant is
the drawn one.

The package follows a sweep from its config to its tables; each module's docstring says
more:

- :mod:`~edcjax.montecarlo.config`: the space's derivation (random leaves, groups, one
  validated nominal spec per group, support ends against the field bounds) and
  ``[montecarlo]`` (pydantic, no JAX: the CLI checks a config without importing JAX);
- :mod:`~edcjax.montecarlo.space`: :class:`MonteCarloSpace`, the validated space and what
  follows from it (sweep hash, windows, row keys, columns, speed bins, CPU load);
- :mod:`~edcjax.montecarlo.sampling`: each id's leaves, drawn on the device per leaf path
  and reproducible by id, and the batched scenarios built from them by the one builder;
- :mod:`~edcjax.montecarlo.chunks`: the chunks of ids and their Parquet files with
  integrity records;
- :mod:`~edcjax.montecarlo.sweep`: the jitted chunk program, dispatch, resume, multi-host
  (:func:`run_sweep`) and :func:`rerun`;
- :mod:`~edcjax.montecarlo.aggregation`: the per-scenario table (:func:`collect`) and the
  per (controller, group) × speed-bin table (:func:`aggregate`).

Every public name of these modules is importable from here (``edcjax.montecarlo.run_sweep``).
They are imported lazily (PEP 562, as in :mod:`edcjax`): importing this package, or
``edcjax.montecarlo.config``, does not import JAX.

Example (``run_sweep(space, "results/mc")`` would run it; ``rerun(space, 3)`` re-runs id 3):
    >>> from edcjax.montecarlo import MonteCarloSpace
    >>> space = MonteCarloSpace.from_config({
    ...     "montecarlo": {"n_scenarios": 100, "chunk_size": 32, "controllers": ["Hc2", "baseline"]},
    ...     "reference": {"speed_rad_s": {"distribution": "uniform", "min": 200.0, "max": 500.0}},
    ...     "encoder": {"ppr": [1, 4]},
    ...     "controller": {"kd": {"distribution": "uniform", "pct": 10.0}},
    ...     "simulation": {"settle_s": 0.2, "print_s": 0.3}})
    >>> space.n_chunks, space.row_keys, space.windows(1)   # (pulses, settle), (samples, settle)
    (4, (('Hc2', 0), ('Hc2', 1), ('baseline', 0)), ((160, 64), (125, 50)))
"""

_LAZY = {
    **dict.fromkeys(
        ("CONTROLLERS", "FAST_LIMITS", "LANE_PAD", "MAX_SCENARIOS", "MAX_SPEED_RAD_S", "MOTOR_KEYS",
         "QUANTILE_SENTINEL", "SCENARIO_TABLES", "SLOT_ERROR_TRUNCATE_SIGMA", "SPECTRUM_SHAPES",
         "SPEC_DEVIATION_RAD", "STRUCTURAL", "Group", "MonteCarloTable", "Variable", "derive",
         "frequency_grid", "psd_Nm2_per_rad_per_rad", "spectrum_amplitudes_Nm", "stream_name",
         "validate_space", "windows"), "config"),
    **dict.fromkeys(("SLOT_ERROR_COLUMNS", "SPEED", "MonteCarloSpace", "load_space"), "space"),
    **dict.fromkeys(("GridSpectrumDisturbance", "sample_parameters", "scenario", "scenario_spec",
                     "scenarios", "scenarios_from_values"), "sampling"),
    **dict.fromkeys(("CHUNK_META_KEY", "chunk_ids", "chunks_for_process"), "chunks"),
    **dict.fromkeys(("SweepResult", "rerun", "run_sweep"), "sweep"),
    **dict.fromkeys(("TIMING_AGGREGATE_COLUMNS", "aggregate", "collect", "worst_ids"), "aggregation"),
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # cache: the next access is a plain attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = sorted(_LAZY)

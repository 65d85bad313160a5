"""Experiment kinds run by ``edcjax run CONFIG.toml --out DIR``.

Each kind is a module here with two functions:

- ``validate(config: dict) -> dict``: check the whole TOML config (raising
  :class:`edcjax.config.ConfigError` naming the dotted key) and return a normalised
  config. Nothing is compiled before this succeeds.
- ``run(cfg: dict, out: edcjax.output.Output, *, fast: bool = False) -> None``: run the
  experiment, writing tables and figures through ``out``. ``fast`` shrinks sizes for CI.
"""

from __future__ import annotations

import importlib

KINDS = {
    "paper": "edcjax.jobs.paper",
    "simulate": "edcjax.jobs.simulate",
    "linear": "edcjax.jobs.linear",
    "compare": "edcjax.jobs.compare",
    "cpu-load": "edcjax.jobs.cpu_load",
    "delay-sweep": "edcjax.jobs.delay_sweep",
    "montecarlo": "edcjax.jobs.montecarlo",
    "tune": "edcjax.jobs.tune",
    "worstcase": "edcjax.jobs.worstcase",
    "pwm": "edcjax.jobs.pwm",
    "encoder-errors": "edcjax.jobs.encoder_errors",
    "timing": "edcjax.jobs.timing",
    "startup": "edcjax.jobs.startup",
    "speed-profile": "edcjax.jobs.speed_profile",
}


def job_module(kind: str):
    """Import the module that implements experiment kind ``kind``."""
    return importlib.import_module(KINDS[kind])

"""edcjax: JAX batch simulator and Monte Carlo robustness analyser for event-driven motor control.

Reproduces and extends Sandee, Heemels, Hulsenboom and van den Bosch, *Analysis and
experimental validation of a sensor-based event-driven controller*: a DC motor with a
1-pulse-per-revolution encoder, controlled at every pulse, simulated in the spatial
(angle) domain as a fixed-step ``jax.lax.scan``.
"""

# The public names are imported lazily (PEP 562): ``edcjax.config`` and the CLI's
# validation path must not import JAX, so that a bad config is answered in well under a
# second. ``edcjax.simulate`` and friends import their module (and JAX) on first use.
_LAZY = {
    "ConstantSpeed": "scenario",
    "DiscreteTF": "controllers",
    "Disturbance": "disturbances",
    "EDCResult": "spatial",
    "MotorParams": "motor",
    "ObserverPD": "observer",
    "PAPER_MOTOR": "motor",
    "Scenario": "scenario",
    "ScheduledPD": "controllers",
    "Status": "status",
    "TimeDrivenResult": "timedriven",
    "baseline_scenario": "timedriven",
    "hc1": "controllers",
    "hc2": "controllers",
    "simulate": "spatial",
    "simulate_timedriven": "timedriven",
    "stack": "scenario",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'edcjax' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # cache: the next access is a plain attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__version__ = "0.1.0"

__all__ = [
    "ConstantSpeed",
    "DiscreteTF",
    "Disturbance",
    "EDCResult",
    "MotorParams",
    "ObserverPD",
    "PAPER_MOTOR",
    "Scenario",
    "ScheduledPD",
    "Status",
    "TimeDrivenResult",
    "baseline_scenario",
    "hc1",
    "hc2",
    "simulate",
    "simulate_timedriven",
    "stack",
]

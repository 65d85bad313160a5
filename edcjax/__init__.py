"""edcjax: JAX batch simulator and Monte Carlo robustness analyser for event-driven motor control.

Reproduces and extends Sandee, Heemels, Hulsenboom and van den Bosch, *Analysis and
experimental validation of a sensor-based event-driven controller*: a DC motor with a
1-pulse-per-revolution encoder, controlled at every pulse, simulated in the spatial
(angle) domain as a fixed-step ``jax.lax.scan``.

The architecture, in the shape of ``diffrax.diffeqsolve``::

    scenario = Scenario(plant=..., encoder=..., controller=..., actuator=...,
                        disturbance=..., reference=...)        # edcjax.scenario: a pytree
    result = simulate(scenario, EventDriven(substeps=4),       # edcjax.loops: how to solve
                      Window.from_seconds(print_s=5, settle_s=2))
    result.to_pandas()                                         # edcjax.result

``TimeDriven(sample_period_s=4e-3)`` runs the same scenario as the sampled baseline.
"""

# The public names are imported lazily (PEP 562): ``edcjax.config`` and the CLI's
# validation path must not import JAX, so that a bad config is answered in well under a
# second. ``edcjax.simulate`` and friends import their module (and JAX) on first use.
_LAZY = {
    "Actuator": "scenario",
    "ConstantSpeed": "scenario",
    "Encoder": "scenario",
    "Plant": "scenario",
    "Scenario": "scenario",
    "stack": "scenario",
    "SpeedProfile": "profiles",
    "Controller": "controllers",
    "DiscreteTF": "controllers",
    "GainTablePD": "controllers",
    "ScheduledPD": "controllers",
    "hc1": "controllers",
    "hc2": "controllers",
    "ObserverPD": "observer",
    "Disturbance": "disturbances",
    "MotorParams": "motor",
    "PAPER_MOTOR": "motor",
    "PWMDrive": "drive",
    "EventDriven": "loops",
    "TimeDriven": "loops",
    "TimeDomain": "loops",
    "Window": "loops",
    "Result": "result",
    "SaveAt": "result",
    "Summary": "result",
    "Trace": "result",
    "simulate": "simulation",
    "simulate_batch": "simulation",
    "scenario_from_spec": "builder",
    "Status": "status",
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


__version__ = "0.4.0"

__all__ = sorted(_LAZY)

"""edcjax: JAX batch simulator and Monte Carlo robustness analyser for event-driven motor control.

Reproduces and extends Sandee, Heemels, Hulsenboom and van den Bosch, *Analysis and
experimental validation of a sensor-based event-driven controller*: a DC motor with a
1-pulse-per-revolution encoder, controlled at every pulse, simulated in the spatial
(angle) domain as a fixed-step ``jax.lax.scan``.
"""

from .controllers import DiscreteTF as DiscreteTF
from .controllers import ScheduledPD as ScheduledPD
from .controllers import hc1 as hc1
from .controllers import hc2 as hc2
from .disturbances import Disturbance as Disturbance
from .motor import PAPER_MOTOR as PAPER_MOTOR
from .observer import ObserverPD as ObserverPD
from .motor import MotorParams as MotorParams
from .scenario import ConstantSpeed as ConstantSpeed
from .scenario import Scenario as Scenario
from .scenario import stack as stack
from .spatial import EDCResult as EDCResult
from .spatial import simulate as simulate
from .status import Status as Status
from .timedriven import TimeDrivenResult as TimeDrivenResult
from .timedriven import baseline_scenario as baseline_scenario
from .timedriven import simulate_timedriven as simulate_timedriven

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

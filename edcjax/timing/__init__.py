"""Real-time timing of the controller's updates, to the level of TrueTime and JitterTime (issue 20).

Lecture 6.2: the computational delay of a digital controller is "shorter but unknown"; it
depends on the processor, the I/O and the other work the CPU does. Lecture 6.2.3: holding the
output back to a fixed instant ("exactly one sample delay") makes it known again. TrueTime
(Lund: Cervin, Henriksson, Ohlin et al.) simulates the kernel behind this — tasks, priorities,
execution times, interrupts; Jitterbug/JitterTime (Cervin; Pazzaglia et al.) evaluate control
loops under random delays, lost samples and controls, overruns and clock drift. This package
holds the data model shared by the loops, the scipy references and the analysis:

- :class:`ExecutionTime`: the execution time C_j of update j, drawn per update (constant,
  uniform, ±3σ normal, cut exponential, discrete, or a given sequence), reparametrised so that
  it is differentiable in its parameters; :func:`execution_time_from_cpuload` derives the base
  from :mod:`edcjax.cpuload`'s operation counts.
- :class:`Task`, :class:`TaskSet`, :func:`response_time_analysis`: periodic tasks under
  fixed-priority preemptive scheduling and their classic worst-case response times;
  :class:`Interference`: the exact finish time of an update preempted by the more urgent tasks.
- :class:`UpdateTiming`: execution time + interference + the output policy ("asap" or
  "fixed") + the overrun policy ("skip", "abort", "queue") + seed.
- :class:`PulseFaults`: missed and spurious encoder pulses and a plausibility window.

The clock (drift in ppm, timer wrap-around) is in :class:`edcjax.scenario.Encoder`.

**Modelled**: per-update execution-time jitter; preemption by more urgent periodic tasks with
exact (event-by-event) interference from their actual release pattern, offsets included;
release at the interrupt (event-driven: the pulse; baseline: the sample instant); output at the
finish or at a fixed instant; overruns with three policies; missed and spurious pulses and
their detection; timer quantisation, wrap-around and controller-clock drift.

**NOT modelled** (each would lengthen or spread the delay; the results are optimistic by that
much): caches and pipelines (execution times are what the distribution says, not history
dependent); DMA and bus contention (no cycle stealing); blocking by lower-priority tasks'
critical sections or interrupt-disabled regions (no priority inversion, no ceiling protocols);
the interrupt entry/exit and nesting cost of a preemption (context switches are free; the
ISR's own entry/exit is inside its execution time when it comes from the CPU-load model); the
CPU-clock drift of execution times (≤ 1e-4 relative, neglected); release jitter of the
competing tasks (they are strictly periodic); sporadic or aperiodic competing tasks; multiple
cores.

Periods and offsets of the tasks are rationalised to 1 µs (the hyperperiod is the lcm on that
grid; more than 10⁶ releases per hyperperiod are refused).
"""

from .execution import DISTRIBUTIONS, ExecutionTime, execution_time_from_cpuload
from .tasks import Interference, Task, TaskSet, response_time_analysis
from .update import OUTPUT_POLICIES, OVERRUN_POLICIES, PulseFaults, UpdateTiming

__all__ = [
    "DISTRIBUTIONS",
    "OUTPUT_POLICIES",
    "OVERRUN_POLICIES",
    "ExecutionTime",
    "Interference",
    "PulseFaults",
    "Task",
    "TaskSet",
    "UpdateTiming",
    "execution_time_from_cpuload",
    "response_time_analysis",
]

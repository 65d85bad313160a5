"""Shared test setup: x64 on (unless a test is about float32), hypothesis profiles.

Profiles (pick one with ``--hypothesis-profile=NAME`` or ``HYPOTHESIS_PROFILE=NAME``):

- ``ci`` (the default, and always under ``CI``): derandomized, so a failure is reproducible.
  The examples it picks still change between hypothesis versions, so the strategies must
  be such that *every* example is a valid case (physical ranges, no subnormal or
  overflowing magnitudes): a test may not pass only because of which examples one
  hypothesis version happens to draw.
- ``random``: the same settings, not derandomized and without the example database, so
  ``--hypothesis-seed=N`` picks the examples. Use it to check that the strategies do not
  depend on the generator: ``for N in 0 1 2 …; do pytest … --hypothesis-profile=random
  --hypothesis-seed=$N; done``.
- ``dev``: random, with the example database (replays past failures first).

Each test's own ``@settings`` fixes its ``max_examples``; ``HYPOTHESIS_EXAMPLES_FACTOR``
(a positive number, default 1) multiplies it, to shake out rare corners now and then
(e.g. ``HYPOTHESIS_EXAMPLES_FACTOR=10 … --hypothesis-profile=random``).
"""

import atexit
import gc
import os
import shutil
import tempfile

import jax
import pytest
from hypothesis import HealthCheck, settings

jax.config.update("jax_enable_x64", True)

# Compile each XLA program once per session: the suite's cost is compiling (XLA:CPU compiling
# the loops is 3/4 or more of a simulating module's time), and the same program was compiled
# again after every module's release below, or under another static argument that lowers to
# the same program (e.g. EventDriven(substeps=3) and EventDriven(substeps=3, substep_unroll=64)).
# JAX's persistent cache keys an entry by the program text, the compile options and the
# jax/XLA versions, so a hit is the executable a compile would have produced. Only programs
# that took >= 0.5 s to compile are written (reading back a small one costs more than
# compiling it). The cache is a temporary directory, removed at exit, unless
# JAX_COMPILATION_CACHE_DIR names one (then a rerun reuses it: README "Tests").
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _cache_dir = tempfile.mkdtemp(prefix="edcjax-tests-xla-")
    atexit.register(shutil.rmtree, _cache_dir, ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", _cache_dir)
if not os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# The JAX tests compile on their first example and run for seconds on a loaded machine:
# no deadline, and the timing health checks off (they would fail by machine, not by code).
_COMMON = {
    "deadline": None,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
    "print_blob": True,
}
settings.register_profile("ci", derandomize=True, **_COMMON)
settings.register_profile("random", derandomize=False, database=None, **_COMMON)
settings.register_profile("dev", derandomize=False, **_COMMON)
settings.load_profile("ci" if os.environ.get("CI") else os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    One pytest process compiles many hundreds of XLA programs (every loop structure, window
    and batch shape of the suite), and each keeps its JIT-compiled code mapped. Late in a
    full run, XLA:CPU's compiler crashed (a segfault, then an abort, both while compiling
    the delayed time-driven loop in tests/test_timedriven_delay.py after ~500 earlier
    tests; the same file alone, or with its neighbours, passes). A program that a later module needs
    again is read back from the session's compilation cache (above), not recompiled, so
    releasing them per module costs little and keeps the process as a fresh one would be.
    """
    yield
    jax.clear_caches()
    gc.collect()


def pytest_collection_modifyitems(config, items):
    """Scale each hypothesis test's max_examples by HYPOTHESIS_EXAMPLES_FACTOR (default 1)."""
    factor = float(os.environ.get("HYPOTHESIS_EXAMPLES_FACTOR", "1"))
    if factor <= 0:
        raise pytest.UsageError(f"HYPOTHESIS_EXAMPLES_FACTOR must be > 0, got {factor}")
    if factor == 1:
        return
    for item in items:
        fn = getattr(item, "obj", None)
        inner = getattr(getattr(fn, "hypothesis", None), "inner_test", None)
        own = getattr(fn, "_hypothesis_internal_use_settings", None)
        if inner is None:
            continue
        if own is None:  # hypothesis keeps a test's settings here (3.x to 6.175 at least)
            raise pytest.UsageError("HYPOTHESIS_EXAMPLES_FACTOR: cannot find the settings "
                                    f"of {item.nodeid} in this hypothesis version")
        fn._hypothesis_internal_use_settings = settings(
            own, max_examples=max(1, round(own.max_examples * factor))
        )

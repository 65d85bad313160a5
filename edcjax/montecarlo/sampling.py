"""Drawing the scenarios: each id's leaves, sampled on the device, and its batched Scenario.

:func:`sample_parameters` draws the random leaves of any ids, :func:`scenarios` /
:func:`scenario` build the batched (or single) :class:`~edcjax.scenario.Scenario` of one
(controller, group) from them, and :func:`scenarios_from_values` builds them with given
leaf values in place of the drawn ones (traceable in those values: the hook of ``tune``
and ``worstcase``). There is ONE builder: each scenario is the nominal spec of its
(controller, group) with the drawn leaves substituted, built by
:func:`edcjax.builder.scenario_from_spec` under ``vmap`` over the ids. A drawn spectrum is
realised on its static frequency grid (:class:`~edcjax.disturbances.GridSpectrumDisturbance`,
fast under ``vmap``).

**Reproducibility.** Scenario ``i`` draws leaf ``P`` from
``fold_in(fold_in(key(seed), i), crc32(stream_name(P)))`` (:func:`_tag`,
:func:`~edcjax.montecarlo.config.stream_name`), on the device: adding a leaf never changes
the draws of the others, and the leaves that 0.1/0.2 drew keep their stream names, so
today's sweeps reproduce their draws. The seeds of the per-update execution times and the
per-pulse faults (``controller.timing.seed``, ``encoder.fault_seed``, … when the spec has
them, :data:`~edcjax.montecarlo.config.PER_SCENARIO_SEEDS`) are drawn the same way, on the
stream of their path with the config's seed folded in, so that every scenario has its own
timing. Results do not depend on how the ids are cut into
chunks, nor on the device count, and any scenario can be re-run alone (:func:`scenario`,
:func:`edcjax.montecarlo.rerun`). They are even *bit*-identical: every batch of ids is
padded (by repeating its last id, :func:`_pad_ids`) to the same size, a multiple of
``LANE_PAD · n_devices`` (:func:`_padded_size`), so each scenario is computed by the same
vectorised machine code whatever its position in a chunk. (XLA:CPU may compute a batch of
one, or the remainder of a vector loop, with other instructions, which changes the last
bits; tests/test_montecarlo.py checks chunk sizes 1, 7, N and 1 vs 2 devices.)

Why a module of its own: what a scenario *is* (its draws and its pytree) is independent
of how many are run and where their rows go; the tuner and the worst-case search build
their batches from :func:`scenarios` / :func:`scenarios_from_values` without any sweep.
"""

from __future__ import annotations

import copy
import math
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from ..config import parse_key_path
from ..disturbances import GridSpectrumDisturbance
from ..schema.scenario import MAX_SEED
from .config import CONTROLLERS, LANE_PAD, PER_SCENARIO_SEEDS, SLOT_ERROR_TRUNCATE_SIGMA, _get, _has
from .space import MAX_SPEED, SPEED, MonteCarloSpace, profile_columns

__all__ = ["GridSpectrumDisturbance", "sample_parameters", "scenario", "scenario_spec", "scenarios",
           "scenarios_from_values"]

_LEVEL = "disturbance.spectrum.level_scale"
_PHASE = "disturbance.spectrum.phase_rad"
_AMPLITUDE = "disturbance.spectrum.amplitude_Nm"
_LOAD = "disturbance.load_Nm"


def _tag(name: str) -> int:
    """A fixed 31-bit tag per stream: adding a leaf never shifts the others' streams."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def _dtype():
    return jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32


def _draw(rv: dict, key, i, dtype):
    """One draw of a normalised random variable (:mod:`edcjax.schema.variables`)."""
    d = rv["distribution"]
    if "delta" in rv:  # tolerance: nominal + δ·U(−1, 1) or nominal + δ·N(0, 1) truncated
        if d == "uniform":
            z = jax.random.uniform(key, (), dtype, -1.0, 1.0)
        else:
            t = rv["truncate_sigma"]
            z = jax.random.truncated_normal(key, -t, t, (), dtype)
        return jnp.asarray(rv["nominal"], dtype) + rv["delta"] * z
    if d == "fixed":
        return jnp.asarray(rv["value"], dtype)
    if d == "uniform":
        return jax.random.uniform(key, (), dtype, rv["min"], rv["max"])
    if d == "loguniform":
        return jnp.exp(jax.random.uniform(key, (), dtype, math.log(rv["min"]), math.log(rv["max"])))
    if d == "normal":
        t = rv["truncate_sigma"]
        return rv["mean"] + rv["std"] * jax.random.truncated_normal(key, -t, t, (), dtype)
    values = jnp.asarray(rv["values"], dtype)
    if d == "grid":
        return values[i % values.shape[0]]
    if rv.get("weights") is not None:
        w = np.asarray(rv["weights"], np.float64)
        return values[jax.random.choice(key, values.shape[0], (), p=jnp.asarray(w / w.sum(), dtype))]
    return values[jax.random.randint(key, (), 0, values.shape[0])]


def _slot_errors(gen: dict, ppr: int, key, dtype):
    """(ε (PPR,), φ): ε_j = rms·z_j + a·sin(2πj/PPR + φ), z_j ~ N(0, 1) truncated at ±3."""
    rms, ecc, phase = gen["rms_rad"], gen["eccentricity_rad"], gen["eccentricity_phase_rad"]
    eps = jnp.zeros((ppr,), dtype)
    if rms > 0:
        t = SLOT_ERROR_TRUNCATE_SIGMA
        eps = rms * jax.random.truncated_normal(key("slot_errors_rad"), -t, t, (ppr,), dtype)
    if ecc > 0:
        phi = (jax.random.uniform(key("eccentricity_phase_rad"), (), dtype, 0.0, 2.0 * math.pi)
               if phase == "random" else jnp.asarray(phase, dtype))
        j = jnp.arange(ppr, dtype=dtype)
        eps = eps + ecc * jnp.sin((2.0 * math.pi / ppr) * j + phi)
    else:
        phi = jnp.zeros((), dtype)  # no eccentricity: its phase is moot
    return eps, phi


def _draw_one(space: MonteCarloSpace, group: int, i, dtype, base_key):
    """(leaves, derived): scenario ``i``'s drawn leaves by spec path, and derived columns."""
    key = jax.random.fold_in(base_key, i)

    def k(name):
        return jax.random.fold_in(key, _tag(name))

    spec = space.specs[group]
    leaves, derived = {}, {}
    for v in space.variables:
        if v.structural:
            continue
        if v.path in ("encoder.slot_errors", "baseline.slot_errors"):
            which = v.path.split(".")[0]
            if not (v.rv["rms_rad"] > 0 or v.rv["eccentricity_rad"] > 0):
                continue  # all zero: the ideal encoder (the fast path)
            eps, phase = _slot_errors(v.rv, spec[which]["ppr"], lambda n, s=v.stream: k(f"{s}.{n}"), dtype)
            leaves[f"{which}.slot_errors_rad"] = eps
            prefix = "" if which == "encoder" else "baseline_"
            derived[prefix + "slot_error_rms_rad"] = jnp.sqrt(jnp.mean(eps * eps))
            derived[prefix + "slot_error_max_abs_rad"] = jnp.max(jnp.abs(eps))
            derived[prefix + "eccentricity_phase_rad"] = phase
            continue
        leaves[v.path] = _draw(v.rv, k(v.stream), i, dtype)
    if space.is_profile:
        # Every entry of the profile is a leaf (drawn, or the nominal's); the speed column is
        # the final speed and MAX_SPEED the highest (derived: the spec has neither key).
        for path in profile_columns(spec["reference"]):
            if path not in leaves:
                leaves[path] = jnp.asarray(_get(spec, path), dtype)
        speeds = [leaves[f"reference.speeds_rad_s[{j}]"] for j in range(len(spec["reference"]["speeds_rad_s"]))]
        derived[SPEED] = speeds[-1]
        derived[MAX_SPEED] = jnp.max(jnp.stack(speeds))
    for path in ((_LOAD,) if space.is_profile else (SPEED, _LOAD)):
        if path not in leaves:
            leaves[path] = jnp.asarray(_get(spec, path), dtype)
    for path in PER_SCENARIO_SEEDS:
        # The per-update / per-pulse draws of each scenario: its own seed from its key (so
        # scenarios differ), the config's seed folded in (so changing it changes every draw).
        if _has(spec, path):
            sk = jax.random.fold_in(k(path), np.uint32(_get(spec, path)))
            leaves[path] = jax.random.randint(sk, (), 0, MAX_SEED, dtype=jnp.int32)
    c = space.config
    if c["inject_stall_ids"]:
        injected = jnp.any(i == jnp.asarray(np.asarray(c["inject_stall_ids"], np.uint32)))
    else:
        injected = jnp.zeros((), bool)
    leaves[_LOAD] = jnp.where(injected, jnp.asarray(c["inject_stall_load_Nm"], dtype), leaves[_LOAD])
    sp = space.spectra[group]
    if sp is not None:
        base = np.asarray(spec["disturbance"]["spectrum"]["base_amplitude_Nm"])
        leaves[_PHASE] = jax.random.uniform(k("spectrum.phase_rad"), (base.size,), dtype, 0.0, 2.0 * math.pi)
        scale = leaves.get(_LEVEL, jnp.asarray(sp["level_scale"]["nominal"], dtype))
        derived["spectrum_rms_Nm"] = scale * jnp.asarray(math.sqrt(0.5 * float(np.sum(base ** 2))), dtype)
    derived["injected"] = injected
    return leaves, derived


def _set(tree, path: str, value) -> None:
    parts = parse_key_path(path)
    node = tree
    for part in parts[:-1]:
        node = node[part]
    node[parts[-1]] = value


def _build_one(space: MonteCarloSpace, controller: str, group: int, leaves: dict, dtype):
    """One scenario: the nominal spec of (controller, group) with ``leaves`` substituted,
    built by the one builder (leaves may be traced)."""
    from ..builder import scenario_from_spec

    spec = copy.deepcopy(space.specs[group])
    if controller != "baseline":
        spec["controller"]["type"] = controller
    for path, value in leaves.items():
        if path not in (_LEVEL, _PHASE, _AMPLITUDE) and not (space.is_profile and path == SPEED):
            _set(spec, path, value)
    sp = spec["disturbance"]["spectrum"]
    if _AMPLITUDE in leaves:
        amp = leaves[_AMPLITUDE]
    elif _LEVEL in leaves:
        amp = leaves[_LEVEL] * jnp.asarray(sp["base_amplitude_Nm"], dtype)
    else:
        amp = jnp.asarray(sp["amplitude_Nm"], dtype)
    sp["amplitude_Nm"] = amp
    sp["phase_rad"] = leaves.get(_PHASE, jnp.asarray(sp["phase_rad"], dtype))
    sc = scenario_from_spec(spec, "baseline" if controller == "baseline" else "edc")
    if space.config["simulation"]["dtype"] == "float32":
        sc = sc.astype(jnp.float32)
    return sc


def _generator(space: MonteCarloSpace, pairs: tuple, groups: tuple = ()):
    """A jitted ``ids → ({group: parameters}, {(controller, group): batched Scenario})``.

    Everything is generated on the device; with several local devices the outputs are
    constrained to the batch sharding, so the simulators' ``shard_batch`` moves nothing.
    """
    pairs = tuple(pairs)
    groups = tuple(sorted(set(groups) | {g for _, g in pairs}))
    key = (pairs, groups)
    if key not in space._generators:
        n_dev = jax.local_device_count()
        seed = np.uint32(space.config["seed"])

        @jax.jit
        def generate(ids):
            dtype = _dtype()
            base = jax.random.key(seed)
            params, scs = {}, {}
            for g in groups:
                leaves, derived = jax.vmap(lambda i, g=g: _draw_one(space, g, i, dtype, base))(ids)
                params[g] = {**leaves, **derived}
                for name, gg in pairs:
                    if gg == g:
                        scs[(name, g)] = jax.vmap(
                            lambda lv, name=name, g=g: _build_one(space, name, g, lv, dtype))(leaves)
            out = (params, scs)
            if n_dev > 1:
                from jax.sharding import NamedSharding, PartitionSpec

                from ..sharding import batch_mesh

                out = jax.lax.with_sharding_constraint(
                    out, NamedSharding(batch_mesh(), PartitionSpec("batch")))
            return out

        space._generators[key] = generate
    return space._generators[key]


def _padded_size(n: int, chunk_size: int) -> int:
    n_dev = jax.local_device_count()
    unit = LANE_PAD * n_dev
    return -(-max(n, chunk_size, 1) // unit) * unit


def _pad_ids(ids, size: int) -> np.ndarray:
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    if ids.size == 0:
        raise ValueError("no scenario ids given")
    out = np.empty(size, dtype=np.uint32)
    out[: ids.size] = ids
    out[ids.size:] = ids[-1]
    return out


def _device_ids(ids_u32: np.ndarray):
    from jax.sharding import NamedSharding, PartitionSpec

    from ..sharding import batch_mesh

    if jax.local_device_count() == 1:
        return jnp.asarray(ids_u32)
    return jax.device_put(ids_u32, NamedSharding(batch_mesh(), PartitionSpec("batch")))


def _check_ids(space: MonteCarloSpace, ids: np.ndarray) -> None:
    if ids.size and (ids.min() < 0 or ids.max() >= space.n_scenarios):
        raise ValueError(f"scenario ids must be in [0, {space.n_scenarios}), got "
                         f"{ids.min() if ids.min() < 0 else ids.max()}")


def _check_group(space: MonteCarloSpace, controller: str | None, group: int) -> None:
    if not 0 <= int(group) < len(space.groups):
        raise ValueError(f"group must be in [0, {len(space.groups)}), got {group}")
    if controller is not None and int(group) not in space.groups_of(controller):
        raise ValueError(f"{controller} does not run group {group} (its groups: "
                         f"{list(space.groups_of(controller))}: it does not read "
                         f"{[p for p in space.axes if p not in space.axes_of(controller)]})")


def _check_controller(space: MonteCarloSpace, controller: str) -> None:
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {list(CONTROLLERS)}, got {controller!r}")


def _ids(space: MonteCarloSpace, ids) -> np.ndarray:
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    _check_ids(space, ids)
    return ids


def sample_parameters(space: MonteCarloSpace, ids, group: int = 0) -> dict[str, np.ndarray]:
    """The drawn leaves (by dotted path: ``reference.speed_rad_s``, ``motor.inertia_kgm2``,
    ``disturbance.spectrum.phase_rad`` (n, n_sines), ``encoder.slot_errors_rad`` (n, PPR) …)
    and the derived columns (``spectrum_rms_Nm``, ``slot_error_rms_rad``, ``injected`` …) of
    the given ids in ``group`` (host arrays)."""
    ids = _ids(space, ids)
    _check_group(space, None, group)
    size = _padded_size(ids.size, 1)
    p, _ = _generator(space, (), (int(group),))(_device_ids(_pad_ids(ids, size)))
    return {k: np.asarray(v)[: ids.size] for k, v in p[int(group)].items()}


def scenarios(space: MonteCarloSpace, ids, controller: str = "Hc2", group: int = 0):
    """The batched :class:`~edcjax.scenario.Scenario` of the given ids (leading axis)."""
    _check_controller(space, controller)
    ids = _ids(space, ids)
    _check_group(space, controller, group)
    pair = (controller, int(group))
    _, scs = _generator(space, (pair,))(_device_ids(_pad_ids(ids, _padded_size(ids.size, 1))))
    return jax.tree.map(lambda x: x[: ids.size], scs[pair])


def scenario(space: MonteCarloSpace, i: int, controller: str = "Hc2", group: int = 0):
    """Scenario ``i`` alone (unbatched), exactly as the sweep samples it."""
    return jax.tree.map(lambda x: x[0], scenarios(space, [int(i)], controller, group))


def scenarios_from_values(space: MonteCarloSpace, ids, controller: str, values: dict,
                          group: int = 0):
    """The batched Scenario of ``ids`` with the given leaf values replacing the drawn (or
    nominal) ones: ``values`` maps dotted spec paths (``controller.kd``,
    ``controller.delay_fraction``, ``disturbance.spectrum.phase_rad`` (n, n_sines), …) to
    arrays with the ids' axis first. Traceable in ``values`` (``jax.grad`` flows through
    the scenario's leaves): the hook of ``tune`` (decision variables) and ``worstcase``
    (adversarial variables). The other leaves are the sweep's draws of those ids.
    """
    _check_controller(space, controller)
    ids = _ids(space, ids)
    _check_group(space, controller, group)
    size = _padded_size(ids.size, 1)
    p, _ = _generator(space, (), (int(group),))(_device_ids(_pad_ids(ids, size)))
    drawn = {k: v[: ids.size] for k, v in p[int(group)].items()}
    spec = space.specs[int(group)]
    leaves = {k: v for k, v in drawn.items()
              if k in (_LEVEL, _PHASE) or "." in k}  # leaves by spec path (not derived columns)
    for path, value in values.items():
        if path not in leaves and path not in (_AMPLITUDE,) and not _in_spec(spec, path):
            raise ValueError(f"{path!r} is not a leaf of this space's scenario spec")
        value = jnp.asarray(value)
        if value.shape[:1] != (ids.size,):
            raise ValueError(f"values[{path!r}] must have the ids' axis first (shape ({ids.size}, ...)), "
                             f"got {value.shape}")
        leaves[path] = value
    dtype = _dtype()
    return jax.vmap(lambda lv: _build_one(space, controller, int(group), lv, dtype))(leaves)


_OPTIONAL_LEAVES = ("controller.gain_exponent", "controller.kd_exponent", "controller.voltage_limit_V",
                    "controller.delay_fraction", "controller.delay_s", "motor.inductance_H",
                    "encoder.timer_resolution_s", "baseline.delay_s", "baseline.delay_fraction",
                    "baseline.voltage_limit_V", "baseline.timer_resolution_s")
"""Leaves the builder reads when present, so a value may be given even if the nominal
config leaves them out."""


def _in_spec(spec: dict, path: str) -> bool:
    if path in _OPTIONAL_LEAVES:
        return True
    try:
        _get(spec, path)
    except (KeyError, IndexError, TypeError):
        return False
    return True


def scenario_spec(space: MonteCarloSpace, i: int, controller: str = "Hc2", group: int = 0) -> dict:
    """Scenario ``i`` as a plain spec dict (numbers) for
    :func:`~edcjax.builder.scenario_from_spec` and the scipy reference
    (:func:`edcjax.reference.simulate_reference`), with the event-driven window of the
    sweep. The spectrum is written as ``disturbance.sine`` entries; the feed-forward is
    the nominal motor's K_ff. Drawn slot errors are *not* in the spec (the scipy reference
    has none): they are ``sample_parameters(space, [i])["encoder.slot_errors_rad"][0]``."""
    p = sample_parameters(space, [i], group)
    spec = copy.deepcopy(space.specs[int(group)])
    if controller != "baseline":
        spec["controller"]["type"] = controller
    for path, v in p.items():
        if space.is_profile and path == SPEED:
            continue  # derived (the final speed): the profile's entries are the spec's keys
        if "." in path and path not in (_LEVEL, _PHASE) and not path.endswith("slot_errors_rad"):
            x = np.asarray(v)[0]
            _set(spec, path, int(x) if np.issubdtype(x.dtype, np.integer) else float(x))
    sp = spec["disturbance"].pop("spectrum")
    scale = float(p[_LEVEL][0]) if _LEVEL in p else space.spectra[int(group)]["level_scale"]["nominal"] \
        if space.spectra[int(group)] is not None else 1.0
    if sp["freq_rad_per_rad"]:
        amp = scale * np.asarray(sp["base_amplitude_Nm"])
        spec["disturbance"]["sine"] = list(spec["disturbance"]["sine"]) + [
            {"amplitude_Nm": float(a), "freq_rad_per_rad": float(nu), "phase_rad": float(ph)}
            for a, nu, ph in zip(amp, sp["freq_rad_per_rad"], p[_PHASE][0], strict=True)]
    n, settle = space.windows(int(group))[0]
    sim = spec["simulation"]
    spec["simulation"] = {"n_pulses": n, "settle_pulses": settle, "substeps": sim["substeps"],
                          "min_speed_fraction": sim["min_speed_fraction"],
                          "max_speed_fraction": sim["max_speed_fraction"]}
    return spec

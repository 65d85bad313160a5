"""Drawing the scenarios: each id's parameters, sampled on the device, and its batched Scenario.

:func:`sample_parameters` draws the parameters of any ids, :func:`scenarios` /
:func:`scenario` build the batched (or single) :class:`~edcjax.scenario.Scenario` of one
controller from them (:func:`_build`), and :func:`scenario_spec` writes one as a spec dict
for the scipy reference. :class:`GridSpectrumDisturbance` is the disturbance those
scenarios carry: the spectrum on a static frequency grid, fast under ``vmap``.

**Reproducibility.** Scenario ``i`` draws all of its randomness from
``jax.random.fold_in(jax.random.key(seed), i)`` (each parameter from a further
``fold_in`` with a fixed tag of its name, :func:`_tag`), on the device. Results therefore
do not depend on how the ids are cut into chunks, nor on the device count, and any
scenario can be re-run alone (:func:`scenario`, :func:`edcjax.montecarlo.rerun`). They
are even *bit*-identical: every batch of ids is padded (by repeating its last id,
:func:`_pad_ids`) to the same size, a multiple of ``LANE_PAD · n_devices``
(:func:`_padded_size`), so each scenario is computed by the same vectorised machine code
whatever its position in a chunk. (XLA:CPU may compute a batch of one, or the remainder
of a vector loop, with other instructions, which changes the last bits; this was
measured, and tests/test_montecarlo.py checks chunk sizes 1, 7, N and 1 vs 2 devices.)

Why a module of its own: what a scenario *is* (its draws and its pytree) is independent
of how many are run and where their rows go; the tuner and the worst-case search build
their batches from :func:`scenarios` without any sweep.
"""

from __future__ import annotations

import math
import zlib
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..disturbances import Disturbance, SheetTrain, Sinusoids, sheet_profile
from .config import CONTROLLERS, LANE_PAD, MOTOR_KEYS, SLOT_ERROR_TRUNCATE_SIGMA
from .space import MonteCarloSpace

__all__ = ["GridSpectrumDisturbance", "sample_parameters", "scenario", "scenario_spec", "scenarios"]


class GridSpectrumDisturbance(eqx.Module):
    """d(θ) = load + Σ_i a_i sin(ν_i θ + φ_i) + one sheet train, with a *static* ν grid.

    The same torque as the equivalent :class:`~edcjax.disturbances.Disturbance`
    (:meth:`to_disturbance`), evaluated faster on the simulator's θ grid: the frequencies
    are static, so sin(ν_i θ) and cos(ν_i θ) on the grid do not depend on the scenario and
    are computed once per batch; each scenario then contributes one coefficient vector
    (a_i cos φ_i, a_i sin φ_i), and under ``vmap`` the sum becomes a single matrix
    product over the whole batch (7× faster than per-scenario sines with 32 sinusoids).

    Attributes (per scenario; arrays of shape (n_sines,) for amplitude and phase):
        load_Nm: mean load d_e. amplitude_Nm, phase_rad: a_i, φ_i.
        sheet_*: the sheet train (torque, pitch, nip length, entry/exit widths, first sheet
            position), as in :class:`~edcjax.disturbances.SheetTrain`.
        freq_rad_per_rad: ν_i (static). edge_shape: sheet edge shape, None without sheets.
    """

    load_Nm: jnp.ndarray
    amplitude_Nm: jnp.ndarray
    phase_rad: jnp.ndarray
    sheet_torque_Nm: jnp.ndarray
    sheet_pitch_rad: jnp.ndarray
    sheet_nip_length_rad: jnp.ndarray
    sheet_entry_width_rad: jnp.ndarray
    sheet_exit_width_rad: jnp.ndarray
    first_sheet_rad: jnp.ndarray
    freq_rad_per_rad: tuple[float, ...] = eqx.field(static=True, default=())
    edge_shape: str | None = eqx.field(static=True, default=None)

    def _coefficients(self, dtype):
        """(a_i cos φ_i, a_i sin φ_i): sin(ν θ + φ) = sin(ν θ) cos φ + cos(ν θ) sin φ."""
        return ((self.amplitude_Nm * jnp.cos(self.phase_rad)).astype(dtype),
                (self.amplitude_Nm * jnp.sin(self.phase_rad)).astype(dtype))

    def _sines_on_shared_grid(self, theta):
        """Σ a_i sin(ν_i θ + φ_i) for a θ grid that is the same for every scenario.

        sin(ν_i θ) and cos(ν_i θ) do not depend on the scenario; the 2-D matrix-vector
        product becomes one (N, 2c) × (2c, B) GEMM under vmap.
        """
        if not self.freq_rad_per_rad:
            return jnp.zeros_like(theta)
        nu = jnp.asarray(self.freq_rad_per_rad, theta.dtype)
        arg = theta.reshape(-1)[:, None] * nu  # (N, c)
        basis = jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)
        cs, cc = self._coefficients(theta.dtype)
        return (basis @ jnp.concatenate([cs, cc])).reshape(theta.shape)

    def _sines(self, theta):
        """Σ a_i sin(ν_i θ + φ_i) at angles that may differ per scenario (the baseline's stages).

        On a linear frequency grid ν_i = ν_0 + i Δν the terms are rotated along with
        z_i = exp(j ν_i θ) = z_0 · w^i, w = exp(j Δν θ): four trigonometric calls per angle
        instead of one per sinusoid (the rounding error grows like i · eps).
        """
        nus = self.freq_rad_per_rad
        if not nus:
            return jnp.zeros_like(theta)
        cs, cc = self._coefficients(theta.dtype)
        step = (nus[-1] - nus[0]) / (len(nus) - 1) if len(nus) > 1 else 0.0
        linear = len(nus) > 2 and all(
            abs((nus[i + 1] - nus[i]) - step) <= 1e-9 * abs(step) for i in range(len(nus) - 1))
        if not linear:
            nu = jnp.asarray(nus, theta.dtype)
            arg = theta[..., None] * nu
            return jnp.sum(cs * jnp.sin(arg) + cc * jnp.cos(arg), axis=-1)
        a0, a1 = nus[0] * theta, step * theta
        re, im = jnp.cos(a0), jnp.sin(a0)
        wr, wi = jnp.cos(a1), jnp.sin(a1)
        acc = cs[..., 0] * im + cc[..., 0] * re
        for i in range(1, len(nus)):  # static, unrolled: a chain of FMAs per scenario
            re, im = re * wr - im * wi, re * wi + im * wr
            acc = acc + cs[..., i] * im + cc[..., i] * re
        return acc

    def _sheets(self, theta):
        if self.edge_shape is None:
            return jnp.zeros_like(theta)
        # The same centred-ramp profile as SheetTrain (edge ramps centred on the edges).
        return sheet_profile(theta, self.sheet_torque_Nm, self.sheet_pitch_rad,
                             self.sheet_nip_length_rad, self.sheet_entry_width_rad,
                             self.sheet_exit_width_rad, self.first_sheet_rad, self.edge_shape)

    def torque_Nm(self, theta_rad):
        """d(θ) [N·m] at any array of angles."""
        theta = jnp.asarray(theta_rad)
        return self.load_Nm + self._sines(theta) + self._sheets(theta)

    def torque_on_grid_Nm(self, theta_start_rad, offsets_rad):
        """d on the product grid θ_k + o_j, shape (n, m): what the spatial scan consumes.

        The grid must be the same for every scenario of a batch (it is: the pulse grid).
        """
        theta = jnp.asarray(theta_start_rad)[:, None] + jnp.asarray(offsets_rad)[None, :]
        return self.load_Nm + self._sines_on_shared_grid(theta) + self._sheets(theta)

    def to_disturbance(self) -> Disturbance:
        """The equivalent :class:`~edcjax.disturbances.Disturbance` (one unbatched scenario)."""
        one = lambda x: jnp.reshape(jnp.asarray(x), (1,))
        dtype = jnp.result_type(self.load_Nm)
        if self.edge_shape is None:
            e = jnp.zeros((0,), dtype)
            sheets = SheetTrain(e, e, e, e, e, e, edge_shape=())
        else:
            sheets = SheetTrain(
                torque_Nm=one(self.sheet_torque_Nm), pitch_rad=one(self.sheet_pitch_rad),
                nip_length_rad=one(self.sheet_nip_length_rad),
                entry_width_rad=one(self.sheet_entry_width_rad),
                exit_width_rad=one(self.sheet_exit_width_rad),
                first_sheet_rad=one(self.first_sheet_rad), edge_shape=(self.edge_shape,),
            )
        return Disturbance(
            load_Nm=jnp.asarray(self.load_Nm),
            sines=Sinusoids(jnp.asarray(self.amplitude_Nm),
                            jnp.asarray(self.freq_rad_per_rad, dtype), jnp.asarray(self.phase_rad)),
            sheets=sheets,
        )


def _tag(name: str) -> int:
    """A fixed 31-bit tag per parameter: adding a parameter never shifts the others' streams."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def _draw(rv: dict, key, i, dtype):
    d = rv["distribution"]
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
    return values[jax.random.randint(key, (), 0, values.shape[0])]


def _sample_one(cfg: dict, base_amp, base_key, i, dtype):
    key = jax.random.fold_in(base_key, i)

    def k(name):
        return jax.random.fold_in(key, _tag(name))

    p: dict[str, Any] = {"speed_rad_s": _draw(cfg["speed_rad_s"], k("speed_rad_s"), i, dtype)}
    for name in MOTOR_KEYS:
        tol = cfg["tolerance"][name]
        nominal = jnp.asarray(cfg["motor"][name], dtype)
        if tol["distribution"] == "uniform":
            delta = jax.random.uniform(k("motor." + name), (), dtype, -1.0, 1.0)
        elif tol["distribution"] == "normal":
            t = tol["truncate_sigma"]
            delta = jax.random.truncated_normal(k("motor." + name), -t, t, (), dtype)
        else:
            delta = jnp.zeros((), dtype)
        p[name] = nominal + tol["abs"] * delta
    if cfg["inject_stall_ids"]:
        injected = jnp.any(i == jnp.asarray(np.asarray(cfg["inject_stall_ids"], np.uint32)))
    else:
        injected = jnp.zeros((), bool)
    load = _draw(cfg["load_Nm"], k("load_Nm"), i, dtype)
    p["load_Nm"] = jnp.where(injected, jnp.asarray(cfg["inject_stall_load_Nm"], dtype), load)
    p["injected"] = injected
    sh = cfg["sheets"]
    if sh is not None:
        p["sheet_torque_Nm"] = _draw(sh["torque_Nm"], k("sheets.torque_Nm"), i, dtype)
        p["first_sheet_rad"] = _draw(sh["first_sheet_rad"], k("sheets.first_sheet_rad"), i, dtype)
        p["sheet_pitch_rad"] = (jnp.asarray(sh["pitch_rad"], dtype) if sh["pitch_rad"] is not None
                                else p["speed_rad_s"] * (60.0 / sh["pages_per_min"]))
    else:
        z = jnp.zeros((), dtype)
        p.update(sheet_torque_Nm=z, first_sheet_rad=z, sheet_pitch_rad=z + 1.0)
    sp = cfg["spectrum"]
    if sp is not None:
        scale = _draw(sp["level_scale"], k("spectrum.level_scale"), i, dtype)
        p["spectrum_scale"] = scale
        p["amplitude_Nm"] = scale * jnp.asarray(base_amp, dtype)
        p["phase_rad"] = jax.random.uniform(k("spectrum.phase_rad"), (len(base_amp),), dtype,
                                            0.0, 2.0 * math.pi)
        p["spectrum_rms_Nm"] = scale * jnp.asarray(math.sqrt(0.5 * float(np.sum(base_amp ** 2))), dtype)
    else:
        z = jnp.zeros((), dtype)
        p.update(spectrum_scale=z, amplitude_Nm=jnp.zeros((0,), dtype),
                 phase_rad=jnp.zeros((0,), dtype), spectrum_rms_Nm=z)
    enc = cfg.get("encoder")
    if enc is not None:
        # Two encoders, two independent streams (tags encoder.edc.*, encoder.baseline.*).
        for prefix, which in (("", "edc"), ("baseline_", "baseline")):
            eps, phase = _slot_errors(enc, cfg[which]["ppr"], lambda n, w=which: k(f"encoder.{w}.{n}"),
                                      dtype)
            p[prefix + "slot_errors_rad"] = eps
            p[prefix + "slot_error_rms_rad"] = jnp.sqrt(jnp.mean(eps * eps))
            p[prefix + "slot_error_max_abs_rad"] = jnp.max(jnp.abs(eps))
            p[prefix + "eccentricity_phase_rad"] = phase
    return p


def _slot_errors(enc: dict, ppr: int, key, dtype):
    """(ε (PPR,), φ): ε_j = rms·z_j + a·sin(2πj/PPR + φ), z_j ~ N(0, 1) truncated at ±3."""
    rms, ecc, phase = enc["slot_error_rms_rad"], enc["eccentricity_rad"], enc["eccentricity_phase_rad"]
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


def _generator(space: MonteCarloSpace, controllers: tuple[str, ...]):
    """A jitted ``ids → (parameters, {controller: batched Scenario})`` for this space.

    Everything is generated on the device; with several local devices the outputs are
    constrained to the batch sharding, so the simulators' ``shard_batch`` moves nothing.
    """
    key = tuple(controllers)
    if key not in space._generators:
        cfg, amp = space.config, space.base_amplitude_Nm
        n_dev = jax.local_device_count()

        @jax.jit
        def generate(ids):
            dtype = jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32
            base = jax.random.key(np.uint32(cfg["seed"]))
            p = jax.vmap(lambda i: _sample_one(cfg, amp, base, i, dtype))(ids)
            out = (p, {name: _build(space, p, name) for name in key})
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


def sample_parameters(space: MonteCarloSpace, ids) -> dict[str, np.ndarray]:
    """The sampled parameters of the given ids (host arrays), as in the per-scenario table."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    _check_ids(space, ids)
    size = _padded_size(ids.size, 1)
    p, _ = _generator(space, ())(_device_ids(_pad_ids(ids, size)))
    return {k: np.asarray(v)[: ids.size] for k, v in p.items()}


def _check_ids(space: MonteCarloSpace, ids: np.ndarray) -> None:
    if ids.size and (ids.min() < 0 or ids.max() >= space.n_scenarios):
        raise ValueError(f"scenario ids must be in [0, {space.n_scenarios}), got "
                         f"{ids.min() if ids.min() < 0 else ids.max()}")


def _broadcast(tree, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), tree)


def _build(space: MonteCarloSpace, p: dict, controller: str):
    """A batched Scenario (leading axis = len of the sampled arrays) for one controller."""
    from ..controllers import hc1, hc2
    from ..motor import MotorParams
    from ..observer import ObserverPD
    from ..scenario import ConstantSpeed, Encoder, Plant, Scenario

    cfg = space.config
    n = p["speed_rad_s"].shape[0]
    dtype = p["speed_rad_s"].dtype
    nominal = MotorParams(**cfg["motor"])
    plant = MotorParams(**{k: p[k] for k in MOTOR_KEYS})
    sh = cfg["sheets"] or {"nip_length_rad": 1.0, "entry_width_rad": 1.0, "exit_width_rad": 1.0,
                           "edge_shape": None}
    full = lambda v: jnp.full((n,), v, dtype)
    dist = GridSpectrumDisturbance(
        load_Nm=p["load_Nm"], amplitude_Nm=p["amplitude_Nm"], phase_rad=p["phase_rad"],
        sheet_torque_Nm=p["sheet_torque_Nm"], sheet_pitch_rad=p["sheet_pitch_rad"],
        sheet_nip_length_rad=full(sh["nip_length_rad"]),
        sheet_entry_width_rad=full(sh["entry_width_rad"]),
        sheet_exit_width_rad=full(sh["exit_width_rad"]),
        first_sheet_rad=p["first_sheet_rad"],
        freq_rad_per_rad=space.freq_rad_per_rad if cfg["spectrum"] is not None else (),
        edge_shape=sh["edge_shape"],
    )
    if controller == "baseline":
        b = cfg["baseline"]
        ctrl = ObserverPD(
            observer_position_gain=b["observer_position_gain"],
            observer_velocity_gain_per_s=b["observer_velocity_gain_per_s"],
            kp_V_per_rad=b["kp_V_per_rad"], kd_V_s_per_rad=b["kd_V_s_per_rad"],
            model=nominal, sample_period_s=b["sample_period_s"],
        )
        ppr = b["ppr"]
    else:
        e = cfg["edc"]
        conv = {k: e[k] for k in ("error_time_unit_s", "schedule_speed_unit_rad_s", "sign")}
        make = hc1 if controller == "Hc1" else hc2
        ctrl = make(e[controller.lower()]["kp"], e[controller.lower()]["kd"], **conv)
        ppr = e["ppr"]
    # The feed-forward is the nominal motor's K_ff (what the controller was designed with).
    ctrl = eqx.tree_at(lambda c: c.feedforward_gain_V_s_per_rad, ctrl,
                       float(nominal.feedforward_gain_V_s_per_rad), is_leaf=lambda x: x is None)
    ctrl = _broadcast(jax.tree.map(lambda x: jnp.asarray(x, dtype), ctrl), n)
    # Drawn slot errors (batch, PPR) are the encoder's; none (or all zero): the ideal encoder.
    eps = None
    if space.slot_errors:
        eps = p["baseline_slot_errors_rad" if controller == "baseline" else "slot_errors_rad"]
    res = None
    if controller == "baseline" and float(cfg["baseline"]["timer_resolution_s"]) > 0:
        res = full(float(cfg["baseline"]["timer_resolution_s"]))
    sc = Scenario(
        plant=Plant(motor=plant, initial_speed_rad_s=p["speed_rad_s"]),
        encoder=Encoder(ppr=ppr, slot_errors_rad=eps, timer_resolution_s=res),
        controller=ctrl, disturbance=dist, reference=ConstantSpeed(p["speed_rad_s"]),
    )
    if space.config["simulation"]["dtype"] == "float32":
        sc = sc.astype(jnp.float32)
    return sc


def _check_controller(space: MonteCarloSpace, controller: str) -> None:
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {list(CONTROLLERS)}, got {controller!r}")


def scenarios(space: MonteCarloSpace, ids, controller: str = "Hc2"):
    """The batched :class:`~edcjax.scenario.Scenario` of the given ids (leading axis)."""
    _check_controller(space, controller)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    _check_ids(space, ids)
    _, scs = _generator(space, (controller,))(_device_ids(_pad_ids(ids, _padded_size(ids.size, 1))))
    return jax.tree.map(lambda x: x[: ids.size], scs[controller])


def scenario(space: MonteCarloSpace, i: int, controller: str = "Hc2"):
    """Scenario ``i`` alone (unbatched), exactly as the sweep samples it."""
    return jax.tree.map(lambda x: x[0], scenarios(space, [int(i)], controller))


def scenario_spec(space: MonteCarloSpace, i: int) -> dict:
    """Scenario ``i`` as a spec dict for :func:`~edcjax.builder.scenario_from_spec` and the scipy reference
    (:func:`edcjax.reference.simulate_reference`), with controller H_c2 and the event-driven
    window of the sweep. The feed-forward is the nominal motor's K_ff.

    Encoder slot errors (``[montecarlo.encoder]``) are *not* in the spec: neither the
    scenario schema (``encoder`` has only ``ppr``) nor the scipy reference
    (:mod:`edcjax.reference`) model them. The scenario's drawn ε are
    ``sample_parameters(space, [i])["slot_errors_rad"][0]`` (deterministic by id), to be
    set as the scenario's ``encoder.slot_errors_rad``."""
    p = sample_parameters(space, [i])
    cfg = space.config
    speed = float(p["speed_rad_s"][0])
    sines = [{"amplitude_Nm": float(a), "freq_rad_per_rad": float(nu), "phase_rad": float(ph)}
             for a, nu, ph in zip(p["amplitude_Nm"][0], space.freq_rad_per_rad, p["phase_rad"][0],
                                  strict=True)]
    sheets = []
    if cfg["sheets"] is not None:
        sh = cfg["sheets"]
        sheets = [{"pages_per_min": speed * 60.0 / float(p["sheet_pitch_rad"][0]),
                   "torque_Nm": float(p["sheet_torque_Nm"][0]),
                   "nip_length_rad": sh["nip_length_rad"], "entry_width_rad": sh["entry_width_rad"],
                   "exit_width_rad": sh["exit_width_rad"],
                   "first_sheet_rad": float(p["first_sheet_rad"][0]), "edge_shape": sh["edge_shape"]}]
    from ..motor import MotorParams

    e = cfg["edc"]
    n, settle = space.edc_window
    return {
        "motor": {k: float(p[k][0]) for k in MOTOR_KEYS},
        "encoder": {"ppr": e["ppr"]},
        "reference": {"speed_rad_s": speed},
        "controller": {"type": "Hc2", "kp": e["hc2"]["kp"], "kd": e["hc2"]["kd"],
                       "error_time_unit_s": e["error_time_unit_s"],
                       "schedule_speed_unit_rad_s": e["schedule_speed_unit_rad_s"], "sign": e["sign"],
                       "feedforward_gain_V_s_per_rad":
                           float(MotorParams(**cfg["motor"]).feedforward_gain_V_s_per_rad)},
        "disturbance": {"load_Nm": float(p["load_Nm"][0]), "sine": sines, "sheets": sheets},
        "simulation": {"n_pulses": n, "settle_pulses": settle, "substeps": e["substeps"],
                       "min_speed_fraction": cfg["simulation"]["min_speed_fraction"],
                       "max_speed_fraction": cfg["simulation"]["max_speed_fraction"]},
    }

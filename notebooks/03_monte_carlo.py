# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 — Monte Carlo robustness of H_c2
#
# A batch of random scenarios — reference speed 200–500 rad/s, every motor parameter
# within ±10 % of nominal (the controller keeps the nominal feedforward), random
# disturbance amplitudes and phases, random sheet positions — run in **one vmapped
# call** of `edcjax.simulate`. The print-quality spec is a deviation
# $\max|e_\theta - \overline{e_\theta}| \le 0.25$ rad.
#
# The batch is built with the public API only: `edcjax.Scenario.build` per scenario,
# then `edcjax.stack` into one Scenario with a leading batch axis (every leaf of the
# pytree gains that axis; `batch.batch_shape` is `(N,)`). `simulate` vmaps over it; with
# `saveat=edcjax.SaveAt(trace=False)` only the per-scenario summary is kept. (For very
# large batches, `edcjax.simulate_batch` runs the same call in cache-sized blocks, sharded
# over the devices; the Monte Carlo job, `edcjax.montecarlo`, uses it.)

# %%
# %matplotlib inline
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import edcjax

FAST = os.environ.get("EDCJAX_NOTEBOOK_FAST", "0") == "1"
N_SCEN = 32 if FAST else 256
N_PULSES = 150 if FAST else 433
SETTLE = 50 if FAST else 124
SPEC_RAD = 0.25
rng = np.random.default_rng(2024)
print(f"FAST={FAST}: {N_SCEN} scenarios x {N_PULSES} pulses")

# %%
NOMINAL = edcjax.MotorParams()
nominal_kff = float(NOMINAL.feedforward_gain_V_s_per_rad)


def random_scenario(rng):
    speed = rng.uniform(200.0, 500.0)
    f = rng.uniform(0.9, 1.1, size=4)  # ±10 % on J, k, R, B
    motor = edcjax.MotorParams(
        inertia_kgm2=1.83e-4 * f[0], torque_constant_Nm_per_A=0.028 * f[1],
        resistance_ohm=1.0 * f[2], damping_Nms_per_rad=3.0e-5 * f[3])
    dist = edcjax.Disturbance.build(
        load_Nm=rng.uniform(0.0, 2e-3),
        sines=[dict(amplitude_Nm=rng.uniform(0.0, 1e-3), freq_rad_per_rad=8e-3,
                    phase_rad=rng.uniform(0, 2 * np.pi)),
               dict(amplitude_Nm=rng.uniform(0.0, 3e-4), freq_rad_per_rad=0.1,
                    phase_rad=rng.uniform(0, 2 * np.pi))],
        sheets=[dict(pages_per_min=80, torque_Nm=rng.uniform(0.0, 5e-3),
                     nip_length_rad=0.5 * speed * 60 / 80,  # half the sheet pitch
                     entry_width_rad=6.3, exit_width_rad=6.3,
                     first_sheet_rad=rng.uniform(0.0, 100.0))],
        speed_rad_s=speed)
    sc = edcjax.Scenario.build(speed_rad_s=speed, motor=motor, controller=edcjax.hc2(),
                               disturbance=dist, feedforward_gain_V_s_per_rad=nominal_kff)
    params = dict(speed_rad_s=speed, J_scale=f[0], k_scale=f[1], R_scale=f[2], B_scale=f[3])
    return sc, params


samples = [random_scenario(rng) for _ in range(N_SCEN)]
batch = edcjax.stack([s for s, _ in samples])
params = pd.DataFrame([p for _, p in samples])
print("batch shape:", batch.batch_shape)

# %%
LOOP = edcjax.EventDriven(substeps=8)
WINDOW = edcjax.Window.of(N_PULSES, SETTLE)
SUMMARY_ONLY = edcjax.SaveAt(trace=False)
t0 = time.perf_counter()
res = edcjax.simulate(batch, LOOP, WINDOW, saveat=SUMMARY_ONLY)
jax.block_until_ready(res.summary.deviation_rad)
t_first = time.perf_counter() - t0
t0 = time.perf_counter()
res = edcjax.simulate(batch, LOOP, WINDOW, saveat=SUMMARY_ONLY)
jax.block_until_ready(res.summary.deviation_rad)
t_second = time.perf_counter() - t0
print(f"first call (with compilation) {t_first:.2f} s, second call {t_second * 1e3:.1f} ms")

table = pd.concat([params, res.to_pandas()], axis=1)
table["pass"] = (table["status"] == 0) & (table["deviation_rad"] <= SPEC_RAD)
table.head(10)

# %%
fig, ax = plt.subplots(figsize=(7, 3.5))
ok = table["status"] == 0
ax.hist(table.loc[ok, "deviation_rad"], bins=20 if FAST else 40, color="C0", alpha=0.8)
ax.axvline(SPEC_RAD, color="C3", ls="--", label=f"spec {SPEC_RAD} rad")
ax.set_xlabel("deviation max|e_θ − mean e_θ| [rad]")
ax.set_ylabel("scenarios")
ax.set_title(f"{ok.sum()} of {len(table)} scenarios finished (status ok)")
ax.legend()
fig.tight_layout()

# %% [markdown]
# ## Worst case and pass rate against speed

# %%
bins = np.linspace(200.0, 500.0, 4 if FAST else 7)
table["speed_bin"] = pd.cut(table["speed_rad_s"], bins, include_lowest=True)
by_speed = table.groupby("speed_bin", observed=False).agg(
    scenarios=("deviation_rad", "size"),
    mean_deviation_rad=("deviation_rad", "mean"),
    worst_deviation_rad=("deviation_rad", "max"),
    pass_rate=("pass", "mean"),
)
by_speed

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
axes[0].scatter(table["speed_rad_s"], table["deviation_rad"], s=10, c=np.where(table["pass"], "C0", "C3"))
centres = 0.5 * (bins[:-1] + bins[1:])
axes[0].plot(centres, by_speed["worst_deviation_rad"], "k-o", ms=4, label="worst per speed bin")
axes[0].axhline(SPEC_RAD, color="C3", ls="--", label="spec")
axes[0].set_xlabel("ω_r [rad/s]")
axes[0].set_ylabel("deviation [rad]")
axes[0].legend(fontsize=8)
axes[1].bar(centres, by_speed["pass_rate"], width=0.8 * np.diff(bins))
axes[1].set_ylim(0, 1.05)
axes[1].set_xlabel("ω_r [rad/s]")
axes[1].set_ylabel(f"pass rate (deviation ≤ {SPEC_RAD} rad)")
fig.tight_layout()

# %%
summary = pd.Series({
    "scenarios": len(table),
    "status ok": int(ok.sum()),
    "pass rate": float(table["pass"].mean()),
    "median deviation [rad]": float(table["deviation_rad"].median()),
    "worst deviation [rad]": float(table["deviation_rad"].max()),
    "worst at speed [rad/s]": float(table.loc[table["deviation_rad"].idxmax(), "speed_rad_s"]),
})
summary.to_frame("value")

# %% [markdown]
# The table and the plots give the robustness picture of $H_{c2}$ under ±10 % plant
# uncertainty and random disturbances: the pass rate against the 0.25 rad spec and
# where in the 200–500 rad/s range the worst cases sit. Every number came from one
# vmapped `simulate` call; after compilation a rerun of the whole batch takes
# milliseconds.

# %% [markdown]
# ## The same study from a config: a Monte Carlo space
#
# The `montecarlo` kind (`edcjax run experiments/robustness.toml`) draws such printers
# from a config. Its scenario tables are the ones every kind reads (`[motor]`,
# `[reference]`, `[controller]`, `[disturbance]`, …), and **any numeric leaf may be a
# random variable** instead of a number: a distribution table, or a `pct`/`abs` tolerance
# around a nominal (here the paper's motor, the keys' defaults). A structural leaf such as
# `encoder.ppr` may be a list: each value is its own compiled group, in the same tables.
# Here: the ±10 % motor, the speed, a computational delay up to 0.6 of the pulse period,
# and 1 or 2 PPR. Scenario i draws leaf P from `fold_in(fold_in(key(seed), i), crc32(P))`,
# so the draws of one leaf do not depend on which other leaves are drawn, and each id is
# reproducible alone. The controller is designed on the nominal motor (K_ff of eq. 6).

# %%
from edcjax.montecarlo import MonteCarloSpace, sample_parameters, scenarios  # noqa: E402

uniform = {"distribution": "uniform"}
space = MonteCarloSpace.from_config({
    "montecarlo": {"n_scenarios": N_SCEN, "seed": 2024, "controllers": ["Hc2"]},
    "reference": {"speed_rad_s": {**uniform, "min": 200.0, "max": 500.0}},
    "motor": {k: {**uniform, "pct": 10.0} for k in
              ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm", "damping_Nms_per_rad")},
    "encoder": {"ppr": [1, 2]},
    "controller": {"delay_fraction": {**uniform, "min": 0.0, "max": 0.6}},
    "disturbance": {
        "load_Nm": {**uniform, "min": 0.0, "max": 2e-3},
        "sine": [{"amplitude_Nm": {**uniform, "min": 0.0, "max": 1e-3}, "freq_rad_per_rad": 8e-3,
                  "phase_rad": {**uniform, "min": 0.0, "max": 2 * np.pi}}],
        "sheets": [{"pages_per_min": 80.0, "nip_length_rad": 120.0,
                    "torque_Nm": {**uniform, "min": 0.0, "max": 5e-3},
                    "first_sheet_rad": {**uniform, "min": 0.0, "max": 100.0}}],
    },
    "simulation": {"settle_s": 0.2 if FAST else 2.0, "print_s": 0.4 if FAST else 5.0, "substeps": 8},
})
print(space)
pd.DataFrame([(v.path, v.rv["distribution"], v.support, v.structural) for v in space.variables],
             columns=["leaf", "distribution", "support", "structural"])

# %% [markdown]
# One vmapped `simulate` per group; the per-scenario table has a column per drawn leaf,
# named by its dotted path. Both groups see the same draws (a paired comparison).

# %%
ids = np.arange(space.n_scenarios)
rows = []
for g in space.groups_of("Hc2"):
    drawn = pd.DataFrame(sample_parameters(space, ids, group=g))
    r = edcjax.simulate(scenarios(space, ids, "Hc2", group=g), space.loop("Hc2", g),
                        space.window("Hc2", g), saveat=SUMMARY_ONLY)
    rows.append(pd.concat([drawn.assign(**space.groups[g].values), r.to_pandas()], axis=1))
mc = pd.concat(rows, ignore_index=True)
mc["pass"] = (mc["status"] == 0) & (mc["deviation_rad"] <= SPEC_RAD)
speeds = [part["reference.speed_rad_s"].to_numpy() for _, part in mc.groupby("encoder.ppr")]
assert all(np.array_equal(speeds[0], s) for s in speeds)  # paired: the same draws in every group
mc.groupby("encoder.ppr").agg(scenarios=("deviation_rad", "size"),
                              median_deviation_rad=("deviation_rad", "median"),
                              worst_deviation_rad=("deviation_rad", "max"),
                              pass_rate=("pass", "mean"))

# %%
fig, ax = plt.subplots(figsize=(7, 3.5))
for ppr, part in mc.groupby("encoder.ppr"):
    ax.scatter(part["controller.delay_fraction"], part["deviation_rad"], s=10, label=f"{ppr} PPR")
ax.axhline(SPEC_RAD, color="C3", ls="--", label="spec")
ax.set_xlabel("computational delay [fraction of the pulse period]")
ax.set_ylabel("deviation [rad]")
ax.legend(fontsize=8)
fig.tight_layout()

# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 - Beyond the article: encoder, gauge noise, delay and plant mismatch
#
# The article simulates ideal sensors, no computation delay and a perfectly known plant. The
# realism options (`docs/benchmark.md`) add what a real rig has, as a wrapper around the article's plant
# (`flexarm_jax.realism.RealisticPlant`): the controllers and the inner loop keep the nominal
# parameters, while
#
# - the motor encoder quantises the motor angle to 2 pi / N (and the speed becomes its backward
#   difference), `encoder_counts`;
# - the strain gauge adds white Gaussian noise (N m) to the coupling torque, `gauge_noise`;
# - the voltage computed at t_k is applied D samples later, `delay_samples`;
# - the true link stiffness, motor inertia and Coulomb friction are scaled, `stiffness_scale`,
#   `inertia_scale`, `friction_scale`.
#
# Every option is a traced leaf of the plant pytree, so a batch of different levels and noise
# seeds is one vmapped simulation (`realism.stack_plants` + `simulate_batch(...,
# plants_batched=True)`). The full stress test of the paper and tuned gains on the robust
# benchmark is `flexarm stress`; its table and figure are in `docs/realism.md`.
#
# **FAST mode** (`FLEXARM_FAST=1`, what `make test` sets): 3 s runs, coarser grids and two
# controllers in the sweeps.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

import flexarm_jax as fj
from flexarm_jax.realism import EFFECTS, realistic_plant, stack_plants
from flexarm_jax.style import controller_color, controller_label

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
DURATION = 3.0 if FAST else 15.0
SCENARIO = fj.make_scenario("tracking", duration=DURATION)
CONFIG = fj.SimConfig(vmax=10.0)
NAMES = ["pid", "pid-dob", "adrc", "sm-adrc"]
LABELS = {n: controller_label(n) for n in NAMES}
COLORS = {n: controller_color(n) for n in NAMES}
print("duration", DURATION, "s; FAST =", FAST)

# %% [markdown]
# ## Sweeps of noise, delay and stiffness mismatch
#
# One batched call per controller and effect: every level (and, for the noise, every seed) is
# one entry of a stacked `RealisticPlant`. The same seeds are used for every controller (common
# random numbers), so differences between controllers are not noise. A cross marks a diverged
# run (its IAE is the IAE up to the divergence).

# %%
SEEDS = [0, 1] if FAST else [0, 1, 2, 3]
SWEEPS = {
    "gauge_noise": np.geomspace(1e-5, 3e-2, 5 if FAST else 13),
    "delay_samples": np.arange(0, 4 if FAST else 6),
    "stiffness_scale": np.linspace(0.9, 1.1, 5 if FAST else 21),
}


def sweep(name, effect, values):
    seeds = SEEDS if effect == "gauge_noise" else [0]
    options = [
        {effect: int(v) if effect == "delay_samples" else float(v), "seed": s}
        for v in values
        for s in seeds
    ]
    plants = stack_plants([realistic_plant(**o) for o in options])
    m = fj.simulate_batch(
        name, None, SCENARIO, [1.0], plant=plants, plants_batched=True, config=CONFIG
    ).metrics
    iae = np.asarray(m.iae).reshape(len(values), len(seeds)).max(axis=1)
    div = np.asarray(m.diverged).reshape(len(values), len(seeds)).any(axis=1)
    return iae, div


SWEPT = ["pid-dob", "sm-adrc"] if FAST else NAMES  # FAST: two of the four controllers
fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
for ax, (effect, values) in zip(axes, SWEEPS.items(), strict=True):
    for name in SWEPT:
        iae, div = sweep(name, effect, values)
        ax.plot(values, iae, "o-", ms=3, color=COLORS[name], label=LABELS[name])
        ax.plot(values[div], iae[div], "kx", ms=8)
    ax.set_title(EFFECTS[effect].label, fontsize=10)
    ax.set_xlabel(f"{effect} ({EFFECTS[effect].unit})")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
axes[0].set_xscale("log")
axes[0].set_ylabel("IAE, tracking m = m0 (rad s)")
axes[0].legend(fontsize=8)
fig.tight_layout()
plt.show()


# %% [markdown]
# ## Sliders: one run on the realistic rig
#
# Pick a controller and set each effect; the figure shows the tip angle and the applied voltage
# against the ideal model (dashed). The defaults are the "realistic rig" (4096 counts,
# 1e-3 N m, one sample of delay).

# %%
def plot_rig(name, mass_ratio=1.0, **options):
    plant = realistic_plant(**options)
    ideal = fj.simulate(name, None, SCENARIO, mass_ratio, config=CONFIG, trace=True)
    real = fj.simulate(name, None, SCENARIO, mass_ratio, plant=plant, config=CONFIG, trace=True)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 3.4))
    t = np.asarray(ideal.trace.t)
    a1.plot(t, np.asarray(ideal.trace.ref), "k:", lw=1, label="reference")
    a1.plot(t, np.asarray(ideal.trace.theta_t), "--", color="0.5", label="ideal")
    a1.plot(t, np.asarray(real.trace.theta_t), color=COLORS[name], label="realistic")
    a2.plot(t, np.asarray(ideal.trace.voltage), "--", color="0.5", lw=0.8)
    a2.plot(t, np.asarray(real.trace.voltage), color=COLORS[name], lw=0.8)
    a1.set_ylabel("tip angle (rad)")
    a2.set_ylabel("applied voltage (V)")
    for ax in (a1, a2):
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    a1.legend(fontsize=8)
    m, m0 = real.metrics, ideal.metrics
    status = "DIVERGED" if bool(m.diverged) else "stable"
    fig.suptitle(
        f"{LABELS[name]}: IAE {float(m.iae):.4g} rad s (ideal {float(m0.iae):.4g}), {status}",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


try:
    import ipywidgets as widgets
except ImportError:
    widgets = None

RIG = {"encoder_counts": 4096, "gauge_noise": 1e-3, "delay_samples": 1}
if widgets is None:
    print("ipywidgets is not installed: static figure (pip install ipywidgets for sliders)")
    plot_rig("adrc", **RIG)
    plt.show()
else:
    boxes = {
        "name": widgets.Dropdown(options=[(LABELS[n], n) for n in NAMES], value="adrc"),
        "mass_ratio": widgets.FloatLogSlider(value=1.0, base=10, min=-1, max=1.3, step=0.01),
        "encoder_counts": widgets.Dropdown(options=[0, 1024, 4096, 16384], value=4096),
        "gauge_noise": widgets.FloatLogSlider(value=1e-3, base=10, min=-5, max=-1, step=0.1),
        "delay_samples": widgets.IntSlider(value=1, min=0, max=5),
        "stiffness_scale": widgets.FloatSlider(value=1.0, min=0.8, max=1.2, step=0.01),
        "inertia_scale": widgets.FloatSlider(value=1.0, min=0.5, max=2.0, step=0.05),
        "friction_scale": widgets.FloatSlider(value=1.0, min=0.0, max=3.0, step=0.1),
        "seed": widgets.IntSlider(value=0, min=0, max=20),
    }
    out = widgets.Output()

    def redraw(_=None):
        values = {k: w.value for k, w in boxes.items()}
        with out:
            out.clear_output(wait=True)
            plot_rig(**values)
            plt.show()

    for key, w in boxes.items():
        w.description = key
        w.continuous_update = False
        w.observe(redraw, "value")
    display(widgets.VBox([*boxes.values(), out]))
    redraw()

# %% [markdown]
# ## The stress test
#
# ```bash
# .venv/bin/flexarm stress --out docs/realism_stress.json --doc docs/realism.md
# ```
#
# runs the paper and the tuned gains (`results/tune/tuned_<controller>.json`, written by
# `make tune`) of the four controllers on the robust benchmark (six runs, 10 V, exact laws,
# float64, the worse of S = 50 and S = 100) under every effect at its stress levels and
# under the combined rig, as one batched simulation per controller and substep count, and writes
# the table and figure of `docs/realism.md`.

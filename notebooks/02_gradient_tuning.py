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
# # 02 - Gradients through the closed loop, and robust gain tuning
#
# The whole closed loop is one differentiable `jax.lax.scan`, so `jax.grad` of the tracking IAE
# with respect to the controller gains goes through every 1 ms period of the run. This notebook
#
# 1. computes $\partial\,\mathrm{IAE} / \partial\,\mathrm{gains}$ for SM-ADRC by reverse mode
#    and checks it against central finite differences;
# 2. tunes the SM-ADRC gains for the whole tip-mass range with the gradient pipeline of
#    `flexarm_jax.tuning` (screen, margin, smoothed minimax gradient polish, judge);
# 3. shows what the judge (`docs/benchmark.md`: float64, exact laws, S = 50 and 100) says of
#    the result, against the paper gains, over the masses.
#
# `make tune` runs the same pipeline at full size for every target; `make tune-compare` compares
# it with random search and CMA-ES at equal runs.
#
# **FAST mode.** With `FLEXARM_FAST=1` (what `make test` sets) the gradient check uses a 5 s
# horizon and the tuning a 3 s benchmark with few candidates and small substep counts (so its
# numbers only show the mechanics). The full version (15 s, the robust benchmark and its judge,
# 2000 candidates, 8 polish steps) takes a few minutes on two CPU cores.

# %%
import os
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64: finite differences need it

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import flexarm_jax as fj
from flexarm_jax import tuning
from flexarm_jax.style import CONTROLLER_COLORS
from flexarm_jax.tuning.config import NO_REQUIREMENTS

# %matplotlib inline

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
GRAD_DURATION = 5.0 if FAST else 15.0  # s, horizon of the gradient check
COLOR = CONTROLLER_COLORS["sm-adrc"]
print(f"FAST={FAST}  JAX {jax.__version__}  {jax.devices()}")

# %% [markdown]
# ## 1. The gradient of IAE with respect to the gains
#
# The exact model is piecewise smooth: the SM law switches with $\mathrm{sign}(s)$ and the motor
# sticks and slips with Coulomb friction, so the derivative of IAE through them is zero almost
# everywhere and says nothing about the switching. Gradients are therefore taken on the
# **smooth model**: $\mathrm{sgn}(s) \to \tanh(s/\varepsilon)$ (here $\varepsilon$ = 0.01 rad/s)
# and the friction law $w_f - \lambda\tanh(w_f/\lambda)$ (`SimConfig(friction="smooth")`). The
# gains are traced, so `jax.grad` compiles once and is then reused for any gains.
#
# Central differences $(\mathrm{IAE}(g + h) - \mathrm{IAE}(g - h)) / 2h$ need a small step:
# $|e|$ has a kink at every zero crossing of the error, and a step that moves a crossing
# across a sample changes the sum discontinuously in its derivative. A relative step of
# $10^{-6}$ in float64 stays well inside the smooth pieces.

# %%
controller = fj.SMADRC(sign="smooth", eps=0.01)
smooth_config = fj.SimConfig(friction="smooth")
scenario = fj.make_scenario("tracking", duration=GRAD_DURATION)
gains0 = controller.default_gains()
FREE = ("wc", "wo", "bhat", "eta", "lam")  # the gains the eq. 24 law uses


def iae(gains):
    return fj.simulate(controller, gains, scenario, 1.0, config=smooth_config).metrics.iae


iae_fn = jax.jit(iae)
grad_fn = jax.jit(jax.grad(iae))
jax.block_until_ready((iae_fn(gains0), grad_fn(gains0)))  # compile both
t0 = time.perf_counter()
grad = jax.block_until_ready(grad_fn(gains0))
t_grad = time.perf_counter() - t0
t0 = time.perf_counter()
value = float(iae_fn(gains0))
t_fwd = time.perf_counter() - t0

rows = ["| gain | value | dIAE/dgain, jax.grad | central difference | relative error |"]
rows.append("|---|---|---|---|---|")
errors = {}
for name in FREE:
    g = getattr(gains0, name)
    h = 1e-6 * abs(g)
    up = float(iae_fn(gains0._replace(**{name: g + h})))
    down = float(iae_fn(gains0._replace(**{name: g - h})))
    fd = (up - down) / (2 * h)
    ad = float(getattr(grad, name))
    errors[name] = abs(ad - fd) / abs(fd)
    rows.append(f"| {name} | {g:g} | {ad:.8e} | {fd:.8e} | {errors[name]:.1e} |")
print(
    f"IAE = {value:.6f} rad s over {GRAD_DURATION:g} s; one forward run {1e3 * t_fwd:.0f} ms, "
    f"the gradient of all {len(gains0)} gains {1e3 * t_grad:.0f} ms"
)
display(Markdown("\n".join(rows)))
assert max(errors.values()) < 1e-4, f"jax.grad disagrees with finite differences: {errors}"

# %% [markdown]
# ### How the finite difference depends on its step
#
# The same check for $\omega_c$ over relative steps from $10^{-10}$ to $10^{-1}$ (all the
# perturbed runs are one vmapped batch, `simulate_batch(..., gains_batched=True)`). Too small a
# step drowns in float64 rounding; too large a step crosses kinks and curvature. The reverse-mode
# gradient has neither problem.

# %%
rel_steps = np.geomspace(1e-10, 1e-1, 19)
wc0 = gains0.wc
wc = np.concatenate([wc0 * (1 + rel_steps), wc0 * (1 - rel_steps)])
batch_gains = controller.gains_type(
    **{k: np.full(wc.size, v) for k, v in gains0._asdict().items()}
)._replace(wc=wc)
batch = fj.simulate_batch(
    controller, batch_gains, scenario, np.ones(wc.size), gains_batched=True, config=smooth_config
)
values = np.asarray(batch.metrics.iae)
fd = (values[: rel_steps.size] - values[rel_steps.size :]) / (2 * wc0 * rel_steps)
fd_error = np.abs(fd - float(grad.wc)) / abs(float(grad.wc))

fig, ax = plt.subplots(figsize=(7, 4))
ax.loglog(rel_steps, np.maximum(fd_error, 1e-16), "o-", color=COLOR)
ax.axvline(1e-6, color="grey", ls="--", lw=0.8, label="step used above (1e-6)")
ax.set_xlabel("relative finite-difference step h / wc")
ax.set_ylabel("|FD - jax.grad| / |jax.grad|")
ax.set_title(f"dIAE/dwc, SM-ADRC (tanh), smooth friction, {GRAD_DURATION:g} s, float64")
ax.grid(alpha=0.3, which="both")
ax.legend()
plt.show()

# %% [markdown]
# ### The smooth objective and the exact one along one gain
#
# IAE along $\omega_c$ for the smooth model (what is differentiated), with the tangent given by
# `jax.grad` at the paper value, and for the exact model (exact sign and friction: what tuned
# gains are finally judged on).

# %%
wc_line = np.linspace(0.5 * wc0, 2.0 * wc0, 61)
line_gains = controller.gains_type(
    **{k: np.full(wc_line.size, v) for k, v in gains0._asdict().items()}
)._replace(wc=wc_line)
ones = np.ones(wc_line.size)
smooth_line = fj.simulate_batch(
    controller, line_gains, scenario, ones, gains_batched=True, config=smooth_config
).metrics
exact_line = fj.simulate_batch(
    fj.SMADRC(), line_gains, scenario, ones, gains_batched=True, config=fj.PAPER_CONFIG
).metrics

fig, ax = plt.subplots(figsize=(8, 4.5))
ax.plot(wc_line, smooth_line.iae, color=COLOR, label="smooth model (tanh sign, smooth friction)")
ax.plot(wc_line, exact_line.iae, color="black", lw=1, label="exact model (sign, stick/slip)")
tangent = value + float(grad.wc) * (wc_line - wc0)
near = np.abs(wc_line - wc0) < 0.25 * wc0
ax.plot(wc_line[near], tangent[near], "--", color="grey", label="tangent from jax.grad")
ax.plot([wc0], [value], "o", color=COLOR)
ax.set_xlabel("controller bandwidth wc (rad/s), other gains at the paper values")
ax.set_ylabel(f"IAE over {GRAD_DURATION:g} s (rad s)")
ax.set_title("SM-ADRC, tracking at nominal mass, paper preset")
ax.grid(alpha=0.3)
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## 2. Robust tuning across tip masses
#
# The robust benchmark (`docs/benchmark.md`) is `tracking` at tip-mass ratios 0.1, 0.3, 1, 4 and 18 plus the
# `varying-mass` scenario, under the realistic preset ($|V| \le 10$ V). `tuning.tune` runs
# the gradient pipeline as a sequence of stages, each batch-wide, under the deployability
# requirements of `docs/benchmark.md` (loop gain, loop delay, computation delay, stiffness,
# gain errors: constraints, not penalties) or, with them off, on the ideal model:
#
# * **screen**: scrambled Sobol candidates in the log-gain box, exact sign and friction;
# * **margin**: the best ones scored by the objective: with requirements, the nominal worst
#   IAE of the gain sets that hold every requirement case; without, the benchmark and
#   jittered plant copies at S = 10 plus the judge's own float64 runs;
# * **polish**: from the best distinct candidates, forward-mode gradients (tanh sign, exact
#   friction) averaged over perturbed copies, a minimax LP step and an Adam step (optax) on
#   the log-sum-exp of the runs, and a line search on the exact objective;
# * **global search**: CMA-ES from the best distinct gain sets so far, side by side, the worse
#   half stopping every few rounds, until its run budget is spent;
# * **refine**: a few small polish steps (the same gradient steps) from its best gain sets;
# * **judge**: float64, exact laws, the worse of S = 50 and S = 100, and a mass grid; with
#   requirements, the best judged gain set that is deployable.
#
# Here a small version of `make tune` on SM-ADRC (FAST: a short horizon, few candidates and
# the ideal model, so that it runs in seconds).

# %%
if FAST:
    overrides = {
        "benchmark": {"duration": 3.0, "mass_ratios": [0.3, 4.0]},
        "screen": {"candidates": 64, "keep": 8, "substeps": 1},
        "margin": {"copies": 1, "substeps": 2},
        "search": {"runs": 40, "popsize": 4},
        "polish": {"starts": 2, "steps": 1, "copies": 2},
        "refine": {"steps": 1},
        "judge": {"pool": 2, "substeps": [5], "grid_points": 4},
        "requirements": NO_REQUIREMENTS,
    }
else:
    overrides = {"screen": {"candidates": 2000}, "search": {"runs": 6000}}
config = tuning.load_config(overrides=overrides)
t0 = time.perf_counter()
result = tuning.tune(config, "sm-adrc", seed=0, log=print)
print(f"tuning and judging took {time.perf_counter() - t0:.1f} s")

# %% [markdown]
# ## 3. What the judge says
#
# The picked gains and their judged scores (float64, exact sign and friction) per benchmark run
# and substep count; then the IAE over the mass grid, against the paper gains.

# %%
j = result["judge"]
lines = [
    "| run | " + " | ".join(f"IAE at S = {s}" for s in j["iae"]) + " |",
    "|---|" + "---|" * len(j["iae"]),
]
for label in next(iter(j["iae"].values())):
    lines.append(f"| {label} | " + " | ".join(f"{v[label]:.4g}" for v in j["iae"].values()) + " |")
display(Markdown("\n".join(lines)))
print("gains:", {k: round(v, 4) for k, v in result["gains"].items() if k in result["free"]})
print(
    "passed:",
    j["passed"],
    " diverged:",
    j["diverged"] or "none",
    " grid diverged at:",
    j["grid_diverged"] or "none",
)
print("runs per stage:", result["budget"]["runs"])
req = result["requirements"]  # against the default requirements when tuned without them
if req is not None:
    print("deployable:", req["deployable"])
    for c in req["cases"]:
        ratios = (
            "diverges"
            if c["diverged"]
            else f"IAE x{c['iae_ratio']:.2f}, RMS V x{c['rms_ratio']:.2f}"
        )
        print(f"  {c['requirement']:34s} {'holds' if c['holds'] else 'BREAKS'} ({ratios})")

space = config.gains["sm-adrc"]
paper = tuning.judge(
    space,
    space.encode()[None],
    tuning.benchmark_cases(config.benchmark.mass_ratios),
    config.judge,
    grid_range=config.grid_range,
    vmax=10.0,
    duration=config.benchmark.duration,
    mesh=None,
    budget=tuning.Budget(),
)[0]
fig, ax = plt.subplots(figsize=(6, 3.5))
for name, jj, style in (("paper", paper, "--"), ("tuned", j, "-")):
    m, v = np.asarray(jj["grid_mass_ratios"]), np.asarray(jj["grid_iae"])
    ax.loglog(m, v, style, color=COLOR, label=f"{name} gains")
    bad = np.isin(m, jj["grid_diverged"])
    ax.plot(m[bad], v[bad], "kx")
ax.set_xlabel("tip-mass ratio m / m0")
ax.set_ylabel("IAE (rad s)")
ax.legend()
ax.set_title("tracking IAE over the mass grid (x: diverged)")
plt.show()

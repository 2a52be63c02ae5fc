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
# # 03 - Robustness sweeps: tip mass, gains, linear stability, sharding
#
# How robust are the four controllers (paper gains) to the tip mass, and which gains would be
# stable over the whole range? This notebook uses the vectorised sweep engine
# (`flexarm_jax.sweep`): every grid point is one closed-loop run, a chunk of runs is one vmapped,
# jitted `jax.lax.scan`, and chunks are split over all visible devices.
#
# 1. IAE, max $|e|$ and max $|V|$ versus the tip-mass ratio $m/m_0$ from 0.05 to 25;
# 2. 2-D stability maps over two gains (fraction of masses at which the run stays stable, and
#    the worst-case IAE over the masses);
# 3. the spectral radius of the linearised closed loop (`jax.jacfwd` of one control period)
#    versus the mass, against the simulated divergences;
# 4. a sweep sharded over the available devices, checked against the one-device result.
#
# **FAST mode.** With `FLEXARM_FAST=1` (what `make test` sets) the grids are smaller (32
# masses instead of 256, 4 x 6 x 6 points per map instead of 16 x 24 x 24, a 16 x 16 sharded
# sweep instead of 64 x 64) and the linear/simulated comparison covers ADRC only. The horizon
# stays 15 s: some divergences (PID at heavy masses, ADRC and SM-ADRC near 20 $m_0$) only show
# after 10 s, and the cost is dominated by compilation anyway. The numbers in the text are from
# the full run.

# %%
# Two CPU devices, so that the sharded sweep of section 4 has something to split over, and
# XLA:CPU's multi-output fusion, as every `flexarm` command sets them. XLA reads its flags
# when JAX starts its backend: this must run before the first JAX computation (restart the
# kernel to change it). On a GPU machine the GPUs are used instead.
import os

from flexarm_jax.host import use_all_cores

use_all_cores(2)

import time

import jax
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

from flexarm_jax import sharding, stability, sweep, sweep_plots
from flexarm_jax.style import CONTROLLER_LABELS

# %matplotlib inline

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
DURATION = 15.0  # s, the article's horizon
N_MASS = 32 if FAST else 256  # mass ratios of the 1-D sweep
MAP_MASS, MAP_GAINS = (4, 6) if FAST else (16, 24)  # map: masses x gains x gains
SHARD_GRID = (16, 16) if FAST else (64, 64)  # mass x eta points of the sharded sweep
CONTROLLERS = ("pid", "pid-dob", "adrc", "sm-adrc")
print(f"FAST={FAST}  JAX {jax.__version__}, {jax.device_count()} device(s): {jax.devices()}")

# %% [markdown]
# ## 1. Metrics versus the tip-mass ratio
#
# `make_cases` builds one *case* per controller (SM-ADRC with the exact sign and with
# $\tanh(s/\varepsilon)$, $\varepsilon$ = 0.01), all on the `tracking` scenario with the paper
# preset (no voltage limit); `run_sweep` evaluates each over the log-spaced masses. A diverged
# run ($|e| > 10$ rad) is data, not an error: it is marked with an x on the axis and left out of
# the lines.

# %%
masses = np.geomspace(0.05, 25.0, N_MASS)
cases = sweep.make_cases(
    CONTROLLERS,
    ("tracking",),
    signs=("exact", "smooth"),
    presets=("paper",),
    sm_options={"eps": 0.01},
    duration=DURATION,
)
t0 = time.perf_counter()
mass_sweep = sweep.run_sweep(cases, masses, progress=True)
print(
    f"{mass_sweep.metrics['iae'].size} runs of {DURATION:g} s in {time.perf_counter() - t0:.1f} s "
    f"on {mass_sweep.info['devices']['n_devices']} device(s)"
)
fig = sweep_plots.plot_metrics_vs_mass(mass_sweep)


# %%
def stable_interval(diverged, nominal_index):
    """Index range [lo, hi] of the contiguous stable runs around the nominal mass."""
    if diverged[nominal_index]:
        return None
    lo = hi = nominal_index
    while lo > 0 and not diverged[lo - 1]:
        lo -= 1
    while hi < diverged.size - 1 and not diverged[hi + 1]:
        hi += 1
    return lo, hi


nominal = int(np.argmin(np.abs(np.log(masses))))
lines = [
    "| case | diverged runs | stable interval around m0 (m / m0) | IAE at m0 (rad s) | "
    "worst IAE in the interval (rad s) |",
    "|---|---|---|---|---|",
]
for i, case in enumerate(mass_sweep.cases):
    div = mass_sweep.metrics["diverged"][i].astype(bool)
    iae = mass_sweep.metrics["iae"][i]
    span = stable_interval(div, nominal)
    if span is None:
        interval, worst = "diverges at m0", "-"
    else:
        lo, hi = span
        edge_lo = "" if lo == 0 else " (diverges below)"
        edge_hi = "" if hi == masses.size - 1 else " (diverges above)"
        interval = f"{masses[lo]:.3g}{edge_lo} to {masses[hi]:.3g}{edge_hi}"
        worst = f"{iae[lo : hi + 1].max():.4g}"
    name = CONTROLLER_LABELS[case["controller"]]
    name += f" ({case['sign']} sign)" if case["sign"] != "-" else ""
    lines.append(
        f"| {name} | {div.sum()} of {div.size} | {interval} | {iae[nominal]:.4g} "
        f"(m = {masses[nominal]:.3g} m0) | {worst} |"
    )
display(Markdown("\n".join(lines)))

# %% [markdown]
# With the paper gains no controller is stable over the whole range 0.05-25 $m_0$. In the full run
# (256 masses) PID and PID+DOB stay stable down to the lightest mass but diverge at heavy ones,
# PID+DOB (whose observer inverts the nominal-mass link model) from about 4.4 $m_0$ and PID from
# about 9.4 $m_0$. ADRC and SM-ADRC (both sign laws) diverge below about 0.18 $m_0$, where the
# link's control gain $c/(m L^2)$ is more than five times the $\hat b$ they were designed with,
# and again above about 21-23 $m_0$. Near the edges the IAE grows by two orders of magnitude
# before a run is flagged as diverged. Inside its stable range SM-ADRC has the lowest IAE.

# %% [markdown]
# ## 2. Stability maps over two gains
#
# For each pair of gains on a log grid, `run_sweep` simulates `tracking` at every mass of a
# log-spaced set over the robust benchmark's range 0.1-18 $m_0$ (paper preset, exact sign); the left map
# is the fraction of those masses at which the run stays stable, the right map the worst-case
# IAE over the masses (marked where some mass diverged). The star marks the paper gains. Two
# maps: ADRC over its bandwidths $(\omega_c, \omega_o)$, SM-ADRC over $(\hat b, \lambda_1)$ with
# the other gains at the paper values.

# %%
MAPS = [
    ("adrc", "wc", f"wc=1:20:{MAP_GAINS}:log", "wo", f"wo=5:200:{MAP_GAINS}:log"),
    ("sm-adrc", "bhat", f"bhat=5:300:{MAP_GAINS}:log", "lam", f"lam=0:0.2:{MAP_GAINS}"),
]
maps = {}
for controller, x, x_grid, y, y_grid in MAPS:
    case = sweep.make_cases((controller,), ("tracking",), presets=("paper",), duration=DURATION)
    grid = [f"mass_ratio=0.1:18:{MAP_MASS}:log", x_grid, y_grid]
    t0 = time.perf_counter()
    res = sweep.run_sweep(case, None, grid, progress=True)
    maps[controller] = res
    data = sweep_plots.stability_map_data(res, x, y)  # (fraction stable, worst-case IAE, ...)
    frac, worst = data[0], data[1]  # worst is not finite where some mass diverged
    xs, ys = res.axes[x], res.axes[y]
    everywhere = frac == 1.0
    lines = [
        f"{CONTROLLER_LABELS[controller]}: {res.metrics['iae'].size} runs in "
        f"{time.perf_counter() - t0:.1f} s; {everywhere.sum()} of {everywhere.size} ({x}, {y}) "
        f"pairs are stable at all {MAP_MASS} masses; the best fraction is {frac.max():.0%}"
    ]
    if everywhere.any():
        iy, ix = np.nonzero(everywhere)
        best = np.where(everywhere, worst, np.inf)
        by, bx = np.unravel_index(np.argmin(best), best.shape)
        lines.append(
            f"  stable everywhere: {x} {xs[ix].min():.3g} to {xs[ix].max():.3g}, {y} "
            f"{ys[iy].min():.3g} to {ys[iy].max():.3g}; lowest worst-case IAE "
            f"{best[by, bx]:.4g} rad s at {x} = {xs[bx]:.3g}, {y} = {ys[by]:.3g}"
        )
    print("\n".join(lines))
    fig = sweep_plots.plot_stability_map(res, x, y)
    plt.show()

# %% [markdown]
# In the full run (16 masses, 24 x 24 gain pairs) no $(\omega_c, \omega_o)$ pair keeps ADRC
# stable at every mass from 0.1 to 18 $m_0$ (at best 15 of the 16 masses), whereas 28
# $(\hat b, \lambda_1)$ pairs do so for SM-ADRC, all with $\hat b$ between about 42 and 72
# (around the paper's 56.94) and $\lambda_1 \ge 0.05$, larger than the paper's 0.02. With the
# paper gains SM-ADRC is not robust over the range (section 1), but the same law with a larger
# sliding-mode gain is, on this grid: robustness over the masses is a question of tuning
# (notebook 02) as much as of the control law. This is the paper preset; the robust benchmark
# (`docs/benchmark.md`) also limits the voltage to 10 V.

# %% [markdown]
# ## 3. Linear stability: spectral radius of the one-period map
#
# Around rest (reference frozen, no disturbance, constant tip mass) the closed loop is a map
# $x_{k+1} = F(x_k)$ on its whole state (plant, controller, inner loop). `linear_stability`
# takes $\partial F / \partial x$ with `jax.jacfwd` (vmapped over the masses) on the smooth model
# (friction off, $\tanh$ sign) and returns its spectral radius $\rho$: the linearised loop is
# stable iff $\rho < 1$. With the eq. 24 gain law $\kappa$ vanishes at rest, so the linearised
# SM-ADRC equals the linearised ADRC: the sliding-mode term acts only at large signal. Circles
# mark the masses at which the simulation of section 1 diverged (SM-ADRC: the $\tanh$ case).

# %%
t0 = time.perf_counter()
linear = {c: stability.linear_stability(c, None, masses) for c in CONTROLLERS}
print(f"{len(CONTROLLERS)} x {masses.size} Jacobians in {time.perf_counter() - t0:.1f} s")
simulated = {
    c: mass_sweep.metrics["diverged"][
        mass_sweep.case_index(controller=c, sign="smooth" if c == "sm-adrc" else "-")
    ].astype(bool)
    for c in CONTROLLERS
}
fig = sweep_plots.plot_spectral_radius(linear, diverged=simulated)
plt.show()

lines = [
    "| controller | both stable | both unstable | linear unstable, simulation bounded | "
    "linear stable, simulation diverged |",
    "|---|---|---|---|---|",
]
for c in CONTROLLERS:
    lin, div = linear[c].stable, simulated[c]
    counts = [np.sum(lin & ~div), np.sum(~lin & div), np.sum(~lin & ~div), np.sum(lin & div)]
    lines.append(f"| {CONTROLLER_LABELS[c]} | " + " | ".join(str(n) for n in counts) + " |")
display(Markdown("\n".join(lines)))

# %% [markdown]
# Where the two disagree, `stability.compare_with_simulation` explains why with diagnostic runs:
# longer horizons (a slowly growing mode may not reach 10 rad in 15 s) and models with one
# nonlinearity removed (Coulomb friction, the exact sign, the voltage limit).

# %%
compared = ("adrc",) if FAST else CONTROLLERS
t0 = time.perf_counter()
report = stability.compare_with_simulation(
    compared, masses[::4] if FAST else masses, duration=DURATION, long_duration=60.0
)
print(f"compared {', '.join(compared)} in {time.perf_counter() - t0:.1f} s")
display(Markdown(stability.agreement_markdown(report)))

# %% [markdown]
# In the full run the linearisation and the 15 s simulations agree on 88-97 % of the masses,
# depending on the controller. Almost every disagreement is a linear instability so slow
# ($\rho$ within $5 \times 10^{-4}$ of 1, e-folding times of seconds to minutes) that the run
# stays below the 10 rad threshold for 15 s; the 60 s diagnostic runs then diverge, or the
# growth is too slow even for the smooth model. At rest the linearisation cannot see what the
# sliding-mode term does at large signal, so for SM-ADRC it predicts the same boundary as for
# ADRC, and the simulations confirm that boundary.

# %% [markdown]
# ## 4. A sweep sharded over the available devices
#
# `run_sweep(..., mesh="auto")` (the default) splits every chunk of runs over a 1-D device mesh
# with `jax.shard_map`: each device simulates its own slice and nothing moves between devices
# until the results are gathered. Here the devices are the two CPU devices forced by
# `XLA_FLAGS` in the first cell (on a GPU machine: the GPUs; on several hosts: every device after
# `jax.distributed.initialize()`, see `flexarm_jax.sharding`). The same sweep, SM-ADRC with the
# $\tanh$ sign over the tip mass and the surface constant $\eta$, runs once on all devices and
# once on one device. The sharded program is compiled separately and fuses differently, so the
# two agree to floating-point rounding at first; with the $\tanh$ sign at small eps and
# stick/slip friction many of these float32 runs are chaotic, and last-bit differences grow over
# 15 s (the same happens between CPU and GPU, or float32 and float64). So the check is on what is
# robust: the stability verdicts and the typical IAE.

# %%
case = sweep.make_cases(
    ("sm-adrc",), ("tracking",), signs=("smooth",), sm_options={"eps": 0.01}, duration=DURATION
)
n_m, n_eta = SHARD_GRID
grid = [f"mass_ratio=0.05:25:{n_m}:log", f"eta=0.5:50:{n_eta}:log"]
chunk = n_m * n_eta // 4  # four chunks: the first one includes compilation
mesh = sharding.resolve_mesh("auto")  # a 1-D "batch" mesh over all devices (None if only one)
print(f"mesh: {mesh}; {sharding.describe(mesh)}")
by_mesh = {}
for label, m in (("all devices", mesh), ("one device", None)):
    res = sweep.run_sweep(case, None, grid, mesh=m, chunk_size=chunk)
    by_mesh[label] = res
    info = res.info
    print(
        f"{label:12s}: {info['devices']['n_devices']} x {info['devices']['platform']}, "
        f"{info['runs']} runs in {info['wall_s']:.2f} s (first chunk {info['first_chunk_s'][0]:.2f}"
        f" s with compilation; then {info['steady_runs_per_s']:.0f} runs/s)"
    )
a, b = by_mesh["all devices"], by_mesh["one device"]
flags_agree = np.mean(a.metrics["diverged"] == b.metrics["diverged"])
rel = np.abs(a.metrics["iae"] - b.metrics["iae"]) / np.abs(b.metrics["iae"])
print(
    f"divergence verdicts agree on {100 * flags_agree:.1f} % of the points; IAE: median "
    f"relative difference {np.median(rel):.1e}, {100 * np.mean(rel < 1e-3):.0f} % within 1e-3"
)
assert flags_agree >= 0.99 and np.median(rel) < 1e-3, "sharded and single-device sweeps disagree"

iae = np.where(a.metrics["diverged"][0], np.nan, a.metrics["iae"][0])
fig, ax = plt.subplots(figsize=(8, 4.5))
mesh_plot = ax.pcolormesh(
    a.axes["mass_ratio"], a.axes["eta"], np.log10(iae.T), shading="nearest", cmap="viridis"
)
fig.colorbar(mesh_plot, ax=ax, label="log10 IAE (rad s); blank: diverged")
ax.axhline(5.0, color="white", ls="--", lw=1, label="paper eta = 5")
ax.set_xscale("log")
ax.set_yscale("log")
ax.set_xlabel("tip-mass ratio m / m0")
ax.set_ylabel("surface constant eta (1/s)")
ax.set_title(f"SM-ADRC (tanh), {DURATION:g} s tracking, sharded over {jax.device_count()} devices")
ax.legend(loc="lower right", fontsize=8)
plt.show()

# %% [markdown]
# On a two-core machine the two CPU "devices" share the same cores, so the sharded run is not
# much faster here; the point is that the same code scales out unchanged. On GPUs (one
# `flexarm sweep` process per host, every visible GPU used) each device takes an equal slice of
# every chunk, and the chunk size bounds the memory whatever the sweep size. The command-line
# equivalent of this sweep is
#
# ```bash
# .venv/bin/flexarm sweep --controller sm-adrc --sign smooth --grid mass_ratio=0.05:25:64:log \
#     --grid eta=0.5:50:64:log --out sweep.npz
# ```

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
# # 05 - Beyond the article: a link with its own mass and higher modes
#
# The article's link is a massless spring with the tip mass at its end: one mode,
# omega0^2 = c / (m L^2). A real link of this stiffness and length (EI = c L / 3 = 0.326 N m^2,
# L = 0.7 m: an aluminium strip of 20 mm x 1.4 mm) weighs about 0.05 kg, as much as the nominal
# tip mass. `flexarm_jax.modal.ModalLink` (`--plant modal`, see `docs/modal.md`) models it as an
# Euler-Bernoulli beam clamped to the hub, with the point tip mass and 1-4 modes; the motor, the
# inner loop and the controllers are the article's, and the controllers still reconstruct the
# tip angle from the strain gauge with the nominal c: y = thm/n - coup/c.
#
# This notebook shows the mode shapes, the frequencies against the tip mass, and what the paper
# gains (and tuned gains, where `results/tune/tuned_<controller>.json` exists) do on the
# article's link and on the modal link.
#
# **FAST mode** (`FLEXARM_FAST=1`, what `make test` sets): 3 s runs, 5 substeps, fewer points,
# no one-mode runs, two of the four controllers in the comparison of the links.

# %%
import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt
import numpy as np

import flexarm_jax as fj
from flexarm_jax.modal import ModalLink, describe_modes
from flexarm_jax.modal_beam import mode_shapes
from flexarm_jax.stress import load_gain_sets
from flexarm_jax.style import controller_color, controller_label

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
DURATION = 3.0 if FAST else 15.0
SUBSTEPS = 5 if FAST else 50
CONFIG = fj.SimConfig(substeps=SUBSTEPS, vmax=10.0)  # 10 V limit, exact friction
SCENARIO = fj.make_scenario("tracking", duration=DURATION)
RATIOS = [0.1, 1.0, 18.0]
NAMES = ["pid", "pid-dob", "adrc", "sm-adrc"]
print("duration", DURATION, "s; substeps", SUBSTEPS, "; FAST =", FAST)

# %% [markdown]
# ## Mode shapes
#
# The mass-normalised shapes psi_i(x / L) at tip mass = beam mass (the default beam at m0), each
# scaled to a unit maximum. The legend gives the tip participation pi_i = gamma_i phi_i(L) / L
# (how much of the tip's motion the mode carries when the hub moves; they sum to 1) and the
# root-torque gain g_i = EI phi_i''(0) L / (phi_i(L) c), the ratio of the root moment the gauge
# reads to the static spring's c (tip deflection / L): the reconstruction assumes g_i = 1.

# %%
xi = np.linspace(0.0, 1.0, 201)
fig, axes = plt.subplots(1, 2, figsize=(12, 3.6))
for ax, mu in zip(axes, (1.0, 0.1), strict=True):
    s = mode_shapes(mu, 4)
    shapes = s.shape(xi)
    for i, psi in enumerate(shapes):
        label = (
            f"mode {i + 1}: x = {s.beta_l[i]:.3f}, pi = {s.tip_participation[i]:+.3f}, "
            f"g = {s.root_torque_gain[i]:+.3g}"
        )
        ax.plot(xi, psi / np.max(np.abs(psi)), label=label)
    ax.plot(xi, xi**2 * (3 - xi) / 2, "k:", label="static cantilever (massless link)")
    ax.set(xlabel="x / L", ylabel="shape (max 1)", title=f"tip mass / beam mass = {mu:g}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Frequencies against the tip mass
#
# omega_i for three beams (aluminium 0.015-0.05 kg, steel 0.11 kg) against the article's one
# spring. The first mode falls below omega0 as the beam's share of the mass grows (at 0.1 m0 it is
# half of it); the second lies at 67-84 rad/s over the article's mass range, between the
# observer bandwidths and the inner loop's 300 rad/s. The same numbers: `flexarm modes`.

# %%
ratios = np.geomspace(0.05, 30, 15 if FAST else 60)
fig, ax = plt.subplots(figsize=(7, 4.2))
for beam, style in ((0.015, ":"), (0.05, "-"), (0.11, "--")):
    rows = describe_modes(ModalLink(beam_mass=beam, modes=3), ratios)
    omega = np.array([r["omega"] for r in rows])
    for i in range(omega.shape[1]):
        ax.plot(ratios, omega[:, i], style, color=f"C{i}", label=f"mode {i + 1}, {beam} kg")
ax.plot(ratios, [r["omega0"] for r in rows], "k-", lw=2, label="article: sqrt(c / (m L^2))")
ax.axhline(300.0, color="0.5", lw=1)
ax.text(0.06, 320, "inner loop a_m = 300 rad/s", fontsize=8, color="0.4")
ax.axhline(40.0, color="0.5", lw=1)
ax.text(0.06, 43, "paper observer bandwidth 40 rad/s", fontsize=8, color="0.4")
ax.set(xscale="log", yscale="log", xlabel="tip mass / m0", ylabel="omega (rad/s)")
ax.grid(True, which="both", alpha=0.3)
ax.legend(fontsize=7, ncol=2)
fig.tight_layout()
plt.show()


# %% [markdown]
# ## What the strain gauge sees
#
# Without a controller: the motor is driven by 0.5 sin(60 t) V (60 rad/s, just below mode 2)
# for 0.5 s, friction off. On the article's link the gauge's reconstruction y = thm/n - coup/c
# is the tip angle exactly; on the modal link the root moment also carries the beam's own
# inertia (mode 2's g_2 pi_2 is about 1.3, as large as mode 1's) and y overstates the tip.

# %%
def driven(plant, seconds=0.5, substeps=50):
    """Tip angle and gauge reconstruction after every substep, voltage 0.5 sin(60 t) V."""
    cfg = fj.SimConfig(substeps=substeps, friction="off")
    h = cfg.ts / substeps
    t = h * np.arange(round(seconds / h))

    def step(state, v):
        state = plant.substep(cfg, state, v, 1.0, 0.0, h)
        return state, (plant.tip_angle(state), plant.measure(state).tip_angle)

    _, (tip, y) = jax.lax.scan(step, plant.init(), 0.5 * np.sin(60.0 * t))
    return t + h, np.asarray(tip), np.asarray(y)


fig, axes = plt.subplots(1, 2, figsize=(12, 3.4), sharey=True)
for ax, (title, plant) in zip(
    axes, (("article's link", fj.PAPER_PLANT), ("modal link, 2 modes", ModalLink())), strict=True
):
    t, tip, y = driven(plant)
    ax.plot(t, tip, label="true tip angle")
    ax.plot(t, y, "--", label="gauge: thm/n - coup/c")
    ax.set(title=title, xlabel="t (s)")
    ax.grid(alpha=0.3)
axes[0].set_ylabel("rad")
axes[0].legend(fontsize=8)
fig.tight_layout()
plt.show()


# %% [markdown]
# ## Paper (and tuned) gains on both links
#
# Tracking at 0.1, 1 and 18 m0, 10 V limit, exact friction, float64. The modal link has the
# default beam (0.05 kg), one or two modes, no modal damping. A cross marks a diverged run (its
# IAE is that up to the divergence); a run at the voltage limit without diverging is a limit
# cycle.

# %%
def tuned_dir():
    """results/tune beside the working directory or one level up (notebooks/), if present."""
    for path in (pathlib.Path("results/tune"), pathlib.Path("../results/tune")):
        if path.is_dir():
            return str(path)
    return None


GAIN_SETS = load_gain_sets(["pid-dob", "sm-adrc"] if FAST else NAMES, tuned_dir())
print("gain sets:", ", ".join(f"{g.controller} {g.label}" for g in GAIN_SETS))
PLANTS = {"article": fj.PAPER_PLANT, "modal, 1 mode": ModalLink(modes=1)}
PLANTS["modal, 2 modes"] = ModalLink(modes=2)
if FAST:  # one compiled program fewer per gain set
    del PLANTS["modal, 1 mode"]
runs = {}
for gs in GAIN_SETS:
    for pname, plant in PLANTS.items():
        res = fj.simulate_batch(
            gs.controller, gs.gains, SCENARIO, RATIOS, plant=plant, config=CONFIG, trace=True
        )
        runs[gs.controller, gs.label, pname] = res

header = f"{'controller':16s} {'gains':7s} " + " ".join(f"{p:>26s}" for p in PLANTS)
print(header)
print(" " * 25 + " ".join(f"{'m = ' + ', '.join(f'{r:g}' for r in RATIOS):>26s}" for _ in PLANTS))
for gs in GAIN_SETS:
    cells = []
    for pname in PLANTS:
        m = runs[gs.controller, gs.label, pname].metrics
        cells.append(
            " ".join(
                f"{float(a):7.3f}{'x' if d else ' '}"
                for a, d in zip(np.asarray(m.iae), np.asarray(m.diverged), strict=True)
            )
        )
    row = " ".join(f"{c:>26s}" for c in cells)
    print(f"{controller_label(gs.controller):16s} {gs.label:7s} {row}")

# %% [markdown]
# The tip angle at m0 for each gain set, on the article's link and on the modal link with two
# modes, side by side.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
panels = (("article", (-0.1, 0.7)), ("modal, 2 modes", (-1.5, 2.0)))
for ax, (pname, ylim) in zip(axes, panels, strict=True):
    for gs in GAIN_SETS:
        res = runs[gs.controller, gs.label, pname]
        valid = np.asarray(res.trace.valid[1])
        t = np.asarray(res.trace.t[1])[valid]
        style = "-" if gs.label == "paper" else "--"
        ax.plot(
            t,
            np.asarray(res.trace.theta_t[1])[valid],
            style,
            color=controller_color(gs.controller),
            label=f"{controller_label(gs.controller)} {gs.label}",
        )
    ax.plot(np.asarray(res.trace.t[1]), np.asarray(res.trace.ref[1]), "k:", lw=1)
    ax.set(title=f"{pname}, m = m0", xlabel="t (s)")
    ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
axes[0].set_ylabel("tip angle (rad)")
axes[0].legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# With one mode the beam acts like a stiffer link seen through the gauge (g_1 = 1.03 at m0,
# 1.12 at 0.1 m0: part of the hub angle leaks into y), which the PID's raw 1 ms derivative does
# not tolerate. With two modes the gauge sees mode 2 about as strongly as mode 1 (g_2 pi_2 ~ 1.3):
# above 70 rad/s the reconstruction moves against the hub, and every paper gain set loses the
# loop. Slow outer loops survive; see `docs/modal.md` and `flexarm simulate --plant modal`.

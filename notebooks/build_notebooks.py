"""Write the four Jupyter notebooks of flexarm-jax from the Python source in this file.

The notebooks are generated, not edited by hand, so that a change to them is a reviewable
diff of this file. Every notebook is written with empty outputs and deterministic cell ids
(commit-ready); ``tests/test_notebooks.py`` checks that the committed files equal what this
script writes, that they stay small, and executes them in FAST mode.

Usage::

    .venv/bin/python notebooks/build_notebooks.py           # (re)write notebooks/*.ipynb
    .venv/bin/python notebooks/build_notebooks.py --check   # exit 1 if a file is out of date

Each notebook reads ``FLEXARM_FAST``: set to 1 (any value but empty or 0), it shrinks horizons,
grids and optimisation steps so that all four run in a few minutes on two CPU cores (what
``make test`` does); unset, they run the full-size versions.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import textwrap

import nbformat

HERE = pathlib.Path(__file__).resolve().parent

KERNELSPEC = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}


def md(text: str) -> tuple[str, str]:
    """A Markdown cell (the text is dedented and stripped)."""
    return ("markdown", textwrap.dedent(text).strip())


def code(text: str) -> tuple[str, str]:
    """A code cell (dedented and stripped; must already be `ruff format`-clean)."""
    return ("code", textwrap.dedent(text).strip())


# --------------------------------------------------------------------------------------------
# 01: the model and the paper reproduction
# --------------------------------------------------------------------------------------------
NB01 = [
    md(
        r"""
# 01 - The flexible arm and the reproduction of Wang et al. (2021)

This notebook introduces the simulated system and reruns the article's experiments
(Wang et al., *Sliding Mode Robust ADRC for Single-Link Flexible Arm with Large Payload
Variations*, Electronics 2021, 10, 2995) with the four controllers it compares: PID,
PID with a disturbance observer (PID+DOB), linear ADRC and sliding-mode ADRC (SM-ADRC).

1. the model: block diagram in words, equations, parameters;
2. one closed-loop run, with the exact and the smooth sign law;
3. the article's scenarios for the four controllers: Table 3 analogue and Figs. 3-9;
4. the article's claims, one verdict each, and what holds and what does not;
5. interactive exploration: sliders for the gains and the tip mass.

Everything below uses the public API of `flexarm_jax` (`simulate`, `reproduce`,
`plotting`); `make reproduce` produces the same tables for `docs/reproduction.md`.
"""
    ),
    md(
        r"""
**FAST mode.** With the environment variable `FLEXARM_FAST=1` (what `make test` sets) this
notebook runs the paper preset only (the realistic, 10 V preset is skipped), so that it takes
well under a minute on two CPU cores. The horizon stays at the article's 15 s even then: the
claims are about 0-15 s, the impact at 6 s and the steady state after the reference comes to
rest at 10 s. The numbers quoted in the text are from the full run (`FLEXARM_FAST` unset).
"""
    ),
    code(
        r"""
import dataclasses
import math
import os
import tempfile

import jax

jax.config.update("jax_enable_x64", True)  # float64, as `flexarm reproduce`

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Markdown, display

import flexarm_jax as fj
from flexarm_jax import reproduce
from flexarm_jax.plotting import CONTROLLER_COLORS, CONTROLLER_LABELS, REFERENCE_STYLE

%matplotlib inline

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
PRESETS = ("paper",) if FAST else ("paper", "realistic")
DURATION = 15.0  # s, the article's horizon
EPS = 0.01  # rad/s, width of tanh(s / eps), the smooth sign of SM-ADRC
WORKDIR = tempfile.TemporaryDirectory(prefix="flexarm_nb01_")  # removed with the kernel
FIGDIR = WORKDIR.name
print(f"FAST={FAST}  presets={PRESETS}  JAX {jax.__version__}  {jax.devices()}")
"""
    ),
    md(
        r"""
## 1. The model

### Block diagram, in words

reference $r(t)$ → **outer-loop controller** (PID, PID+DOB, ADRC or SM-ADRC; it sees
the tip angle $y = \theta_t$) → commanded gearbox angle $u$ → **inner PD motor loop**
(motor-side reference $n u$, coupling-torque decoupling, optional voltage limit) →
voltage $V$ → **DC motor** with viscous and Coulomb friction → **gearbox** (ratio $n$)
→ **flexible link** with tip mass $m(t)$ and tip disturbance $d(t)$ → tip angle
$\theta_t$, measured through the strain gauge, fed back to the outer loop.

### Plant

With $\theta_m$ the motor angle (motor side), $\omega_m$ its speed, $\theta_t$ the tip
angle and $\omega_t$ the tip speed:

$$\tau_c = c\left(\frac{\theta_m}{n} - \theta_t\right)
\qquad\text{(coupling torque, measured by the strain gauge)}$$

$$J\,\dot\omega_m = k V - v\,\omega_m - \Gamma_c - \frac{\tau_c}{n},
\qquad \Gamma_c = \Gamma_\mathrm{coul}\,\mathrm{sign}(\omega_m)\ \text{when moving}
\ (\text{stick at } \omega_m = 0)$$

$$\dot\omega_t = \omega_0(t)^2\left(\frac{\theta_m}{n} - \theta_t - d(t)\right),
\qquad \omega_0(t)^2 = \frac{c}{m(t)\,L^2}$$

### Time stepping

The controller samples at $t_k = k T_s$ ($T_s$ = 1 ms, integer $k$) and holds $V$ over
the period. Per plant step of $h = T_s / S$ the viscous term and the Coulomb friction
are implicit, so the motor sticks exactly when the applied torque cannot overcome
$\Gamma_\mathrm{coul}$ (no chattering at zero speed):

$$w_f = \frac{\omega_m + h\,(kV - \tau_c/n)/J}{1 + h v / J},\qquad
\lambda = \frac{h\,\Gamma_\mathrm{coul}/J}{1 + h v/J},\qquad
\omega_m^+ = w_f - \mathrm{clip}(w_f, -\lambda, \lambda)$$

$$\theta_m^+ = \theta_m + h\,\omega_m^+,\qquad
\omega_t^+ = \omega_t + h\,\omega_0^2\left(\frac{\theta_m^+}{n} - \theta_t - d\right),
\qquad \theta_t^+ = \theta_t + h\,\omega_t^+$$

### Inner PD loop (Section 3.1)

$$\theta_r = n u,\qquad V = \frac{a_m^2(\theta_r - \theta_m)
+ 2 a_m(\dot\theta_r - \omega_m)}{k/J} + \frac{v\,\omega_m}{k}
+ \frac{\tau_c}{k\,n},\qquad V \leftarrow \mathrm{clip}(V, \pm V_\max)$$

with $\dot\theta_r$ a backward difference and $V_\max$ = 10 V in the realistic preset
only (the paper preset has no limit).

### Outer-loop controllers (Section 4), with $e = r - y$

* **PID**: $u = k_p e + k_i \sum_k T_s e_k + k_d (e_k - e_{k-1}) / T_s$.
* **PID+DOB**: $u = u_\mathrm{PID} - \hat d$,
  $\hat d = Q P_n^{-1} y - Q u$, with the nominal link
  $P_n(s) = \omega_0^2 / (s^2 + \omega_0^2)$ and the filter
  $Q(s) = \omega_q^2 / (s + \omega_q)^2$ (assumed: the article does not give it).
* **ADRC**: the extended-state observer (eq. 15) estimates $z_1 \approx y$,
  $z_2 \approx \dot y$ and the total disturbance $z_3 \approx f$:

  $$z_1^+ = z_1 + T_s\left(z_2 + \beta_1 (y - z_1)\right),\quad
  z_2^+ = z_2 + T_s\left(z_3 + \beta_2 (y - z_1) + \hat b\,u\right),\quad
  z_3^+ = z_3 + T_s\,\beta_3 (y - z_1)$$

  with $(\beta_1, \beta_2, \beta_3) = (3\omega_o, 3\omega_o^2, \omega_o^3)$, and

  $$u_0 = \omega_c^2 (r - z_1) + 2\omega_c (\dot r - z_2),\qquad
  u = \frac{u_0 - z_3}{\hat b}.$$

* **SM-ADRC** (eqs. 22, 24): ADRC plus a sliding-mode term on the surface
  $s = \eta e_1 + e_2$ with $e_1 = z_1 - r$, $e_2 = z_2 - \dot r$:

  $$\kappa = \lambda_1 \left|\hat{\dot f}\right| + |u_0| + |\eta e_2 - \ddot r|,\qquad
  \hat{\dot f} = \beta_3 (y - z_1),\qquad
  u = \frac{u_0 - z_3 - \kappa\,\mathrm{sgn}(s)}{\hat b}$$

  with $\mathrm{sgn}$ the exact sign or, for gradients, $\tanh(s/\varepsilon)$.

### Metrics

$\mathrm{IAE} = T_s \sum_{k=1}^{N} |e_k|$ (rad s) over the run and over $6 < t \le 7$ s
(the impact), max $|e|$, max $|V|$, the total variation of $u$ (chattering) and the SM
gain $\kappa$ at the end. A run whose $|e|$ exceeds 10 rad is flagged *diverged*, with
the time it happened; it never produces NaN.

Every assumption the article leaves open (gear ratio $n = 50$, the DOB filter, the
reference curve, the sign of $d$, the surface form ...) is listed with the option that
changes it in `docs/model.md`.
"""
    ),
    code(
        r"""
UNITS = {
    "motor_inertia": ("J", "kg m^2"),
    "viscous_friction": ("v", "N m s"),
    "motor_constant": ("k", "N m / V"),
    "coulomb_friction": ("Gamma_coul", "N m"),
    "nominal_tip_mass": ("m0", "kg"),
    "link_length": ("L", "m"),
    "link_stiffness": ("c", "N m"),
    "gear_ratio": ("n", "-"),
    "inner_loop_pole": ("a_m", "rad/s"),
}
plant = fj.PAPER_PLANT
rows = [
    f"| {UNITS[f.name][0]} | `{f.name}` | {getattr(plant, f.name):g} | {UNITS[f.name][1]} |"
    for f in dataclasses.fields(plant)
]
w0 = fj.nominal_omega0(plant)
rows.append(f"| omega0 | sqrt(c / (m0 L^2)) | {w0:.4g} | rad/s |")
rows.append(f"| omega0^2 | the link's control gain b | {w0**2:.4g} | 1/s^2 |")
gains = "\n".join(
    f"| {CONTROLLER_LABELS[name]} | "
    + ", ".join(f"{k} = {v:g}" for k, v in cls().default_gains()._asdict().items())
    + " |"
    for name, cls in fj.CONTROLLERS.items()
)
display(
    Markdown(
        "**Plant parameters (Tables 1-2 of the article)**\n\n"
        "| symbol | field | value | unit |\n|---|---|---|---|\n"
        + "\n".join(rows)
        + "\n\n**Paper gains (Section 4.1)**\n\n| controller | gains |\n|---|---|\n"
        + gains
    )
)
"""
    ),
    md(
        r"""
## 2. One closed-loop run

`simulate` runs the whole loop as one jitted `jax.lax.scan` over the 15 000 control
periods. Below: SM-ADRC with the paper gains at nominal tip mass on the `tracking`
scenario (quintic move out to 0.5 rad at 1-3 s and back at 8-10 s, and a 1 degree
impact pulse at the tip at 6 s), once with the exact sign and once with
$\tanh(s/\varepsilon)$. The voltage panel shows what the article does not: the exact
sign switches $u$ every time $s$ changes sign and the stiff inner loop turns this into
voltage spikes.
"""
    ),
    code(
        r"""
scenario = fj.make_scenario("tracking", duration=DURATION)
single = {}
for sign in ("exact", "smooth"):
    ctrl = fj.SMADRC(sign=sign, eps=EPS)
    single[sign] = fj.simulate(ctrl, None, scenario, 1.0, trace=True)
    m = fj.metrics_to_dict(single[sign].metrics)
    print(
        f"SM-ADRC ({sign:6s} sign): IAE {m['iae']:.5f} rad s, max |e| "
        f"{m['max_abs_error']:.4f} rad, max |V| {m['max_abs_voltage']:8.2f} V, "
        f"TV(u) {m['tv_u']:.3f} rad, diverged {m['diverged']}"
    )

fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
tr = single["exact"].trace
axes[0].plot(tr.t, tr.ref, label="reference r", **REFERENCE_STYLE)
for sign, ls in (("exact", "-"), ("smooth", "--")):
    tr = single[sign].trace
    label = f"SM-ADRC ({'sign' if sign == 'exact' else 'tanh'})"
    color = CONTROLLER_COLORS["sm-adrc"]
    axes[0].plot(tr.t, tr.theta_t, color=color, ls=ls, label=label)
    axes[1].plot(tr.t, tr.error, color=color, ls=ls, label=label)
    axes[2].plot(tr.t, tr.voltage, color=color, ls=ls, lw=0.8, label=label)
axes[0].set_ylabel("tip angle (rad)")
axes[1].set_ylabel("tracking error r - tip (rad)")
axes[2].set_ylabel("motor voltage V (V)")
axes[2].set_yscale("symlog", linthresh=1.0)
axes[2].set_xlabel("time (s)")
for ax in axes:
    ax.grid(alpha=0.3)
    ax.axvline(6.0, color="grey", ls="--", lw=0.8)
axes[0].legend(fontsize=8)
axes[2].legend(fontsize=8)
fig.suptitle("SM-ADRC, paper gains, nominal tip mass, paper preset (no voltage limit)")
fig.tight_layout()
plt.show()
"""
    ),
    md(
        r"""
## 3. The article's scenarios for the four controllers

`reproduce.run_all` runs every SPEC 7 case (tracking at tip-mass ratios 1, 0.1 and 4,
the sine disturbance $d = 0.1\sin(\pi t)$ rad, and the tip mass varying in
[0.1, 18] $m_0$) for PID, PID+DOB, ADRC and SM-ADRC with both sign laws, as one
vmapped batch per preset: **paper** (no voltage limit) and **realistic**
($|V| \le 10$ V). `reproduce.analyse` turns the metrics into the Table 3 analogue and
the claim verdicts.
"""
    ),
    code(
        r"""
runs, traces = reproduce.run_all(PRESETS, reproduce.VARIANTS[:1], DURATION, EPS, log=print)
analysis = reproduce.analyse(runs, PRESETS, reproduce.VARIANTS[:1], reproduce.DEFAULT_CRITERIA)
results = {"meta": {"presets": list(PRESETS)}, "runs": runs["baseline"], **analysis}
n_runs = len(reproduce.make_jobs(PRESETS, reproduce.VARIANTS[:1]))
print(f"{n_runs} runs of {DURATION:g} s")
"""
    ),
    md(
        r"""
### Table 3 analogue (tracking at nominal mass, impact at 6 s)

The article's Table 3 has unstated units and a different reference curve, so only the
ratios to SM-ADRC are comparable.
"""
    ),
    code(
        r"""
for preset, sign in reproduce.combos(PRESETS):
    display(Markdown(f"**{reproduce.combo_label(preset, sign)}**"))
    display(Markdown(reproduce.render_table3(results, preset, sign)))
"""
    ),
    md(
        r"""
### Figures 3-9 (paper preset)

The analogues of the article's figures; the last one (command $u$ and voltage $V$ per
controller) is not in the article. A diverged run is drawn up to its divergence and
its legend says when it diverged.
"""
    ),
    code(
        r"""
figures = reproduce.make_figures(traces, "paper", FIGDIR, DURATION)
for fig_info in figures:
    display(Markdown(f"**{fig_info['caption']}**"))
    display(Image(filename=os.path.join(FIGDIR, fig_info["file"])))
"""
    ),
    md(
        r"""
## 4. The claims: verdicts

Each claim of the article (SPEC 9) is turned into explicit checks (`judge_claims`); a
claim is *reproduced* when every check passes, *not reproduced* when none does, and
*partly* otherwise.
"""
    ),
    code(
        r"""
display(Markdown(reproduce.render_summary(results)))
for preset, sign in reproduce.combos(PRESETS):
    display(Markdown(f"#### Checks: {reproduce.combo_label(preset, sign)}"))
    display(Markdown(reproduce.render_claims_detail(results, preset, sign)))
"""
    ),
    md(
        r"""
### What holds and what does not

(Numbers: paper preset, exact sign, full 15 s runs; the cell below checks each
statement against the runs of this notebook.)

* **Claim 1 holds** with the exact sign: SM-ADRC has the lowest IAE over 0-15 s and over
  6-7 s, and the ratios PID/SM-ADRC, PID+DOB/SM-ADRC, ADRC/SM-ADRC (2.77, 2.75, 3.56)
  are within 25 % of the article's (2.83, 2.80, 3.22). With the smooth sign
  SM-ADRC is still best over 0-15 s, but PID+DOB recovers better from the impact.
* **Claim 2 holds in part**: the ranking of max $|e|$ under the sine disturbance is
  the article's, but PID+DOB's max $|e|$ is only ~1.35x SM-ADRC's, not "at least
  double". All our max $|e|$ are several times the article's: the article's disturbance
  is read as $d = 0.1\sin(\pi t)$ rad at the tip (its units were lost).
* **Claim 3 holds in part**: ADRC diverges at 0.1 $m_0$ as the article says, and
  SM-ADRC is nearly unchanged at 4 $m_0$, **but SM-ADRC diverges at 0.1 $m_0$ too**
  (paper gains, every preset and sign law). At 0.1 $m_0$ the link's control gain is
  $10\,\hat b$, and the sliding-mode term, divided by the same $\hat b$, does not
  restore the margin.
* **Claim 4 does not hold as stated**: with the tip mass varying in [0.1, 18] $m_0$,
  ADRC oscillates and diverges, but so does SM-ADRC; PID has the lowest IAE.
  `docs/reproduction.md` shows that with an ideal inner loop SM-ADRC survives: the PD
  motor loop, not the outer law alone, decides this claim.
* **Claim 5 holds in part**: at nominal mass $\kappa$ falls to under 5 % of its peak
  at steady state, but with the exact sign $u$ keeps switching (chattering) and the
  voltage peaks exceed 1000 V without a limit; the $\tanh$ law does not chatter.

Notebook 03 maps where each controller is stable over the tip mass and the gains, and
notebook 02 tunes the gains for the whole mass range.
"""
    ),
    code(
        r'''
def check_passed(claim, name, preset="paper", sign="exact"):
    """Outcome of the one check of `claim` whose name starts with `name`."""
    checks = results["checks"]["baseline"][preset][sign][str(claim)]
    hits = [c for c in checks if c["name"].startswith(name)]
    if len(hits) != 1:
        raise KeyError(f"claim {claim}: {len(hits)} checks named {name!r}")
    return hits[0]["passed"]


tracking = results["runs"]["paper"]["tracking"]["1"]
STATEMENTS = [
    (
        "claim 1: SM-ADRC lowest IAE 0-15 s (sign)",
        check_passed(1, "SM-ADRC has the lowest IAE over 0-15"),
        True,
    ),
    (
        "claim 1: SM-ADRC lowest IAE 6-7 s (sign)",
        check_passed(1, "SM-ADRC has the lowest IAE over 6-7"),
        True,
    ),
    ("claim 1: ratios within 25 % (sign)", check_passed(1, "IAE ratios"), True),
    (
        "claim 1: PID+DOB beats SM-ADRC over 6-7 s (tanh)",
        check_passed(1, "SM-ADRC has the lowest IAE over 6-7", sign="smooth"),
        False,
    ),
    ("claim 2: ranking as in the article", check_passed(2, "max |e| ranking"), True),
    ("claim 2: 'at least double' fails", check_passed(2, "every other controller"), False),
    ("claim 3: ADRC unstable at 0.1 m0", check_passed(3, "ADRC unstable at 0.1"), True),
    ("claim 3: SM-ADRC diverges at 0.1 m0", check_passed(3, "SM-ADRC stable at 0.1"), False),
    (
        "claim 3: SM-ADRC nearly unchanged at 4 m0",
        check_passed(3, "SM-ADRC nearly unchanged at 4"),
        True,
    ),
    ("claim 4: ADRC oscillates", check_passed(4, "ADRC oscillates"), True),
    ("claim 4: SM-ADRC diverges", check_passed(4, "SM-ADRC stable"), False),
    ("claim 4: SM-ADRC not the best", check_passed(4, "SM-ADRC has the lowest IAE"), False),
    (
        "claim 5: kappa near zero, nominal mass",
        check_passed(5, "kappa near zero at steady state, nominal"),
        True,
    ),
    ("claim 5: u chatters with the sign", check_passed(5, "no chattering"), False),
    ("claim 5: no chattering with tanh", check_passed(5, "no chattering", sign="smooth"), True),
    (
        "voltage peaks > 1000 V with the sign",
        tracking["sm-adrc"]["exact"]["max_abs_voltage"] > 1000.0,
        True,
    ),
]
mismatches = [text for text, observed, expected in STATEMENTS if observed != expected]
for text, observed, expected in STATEMENTS:
    print(f"{'ok ' if observed == expected else 'NO '} {text}")
assert not mismatches, f"the commentary above no longer matches the runs: {mismatches}"
'''
    ),
    md(
        r"""
## 5. Interactive exploration

With `ipywidgets` installed (`.venv/bin/pip install ipywidgets`), the cell below shows a
controller menu, sliders for its gains (log scale, a decade either side of the paper value)
and for the tip-mass ratio, and buttons for the preset and the SM-ADRC sign law. Every change
reruns the 15 s `tracking` scenario (a fraction of a second once compiled: the gains and the
mass are traced, so moving a slider never recompiles; a new controller, preset or sign law
compiles once) and redraws the tip trajectory and the motor voltage. Without `ipywidgets` it
draws one static figure: SM-ADRC (tanh sign) with the paper gains at three tip masses.
"""
    ),
    code(
        r'''
UNUSED_GAINS = {"sm-adrc": ("lam2", "kappa0")}  # not used by the default eq. 24 law
CONFIGS = {"paper": fj.PAPER_CONFIG, "realistic": fj.REALISTIC_CONFIG}


def shade(color, f):
    """The colour blended towards black (f < 0) or white (f > 0) by |f| (0..1)."""
    rgb = np.asarray(matplotlib.colors.to_rgb(color))
    return tuple(rgb + f * (1.0 - rgb) if f > 0 else rgb * (1.0 + f))


def plot_runs(controller, gains=None, mass_ratios=(1.0,), preset="paper", sign="exact"):
    """Tip angle and motor voltage of `tracking` runs at several tip-mass ratios.

    `sign` ("exact" or "smooth": tanh(s / EPS)) only applies to SM-ADRC.
    """
    options = {"sign": sign, "eps": EPS} if controller == "sm-adrc" else {}
    ctrl = fj.make_controller(controller, **options)
    res = fj.simulate_batch(ctrl, gains, scenario, mass_ratios, config=CONFIGS[preset], trace=True)
    fig, (ax_tip, ax_v) = plt.subplots(2, 1, figsize=(10, 5.8), sharex=True)
    tr = res.trace
    ax_tip.plot(tr.t[0], tr.ref[0], label="reference r", **REFERENCE_STYLE)
    shades = np.linspace(-0.4, 0.4, len(mass_ratios)) if len(mass_ratios) > 1 else [0.0]
    for i, ratio in enumerate(mass_ratios):
        m = fj.metrics_to_dict(res.metrics, i)
        ok = np.asarray(tr.valid[i])
        status = f"diverged at {m['t_diverged']:.2f} s" if m["diverged"] else "stable"
        label = f"m = {ratio:.3g} m0: IAE {m['iae']:.4f} rad s, max |V| "
        label += f"{m['max_abs_voltage']:.3g} V, {status}"
        kw = {"color": shade(CONTROLLER_COLORS[controller], shades[i])}
        ax_tip.plot(tr.t[i][ok], tr.theta_t[i][ok], label=label, **kw)
        ax_v.plot(tr.t[i][ok], tr.voltage[i][ok], lw=0.8, alpha=0.8, **kw)
    if CONFIGS[preset].vmax is not None:
        for s in (-1, 1):
            ax_v.axhline(s * CONFIGS[preset].vmax, color="grey", ls="--", lw=0.7)
    ax_tip.set_ylabel("tip angle (rad)")
    ax_tip.set_ylim(-0.3, 0.8)
    ax_v.set_ylabel("motor voltage V (V)")
    ax_v.set_yscale("symlog", linthresh=1.0)
    ax_v.set_xlabel("time (s)")
    for ax in (ax_tip, ax_v):
        ax.grid(alpha=0.3)
    ax_tip.legend(fontsize=8, loc="upper right")
    used = {
        k: v
        for k, v in ctrl.make_gains(gains)._asdict().items()
        if k not in UNUSED_GAINS.get(controller, ())
    }
    name = CONTROLLER_LABELS[controller]
    if controller == "sm-adrc":
        name += " (sign)" if sign == "exact" else f" (tanh, eps = {EPS:g})"
    gains_text = ", ".join(f"{k} = {v:.3g}" for k, v in used.items())
    fig.suptitle(f"{name}, {preset} preset, tracking: {gains_text}", fontsize=10)
    fig.tight_layout()
    return fig


try:
    import ipywidgets as widgets
except ImportError:
    widgets = None

if widgets is None:
    print("ipywidgets is not installed: static figure (pip install ipywidgets for sliders)")
    plot_runs("sm-adrc", None, (0.3, 1.0, 4.0), sign="smooth")
    plt.show()
else:
    controller_box = widgets.Dropdown(
        options=[(CONTROLLER_LABELS[c], c) for c in fj.CONTROLLERS],
        value="sm-adrc",
        description="controller",
    )
    preset_box = widgets.ToggleButtons(options=list(CONFIGS), description="preset")
    sign_box = widgets.ToggleButtons(options=["exact", "smooth"], description="SM sign")
    mass_slider = widgets.FloatLogSlider(
        value=1.0,
        base=10,
        min=math.log10(0.05),
        max=math.log10(25.0),
        step=0.01,
        description="m / m0",
        continuous_update=False,
    )
    gain_box = widgets.VBox()
    out = widgets.Output()
    sliders = {}

    def redraw(_=None):
        gains = {name: slider.value for name, slider in sliders.items()}
        args = (controller_box.value, gains, (mass_slider.value,), preset_box.value)
        with out:
            out.clear_output(wait=True)
            plot_runs(*args, sign=sign_box.value)
            plt.show()

    def make_sliders(_=None):
        name = controller_box.value
        sliders.clear()
        for gain, value in fj.make_controller(name).default_gains()._asdict().items():
            if gain in UNUSED_GAINS.get(name, ()):
                continue
            sliders[gain] = widgets.FloatLogSlider(
                value=value,
                base=10,
                min=math.log10(value) - 1,
                max=math.log10(value) + 1,
                step=0.01,
                description=gain,
                continuous_update=False,
            )
            sliders[gain].observe(redraw, "value")
        gain_box.children = tuple(sliders.values())
        sign_box.disabled = name != "sm-adrc"
        redraw()

    controller_box.observe(make_sliders, "value")
    for w in (preset_box, sign_box, mass_slider):
        w.observe(redraw, "value")
    display(
        widgets.VBox(
            [widgets.HBox([controller_box, preset_box, sign_box]), mass_slider, gain_box, out]
        )
    )
    make_sliders()
'''
    ),
]

# --------------------------------------------------------------------------------------------
# 02: gradients and robust gradient tuning
# --------------------------------------------------------------------------------------------
NB02 = [
    md(
        r"""
# 02 - Gradients through the closed loop, and robust gain tuning

The whole closed loop is one differentiable `jax.lax.scan`, so `jax.grad` of the tracking IAE
with respect to the controller gains goes through every 1 ms period of the run. This notebook

1. computes $\partial\,\mathrm{IAE} / \partial\,\mathrm{gains}$ for SM-ADRC by reverse mode
   and checks it against central finite differences;
2. tunes the SM-ADRC gains for the whole tip-mass range with the gradient pipeline of
   `flexarm_jax.tuning` (screen, margin, smoothed minimax gradient polish, judge);
3. shows what the SPEC 10 judge (float64, exact laws, S = 50 and 100) says of the result,
   against the paper gains, over the masses.

`make tune` runs the same pipeline at full size for every target; `make tune-compare` compares
it with random search and CMA-ES at equal runs.

**FAST mode.** With `FLEXARM_FAST=1` (what `make test` sets) the gradient check uses a 5 s
horizon and the tuning a 3 s benchmark with few candidates and small substep counts (so its
numbers only show the mechanics). The full version (15 s, the SPEC 10 benchmark and judge,
2000 candidates, 8 polish steps) takes a few minutes on two CPU cores.
"""
    ),
    code(
        r"""
import os
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64: finite differences need it

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import flexarm_jax as fj
from flexarm_jax import tuning
from flexarm_jax.plotting import CONTROLLER_COLORS

%matplotlib inline

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
GRAD_DURATION = 5.0 if FAST else 15.0  # s, horizon of the gradient check
COLOR = CONTROLLER_COLORS["sm-adrc"]
print(f"FAST={FAST}  JAX {jax.__version__}  {jax.devices()}")
"""
    ),
    md(
        r"""
## 1. The gradient of IAE with respect to the gains

The exact model is piecewise smooth: the SM law switches with $\mathrm{sign}(s)$ and the motor
sticks and slips with Coulomb friction, so the derivative of IAE through them is zero almost
everywhere and says nothing about the switching. Gradients are therefore taken on the
**smooth model**: $\mathrm{sgn}(s) \to \tanh(s/\varepsilon)$ (here $\varepsilon$ = 0.01 rad/s)
and the friction law $w_f - \lambda\tanh(w_f/\lambda)$ (`SimConfig(friction="smooth")`). The
gains are traced, so `jax.grad` compiles once and is then reused for any gains.

Central differences $(\mathrm{IAE}(g + h) - \mathrm{IAE}(g - h)) / 2h$ need a small step:
$|e|$ has a kink at every zero crossing of the error, and a step that moves a crossing
across a sample changes the sum discontinuously in its derivative. A relative step of
$10^{-6}$ in float64 stays well inside the smooth pieces.
"""
    ),
    code(
        r"""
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
"""
    ),
    md(
        r"""
### How the finite difference depends on its step

The same check for $\omega_c$ over relative steps from $10^{-10}$ to $10^{-1}$ (all the
perturbed runs are one vmapped batch, `simulate_batch(..., gains_batched=True)`). Too small a
step drowns in float64 rounding; too large a step crosses kinks and curvature. The reverse-mode
gradient has neither problem.
"""
    ),
    code(
        r"""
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
"""
    ),
    md(
        r"""
### The smooth objective and the exact one along one gain

IAE along $\omega_c$ for the smooth model (what is differentiated), with the tangent given by
`jax.grad` at the paper value, and for the exact model (exact sign and friction: what tuned
gains are finally judged on).
"""
    ),
    code(
        r"""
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
"""
    ),
    md(
        r"""
## 2. Robust tuning across tip masses

The benchmark (SPEC 10) is `tracking` at tip-mass ratios 0.1, 0.3, 1, 4 and 18 plus the
`varying-mass` scenario, under the realistic preset ($|V| \le 10$ V). `tuning.run_method`
runs the gradient pipeline as a sequence of stages, each batch-wide:

* **screen**: scrambled Sobol candidates in the log-gain box, exact sign and friction;
* **margin**: the best ones scored on the benchmark and jittered plant copies (mass,
  stiffness, inertia, friction within 10 %) at S = 10, plus the judge's own float64 runs;
* **polish**: from the best distinct margin candidates, forward-mode gradients (tanh sign,
  exact friction) averaged over perturbed copies, a minimax LP step and a log-sum-exp step
  over the runs, and a line search on the exact margin score;
* **global search**: a short CMA-ES from the polished best, along the stability edge;
* **judge**: float64, exact laws, the worse of S = 50 and S = 100, and a mass grid.

Here a small version of `make tune` on SM-ADRC (FAST: a short horizon and few candidates).
"""
    ),
    code(
        r"""
if FAST:
    overrides = {
        "benchmark": {"duration": 3.0, "mass_ratios": [0.3, 4.0]},
        "screen": {"candidates": 64, "keep": 8, "substeps": 1},
        "margin": {"copies": 1, "substeps": 2},
        "search": {"generations": 2, "popsize": 4},
        "polish": {"starts": 2, "queue": 2, "steps": 3, "copies": 2, "substeps": 2},
        "judge": {"pool": 2, "substeps": [5, 10], "grid_points": 8, "grid_substeps": 5},
    }
else:
    overrides = {"screen": {"candidates": 2000}, "polish": {"steps": 8}}
config = tuning.load_config(overrides=overrides)
t0 = time.perf_counter()
result = tuning.run_method(config, "sm-adrc", "gradient", seed=0, log=print)
print(f"tuning and judging took {time.perf_counter() - t0:.1f} s")
"""
    ),
    md(
        r"""
## 3. What the judge says

The picked gains and their judged scores (float64, exact sign and friction) per benchmark run
and substep count; then the IAE over the mass grid, against the paper gains.
"""
    ),
    code(
        r"""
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

space = config.gains["sm-adrc"]
paper = tuning.judge(
    space,
    space.encode()[None],
    tuning.benchmark_cases(config.benchmark.mass_ratios),
    config.judge,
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
"""
    ),
]

# --------------------------------------------------------------------------------------------
# 03: robustness sweeps, stability maps, linear stability, sharding
# --------------------------------------------------------------------------------------------
NB03 = [
    md(
        r"""
# 03 - Robustness sweeps: tip mass, gains, linear stability, sharding

How robust are the four controllers (paper gains) to the tip mass, and which gains would be
stable over the whole range? This notebook uses the vectorised sweep engine
(`flexarm_jax.sweep`): every grid point is one closed-loop run, a chunk of runs is one vmapped,
jitted `jax.lax.scan`, and chunks are split over all visible devices.

1. IAE, max $|e|$ and max $|V|$ versus the tip-mass ratio $m/m_0$ from 0.05 to 25;
2. 2-D stability maps over two gains (fraction of masses at which the run stays stable, and
   the worst-case IAE over the masses);
3. the spectral radius of the linearised closed loop (`jax.jacfwd` of one control period)
   versus the mass, against the simulated divergences;
4. a sweep sharded over the available devices, checked against the one-device result.

**FAST mode.** With `FLEXARM_FAST=1` (what `make test` sets) the grids are smaller (32
masses instead of 256, 4 x 6 x 6 points per map instead of 16 x 24 x 24, a 16 x 16 sharded
sweep instead of 64 x 64) and the linear/simulated comparison covers ADRC only. The horizon
stays 15 s: some divergences (PID at heavy masses, ADRC and SM-ADRC near 20 $m_0$) only show
after 10 s, and the cost is dominated by compilation anyway. The numbers in the text are from
the full run.
"""
    ),
    code(
        r"""
import os

# Two CPU devices, so that the sharded sweep of section 4 has something to split over. XLA
# reads this when JAX starts: it must be set before `import jax` (restart the kernel to change
# it). On a GPU machine the GPUs are used instead and this flag has no effect.
flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=2".strip()

import time

import jax
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

from flexarm_jax import sharding, stability, sweep, sweep_plots
from flexarm_jax.plotting import CONTROLLER_LABELS

%matplotlib inline

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
DURATION = 15.0  # s, the SPEC horizon
N_MASS = 32 if FAST else 256  # mass ratios of the 1-D sweep
MAP_MASS, MAP_GAINS = (4, 6) if FAST else (16, 24)  # map: masses x gains x gains
SHARD_GRID = (16, 16) if FAST else (64, 64)  # mass x eta points of the sharded sweep
CONTROLLERS = ("pid", "pid-dob", "adrc", "sm-adrc")
print(f"FAST={FAST}  JAX {jax.__version__}, {jax.device_count()} device(s): {jax.devices()}")
"""
    ),
    md(
        r"""
## 1. Metrics versus the tip-mass ratio

`make_cases` builds one *case* per controller (SM-ADRC with the exact sign and with
$\tanh(s/\varepsilon)$, $\varepsilon$ = 0.01), all on the `tracking` scenario with the paper
preset (no voltage limit); `run_sweep` evaluates each over the log-spaced masses. A diverged
run ($|e| > 10$ rad) is data, not an error: it is marked with an x on the axis and left out of
the lines.
"""
    ),
    code(
        r"""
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
"""
    ),
    code(
        r'''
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
'''
    ),
    md(
        r"""
With the paper gains no controller is stable over the whole range 0.05-25 $m_0$. In the full run
(256 masses) PID and PID+DOB stay stable down to the lightest mass but diverge at heavy ones,
PID+DOB (whose observer inverts the nominal-mass link model) from about 4.4 $m_0$ and PID from
about 9.4 $m_0$. ADRC and SM-ADRC (both sign laws) diverge below about 0.18 $m_0$, where the
link's control gain $c/(m L^2)$ is more than five times the $\hat b$ they were designed with,
and again above about 21-23 $m_0$. Near the edges the IAE grows by two orders of magnitude
before a run is flagged as diverged. Inside its stable range SM-ADRC has the lowest IAE.
"""
    ),
    md(
        r"""
## 2. Stability maps over two gains

For each pair of gains on a log grid, `run_sweep` simulates `tracking` at every mass of a
log-spaced set over the SPEC 10 range 0.1-18 $m_0$ (paper preset, exact sign); the left map
is the fraction of those masses at which the run stays stable, the right map the worst-case
IAE over the masses (marked where some mass diverged). The star marks the paper gains. Two
maps: ADRC over its bandwidths $(\omega_c, \omega_o)$, SM-ADRC over $(\hat b, \lambda_1)$ with
the other gains at the paper values.
"""
    ),
    code(
        r"""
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
"""
    ),
    md(
        r"""
In the full run (16 masses, 24 x 24 gain pairs) no $(\omega_c, \omega_o)$ pair keeps ADRC
stable at every mass from 0.1 to 18 $m_0$ (at best 15 of the 16 masses), whereas 28
$(\hat b, \lambda_1)$ pairs do so for SM-ADRC, all with $\hat b$ between about 42 and 72
(around the paper's 56.94) and $\lambda_1 \ge 0.05$, larger than the paper's 0.02. With the
paper gains SM-ADRC is not robust over the range (section 1), but the same law with a larger
sliding-mode gain is, on this grid: robustness over the masses is a question of tuning
(notebook 02) as much as of the control law. This is the paper preset; SPEC 10 also limits
the voltage to 10 V.
"""
    ),
    md(
        r"""
## 3. Linear stability: spectral radius of the one-period map

Around rest (reference frozen, no disturbance, constant tip mass) the closed loop is a map
$x_{k+1} = F(x_k)$ on its whole state (plant, controller, inner loop). `linear_stability`
takes $\partial F / \partial x$ with `jax.jacfwd` (vmapped over the masses) on the smooth model
(friction off, $\tanh$ sign) and returns its spectral radius $\rho$: the linearised loop is
stable iff $\rho < 1$. With the eq. 24 gain law $\kappa$ vanishes at rest, so the linearised
SM-ADRC equals the linearised ADRC: the sliding-mode term acts only at large signal. Circles
mark the masses at which the simulation of section 1 diverged (SM-ADRC: the $\tanh$ case).
"""
    ),
    code(
        r"""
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
"""
    ),
    md(
        r"""
Where the two disagree, `stability.compare_with_simulation` explains why with diagnostic runs:
longer horizons (a slowly growing mode may not reach 10 rad in 15 s) and models with one
nonlinearity removed (Coulomb friction, the exact sign, the voltage limit).
"""
    ),
    code(
        r"""
compared = ("adrc",) if FAST else CONTROLLERS
t0 = time.perf_counter()
report = stability.compare_with_simulation(
    compared, masses[::4] if FAST else masses, duration=DURATION, long_duration=60.0
)
print(f"compared {', '.join(compared)} in {time.perf_counter() - t0:.1f} s")
display(Markdown(stability.agreement_markdown(report)))
"""
    ),
    md(
        r"""
In the full run the linearisation and the 15 s simulations agree on 88-97 % of the masses,
depending on the controller. Almost every disagreement is a linear instability so slow
($\rho$ within $5 \times 10^{-4}$ of 1, e-folding times of seconds to minutes) that the run
stays below the 10 rad threshold for 15 s; the 60 s diagnostic runs then diverge, or the
growth is too slow even for the smooth model. At rest the linearisation cannot see what the
sliding-mode term does at large signal, so for SM-ADRC it predicts the same boundary as for
ADRC, and the simulations confirm that boundary.
"""
    ),
    md(
        r"""
## 4. A sweep sharded over the available devices

`run_sweep(..., mesh="auto")` (the default) splits every chunk of runs over a 1-D device mesh
with `jax.shard_map`: each device simulates its own slice and nothing moves between devices
until the results are gathered. Here the devices are the two CPU devices forced by
`XLA_FLAGS` in the first cell (on a GPU machine: the GPUs; on several hosts: every device after
`jax.distributed.initialize()`, see `flexarm_jax.sharding`). The same sweep, SM-ADRC with the
$\tanh$ sign over the tip mass and the surface constant $\eta$, runs once on all devices and
once on one device. The sharded program is compiled separately and fuses differently, so the
two agree to floating-point rounding at first; with the $\tanh$ sign at small eps and
stick/slip friction many of these float32 runs are chaotic, and last-bit differences grow over
15 s (the same happens between CPU and GPU, or float32 and float64). So the check is on what is
robust: the stability verdicts and the typical IAE.
"""
    ),
    code(
        r"""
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
"""
    ),
    md(
        r"""
On a two-core machine the two CPU "devices" share the same cores, so the sharded run is not
much faster here; the point is that the same code scales out unchanged. On GPUs (one
`flexarm sweep` process per host, every visible GPU used) each device takes an equal slice of
every chunk, and the chunk size bounds the memory whatever the sweep size. The command-line
equivalent of this sweep is

```bash
.venv/bin/flexarm sweep --controller sm-adrc --sign smooth --grid mass_ratio=0.05:25:64:log \
    --grid eta=0.5:50:64:log --out sweep.npz
```
"""
    ),
]

# --------------------------------------------------------------------------------------------
# 04: beyond the article: sensors, delay and plant mismatch
# --------------------------------------------------------------------------------------------
NB04 = [
    md(
        r"""
# 04 - Beyond the article: encoder, gauge noise, delay and plant mismatch

The article simulates ideal sensors, no computation delay and a perfectly known plant. SPEC 11
adds what a real rig has, as a wrapper around the article's plant
(`flexarm_jax.realism.RealisticPlant`): the controllers and the inner loop keep the nominal
parameters, while

- the motor encoder quantises the motor angle to 2 pi / N (and the speed becomes its backward
  difference), `encoder_counts`;
- the strain gauge adds white Gaussian noise (N m) to the coupling torque, `gauge_noise`;
- the voltage computed at t_k is applied D samples later, `delay_samples`;
- the true link stiffness, motor inertia and Coulomb friction are scaled, `stiffness_scale`,
  `inertia_scale`, `friction_scale`.

Every option is a traced leaf of the plant pytree, so a batch of different levels and noise
seeds is one vmapped simulation (`realism.stack_plants` + `simulate_batch(...,
plants_batched=True)`). The full stress test of the paper and tuned gains on the SPEC 10
benchmark is `flexarm stress`; its table and figure are in `docs/realism.md`.

**FAST mode** (`FLEXARM_FAST=1`, what `make test` sets): 3 s runs and coarser grids.
"""
    ),
    code(
        r"""
import os

import matplotlib.pyplot as plt
import numpy as np

import flexarm_jax as fj
from flexarm_jax.realism import EFFECTS, realistic_plant, stack_plants

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
DURATION = 3.0 if FAST else 15.0
SCENARIO = fj.make_scenario("tracking", duration=DURATION)
CONFIG = fj.SimConfig(vmax=10.0)
NAMES = ["pid", "pid-dob", "adrc", "sm-adrc"]
LABELS = {n: fj.make_controller(n).label for n in NAMES}
COLORS = {n: fj.make_controller(n).color for n in NAMES}
print("duration", DURATION, "s; FAST =", FAST)
"""
    ),
    md(
        r"""
## Sweeps of noise, delay and stiffness mismatch

One batched call per controller and effect: every level (and, for the noise, every seed) is
one entry of a stacked `RealisticPlant`. The same seeds are used for every controller (common
random numbers), so differences between controllers are not noise. A cross marks a diverged
run (its IAE is the IAE up to the divergence).
"""
    ),
    code(
        r"""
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


fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
for ax, (effect, values) in zip(axes, SWEEPS.items(), strict=True):
    for name in NAMES:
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
"""
    ),
    md(
        r"""
## Sliders: one run on the realistic rig

Pick a controller and set each effect; the figure shows the tip angle and the applied voltage
against the ideal model (dashed). The defaults are the SPEC 11 "realistic rig" (4096 counts,
1e-3 N m, one sample of delay).
"""
    ),
    code(
        r"""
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
"""
    ),
    md(
        r"""
## The stress test

```bash
.venv/bin/flexarm stress --out docs/realism_stress.json --doc docs/realism.md
```

runs the paper and the tuned gains (`results/tune/tuned_<controller>.json`, written by
`make tune`) of the four controllers on the SPEC 10 benchmark (six runs, 10 V, exact laws,
float64, the worse of S = 50 and S = 100) under every effect at its SPEC 11 stress levels and
under the combined rig, as one batched simulation per controller and substep count, and writes
the table and figure of `docs/realism.md`.
"""
    ),
]


NOTEBOOKS = {
    "01_paper_reproduction.ipynb": NB01,
    "02_gradient_tuning.ipynb": NB02,
    "03_robustness_sweeps.ipynb": NB03,
    "04_realism.ipynb": NB04,
}


def make_notebook(stem: str, cells) -> nbformat.NotebookNode:
    """A notebook with empty outputs and deterministic cell ids (``nb01-00``, ``nb01-01``, ...)."""
    nb = nbformat.v4.new_notebook()
    nb.metadata = {
        "kernelspec": dict(KERNELSPEC),
        "language_info": {"name": "python", "pygments_lexer": "ipython3"},
    }
    short = stem.split("_")[0]
    for i, (kind, source) in enumerate(cells):
        cell_id = f"nb{short}-{i:02d}"
        if kind == "markdown":
            cell = nbformat.v4.new_markdown_cell(source, id=cell_id)
        else:
            cell = nbformat.v4.new_code_cell(source, id=cell_id)
        nb.cells.append(cell)
    nbformat.validate(nb)
    return nb


def render(name: str) -> str:
    """The exact file contents of notebook ``name``."""
    nb = make_notebook(pathlib.Path(name).stem, NOTEBOOKS[name])
    return nbformat.writes(nb) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only check that the files are current")
    p.add_argument("--out", default=str(HERE), help="folder to write to (default: notebooks/)")
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    stale = []
    for name in NOTEBOOKS:
        text = render(name)
        path = out / name
        current = path.read_text() if path.exists() else None
        if current == text:
            continue
        stale.append(name)
        if not args.check:
            path.write_text(text)
            print(f"wrote {path}")
    if args.check and stale:
        print(f"out of date (run {pathlib.Path(__file__).name}): {', '.join(stale)}")
        return 1
    if not stale:
        print("notebooks are up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())

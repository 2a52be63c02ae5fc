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
# # 01 - The flexible arm and the reproduction of Wang et al. (2021)
#
# This notebook introduces the simulated system and reruns the article's experiments
# (Wang et al., *Sliding Mode Robust ADRC for Single-Link Flexible Arm with Large Payload
# Variations*, Electronics 2021, 10, 2995) with the four controllers it compares: PID,
# PID with a disturbance observer (PID+DOB), linear ADRC and sliding-mode ADRC (SM-ADRC).
#
# 1. the model: block diagram in words, equations, parameters;
# 2. one closed-loop run, with the exact and the smooth sign law;
# 3. the article's scenarios for the four controllers: Table 3 analogue and Figs. 3-9;
# 4. the article's claims, one verdict each, and what holds and what does not;
# 5. interactive exploration: sliders for the gains and the tip mass.
#
# Everything below uses the public API of `flexarm_jax` (`simulate`, `reproduce`,
# `plotting`); `make reproduce` produces the same tables for `docs/reproduction.md`.

# %% [markdown]
# **FAST mode.** With the environment variable `FLEXARM_FAST=1` (what `make test` sets) this
# notebook runs the paper preset only (the realistic, 10 V preset is skipped), so that it takes
# well under a minute on two CPU cores. The horizon stays at the article's 15 s even then: the
# claims are about 0-15 s, the impact at 6 s and the steady state after the reference comes to
# rest at 10 s. The numbers quoted in the text are from the full run (`FLEXARM_FAST` unset).

# %%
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
from flexarm_jax.plotting import REFERENCE_STYLE
from flexarm_jax.style import CONTROLLER_COLORS, CONTROLLER_LABELS

# %matplotlib inline

FAST = os.environ.get("FLEXARM_FAST", "") not in ("", "0")
PRESETS = ("paper",) if FAST else ("paper", "realistic")
DURATION = 15.0  # s, the article's horizon
EPS = 0.01  # rad/s, width of tanh(s / eps), the smooth sign of SM-ADRC
WORKDIR = tempfile.TemporaryDirectory(prefix="flexarm_nb01_")  # removed with the kernel
FIGDIR = WORKDIR.name
print(f"FAST={FAST}  presets={PRESETS}  JAX {jax.__version__}  {jax.devices()}")

# %% [markdown]
# ## 1. The model
#
# ### Block diagram, in words
#
# reference $r(t)$ → **outer-loop controller** (PID, PID+DOB, ADRC or SM-ADRC; it sees
# the tip angle $y = \theta_t$) → commanded gearbox angle $u$ → **inner PD motor loop**
# (motor-side reference $n u$, coupling-torque decoupling, optional voltage limit) →
# voltage $V$ → **DC motor** with viscous and Coulomb friction → **gearbox** (ratio $n$)
# → **flexible link** with tip mass $m(t)$ and tip disturbance $d(t)$ → tip angle
# $\theta_t$, measured through the strain gauge, fed back to the outer loop.
#
# ### Plant
#
# With $\theta_m$ the motor angle (motor side), $\omega_m$ its speed, $\theta_t$ the tip
# angle and $\omega_t$ the tip speed:
#
# $$\tau_c = c\left(\frac{\theta_m}{n} - \theta_t\right)
# \qquad\text{(coupling torque, measured by the strain gauge)}$$
#
# $$J\,\dot\omega_m = k V - v\,\omega_m - \Gamma_c - \frac{\tau_c}{n},
# \qquad \Gamma_c = \Gamma_\mathrm{coul}\,\mathrm{sign}(\omega_m)\ \text{when moving}
# \ (\text{stick at } \omega_m = 0)$$
#
# $$\dot\omega_t = \omega_0(t)^2\left(\frac{\theta_m}{n} - \theta_t - d(t)\right),
# \qquad \omega_0(t)^2 = \frac{c}{m(t)\,L^2}$$
#
# ### Time stepping
#
# The controller samples at $t_k = k T_s$ ($T_s$ = 1 ms, integer $k$) and holds $V$ over
# the period. Per plant step of $h = T_s / S$ the viscous term and the Coulomb friction
# are implicit, so the motor sticks exactly when the applied torque cannot overcome
# $\Gamma_\mathrm{coul}$ (no chattering at zero speed):
#
# $$w_f = \frac{\omega_m + h\,(kV - \tau_c/n)/J}{1 + h v / J},\qquad
# \lambda = \frac{h\,\Gamma_\mathrm{coul}/J}{1 + h v/J},\qquad
# \omega_m^+ = w_f - \mathrm{clip}(w_f, -\lambda, \lambda)$$
#
# $$\theta_m^+ = \theta_m + h\,\omega_m^+,\qquad
# \omega_t^+ = \omega_t + h\,\omega_0^2\left(\frac{\theta_m^+}{n} - \theta_t - d\right),
# \qquad \theta_t^+ = \theta_t + h\,\omega_t^+$$
#
# ### Inner PD loop (Section 3.1)
#
# $$\theta_r = n u,\qquad V = \frac{a_m^2(\theta_r - \theta_m)
# + 2 a_m(\dot\theta_r - \omega_m)}{k/J} + \frac{v\,\omega_m}{k}
# + \frac{\tau_c}{k\,n},\qquad V \leftarrow \mathrm{clip}(V, \pm V_\max)$$
#
# with $\dot\theta_r$ a backward difference and $V_\max$ = 10 V in the realistic preset
# only (the paper preset has no limit).
#
# ### Outer-loop controllers (Section 4), with $e = r - y$
#
# * **PID**: $u = k_p e + k_i \sum_k T_s e_k + k_d (e_k - e_{k-1}) / T_s$.
# * **PID+DOB**: $u = u_\mathrm{PID} - \hat d$,
#   $\hat d = Q P_n^{-1} y - Q u$, with the nominal link
#   $P_n(s) = \omega_0^2 / (s^2 + \omega_0^2)$ and the filter
#   $Q(s) = \omega_q^2 / (s + \omega_q)^2$ (assumed: the article does not give it).
# * **ADRC**: the extended-state observer (eq. 15) estimates $z_1 \approx y$,
#   $z_2 \approx \dot y$ and the total disturbance $z_3 \approx f$:
#
#   $$z_1^+ = z_1 + T_s\left(z_2 + \beta_1 (y - z_1)\right),\quad
#   z_2^+ = z_2 + T_s\left(z_3 + \beta_2 (y - z_1) + \hat b\,u\right),\quad
#   z_3^+ = z_3 + T_s\,\beta_3 (y - z_1)$$
#
#   with $(\beta_1, \beta_2, \beta_3) = (3\omega_o, 3\omega_o^2, \omega_o^3)$, and
#
#   $$u_0 = \omega_c^2 (r - z_1) + 2\omega_c (\dot r - z_2),\qquad
#   u = \frac{u_0 - z_3}{\hat b}.$$
#
# * **SM-ADRC** (eqs. 22, 24): ADRC plus a sliding-mode term on the surface
#   $s = \eta e_1 + e_2$ with $e_1 = z_1 - r$, $e_2 = z_2 - \dot r$:
#
#   $$\kappa = \lambda_1 \left|\hat{\dot f}\right| + |u_0| + |\eta e_2 - \ddot r|,\qquad
#   \hat{\dot f} = \beta_3 (y - z_1),\qquad
#   u = \frac{u_0 - z_3 - \kappa\,\mathrm{sgn}(s)}{\hat b}$$
#
#   with $\mathrm{sgn}$ the exact sign or, for gradients, $\tanh(s/\varepsilon)$.
#
# ### Metrics
#
# $\mathrm{IAE} = T_s \sum_{k=1}^{N} |e_k|$ (rad s) over the run and over $6 < t \le 7$ s
# (the impact), max $|e|$, max $|V|$, the total variation of $u$ (chattering) and the SM
# gain $\kappa$ at the end. A run whose $|e|$ exceeds 10 rad is flagged *diverged*, with
# the time it happened; it never produces NaN.
#
# Every assumption the article leaves open (gear ratio $n = 50$, the DOB filter, the
# reference curve, the sign of $d$, the surface form ...) is listed with the option that
# changes it in `docs/model.md`.

# %%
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

# %% [markdown]
# ## 2. One closed-loop run
#
# `simulate` runs the whole loop as one jitted `jax.lax.scan` over the 15 000 control
# periods. Below: SM-ADRC with the paper gains at nominal tip mass on the `tracking`
# scenario (quintic move out to 0.5 rad at 1-3 s and back at 8-10 s, and a 1 degree
# impact pulse at the tip at 6 s), once with the exact sign and once with
# $\tanh(s/\varepsilon)$. The voltage panel shows what the article does not: the exact
# sign switches $u$ every time $s$ changes sign and the stiff inner loop turns this into
# voltage spikes.

# %%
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

# %% [markdown]
# ## 3. The article's scenarios for the four controllers
#
# `reproduce.run_all` runs every scenario of `docs/model.md` (tracking at tip-mass ratios 1,
# 0.1 and 4, the sine disturbance $d = 0.1\sin(\pi t)$ rad, and the tip mass varying in
# [0.1, 18] $m_0$) for PID, PID+DOB, ADRC and SM-ADRC with both sign laws, as one
# vmapped batch per preset: **paper** (no voltage limit) and **realistic**
# ($|V| \le 10$ V). `reproduce.analyse` turns the metrics into the Table 3 analogue and
# the claim verdicts.

# %%
runs, traces = reproduce.run_all(PRESETS, reproduce.VARIANTS[:1], DURATION, EPS, log=print)
analysis = reproduce.analyse(runs, PRESETS, reproduce.VARIANTS[:1], reproduce.DEFAULT_CRITERIA)
results = {"meta": {"presets": list(PRESETS)}, "runs": runs["baseline"], **analysis}
n_runs = len(reproduce.make_jobs(PRESETS, reproduce.VARIANTS[:1]))
print(f"{n_runs} runs of {DURATION:g} s")

# %% [markdown]
# ### Table 3 analogue (tracking at nominal mass, impact at 6 s)
#
# The article's Table 3 has unstated units and a different reference curve, so only the
# ratios to SM-ADRC are comparable.

# %%
for preset, sign in reproduce.combos(PRESETS):
    display(Markdown(f"**{reproduce.combo_label(preset, sign)}**"))
    display(Markdown(reproduce.render_table3(results, preset, sign)))

# %% [markdown]
# ### Figures 3-9 (paper preset)
#
# The analogues of the article's figures; the last one (command $u$ and voltage $V$ per
# controller) is not in the article. A diverged run is drawn up to its divergence and
# its legend says when it diverged.

# %%
figures = reproduce.make_figures(traces, "paper", FIGDIR, DURATION)
for fig_info in figures:
    display(Markdown(f"**{fig_info['caption']}**"))
    display(Image(filename=os.path.join(FIGDIR, fig_info["file"])))

# %% [markdown]
# ## 4. The claims: verdicts
#
# Each claim of the article is turned into explicit checks (`judge_claims`); a
# claim is *reproduced* when every check passes, *not reproduced* when none does, and
# *partly* otherwise.

# %%
display(Markdown(reproduce.render_summary(results)))
for preset, sign in reproduce.combos(PRESETS):
    display(Markdown(f"#### Checks: {reproduce.combo_label(preset, sign)}"))
    display(Markdown(reproduce.render_claims_detail(results, preset, sign)))


# %% [markdown]
# ### What holds and what does not
#
# (Numbers: paper preset, exact sign, full 15 s runs; the cell below checks each
# statement against the runs of this notebook.)
#
# * **Claim 1 holds** with the exact sign: SM-ADRC has the lowest IAE over 0-15 s and over
#   6-7 s, and the ratios PID/SM-ADRC, PID+DOB/SM-ADRC, ADRC/SM-ADRC (2.77, 2.75, 3.56)
#   are within 25 % of the article's (2.83, 2.80, 3.22). With the smooth sign
#   SM-ADRC is still best over 0-15 s, but PID+DOB recovers better from the impact.
# * **Claim 2 holds in part**: the ranking of max $|e|$ under the sine disturbance is
#   the article's, but PID+DOB's max $|e|$ is only ~1.35x SM-ADRC's, not "at least
#   double". All our max $|e|$ are several times the article's: the article's disturbance
#   is read as $d = 0.1\sin(\pi t)$ rad at the tip (its units were lost).
# * **Claim 3 holds in part**: ADRC diverges at 0.1 $m_0$ as the article says, and
#   SM-ADRC is nearly unchanged at 4 $m_0$, **but SM-ADRC diverges at 0.1 $m_0$ too**
#   (paper gains, every preset and sign law). At 0.1 $m_0$ the link's control gain is
#   $10\,\hat b$, and the sliding-mode term, divided by the same $\hat b$, does not
#   restore the margin.
# * **Claim 4 does not hold as stated**: with the tip mass varying in [0.1, 18] $m_0$,
#   ADRC oscillates and diverges, but so does SM-ADRC; PID has the lowest IAE.
#   `docs/reproduction.md` shows that with an ideal inner loop SM-ADRC survives: the PD
#   motor loop, not the outer law alone, decides this claim.
# * **Claim 5 holds in part**: at nominal mass $\kappa$ falls to under 5 % of its peak
#   at steady state, but with the exact sign $u$ keeps switching (chattering) and the
#   voltage peaks exceed 1000 V without a limit; the $\tanh$ law does not chatter.
#
# Notebook 03 maps where each controller is stable over the tip mass and the gains, and
# notebook 02 tunes the gains for the whole mass range.

# %%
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

# %% [markdown]
# ## 5. Interactive exploration
#
# With `ipywidgets` installed (`.venv/bin/pip install ipywidgets`), the cell below shows a
# controller menu, sliders for its gains (log scale, a decade either side of the paper value)
# and for the tip-mass ratio, and buttons for the preset and the SM-ADRC sign law. Every change
# reruns the 15 s `tracking` scenario (a fraction of a second once compiled: the gains and the
# mass are traced, so moving a slider never recompiles; a new controller, preset or sign law
# compiles once) and redraws the tip trajectory and the motor voltage. Without `ipywidgets` it
# draws one static figure: SM-ADRC (tanh sign) with the paper gains at three tip masses.

# %%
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

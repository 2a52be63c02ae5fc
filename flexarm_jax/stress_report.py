"""Figure and markdown page of a `flexarm stress` result (every number from the result dict)."""

from __future__ import annotations

import datetime
import os

import matplotlib
import matplotlib.transforms

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .io import savefig_atomic, write_text_atomic
from .realism import EFFECTS
from .stress import (
    DOC_MARKERS,
    LIMIT_CYCLE_NOMINAL_FACTOR,
    LIMIT_CYCLE_RMS_SHARE,
    MODAL_BEAM_MASSES,
    breaking_table,
    stress_table,
    survival_text,
)
from .style import controller_color, controller_label

BEGIN, END = DOC_MARKERS
LOG_X = {"encoder_counts", "gauge_noise"}


def _series(result):
    """(controller, gain set) -> effect -> list of rows in level order."""
    out = {}
    for r in result["rows"]:
        out.setdefault((r["controller"], r["gain_set"]), {}).setdefault(r["effect"], []).append(r)
    return out


def _panel_rows(by_effect, effect):
    nominal = by_effect.get("nominal", [])
    if effect == "rig":
        rows = nominal + by_effect.get("rig", [])
        return rows, np.arange(len(rows), dtype=float)
    if effect == "modal":  # the nominal (massless) link at beam mass 0
        rows = nominal + by_effect.get("modal", [])
        return rows, np.array([0.0] + [r["level"] for r in rows[len(nominal) :]], float)
    rows = by_effect.get(effect, [])
    return rows, np.array([r["level"] for r in rows], float)


def plot_stress(result, path):
    """One column per effect (one for nominal vs the rig, and one for the modal link's beam
    masses with the nominal massless link at 0), one line per controller and gain set (solid:
    paper gains, dashed: tuned; dotted / dash-dotted: the same with the derivative filter).
    Top: worst-case IAE vs level over the settings where no run diverged (a diverged setting's
    IAE is only up to the divergence, so not a score: a cross in its line's colour at the top of
    the panel marks it). Bottom: the share of benchmark runs that diverged."""
    series = _series(result)
    effects = [e for e in EFFECTS if any(e in s for s in series.values())]
    panels = effects + [p for p in ("rig", "modal") if any(p in s for s in series.values())]
    ncols = len(panels)
    fig, axes = plt.subplots(
        2, ncols, figsize=(3.1 * ncols, 6.2), squeeze=False, height_ratios=(3, 2), sharex="col"
    )
    for col, effect in enumerate(panels):
        ax, ax_div = axes[0, col], axes[1, col]
        marks = matplotlib.transforms.blended_transform_factory(ax.transData, ax.transAxes)
        finite = []
        for i, ((c, g), by_effect) in enumerate(series.items()):
            rows, x = _panel_rows(by_effect, effect)
            if not rows:
                continue
            color = controller_color(c)
            style = {"paper": "-", "tuned": "--"}.get(g, ":" if g.startswith("paper") else "-.")
            label = f"{controller_label(c)} {g}"
            div = np.array([r["diverged"] for r in rows])
            y = np.array([np.nan if d else r["worst_iae"] for r, d in zip(rows, div, strict=True)])
            finite.extend(y[np.isfinite(y) & (y > 0)])
            ax.plot(x, y, style, color=color, marker="o", ms=3, label=label)
            yy = np.full(int(div.sum()), 0.97 - 0.025 * i)
            ax.plot(x[div], yy, "x", color=color, ms=4, mew=1.2, transform=marks)
            share = np.array([r["n_diverged"] / max(r["n_runs"], 1) for r in rows])
            ax_div.plot(x, 100 * share, style, color=color, marker="o", ms=3)
        if finite:
            ax.set_yscale("log")
            lo, hi = np.log10(min(finite)), np.log10(max(finite))
            ax.set_ylim(10 ** (lo - 0.2), 10 ** (hi + 0.25 * max(hi - lo, 1.0) + 0.2))
        else:
            ax.set_yticks([])
            ax.text(
                0.5,
                0.4,
                "no setting\nwithout divergence",
                transform=ax.transAxes,
                ha="center",
                fontsize=8,
            )
        if effect == "rig":
            ax.set_title("nominal vs realistic rig", fontsize=9)
            ax_div.set_xticks([0, 1], ["nominal", "rig"])
        elif effect == "modal":
            modes = result["settings"]["modal"]["modes"]
            ax.set_title(f"modal link ({modes} modes)", fontsize=9)
            ax_div.set_xlabel("beam mass (kg; 0: the article's link)", fontsize=8)
        else:
            e = EFFECTS[effect]
            ax.set_title(e.label, fontsize=9)
            ax_div.set_xlabel(f"{e.field} ({e.unit})", fontsize=8)
            if effect in LOG_X:
                ax_div.set_xscale("log")
        ax_div.set_ylim(-5, 105)
        for a in (ax, ax_div):
            a.grid(True, which="both", alpha=0.3)
            a.tick_params(labelsize=7)
    axes[0, 0].set_ylabel("worst IAE, no run diverged (rad s)", fontsize=8)
    axes[1, 0].set_ylabel("benchmark runs diverged (%)", fontsize=8)
    handles, labels = [], []
    for a in axes[0]:
        for h, lab in zip(*a.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=8, frameon=False)
    s = result["settings"]
    fig.suptitle(
        "robust benchmark under realism effects (S = "
        + ", ".join(map(str, s["substeps"]))
        + f", {'float64' if s['float64'] else 'float32'}; x: a run diverged)",
        fontsize=10,
    )
    fig.subplots_adjust(left=0.04, right=0.99, top=0.9, bottom=0.2, wspace=0.3, hspace=0.12)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    savefig_atomic(fig, path, dpi=90)
    plt.close(fig)
    return path


def _levels_text(result=None) -> str:
    lines = ["| column | effect | levels |", "|---|---|---|"]
    short = {
        "encoder_counts": "enc N",
        "gauge_noise": "noise sigma",
        "delay_samples": "delay D",
        "stiffness_scale": "c x s",
        "inertia_scale": "J x s",
        "friction_scale": "Fc x s",
    }
    for f, e in EFFECTS.items():
        lv = ", ".join(f"{v:g}" for v in e.levels)
        lines.append(f"| {short[f]} | {e.label} (`{e.option}`, {e.unit}) | {lv} |")
    modal = (result or {}).get("settings", {}).get("modal")
    if modal:
        masses = ", ".join(f"{b:g}" for b in modal.get("beam_masses", MODAL_BEAM_MASSES))
        lines.append(
            f"| modal m_b | the modal link (`--plant modal --modes {modal['modes']} "
            f"--modal-damping {modal['modal_damping']:g}`, ideal sensors; `--beam-mass`, kg) "
            f"| {masses} |"
        )
    return "\n".join(lines)


def generated_section(result, plot, command, doc_dir) -> str:
    s = result["settings"]
    rel = os.path.relpath(plot, doc_dir)
    rig = ", ".join(f"{EFFECTS[k].option} {v:g}" for k, v in s["rig"].items())
    tuned = [gs for gs in s["gain_sets"] if gs["label"].startswith("tuned")]
    tuned_text = (
        "tuned gains from " + ", ".join(dict.fromkeys(f"`{gs['source']}`" for gs in tuned))
        if tuned
        else "no tuned gain files found (paper gains only)"
    )
    modal = s.get("modal")
    modal_text = (
        f" Modal link (columns `modal m_b`, [modal.md](modal.md)): {modal['modes']} modes, "
        f"damping {modal['modal_damping']:g}, beam masses "
        + ", ".join(f"{b:g}" for b in modal["beam_masses"])
        + " kg, ideal sensors, the same benchmark and gains."
        if modal
        else ""
    )
    judge = (
        "the judge's model (docs/benchmark.md#the-judge)"
        if s["judge"]
        else "**a cheaper, non-judge model**"
    )
    lines = [
        BEGIN,
        "",
        f"Command: `{command}`; written {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC;"
        f" {result['runs']} runs in {result['wall_s']:.0f} s on "
        f"{result['devices']['n_devices']} {result['devices']['platform']} device(s).",
        "",
        f"Model: {judge}: float64 = {s['float64']}, exact friction and exact sign, "
        f"{s['vmax']:g} V, S = {', '.join(map(str, s['substeps']))} (the worst counts), "
        f"{s['duration']:g} s; benchmark runs: {', '.join(s['benchmark'])}; noise seeds "
        f"{s['seeds']} (the worst counts; common random numbers across gain sets). "
        f"Realistic rig: {rig}.{modal_text} Gains: paper (the article) and {tuned_text}.",
        "",
        "Each cell: the worst IAE (rad s) over the benchmark runs, seeds and substep counts; "
        "**DIV** (n): n of those runs diverged (|e| > 10 rad or non-finite); a diverged "
        "setting's IAE (up to the divergence) is not a score; lim: no run diverged, but the "
        f"worst RMS voltage exceeds {LIMIT_CYCLE_RMS_SHARE:g} x {s['vmax']:g} V and, where "
        f"the gain set's nominal setting has no divergence, {LIMIT_CYCLE_NOMINAL_FACTOR:g} x "
        "its nominal one (a limit cycle at the voltage limit, not a result).",
        "",
        stress_table(result),
        "",
        _levels_text(result),
        "",
        f"![worst-case IAE vs stress level]({rel})",
        "",
        "The stress levels of each effect (mildest first) at which more benchmark runs "
        "diverge than in the nominal model (`-`: none of the levels does; nominal diverged: "
        "runs diverged / runs simulated, over runs, seeds and substep counts):",
        "",
        breaking_table(result),
        "",
        "Which gains survive (no benchmark run diverges):",
        "",
        survival_text(result),
        "",
        END,
    ]
    return "\n".join(lines)


def write_doc(result, path, plot, command):
    """Write the generated section into ``path`` (between the markers, keeping the hand-written
    text around them), or a new page holding only that section."""
    section = generated_section(result, plot, command, os.path.dirname(os.path.abspath(path)))
    if os.path.exists(path):
        with open(path) as f:
            text = f.read()
        if BEGIN in text and END in text:
            head, rest = text.split(BEGIN, 1)
            _, tail = rest.split(END, 1)
            text = head + section + tail
        else:
            text = text.rstrip("\n") + "\n\n" + section + "\n"
    else:
        text = "# Realism stress test\n\n" + section + "\n"
    write_text_atomic(path, text)
    return path

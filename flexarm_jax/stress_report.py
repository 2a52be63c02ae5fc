"""Figure and markdown page of a `flexarm stress` result (every number from the result dict)."""

from __future__ import annotations

import datetime
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .controllers import CONTROLLERS
from .io import savefig_atomic, write_text_atomic
from .realism import EFFECTS
from .stress import DOC_MARKERS, breaking_table, controller_label, stress_table, survival_text

BEGIN, END = DOC_MARKERS
LOG_X = {"encoder_counts", "gauge_noise"}


def _series(result):
    """(controller, gain set) -> effect -> list of rows in level order."""
    out = {}
    for r in result["rows"]:
        out.setdefault((r["controller"], r["gain_set"]), {}).setdefault(r["effect"], []).append(r)
    return out


def plot_stress(result, path):
    """Worst-case IAE vs level, one panel per effect (and one for nominal vs rig), one line
    per controller and gain set (solid: paper gains, dashed: tuned; dotted / dash-dotted: the
    same with the derivative filter); x marks a diverged
    setting (its IAE is only up to the divergence)."""
    series = _series(result)
    effects = [e for e in EFFECTS if any(e in s for s in series.values())]
    panels = [*effects, "rig"] if any("rig" in s for s in series.values()) else effects
    ncols = min(4, len(panels))
    nrows = int(np.ceil(len(panels) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.4 * nrows), squeeze=False)
    for ax, effect in zip(axes.flat, panels, strict=False):
        for (c, g), by_effect in series.items():
            color = CONTROLLERS[c].color
            style = {"paper": "-", "tuned": "--"}.get(g, ":" if g.startswith("paper") else "-.")
            nominal = by_effect.get("nominal", [])
            if effect == "rig":
                rows = nominal + by_effect.get("rig", [])
                x = np.arange(len(rows))
            else:
                rows = by_effect.get(effect, [])
                x = np.array([r["level"] for r in rows], float)
            if not rows:
                continue
            y = np.array([r["worst_iae"] for r in rows], float)
            div = np.array([r["diverged"] for r in rows])
            ax.plot(x, y, style, color=color, marker="o", ms=3, label=f"{controller_label(c)} {g}")
            ax.plot(x[div], y[div], "x", color="k", ms=8, mew=2)
        if effect == "rig":
            ax.set_xticks([0, 1], ["nominal", "realistic rig"])
            ax.set_title("combined realistic rig", fontsize=9)
        else:
            e = EFFECTS[effect]
            ax.set_title(e.label, fontsize=9)
            ax.set_xlabel(f"{e.field} ({e.unit})")
            if effect in LOG_X:
                ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    axes.flat[0].set_ylabel("worst IAE over the benchmark (rad s)")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    s = result["settings"]
    fig.suptitle(
        "SPEC 10 benchmark under SPEC 11 effects (S = "
        + ", ".join(map(str, s["substeps"]))
        + f", {'float64' if s['float64'] else 'float32'}; x: diverged)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    savefig_atomic(fig, path, dpi=90)
    plt.close(fig)
    return path


def _levels_text() -> str:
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
    return "\n".join(lines)


def generated_section(result, plot, command, doc_dir) -> str:
    s = result["settings"]
    rel = os.path.relpath(plot, doc_dir)
    rig = ", ".join(f"{EFFECTS[k].option} {v:g}" for k, v in s["rig"].items())
    tuned = [gs for gs in s["gain_sets"] if gs["label"] == "tuned"]
    tuned_text = (
        "tuned gains from " + ", ".join(f"`{gs['source']}`" for gs in tuned)
        if tuned
        else "no tuned gain files found (paper gains only)"
    )
    judge = "the SPEC 10 judge's model" if s["judge"] else "**a cheaper, non-judge model**"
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
        f"Realistic rig: {rig}. Gains: paper (SPEC 1) and {tuned_text}.",
        "",
        "Each cell: the worst IAE (rad s) over the benchmark runs, seeds and substep counts; "
        "**DIV** (n): n of those runs diverged (|e| > 10 rad or non-finite); a diverged "
        "setting's IAE (up to the divergence) is not a score.",
        "",
        stress_table(result),
        "",
        _levels_text(),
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

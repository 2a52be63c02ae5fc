"""The reproduction figures (trajectories, errors and voltages per scenario)."""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

from .article import NAMES
from .runs import CONTROLLER_RUNS, PRESET_VMAX, SIGN_LAWS

# ------------------------------------------------------------------------------ figures
SIGN_LABEL = {"none": "", "exact": " (sign)", "smooth": " (tanh)"}
SIGN_STYLE = {"none": "-", "exact": "-", "smooth": "--"}
PRESET_TEXT = {
    "paper": "paper preset (no voltage limit)",
    "realistic": "realistic preset (|V| <= 10 V)",
}


def _curves(traces, preset, scenario, mk, runs=CONTROLLER_RUNS):
    from ..plotting import Curve

    return [
        Curve(c, NAMES[c] + SIGN_LABEL[s], traces[(preset, scenario, mk, c, s)], SIGN_STYLE[s])
        for c, s in runs
        if (preset, scenario, mk, c, s) in traces
    ]


def make_figures(traces: Mapping, preset: str, figdir: str, duration: float) -> list[dict]:
    """The article's Figs. 3-9 and the actuation figure for one preset; [{file, caption}]."""
    from .. import plotting
    from ..plotting import Curve

    os.makedirs(figdir, exist_ok=True)
    impact = 6.0 if duration > 6.0 else None
    where = PRESET_TEXT[preset]
    figs = []

    def add(fname, caption):
        figs.append({"file": fname, "caption": caption, "preset": preset})

    name = f"fig3_tracking_{preset}.png"
    plotting.plot_tracking(
        _curves(traces, preset, "tracking", "1"),
        os.path.join(figdir, name),
        f"Fig. 3 analogue: tracking at nominal mass, impact at 6 s - {where}",
        impact,
    )
    add(
        name,
        f"Fig. 3 analogue: tip trajectories and tracking errors at nominal tip mass, "
        f"1 deg impact pulse at 6 s; {where}.",
    )
    name = f"fig4_sine_{preset}.png"
    plotting.plot_tracking(
        _curves(traces, preset, "sine", "1"),
        os.path.join(figdir, name),
        f"Fig. 4 analogue: sine disturbance d = 0.1 sin(pi t) rad - {where}",
    )
    add(name, f"Fig. 4 analogue: tracking under the sine disturbance; {where}.")
    name = f"fig5_6_mass_ratios_{preset}.png"
    columns = [
        (f"tip mass {m} m0", _curves(traces, preset, "tracking", m)) for m in ("0.1", "1", "4")
    ]
    plotting.plot_mass_ratios(
        columns,
        os.path.join(figdir, name),
        f"Figs. 5-6 analogue: tip mass 0.1, 1 and 4 m0 - {where}",
        impact,
    )
    add(
        name,
        f"Figs. 5-6 analogue: trajectories (top) and errors (bottom) at 0.1, 1 and 4 m0; {where}.",
    )
    name = f"fig7_8_varying_mass_{preset}.png"
    plotting.plot_varying_mass(
        _curves(traces, preset, "varying-mass", "1"),
        os.path.join(figdir, name),
        f"Figs. 7-8 analogue: tip mass varying in [0.1, 18] m0 - {where}",
        impact,
    )
    add(
        name,
        f"Figs. 7-8 analogue: mass profile, trajectories and errors with the varying tip "
        f"mass; {where}.",
    )
    name = f"fig9_kappa_{preset}.png"
    panels = []
    for sign in SIGN_LAWS:
        curves = []
        for (scen, mk), style in zip(
            (("tracking", "0.1"), ("tracking", "1"), ("tracking", "4"), ("varying-mass", "1")),
            ("-", "--", ":", "-."),
            strict=True,
        ):
            key = (preset, scen, mk, "sm-adrc", sign)
            if key in traces:
                label = f"{mk} m0" if scen == "tracking" else "varying mass"
                curves.append(Curve("sm-adrc", label, traces[key], style))
        panels.append((f"SM-ADRC{SIGN_LABEL[sign]}", curves))
    plotting.plot_kappa(
        panels, os.path.join(figdir, name), f"Fig. 9 analogue: SM gain kappa - {where}"
    )
    add(
        name,
        f"Fig. 9 analogue: the SM gain kappa over time for the robustness runs, both sign "
        f"laws (log scale); {where}.",
    )
    name = f"actuation_{preset}.png"
    width = min(0.05, 0.01 * duration)
    z0 = 0.16 * duration
    chatter = traces.get((preset, "tracking", "1", "sm-adrc", "exact"))
    if chatter is not None and np.asarray(chatter["valid"]).any():
        good = np.asarray(chatter["valid"], bool)
        peak = np.argmax(np.where(good, np.abs(chatter["voltage"]), -1.0))
        z0 = max(0.0, float(chatter["t"][peak]) - width / 2)  # centred on the largest |V|
    plotting.plot_actuation(
        _curves(traces, preset, "tracking", "1"),
        os.path.join(figdir, name),
        f"Not in the article: command u and motor voltage V at nominal mass - {where}",
        zoom=(z0, z0 + width),
        vmax=PRESET_VMAX[preset],
    )
    add(
        name,
        f"Not in the article: outer-loop command u and motor voltage V per controller at "
        f"nominal mass, with a zoom on the steady state where chattering shows; {where}.",
    )
    return figs

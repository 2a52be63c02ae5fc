"""Figures of robustness sweeps and linear stability (headless, PNG).

- `plot_stability_map`: fraction of stable runs and worst-case IAE over a 2-D gain grid, across
  the swept mass ratios, with the paper gains (and any tuned gains) marked;
- `plot_metrics_vs_mass`: IAE, max |e| and max |V| versus mass ratio, one line per case
  (controller colours from `flexarm_jax.plotting`), diverged runs marked;
- `plot_spectral_radius`: spectral radius of the linearised loop versus mass ratio.

``python -m flexarm_jax.sweep_plots OUTDIR`` regenerates the figures and tables of
docs/sweeps.md (see ``--help``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from . import plotting  # noqa: F401  (selects the Agg backend)
from .errors import ValidationError
from .style import CONTROLLER_COLORS, CONTROLLER_LABELS

MASS_AXIS = "mass_ratio"


def _plt():
    import matplotlib.pyplot as plt

    return plt


def _is_log_spaced(values) -> bool:
    v = np.asarray(values, dtype=float)
    if v.size < 3 or np.any(v <= 0):
        return False
    r = np.diff(np.log(v))
    return bool(np.allclose(r, r[0], rtol=1e-6)) and not np.allclose(np.diff(v), np.diff(v)[0])


def _edges(values, log):
    v = np.log(values) if log else np.asarray(values, dtype=float)
    if v.size == 1:
        e = np.array([v[0] - 0.5, v[0] + 0.5]) if not log else np.array([v[0] - 0.1, v[0] + 0.1])
    else:
        mid = 0.5 * (v[1:] + v[:-1])
        e = np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])
    return np.exp(e) if log else e


def _case_name(case: dict) -> str:
    label = CONTROLLER_LABELS.get(case["controller"], case["controller"])
    if case.get("sign", "-") != "-":
        label += f" ({case['sign']} sign)"
    return label


def stability_map_data(result, x: str, y: str, case: int = 0):
    """Per gain pair (arrays of shape (len(y values), len(x values))):

    - the fraction of the swept mass ratios whose run did not diverge;
    - the worst-case IAE over the mass ratios (inf where any run diverged: unbounded);
    - the worst IAE over the runs that did not diverge (NaN where none survived).
    """
    names = result.axis_names
    if MASS_AXIS not in names or set(names) != {MASS_AXIS, x, y} or x == y:
        raise ValidationError(
            f"a stability map needs a sweep over exactly mass_ratio, {x} and {y}; "
            f"this one has axes {', '.join(names)}"
        )
    m = result.case_metrics(case)
    order = [names.index(MASS_AXIS), names.index(y), names.index(x)]
    div = np.transpose(m["diverged"], order).astype(bool)
    iae = np.transpose(m["iae"], order).astype(float)
    frac = 1.0 - div.mean(axis=0)
    worst = np.where(div.any(axis=0), np.inf, iae.max(axis=0))
    stable_iae = np.where(div, -np.inf, iae).max(axis=0)
    worst_stable = np.where(div.all(axis=0), np.nan, stable_iae)
    return frac, worst, worst_stable


def plot_stability_map(
    result,
    x: str,
    y: str,
    *,
    case: int = 0,
    marks: dict | None = None,
    path: str | None = None,
    paper_gains: dict | None = None,
):
    """Heat maps over gains (x, y): fraction of stable runs and worst-case IAE over mass.

    Args:
      result: a `SweepResult` over exactly ``mass_ratio``, ``x`` and ``y``.
      marks: extra gain points to mark, label -> {gain: value} (e.g. tuned gains).
      paper_gains: the point marked "paper gains" (default: the controller's paper gains).
    """
    plt = _plt()
    from matplotlib.colors import LogNorm

    frac, worst, worst_stable = stability_map_data(result, x, y, case)
    info = result.cases[case]
    xs, ys = result.axes[x], result.axes[y]
    lx, ly = _is_log_spaced(xs), _is_log_spaced(ys)
    xe, ye = _edges(xs, lx), _edges(ys, ly)
    masses = result.axes[MASS_AXIS]
    if paper_gains is None:
        from .controllers import make_controller

        paper_gains = make_controller(info["controller"]).default_gains()._asdict()
    points = {"paper gains": paper_gains, **(marks or {})}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    im0 = axes[0].pcolormesh(xe, ye, frac, cmap="RdYlGn", vmin=0.0, vmax=1.0)
    fig.colorbar(im0, ax=axes[0], label="fraction of stable runs")
    finite = worst_stable[np.isfinite(worst_stable)]
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.6")
    norm = LogNorm(vmin=finite.min(), vmax=finite.max()) if finite.size else None
    im1 = axes[1].pcolormesh(xe, ye, np.ma.masked_invalid(worst_stable), cmap=cmap, norm=norm)
    fig.colorbar(im1, ax=axes[1], label="worst-case IAE over mass, rad s")
    # hatch the pairs with a diverged run: their true worst case is unbounded
    from matplotlib.patches import Rectangle

    for iy, ix in zip(*np.nonzero(~np.isfinite(worst)), strict=True):
        axes[1].add_patch(
            Rectangle(
                (xe[ix], ye[iy]),
                xe[ix + 1] - xe[ix],
                ye[iy + 1] - ye[iy],
                fill=False,
                hatch="///",
                edgecolor="white",
                linewidth=0.0,
                alpha=0.7,
            )
        )
    n_bounded = int(np.isfinite(worst).sum())
    axes[1].set_title(
        f"worst-case IAE ({n_bounded}/{worst.size} pairs stable at every mass; hatched: "
        "some run diverged,\nworst over its stable runs shown; grey: all diverged)",
        fontsize=9,
    )
    styles = ["*", "P", "X", "D", "^", "v"]
    for ax in axes:
        ax.set_xscale("log" if lx else "linear")
        ax.set_yscale("log" if ly else "linear")
        ax.set_xlabel(_gain_label(x))
        ax.set_ylabel(_gain_label(y))
        for (label, g), marker in zip(points.items(), styles, strict=False):
            if x in g and y in g:
                ax.plot(
                    g[x],
                    g[y],
                    marker=marker,
                    ms=14,
                    mfc="white",
                    mec="black",
                    ls="none",
                    label=label,
                )
        ax.legend(loc="best", fontsize=8)
    axes[0].set_title("fraction of stable runs")
    fig.suptitle(
        f"{_case_name(info)}, {info['scenario']}, {info['preset']} preset: "
        f"{len(masses)} mass ratios {masses.min():.3g}-{masses.max():.3g}"
    )
    return _finish(fig, path)


_GAIN_UNITS = {
    "wc": "controller bandwidth wc, rad/s",
    "wo": "observer bandwidth wo, rad/s",
    "bhat": "b_hat, 1/s^2",
    "eta": "surface constant eta, 1/s",
    "lam": "SM gain lambda1",
    "kp": "kp",
    "ki": "ki, 1/s",
    "kd": "kd, s",
    "wq": "DOB bandwidth wq, rad/s",
}


def _gain_label(name):
    return _GAIN_UNITS.get(name, name)


def plot_metrics_vs_mass(result, *, cases=None, path: str | None = None):
    """IAE, max |e| and max |V| versus mass ratio (log x), one line per case.

    ``result`` is a `SweepResult` whose only axis is ``mass_ratio``. Diverged runs are left
    out of the lines and marked with x on the axis.
    """
    plt = _plt()
    if result.axis_names != (MASS_AXIS,):
        raise ValidationError(
            f"metrics versus mass needs a sweep over mass_ratio only; got {result.axis_names}"
        )
    masses = result.axes[MASS_AXIS]
    cases = range(len(result.cases)) if cases is None else cases
    panels = [
        ("iae", "IAE, rad s"),
        ("max_abs_error", "max |e|, rad"),
        ("max_abs_voltage", "max |V|, V"),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), constrained_layout=True)
    linestyles = {"-": "-", "exact": "-", "smooth": "--"}
    for row, c in enumerate(cases):
        info = result.cases[c]
        m = result.case_metrics(c)
        div = m["diverged"].astype(bool)
        color = CONTROLLER_COLORS.get(info["controller"], "black")
        ls = linestyles.get(info.get("sign", "-"), ":")
        label = _case_name(info)
        if len(result.cases) > 1 and len({cc["preset"] for cc in result.cases}) > 1:
            label += f", {info['preset']}"
        for ax, (key, _) in zip(axes, panels, strict=True):
            y = np.where(div, np.nan, m[key].astype(float))
            ax.plot(masses, y, color=color, ls=ls, label=f"{label} ({div.sum()} diverged)")
            if div.any():
                ax.plot(  # one row of ticks per case, in axes coordinates
                    masses[div],
                    np.full(div.sum(), 0.02 + 0.025 * row),
                    "|",
                    color=color,
                    ms=5,
                    transform=ax.get_xaxis_transform(),
                )
    for ax, (_, ylabel) in zip(axes, panels, strict=True):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("tip-mass ratio m / m0")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    info = result.cases[0]
    fig.suptitle(
        f"{info['scenario']}, {info['duration']:g} s; ticks along the bottom: diverged runs, "
        "one row per line (they are not drawn in the lines)"
    )
    return _finish(fig, path)


def plot_spectral_radius(
    stabilities: dict, *, diverged: dict | None = None, path: str | None = None
):
    """Spectral radius of the linearised loop versus mass ratio for each controller.

    Args:
      stabilities: controller name -> `LinearStability`.
      diverged: optional controller name -> bool array (same mass ratios): simulated
        divergences, drawn as markers on the curves.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4.8), constrained_layout=True)
    drawn = {}
    for name, st in stabilities.items():
        color = CONTROLLER_COLORS.get(name, "black")
        label = CONTROLLER_LABELS.get(name, name)
        # a controller whose linearisation equals one drawn before (e.g. a switching term
        # that is second order at rest) is drawn dashed over it
        same = [o for o, r in drawn.items() if np.shape(r) == np.shape(st.spectral_radius)]
        twin = next((o for o in same if np.allclose(st.spectral_radius, drawn[o])), None)
        label += f" (= {CONTROLLER_LABELS.get(twin, twin)} at rest)" if twin else ""
        ls = "--" if twin else "-"
        drawn[name] = st.spectral_radius
        ax.plot(st.mass_ratio, st.spectral_radius, color=color, ls=ls, label=label)
        if diverged is not None and name in diverged:
            d = np.asarray(diverged[name], bool)
            ax.plot(st.mass_ratio[d], st.spectral_radius[d], "o", ms=3, mfc="none", color=color)
    ax.axhline(1.0, color="black", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("tip-mass ratio m / m0")
    ax.set_ylabel("spectral radius of the one-period Jacobian")
    title = "linearised at rest (friction off, smooth sign); > 1: unstable"
    if diverged is not None:
        title += "\ncircles: the 15 s simulation diverged"
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _finish(fig, path)


def _finish(fig, path):
    if path is not None:
        tmp = f"{path}.tmp{os.getpid()}.png"
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, path)
        _plt().close(fig)
        return path
    return fig


# ------------------------------------------------------------------------ docs figures
MAPS = (
    ("adrc", "wc", "wc=1:20:24:log", "wo", "wo=5:200:24:log"),
    ("sm-adrc", "bhat", "bhat=5:300:24:log", "lam", "lam=0:0.2:21"),
    ("pid", "kp", "kp=0.1:30:24:log", "kd", "kd=0.01:5:24:log"),
)


def make_docs(
    outdir: str,
    *,
    n_mass: int = 512,
    n_map_mass: int = 32,
    tuned: dict | None = None,
    chunk_size: int = 4096,
    progress: bool = True,
) -> dict:
    """Regenerate the figures and tables of docs/sweeps.md into ``outdir``; returns a summary."""
    from . import stability
    from .params import PAPER_CONFIG, REALISTIC_CONFIG
    from .sweep import make_cases, run_sweep

    os.makedirs(outdir, exist_ok=True)
    summary = {}
    masses = np.geomspace(0.05, 25.0, n_mass)
    controllers = ("pid", "pid-dob", "adrc", "sm-adrc")
    for preset in ("paper", "realistic"):
        cases = make_cases(
            controllers,
            ("tracking",),
            signs=("exact", "smooth"),
            presets=(preset,),
            sm_options={"eps": 0.01},
        )
        t0 = time.perf_counter()
        res = run_sweep(cases, masses, chunk_size=chunk_size, progress=progress)
        res.to_npz(os.path.join(outdir, f"mass_sweep_{preset}.npz"))
        plot_metrics_vs_mass(res, path=os.path.join(outdir, f"metrics_vs_mass_{preset}.png"))
        summary[f"mass_sweep_{preset}"] = {
            "wall_s": time.perf_counter() - t0,
            "diverged": {
                c["label"]: int(res.metrics["diverged"][i].sum()) for i, c in enumerate(res.cases)
            },
            "runs": int(res.metrics["iae"].size),
        }
    for ctrl, x, gx, y, gy in MAPS:
        mass = f"mass_ratio=0.05:25:{n_map_mass}:log"
        preset_cases = make_cases(
            (ctrl,), ("tracking",), signs=("exact",), presets=("paper",), sm_options={"eps": 0.01}
        )
        t0 = time.perf_counter()
        res = run_sweep(
            preset_cases, None, [mass, gx, gy], chunk_size=chunk_size, progress=progress
        )
        marks = {"tuned": tuned[ctrl]} if tuned and ctrl in tuned else None
        plot_stability_map(
            res, x, y, marks=marks, path=os.path.join(outdir, f"stability_map_{ctrl}_{x}_{y}.png")
        )
        frac, worst, _ = stability_map_data(res, x, y)
        summary[f"map_{ctrl}_{x}_{y}"] = {
            "runs": int(res.metrics["iae"].size),
            "wall_s": time.perf_counter() - t0,
            "fraction_of_gain_pairs_stable_at_every_mass": float(np.mean(frac == 1.0)),
            "max_fraction_of_masses_stable": float(frac.max()),
            "gains_with_max_fraction": _argbest(res, x, y, -frac),
            "best_worst_case_iae": float(worst.min()) if np.isfinite(worst).any() else None,
            "best_gains": _argbest(res, x, y, worst),
        }
    stab = {c: stability.linear_stability(c, None, masses) for c in controllers}
    reports = {}
    for preset, config in (("paper", PAPER_CONFIG), ("realistic", REALISTIC_CONFIG)):
        rep = stability.compare_with_simulation(
            controllers, masses, config=config, chunk_size=chunk_size
        )
        reports[preset] = rep
        with open(os.path.join(outdir, f"agreement_{preset}.md"), "w") as f:
            f.write(stability.agreement_markdown(rep))
        with open(os.path.join(outdir, f"agreement_{preset}.json"), "w") as f:
            json.dump(rep, f, separators=(",", ":"))
    div = {
        c: np.array([r["diverged"] for r in reports["paper"]["rows"] if r["controller"] == c])
        for c in controllers
    }
    plot_spectral_radius(stab, diverged=div, path=os.path.join(outdir, "spectral_radius.png"))
    summary["agreement_counts"] = {k: v["counts"] for k, v in reports.items()}
    with open(os.path.join(outdir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def _argbest(res, x, y, worst):
    if not np.isfinite(worst).any():
        return None
    iy, ix = np.unravel_index(np.argmin(worst), worst.shape)
    return {x: float(res.axes[x][ix]), y: float(res.axes[y][iy])}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m flexarm_jax.sweep_plots", description=__doc__)
    p.add_argument("outdir", help="folder for the figures, .npz results and tables")
    p.add_argument("--n-mass", type=int, default=512, help="mass ratios of the 1-D sweeps")
    p.add_argument("--n-map-mass", type=int, default=32, help="mass ratios of each map")
    p.add_argument("--tuned", default=None, help="JSON {controller: {gain: value}} to mark")
    p.add_argument("--x64", action="store_true", help="simulate in float64")
    args = p.parse_args(argv)
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    tuned = None
    if args.tuned:
        with open(args.tuned) as f:
            tuned = json.load(f)
    summary = make_docs(args.outdir, n_mass=args.n_mass, n_map_mass=args.n_map_mass, tuned=tuned)
    json.dump(summary, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

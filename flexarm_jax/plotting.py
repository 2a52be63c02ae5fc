"""Shared plotting conventions (headless backend; colours and labels from `style`) and the
figures of `flexarm reproduce`.

Every figure function takes traces as mappings of NumPy arrays with the `Trace` field names
(``t``, ``ref``, ``theta_t``, ``u``, ``voltage``, ``kappa``, ``error``, ``mass_ratio``,
``valid``), writes one PNG and returns its path. A diverged run is drawn up to its divergence
and its legend entry says when it diverged; axis limits follow the runs that stayed stable.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from .style import controller_color

DPI = 100
REFERENCE_STYLE = {"color": "black", "linestyle": ":", "linewidth": 1.2}


class Curve(NamedTuple):
    """One run to draw: controller key (sets the colour), legend label, trace, line style."""

    controller: str
    label: str
    trace: Mapping[str, np.ndarray]
    linestyle: str = "-"


def _good(trace) -> np.ndarray:
    return np.asarray(trace["valid"], bool)


def divergence_time(trace) -> float | None:
    """Time (s) of the first invalid sample, None if the run stayed valid."""
    bad = ~_good(trace)
    return float(np.asarray(trace["t"])[np.argmax(bad)]) if bad.any() else None


def _legend_label(curve: Curve) -> str:
    t = divergence_time(curve.trace)
    return curve.label if t is None else f"{curve.label} (diverged at {t:.2f} s)"


def _draw(ax, curve: Curve, key: str, scale=1.0, **kw):
    good = _good(curve.trace)
    t = np.asarray(curve.trace["t"])[good]
    y = np.asarray(curve.trace[key])[good] * scale
    ax.plot(
        t,
        y,
        color=controller_color(curve.controller),
        linestyle=curve.linestyle,
        linewidth=1.1,
        label=_legend_label(curve),
        **kw,
    )


def _limits(curves: Sequence[Curve], key: str, pad=0.15, floor=1e-6):
    """Symmetric-ish y limits from the stable runs (all runs if none is stable)."""
    stable = [c for c in curves if _good(c.trace).all()] or list(curves)
    vals = [np.asarray(c.trace[key])[_good(c.trace)] for c in stable]
    vals = [v for v in vals if v.size]
    if not vals:
        return -1.0, 1.0
    lo = min(float(v.min()) for v in vals)
    hi = max(float(v.max()) for v in vals)
    span = max(hi - lo, floor)
    return lo - pad * span, hi + pad * span


def _event(ax, t_event):
    if t_event is not None:
        ax.axvline(t_event, color="grey", linestyle="--", linewidth=0.8)


def _finish(fig, path, title):
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _angle_and_error(ax_angle, ax_err, curves: Sequence[Curve], t_event=None, legend=True):
    ref = curves[0].trace
    ax_angle.plot(ref["t"], ref["ref"], label="reference", **REFERENCE_STYLE)
    for c in curves:
        _draw(ax_angle, c, "theta_t")
        _draw(ax_err, c, "error")
    lo, hi = _limits([Curve("pid", "ref", ref)], "ref", pad=0.25, floor=0.1)
    ax_angle.set_ylim(
        min(lo, _limits(curves, "theta_t")[0]), max(hi, _limits(curves, "theta_t")[1])
    )
    ax_err.set_ylim(*_limits(curves, "error"))
    ax_angle.set_ylabel("tip angle (rad)")
    ax_err.set_ylabel("tracking error r - tip (rad)")
    ax_err.set_xlabel("time (s)")
    for ax in (ax_angle, ax_err):
        _event(ax, t_event)
        ax.grid(alpha=0.3)
    if legend:
        ax_angle.legend(fontsize=8, loc="best")


def _event_inset(ax, curves: Sequence[Curve], t_event: float, width: float = 1.0):
    """An inset of the error over [t_event - 0.1, t_event + width] s (the impact response)."""
    ins = ax.inset_axes([0.64, 0.58, 0.34, 0.38])
    window = None
    for c in curves:
        t = np.asarray(c.trace["t"])
        sel = _good(c.trace) & (t >= t_event - 0.1) & (t <= t_event + width)
        if not sel.any():
            continue
        e = np.asarray(c.trace["error"])[sel]
        ins.plot(t[sel], e, color=controller_color(c.controller), linestyle=c.linestyle, lw=1.0)
        if _good(c.trace).all():
            window = max(window or 0.0, float(np.max(np.abs(e))))
    if window:
        ins.set_ylim(-1.2 * window, 1.2 * window)
    ins.set_title(f"impact response, {t_event - 0.1:g}-{t_event + width:g} s", fontsize=8)
    ins.tick_params(labelsize=7)
    ins.grid(alpha=0.3)


def plot_tracking(curves: Sequence[Curve], path, title: str, t_event: float | None = None):
    """Tip trajectories with the reference (top) and tracking errors (bottom); rad vs s.

    With ``t_event`` (s) a dashed line marks it and an inset zooms on the error after it.
    """
    fig, (a, b) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    _angle_and_error(a, b, curves, t_event)
    if t_event is not None:
        _event_inset(b, curves, t_event)
    return _finish(fig, path, title)


def plot_mass_ratios(
    columns: Sequence[tuple[str, Sequence[Curve]]], path, title: str, t_event=None
):
    """One column per tip-mass ratio: tip trajectories (top row) and errors (bottom row)."""
    n = len(columns)
    fig, axes = plt.subplots(2, n, figsize=(5.0 * n, 7), sharex=True, squeeze=False)
    for j, (label, curves) in enumerate(columns):
        _angle_and_error(axes[0, j], axes[1, j], curves, t_event)
        axes[0, j].set_title(label, fontsize=10)
    return _finish(fig, path, title)


def plot_varying_mass(curves: Sequence[Curve], path, title: str, t_event=None):
    """Tip-mass profile m(t)/m0 (top, log scale), tip trajectories and errors."""
    fig, (m, a, b) = plt.subplots(
        3, 1, figsize=(10, 8.5), sharex=True, gridspec_kw={"height_ratios": [1, 2, 2]}
    )
    tr = curves[0].trace
    m.semilogy(tr["t"], tr["mass_ratio"], color="black", linewidth=1.2)
    m.set_ylabel("tip mass m / m0")
    m.grid(alpha=0.3, which="both")
    _angle_and_error(a, b, curves, t_event)
    return _finish(fig, path, title)


def plot_kappa(panels: Sequence[tuple[str, Sequence[Curve]]], path, title: str, floor=1e-10):
    """SM gain kappa over time (log scale; values below ``floor`` drawn at it), one panel each."""
    n = len(panels)
    fig, axes = plt.subplots(n, 1, figsize=(10, 3.2 * n), sharex=True, squeeze=False)
    for ax, (label, curves) in zip(axes[:, 0], panels, strict=True):
        for c in curves:
            good = _good(c.trace)
            k = np.maximum(np.asarray(c.trace["kappa"])[good], floor)
            ax.semilogy(
                np.asarray(c.trace["t"])[good],
                k,
                color=controller_color(c.controller),
                linestyle=c.linestyle,
                linewidth=1.0,
                label=_legend_label(c),
            )
        ax.set_title(label, fontsize=10)
        ax.set_ylabel("kappa (rad/s^2)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, loc="best")
    axes[-1, 0].set_xlabel("time (s)")
    return _finish(fig, path, title)


def plot_actuation(
    curves: Sequence[Curve],
    path,
    title: str,
    zoom: tuple[float, float] = (2.40, 2.45),
    vmax: float | None = None,
):
    """Per controller: the outer-loop command u (rad), the motor voltage V (V), and V zoomed
    on ``zoom`` (s) so that chattering (switching every sample) is visible."""
    n = len(curves)
    fig, axes = plt.subplots(n, 3, figsize=(13, 2.2 * n + 0.8), squeeze=False)
    for i, c in enumerate(curves):
        au, av, az = axes[i]
        _draw(au, c, "u")
        _draw(av, c, "voltage")
        t = np.asarray(c.trace["t"])
        sel = _good(c.trace) & (t >= zoom[0]) & (t <= zoom[1])
        az.plot(
            t[sel],
            np.asarray(c.trace["voltage"])[sel],
            color=controller_color(c.controller),
            linestyle=c.linestyle,
            marker=".",
            markersize=2,
            linewidth=0.8,
        )
        if vmax is not None:
            for ax in (av, az):
                for s in (-1, 1):
                    ax.axhline(s * vmax, color="grey", linestyle="--", linewidth=0.7)
        au.set_ylabel("u (rad)")
        av.set_ylabel("V (V)")
        az.set_ylabel("V (V)")
        au.set_title(_legend_label(c), fontsize=9, loc="left")
        az.set_title(f"V zoomed on {zoom[0]:.3f}-{zoom[1]:.3f} s", fontsize=9, loc="left")
        for ax in (au, av, az):
            ax.grid(alpha=0.3)
            ax.ticklabel_format(axis="y", useOffset=False)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    return _finish(fig, path, title)

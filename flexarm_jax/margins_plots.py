"""Figures of `flexarm margins`: the Bode and Nyquist plots of the loop transfer L, one curve
per mass ratio, with the crossovers and margins marked (docs/margins.md)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")  # headless

import matplotlib.pyplot as plt
import numpy as np

from .io import savefig_atomic
from .margins import LoopModel, frequency_grid, loop_transfer
from .plotting import DPI

NYQUIST_WINDOW = 3.0  # half-width of the Nyquist plot around the origin (L is huge at the link)


def _label(row: dict) -> str:
    head = f"m = {row['mass_ratio']:.3g} m0"
    if not row["stable"]:
        return f"{head}: closed loop unstable ({row['unstable_poles']} poles)"

    def num(x, fmt):
        return "inf" if x is None else format(x, fmt)

    return (
        f"{head}: GM x{num(row['gain_margin_upper'], '.3g')}"
        f" / x{num(row['gain_margin_lower'], '.3g')}, PM {num(row['phase_margin_deg'], '.1f')} deg,"
        f" DM {num(row['delay_margin_samples'], '.3g')} samples,"
        f" disk {row['disk_margin_alpha']:.3g}"
    )


def _colors(n):
    return plt.get_cmap("viridis")(np.linspace(0.0, 0.85, max(n, 1)))


def plot_bode(models: Sequence[LoopModel], rows: Sequence[dict], path: str) -> str:
    """|L| (dB) and the phase of L (deg) vs frequency; dots: gain crossovers on 0 dB, phase
    crossovers on -180 deg (mod 360)."""
    fig, (ax_mag, ax_ph) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for model, row, color in zip(models, rows, _colors(len(models)), strict=True):
        w = frequency_grid(model)
        loop = loop_transfer(model, w)
        with np.errstate(all="ignore"):
            mag = 20.0 * np.log10(np.abs(loop))
        phase = np.degrees(np.unwrap(np.angle(loop)))
        ax_mag.semilogx(w, mag, color=color, lw=1.2, label=_label(row))
        ax_ph.semilogx(w, phase, color=color, lw=1.2)
        for wc in row.get("gain_crossovers_rad_s", []):
            ax_mag.plot(wc, 0.0, "o", color=color, ms=5)
        for wp in row.get("phase_crossovers_rad_s", []):
            ph = np.interp(wp, w, phase)
            ax_ph.plot(wp, -180.0 + 360.0 * round((ph + 180.0) / 360.0), "s", color=color, ms=5)
    ax_mag.axhline(0.0, color="black", lw=0.8, ls=":")
    ax_mag.set_ylim(-80.0, 80.0)
    ax_mag.set_ylabel("|L| (dB)")
    ax_mag.legend(fontsize=7, loc="lower left")
    lo, hi = ax_ph.get_ylim()
    for k in range(math.floor((lo + 180.0) / 360.0), math.ceil((hi + 180.0) / 360.0) + 1):
        ax_ph.axhline(-180.0 + 360.0 * k, color="black", lw=0.8, ls=":")
    ax_ph.set_ylabel("phase of L (deg)")
    ax_ph.set_xlabel("frequency (rad/s), up to pi / Ts")
    ax_mag.set_title("Loop transfer L broken at u (dots: |L| = 1; squares: L < 0)")
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=DPI)
    plt.close(fig)
    return path


def plot_nyquist(models: Sequence[LoopModel], rows: Sequence[dict], path: str) -> str:
    """L(e^{j w Ts}) for 0 < w <= pi / Ts (solid; its mirror image dashed) near the critical
    point -1, with the unit circle, the gain margins (-1 / K on the real axis) and the
    disk of the symmetric disk margin."""
    fig, ax = plt.subplots(figsize=(7.5, 8.5))
    t = np.linspace(0.0, 2.0 * math.pi, 400)
    ax.plot(np.cos(t), np.sin(t), color="black", lw=0.8, ls=":")
    ax.plot(-1.0, 0.0, "k+", ms=12, mew=2)
    for model, row, color in zip(models, rows, _colors(len(models)), strict=True):
        loop = loop_transfer(model, frequency_grid(model))
        far = np.abs(loop) > 1e3 * NYQUIST_WINDOW  # break the curve where it leaves the window
        shown = np.where(far, np.nan, loop)
        ax.plot(shown.real, shown.imag, color=color, lw=1.2, label=_label(row))
        ax.plot(shown.real, -shown.imag, color=color, lw=0.8, ls="--")
        for key in ("gain_margin_upper", "gain_margin_lower"):
            if row.get(key):
                ax.plot(-1.0 / row[key], 0.0, "s", color=color, ms=6)
        for wc in row.get("gain_crossovers_rad_s", []):
            z = loop_transfer(model, [wc])[0]
            ax.plot(z.real, z.imag, "o", color=color, ms=5)
        if row["stable"]:
            # the critical points -1/f for every factor f of the disk margin's disk: a disk
            # symmetric about the real axis through -1/f at the disk's gain range ends
            lo, hi = row["disk_gain_range"]
            left = -1.0 / lo if lo > 0 else -np.inf
            right = -1.0 / hi if hi is not None else 0.0
            if np.isfinite(left):
                centre, radius = (left + right) / 2.0, (right - left) / 2.0
                ax.plot(centre + radius * np.cos(t), radius * np.sin(t), color=color, lw=0.6)
    ax.set_xlim(-NYQUIST_WINDOW, NYQUIST_WINDOW / 2.0)
    ax.set_ylim(-NYQUIST_WINDOW, NYQUIST_WINDOW)
    ax.set_aspect("equal")
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.axvline(0.0, color="grey", lw=0.5)
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.set_title(
        "Nyquist plot of L (dots: |L| = 1; squares: -1/K at the gain margins;\n"
        "thin circle: the critical points -1/f covered by the disk margin)"
    )
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.08))
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=DPI)
    plt.close(fig)
    return path

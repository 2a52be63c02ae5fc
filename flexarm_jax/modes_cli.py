"""`flexarm modes`: the modal link's frequencies, tip participations and root-torque gains per
tip mass ratio, as JSON (and a figure of omega_i against the mass ratio); docs/modal.md."""

from __future__ import annotations

import json

from .cli_common import (
    CLIError,
    add_repeatable_mass_ratio_options,
    number_in,
    positive_float,
    repeated_mass_ratios,
)
from .modal_beam import MAX_MODES


def plot_modes(result: dict, path: str) -> str:
    """omega_i (rad/s) against the tip mass ratio, log-log, with the article's omega0."""
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = result["mass_ratios"]
    ratio = np.array([r["mass_ratio"] for r in rows])
    omega = np.array([r["omega"] for r in rows])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    marker = "o" if len(ratio) < 12 else None
    for i in range(omega.shape[1]):
        ax.plot(ratio, omega[:, i], marker=marker, label=f"mode {i + 1}")
    omega0 = [r["omega0"] for r in rows]
    ax.plot(ratio, omega0, "k--", marker=marker, label="article: sqrt(c / (m L^2))")
    ax.set(xscale="log", yscale="log", xlabel="tip mass / m0", ylabel="omega (rad/s)")
    ax.set_title(f"modal link, beam mass {result['beam_mass']:g} kg")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = f"{path}.tmp{os.getpid()}.png"
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)
    plt.close(fig)
    return path


def cmd_modes(args):
    from .modal import ModalLink, describe_modes

    if args.plot and not args.plot.endswith(".png"):
        raise CLIError(f"--plot must end in .png; got {args.plot!r}")
    plant = ModalLink(beam_mass=args.beam_mass, modes=args.modes)
    result = {
        "beam_mass": args.beam_mass,
        "modes": args.modes,
        "link_length": plant.link_length,
        "link_stiffness": plant.link_stiffness,
        "flexural_rigidity": plant.flexural_rigidity,
        "nominal_tip_mass": plant.nominal_tip_mass,
        "mass_ratios": describe_modes(plant, repeated_mass_ratios(args)),
    }
    if args.plot:
        plot_modes(result, args.plot)
    print(json.dumps(result))


def register(sub):
    p = sub.add_parser(
        "modes",
        help="the modal link's frequencies and gains per tip mass ratio (JSON)",
        description="Frequencies omega_i, roots beta_i L, tip participations gamma_i phi_i(L) / L "
        "and root-torque gains EI phi_i''(0) L / (phi_i(L) c) of the modal link (--plant modal) "
        "per tip mass ratio, beside the article's one-spring omega0 = sqrt(c / (m L^2)).",
    )
    p.add_argument(
        "--beam-mass", type=positive_float("--beam-mass"), default=0.05, help="kg (default 0.05)"
    )
    p.add_argument(
        "--modes",
        type=number_in("--modes", 1, MAX_MODES, integer=True),
        default=2,
        help=f"number of modes, 1-{MAX_MODES} (default 2)",
    )
    add_repeatable_mass_ratio_options(p)
    p.add_argument("--plot", default=None, metavar="FILE.png", help="omega_i vs mass ratio")
    p.set_defaults(func=cmd_modes)

"""Linearised closed-loop stability: the Jacobian of the one-period map around rest.

The closed loop advances its whole state x (plant, outer controller, inner loop; flattened
with `jax.flatten_util.ravel_pytree`) by one control period: x_{k+1} = F(x_k). Around rest
(reference frozen at 0, no disturbance, constant tip mass) F is linearised with `jax.jacfwd`;
the loop is asymptotically stable when the spectral radius of dF/dx is < 1.

The linearisation uses the smooth, differentiable model: Coulomb friction off (the exact stick
law is not differentiable at rest, where it sticks) and, for SM-ADRC, the smooth sign
tanh(s / eps). Note that with the eq. 24 / eq. 31 gain laws kappa is a sum of absolute values
that vanish at rest, so the robust term kappa tanh(s / eps) is second order and the linearised
SM-ADRC equals the linearised ADRC; only a constant kappa (kappa0 / eps) changes the linear
dynamics. The rest state is the state one period after the initial state at rest, so the
"first sample" flags are already set: it is a fixed point F(x*) = x*.

`compare_with_simulation` tabulates linear stability against simulated divergence over a mass
sweep and explains the disagreements with extra diagnostic runs.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .controllers import CONTROLLERS, make_controller
from .errors import ValidationError
from .params import PAPER_CONFIG, PAPER_PLANT, PlantParams, SimConfig
from .scenarios import ConstantSignal, Scenario, make_scenario
from .simulate import check_mass_ratio, initial_loop_state, one_period


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RestReference:
    """A reference frozen at ``value`` (rad): (r, dr, ddr) = (value, 0, 0)."""

    value: float = 0.0

    def __call__(self, t):
        zero = jnp.zeros_like(t)
        return zero + self.value, zero, zero


def rest_scenario(duration: float = 1.0) -> Scenario:
    """Reference at rest, no disturbance, constant tip mass (the linearisation's scenario)."""
    return Scenario(
        reference=RestReference(),
        disturbance=ConstantSignal(0.0),
        mass_profile=ConstantSignal(1.0),
        duration=duration,
        name="rest",
    )


def linearization_model(controller, config: SimConfig = PAPER_CONFIG):
    """(controller, config) of the differentiable model: smooth SM sign, friction off."""
    if controller.has_switching_law:
        controller = controller.smoothed(controller.eps)
    if config.friction != "off":
        config = dataclasses.replace(config, friction="off")
    return controller, config


def _resolve(controller, gains):
    if isinstance(controller, str):
        controller = make_controller(controller)
    gains = controller.default_gains() if gains is None else controller.make_gains(gains)
    return controller, gains


def _rest_and_map(controller, gains, mass_ratio, plant, config):
    """(x_rest, F, unravel) with F the flat one-period map; traceable."""
    scenario = rest_scenario()
    mass_ratio = jnp.asarray(mass_ratio, jax.dtypes.canonicalize_dtype(jnp.float64))
    loop0 = initial_loop_state(controller, gains, plant)
    rest, _ = one_period(
        controller, gains, scenario, mass_ratio, plant, config, loop0, jnp.zeros((), jnp.int32)
    )
    x_rest, unravel = ravel_pytree(rest)

    def step(x):
        new, _ = one_period(
            controller,
            gains,
            scenario,
            mass_ratio,
            plant,
            config,
            unravel(x),
            jnp.ones((), jnp.int32),
        )
        return ravel_pytree(new)[0]

    return x_rest, step, unravel


def step_map(
    controller="adrc", gains=None, mass_ratio=1.0, *, plant=PAPER_PLANT, config=PAPER_CONFIG
):
    """The flat one-period map F of the linearisation model and its rest point.

    Returns (F, x_rest, unravel): ``F(x)`` maps a flat LoopState vector to the next one,
    ``unravel(x)`` gives the LoopState back (plant, controller, inner-loop fields).
    """
    controller, gains = _resolve(controller, gains)
    check_mass_ratio(mass_ratio)
    controller, config = linearization_model(controller, config)
    x_rest, step, unravel = _rest_and_map(controller, gains, mass_ratio, plant, config)
    return jax.jit(step), x_rest, unravel


def _jacobian_at_rest_impl(controller, gains, mass_ratio, plant, config):
    x_rest, step, _ = _rest_and_map(controller, gains, mass_ratio, plant, config)
    return jax.jacfwd(step)(x_rest), x_rest, step(x_rest)


_jacobian_at_rest = jax.jit(_jacobian_at_rest_impl, static_argnums=4)
_jacobian_batch = jax.jit(
    jax.vmap(_jacobian_at_rest_impl, in_axes=(None, None, 0, None, None)), static_argnums=4
)


def closed_loop_jacobian(
    controller="adrc",
    gains=None,
    mass_ratio=1.0,
    *,
    plant=PAPER_PLANT,
    config=PAPER_CONFIG,
    state=None,
):
    """dF/dx of the one-period map (smooth sign, friction off), by `jax.jacfwd`.

    Args:
      state: flat state to linearise about; None = the rest point.
    Returns (J, x) with J of shape (n, n) and x the linearisation point.
    """
    controller, gains = _resolve(controller, gains)
    check_mass_ratio(mass_ratio)
    controller, config = linearization_model(controller, config)
    if state is None:
        jac, x_rest, _ = _jacobian_at_rest(controller, gains, mass_ratio, plant, config)
        return jac, x_rest
    step, _, _ = step_map(controller, gains, mass_ratio, plant=plant, config=config)
    x = jnp.asarray(state)
    return jax.jacfwd(step)(x), x


def finite_difference_jacobian(fn, x, rel_step=1e-6, abs_step=1e-7):
    """Central-difference Jacobian of ``fn`` at ``x`` (steps rel_step |x_j| + abs_step)."""
    x = np.asarray(x, dtype=float)
    fx = np.asarray(fn(jnp.asarray(x)))
    jac = np.empty((fx.size, x.size))
    for j in range(x.size):
        h = rel_step * abs(x[j]) + abs_step
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        jac[:, j] = (np.asarray(fn(jnp.asarray(xp))) - np.asarray(fn(jnp.asarray(xm)))) / (2 * h)
    return jac


class LinearStability(NamedTuple):
    """Linear stability over mass ratios.

    spectral_radius: max |eigenvalue| of the one-period Jacobian (stable iff < 1).
    growth_rate: ln(spectral_radius) / Ts in 1/s (> 0: the dominant mode grows as exp(rate t)).
    dominant_frequency: |angle| of the dominant eigenvalue / Ts, rad/s.
    eigenvalues: (B, n) complex, sorted by decreasing modulus.
    """

    mass_ratio: np.ndarray
    spectral_radius: np.ndarray
    stable: np.ndarray
    growth_rate: np.ndarray
    dominant_frequency: np.ndarray
    eigenvalues: np.ndarray


def linear_stability(
    controller="adrc", gains=None, mass_ratios=(1.0,), *, plant=PAPER_PLANT, config=PAPER_CONFIG
) -> LinearStability:
    """Spectral radius of the linearised loop for every mass ratio (vmapped jacfwd)."""
    controller, gains = _resolve(controller, gains)
    ratios = np.atleast_1d(np.asarray(mass_ratios, dtype=float))
    if ratios.ndim != 1:
        raise ValidationError(f"mass_ratios must be 1-D; got shape {ratios.shape}")
    check_mass_ratio(ratios, "mass_ratios")
    controller, config = linearization_model(controller, config)
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    jac, x_rest, fx = _jacobian_batch(controller, gains, jnp.asarray(ratios, dtype), plant, config)
    jac = np.asarray(jac, dtype=float)
    if not np.allclose(np.asarray(fx), np.asarray(x_rest), atol=1e-12):
        raise RuntimeError("internal: the rest state is not a fixed point of the one-period map")
    eig = np.linalg.eigvals(jac)
    order = np.argsort(-np.abs(eig), axis=1)
    eig = np.take_along_axis(eig, order, axis=1)
    rho = np.abs(eig[:, 0])
    ts = config.ts
    return LinearStability(
        mass_ratio=ratios,
        spectral_radius=rho,
        stable=rho < 1.0,
        growth_rate=np.log(rho) / ts,
        dominant_frequency=np.abs(np.angle(eig[:, 0])) / ts,
        eigenvalues=eig,
    )


def stability_rows(controller="adrc", gains=None, mass_ratios=(1.0,), **kwargs) -> list[dict]:
    """Rows ``{mass_ratio, spectral_radius, stable}`` (what ``flexarm stability`` prints)."""
    res = linear_stability(controller, gains, mass_ratios, **kwargs)
    return [
        {"mass_ratio": float(m), "spectral_radius": float(r), "stable": bool(s)}
        for m, r, s in zip(res.mass_ratio, res.spectral_radius, res.stable, strict=True)
    ]


# ------------------------------------------------------------ linear vs simulated divergence
AGREE_STABLE = "both stable"
AGREE_UNSTABLE = "both unstable"
LIN_UNSTABLE_SIM_BOUNDED = "linear unstable, simulation bounded"
LIN_STABLE_SIM_DIVERGED = "linear stable, simulation diverged"
CATEGORIES = (AGREE_STABLE, AGREE_UNSTABLE, LIN_UNSTABLE_SIM_BOUNDED, LIN_STABLE_SIM_DIVERGED)


def _diverged(controller, gains, scenario, ratios, plant, config, chunk_size, mesh):
    from .sweep import evaluate_points

    if len(ratios) == 0:
        return np.zeros(0, bool), np.zeros(0)
    m = evaluate_points(
        controller,
        gains,
        scenario,
        ratios,
        plant=plant,
        config=config,
        chunk_size=chunk_size,
        mesh=mesh,
    )
    return m["diverged"].astype(bool), m["t_diverged"].astype(float)


def _variants(ctrl, config):
    """Models that each remove one nonlinearity of the simulation, and one without all three
    (friction off, smooth sign, no voltage limit: exactly linear for PID, PID+DOB and ADRC)."""
    smooth_ctrl, off_cfg = linearization_model(ctrl, config)
    out = {"actual": (ctrl, config), "friction_off": (ctrl, off_cfg)}
    if smooth_ctrl is not ctrl:
        out["smooth_sign"] = (smooth_ctrl, config)
    if config.vmax is not None:
        out["no_vmax"] = (ctrl, dataclasses.replace(config, vmax=None))
    out["smooth_model"] = (smooth_ctrl, dataclasses.replace(off_cfg, vmax=None))
    return out


_CAUSES = {
    "friction_off": "Coulomb friction",
    "smooth_sign": "the exact sign law",
    "no_vmax": "the voltage limit",
}


def compare_with_simulation(
    controllers: Sequence[str] = ("pid", "pid-dob", "adrc", "sm-adrc"),
    mass_ratios=None,
    *,
    scenario: str = "tracking",
    config: SimConfig = PAPER_CONFIG,
    plant: PlantParams = PAPER_PLANT,
    sm_options=None,
    gains=None,
    duration: float = 15.0,
    long_duration: float = 60.0,
    chunk_size: int = 4096,
    mesh="auto",
) -> dict:
    """Linear stability (rest linearisation) versus simulated divergence, with reasons.

    For every controller and mass ratio the point is classified as both stable, both unstable,
    linear-unstable but bounded in simulation, or linear-stable but diverged. Disagreements are
    explained by diagnostic runs of models that each remove one nonlinearity of the simulation
    (Coulomb friction off; smooth sign for SM-ADRC; no voltage limit) and of the fully linear
    model (all three): over ``long_duration`` s for bounded runs (does it diverge later, or
    once a nonlinearity is removed?) and over ``duration`` s for diverged ones (which removal
    prevents the divergence?).

    Returns a dict with ``rows`` (one per controller and mass ratio: rho, growth rate, the
    simulated result and, for disagreements, a reason) and ``counts`` per controller.
    """
    ratios = np.geomspace(0.05, 25.0, 128) if mass_ratios is None else np.asarray(mass_ratios)
    ratios = np.atleast_1d(ratios.astype(float))
    check_mass_ratio(ratios, "mass_ratios")
    for label, value in (("duration", duration), ("long_duration", long_duration)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValidationError(f"{label} must be a time in s, > 0; got {value!r}")
    sc = make_scenario(scenario, duration=duration)
    sc_long = make_scenario(scenario, duration=long_duration)
    gains = dict(gains or {})
    rows, counts = [], {}
    common = dict(plant=plant, chunk_size=chunk_size, mesh=mesh)
    for name in controllers:
        ctrl = make_controller(name, **_switching_options(name, sm_options))
        g = ctrl.make_gains(gains.get(name, {}))
        lin = linear_stability(ctrl, g, ratios, plant=plant, config=config)
        div, t_div = _diverged(ctrl, g, sc, ratios, config=config, **common)
        variants = _variants(ctrl, config)
        bounded = np.flatnonzero(~lin.stable & ~div)
        diverged = np.flatnonzero(lin.stable & div)
        diag = {}
        for key, (c, cfg) in variants.items():
            long_res = _diverged(c, g, sc_long, ratios[bounded], config=cfg, **common)
            short_res = (
                _diverged(c, g, sc, ratios[diverged], config=cfg, **common)
                if key != "actual"
                else (div[diverged], t_div[diverged])
            )
            for j, i in enumerate(bounded):
                diag.setdefault(int(i), {})[key] = (bool(long_res[0][j]), float(long_res[1][j]))
            for j, i in enumerate(diverged):
                diag.setdefault(int(i), {})[key] = (bool(short_res[0][j]), float(short_res[1][j]))
        counts[name] = dict.fromkeys(CATEGORIES, 0)
        for i, m in enumerate(ratios):
            if bool(lin.stable[i]) == (not div[i]):
                cat = AGREE_STABLE if lin.stable[i] else AGREE_UNSTABLE
                reason = ""
            else:
                cat = LIN_STABLE_SIM_DIVERGED if div[i] else LIN_UNSTABLE_SIM_BOUNDED
                reason = _reason(cat, diag[i], lin.growth_rate[i], config, long_duration)
            counts[name][cat] += 1
            rows.append(
                {
                    "controller": name,
                    "mass_ratio": float(m),
                    "spectral_radius": float(lin.spectral_radius[i]),
                    "growth_rate": float(lin.growth_rate[i]),
                    "linear_stable": bool(lin.stable[i]),
                    "diverged": bool(div[i]),
                    "t_diverged": float(t_div[i]) if div[i] else None,
                    "category": cat,
                    "reason": reason,
                    "diagnostics": diag.get(i, {}),
                }
            )
    return {
        "scenario": scenario,
        "duration": sc.duration,
        "long_duration": long_duration,
        "vmax": config.vmax,
        "friction": config.friction,
        "signs": {
            name: make_controller(name, **_switching_options(name, sm_options)).sign
            for name in controllers
            if CONTROLLERS[name].has_switching_law
        },
        "mass_ratios": [float(r) for r in ratios],
        "counts": counts,
        "rows": rows,
    }


def _switching_options(name: str, options) -> dict:
    """The switching-law options (sign, eps, ...) a controller declares, for those that have
    a switching law; none for the others."""
    cls = CONTROLLERS[name]
    if not cls.has_switching_law:
        return {}
    fields = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in (options or {}).items() if k in fields}


def _reason(cat, d, growth_rate, config, long_duration) -> str:
    """A one-line explanation of a disagreement from the diagnostic runs ``d``.

    ``d[variant] = (diverged, t_diverged)``: over ``long_duration`` for bounded runs, over the
    sweep's duration for diverged ones.
    """
    removals = [k for k in _CAUSES if k in d]
    if cat == LIN_UNSTABLE_SIM_BOUNDED:
        efold = 1.0 / growth_rate
        if d["actual"][0]:
            return (
                f"slow growth: e-folding time {efold:.2g} s; diverges at t = {d['actual'][1]:.2f} s"
                f" in a {long_duration:g} s run"
            )
        causes = [
            f"{_CAUSES[k]} (diverges at t = {d[k][1]:.2f} s without it)"
            for k in removals
            if d[k][0]
        ]
        if causes:
            return "bounded by " + " and by ".join(causes)
        if d["smooth_model"][0]:
            return (
                "bounded by the nonlinearities together: only the smooth model (no friction, "
                f"smooth sign, no limit) diverges (t = {d['smooth_model'][1]:.2f} s)"
            )
        return (
            f"no divergence within {long_duration:g} s, even for the smooth model (no friction, "
            f"smooth sign, no limit): growth too slow (e-folding {efold:.2g} s) from the small "
            "excitation"
        )
    causes = [_CAUSES[k] for k in removals if not d[k][0]]
    if causes:
        return "caused by " + " or ".join(causes) + " (no divergence without it)"
    if not d["smooth_model"][0]:
        return (
            "caused by the nonlinearities together (the smooth model: no friction, smooth sign, "
            "no limit, does not diverge)"
        )
    return (
        "large-signal instability: the rest linearisation is stable, but the smooth model (no "
        "friction, smooth sign, no limit) diverges too (the SM gain kappa grows with the error)"
    )


def agreement_markdown(report: dict) -> str:
    """Markdown: counts per controller, then the disagreements grouped into mass-ratio ranges."""
    lines = [
        f"Scenario `{report['scenario']}`, {report['duration']:g} s, friction "
        f"`{report['friction']}`, vmax {report['vmax']}, "
        + "".join(f"{n} sign `{sign}`, " for n, sign in report["signs"].items())
        + f"{len(report['mass_ratios'])} log-spaced mass ratios "
        f"{min(report['mass_ratios']):g}-{max(report['mass_ratios']):g}.",
        "",
        "| controller | " + " | ".join(CATEGORIES) + " | agreement |",
        "|---|" + "---|" * (len(CATEGORIES) + 1),
    ]
    for name, c in report["counts"].items():
        total = sum(c.values())
        agree = c[AGREE_STABLE] + c[AGREE_UNSTABLE]
        lines.append(
            f"| {name} | "
            + " | ".join(str(c[k]) for k in CATEGORIES)
            + f" | {100 * agree / total:.1f}% |"
        )
    groups = _group_disagreements(report["rows"])
    if groups:
        lines += [
            "",
            "| controller | mass ratio range | points | rho | disagreement | reason |",
            "|---|---|---|---|---|---|",
        ]
        for g in groups:
            lines.append(
                f"| {g['controller']} | {g['lo']:.3g}-{g['hi']:.3g} | {g['n']} | "
                f"{g['rho_lo']:.5f}-{g['rho_hi']:.5f} | {g['category']} | {g['reason']} |"
            )
    return "\n".join(lines) + "\n"


def _reason_key(reason: str) -> str:
    # group by the kind of reason, not the per-point numbers
    return reason.split(":")[0]


def _group_disagreements(rows) -> list[dict]:
    groups = []
    prev = None
    for r in rows:
        if not r["reason"]:
            prev = None
            continue
        key = (r["controller"], r["category"], _reason_key(r["reason"]))
        if prev is not None and prev["key"] == key:
            g = prev
            g["hi"] = r["mass_ratio"]
            g["n"] += 1
            g["rho_lo"] = min(g["rho_lo"], r["spectral_radius"])
            g["rho_hi"] = max(g["rho_hi"], r["spectral_radius"])
            g["reasons"].append(r["reason"])
        else:
            g = {
                "key": key,
                "controller": r["controller"],
                "category": r["category"],
                "lo": r["mass_ratio"],
                "hi": r["mass_ratio"],
                "n": 1,
                "rho_lo": r["spectral_radius"],
                "rho_hi": r["spectral_radius"],
                "reasons": [r["reason"]],
            }
            groups.append(g)
        prev = g
    for g in groups:
        g["reason"] = (
            g["reasons"][0]
            if g["n"] == 1
            else (
                f"{g['reasons'][0]} (first point) ... {g['reasons'][-1]} (last point)"
                if g["reasons"][0] != g["reasons"][-1]
                else g["reasons"][0]
            )
        )
    return groups

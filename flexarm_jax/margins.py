"""Linear stability margins of the loop broken at the outer controller's output u
(docs/margins.md).

The loop is linearised at rest as `stability` does it (friction off, no voltage limit, ideal
sensors, smooth sign; the one-period map of docs/model.md#time-stepping), but broken at u: the
inner loop receives an external input w instead of the controller's u. One control period of
the plant (inner loop plus arm) and the controller is then the discrete-time model

    x_{k+1} = A x_k + B w_k,    u_k = C x_k + D w_k,

by `jax.jacfwd` of `simulate.one_period` with a `BrokenLoopPlant`. The real loop closes it with
w = u, so the negative-feedback loop transfer is L(z) = -(C (zI - A)^-1 B + D): 1 + L = 0 are
the closed-loop poles, and a loop gain K (the inner loop receives K u, `realism.loop_gain`)
gives 1 + K L. Margins are read from L(e^{j w Ts}) on 0 < w <= pi / Ts (`loop_margins`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .controllers import make_controller
from .errors import ValidationError
from .params import PAPER_PLANT, SimConfig
from .plant import Plant, float_zero
from .realism import RealisticPlant
from .simulate import check_mass_ratio, initial_loop_state, one_period
from .stability import linearization_model, rest_scenario

DEFAULT_SUBSTEPS = 50  # plant substeps per control period, as the judge's model
SM_NOTE = (
    "SM-ADRC: the switching term kappa sgn(s) is second order at rest (kappa vanishes there), "
    "so these are the margins of its linear part, ADRC with the same wc, wo and bhat"
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BrokenLoopPlant(Plant):
    """``base`` with its inner loop fed ``loop_input`` (rad, gearbox angle) instead of the
    controller's u: the loop broken at u, for the linearisation only."""

    base: Plant
    loop_input: Any = 0.0

    def init(self):
        return self.base.init()

    def init_inner(self):
        return self.base.init_inner()

    def measure(self, state):
        return self.base.measure(state)

    def actuate(self, config, inner, meas, u, ts):
        return self.base.actuate(config, inner, meas, self.loop_input, ts)

    def substep(self, config, state, hold, mass_ratio, d, h):
        return self.base.substep(config, state, hold, mass_ratio, d, h)

    def tip_angle(self, state):
        return self.base.tip_angle(state)

    def motor_angle(self, state):
        return self.base.motor_angle(state)


class LoopModel(NamedTuple):
    """One control period of the loop broken at u, at rest: x+ = A x + B w, u = C x + D w.

    w is what the inner loop receives and u the controller's output (rad); the loop transfer
    is L(z) = -(C (zI - A)^-1 B + D). ``states`` names the kept entries of the loop state
    (those that influence u; see `loop_models`), ``inert_poles`` are the eigenvalues of the
    dropped ones (they influence nothing); ``ts`` is the control period, s.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    ts: float
    mass_ratio: float
    states: tuple
    inert_poles: np.ndarray = np.zeros(0)


def _broken_loop_matrices(controller, gains, mass_ratio, plant, config):
    scenario = rest_scenario()
    zero = float_zero()
    mass_ratio = jnp.asarray(mass_ratio, zero.dtype)
    at_rest = BrokenLoopPlant(plant, zero)
    loop0 = initial_loop_state(controller, gains, at_rest)
    k0, k1 = jnp.zeros((), jnp.int32), jnp.ones((), jnp.int32)
    rest, _ = one_period(controller, gains, scenario, mass_ratio, at_rest, config, loop0, k0)
    x_rest, unravel = ravel_pytree(rest)

    def step(x, w):
        broken = BrokenLoopPlant(plant, w)
        new, out = one_period(
            controller, gains, scenario, mass_ratio, broken, config, unravel(x), k1
        )
        return ravel_pytree(new)[0], out["u"]

    (a, b), (c, d) = jax.jacfwd(step, argnums=(0, 1))(x_rest, zero)
    x_next, u_rest = step(x_rest, zero)
    return a, b, c, d, x_rest, x_next, u_rest


_matrices_batch = jax.jit(
    jax.vmap(_broken_loop_matrices, in_axes=(None, None, 0, None, None)), static_argnums=4
)


def state_names(controller, gains, plant=PAPER_PLANT) -> list[str]:
    """The names of the flat loop-state entries (plant, controller, inner loop fields), in the
    order of `jax.flatten_util.ravel_pytree`; an array field of n entries (e.g. the modal
    link's ``deflection``) gives ``name[0]`` .. ``name[n-1]``."""
    loop = initial_loop_state(controller, gains, plant)
    names = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(loop)[0]:
        name = jax.tree_util.keystr(path).replace(".", "", 1)
        size = int(np.size(leaf))
        names.extend([name] if np.ndim(leaf) == 0 else [f"{name}[{i}]" for i in range(size)])
    return names


def _influencing_states(a, c) -> np.ndarray:
    """The states that reach u through A (directly, or through other such states): a state
    that influences nothing (e.g. a derivative-filter state with the filter off, whose own
    eigenvalue is exactly 1, or a first-sample flag) is no part of the loop."""
    keep = np.abs(c) > 0
    while True:
        off = a.copy()
        np.fill_diagonal(off, 0.0)
        grown = keep | (np.abs(off[keep]).sum(axis=0) > 0)
        if np.array_equal(grown, keep):
            return keep
        keep = grown


def loop_models(
    controller="pid",
    gains=None,
    mass_ratios=(1.0,),
    *,
    plant: Plant = PAPER_PLANT,
    substeps: int = DEFAULT_SUBSTEPS,
    ts: float = 1e-3,
) -> list[LoopModel]:
    """The `LoopModel` of every mass ratio (one vmapped `jax.jacfwd`; float64 under x64).

    The model is friction off, no voltage limit, the smooth sign
    (`stability.linearization_model`) and ``substeps`` plant substeps per control period of
    ``ts`` s; ``plant`` has ideal sensors: the article's `PlantParams` or the modal link
    (`modal.ModalLink`, with its modal parameters at each mass ratio). States that influence
    neither u nor a state that does (`_influencing_states`) are dropped: they cannot change L
    or the loop, and the unused derivative-filter state of PID (no filter) has the eigenvalue 1
    exactly, bounded but not "asymptotically stable". Their eigenvalues are kept as
    ``inert_poles``; one outside the unit circle still makes the loop unstable.
    """
    if isinstance(plant, RealisticPlant):
        raise ValidationError(
            "plant must have ideal sensors and no delay buffers (the article's PlantParams or a "
            "ModalLink): "
            "a RealisticPlant's sample counter and ring buffers are no time-invariant linear map"
        )
    if isinstance(controller, str):
        controller = make_controller(controller)
    gains = controller.default_gains() if gains is None else controller.make_gains(gains)
    controller.check_gains(gains, ts)
    ratios = np.atleast_1d(np.asarray(mass_ratios, dtype=float))
    if ratios.ndim != 1:
        raise ValidationError(f"mass_ratios must be 1-D; got shape {ratios.shape}")
    check_mass_ratio(ratios, "mass_ratios")
    # one substep per iteration of the substep loop: the same arithmetic, faster to compile
    config = SimConfig(ts=ts, substeps=substeps, friction="off", vmax=None, substep_unroll=1)
    controller, config = linearization_model(controller, config)
    dtype = float_zero().dtype
    gains = jax.tree.map(lambda g: jnp.asarray(g, dtype), gains)
    a, b, c, d, x_rest, x_next, u_rest = (
        np.asarray(v, float)
        for v in _matrices_batch(controller, gains, jnp.asarray(ratios, dtype), plant, config)
    )
    if not (np.allclose(x_next, x_rest, atol=1e-12) and np.allclose(u_rest, 0.0, atol=1e-12)):
        raise RuntimeError("internal: the rest state is not a fixed point of the one-period map")
    names = state_names(controller, gains, plant)
    models = []
    for i, m in enumerate(ratios):
        keep = _influencing_states(a[i], c[i])
        models.append(
            LoopModel(
                a=a[i][np.ix_(keep, keep)],
                b=b[i][keep],
                c=c[i][keep],
                d=float(d[i]),
                ts=float(ts),
                mass_ratio=float(m),
                states=tuple(n for n, k in zip(names, keep, strict=True) if k),
                inert_poles=np.linalg.eigvals(a[i][np.ix_(~keep, ~keep)]),
            )
        )
    return models


# ------------------------------------------------------------------- frequency response
def loop_transfer(model: LoopModel, omega) -> np.ndarray:
    """L(e^{j omega Ts}) = -(C (zI - A)^-1 B + D) at the frequencies ``omega`` (rad/s)."""
    omega = np.atleast_1d(np.asarray(omega, float))
    n = model.a.shape[0]
    z = np.exp(1j * omega * model.ts)
    out = np.empty(omega.shape, complex)
    for lo in range(0, omega.size, 2048):  # chunks: (chunk, n, n) complex systems
        zz = z[lo : lo + 2048]
        m = zz[:, None, None] * np.eye(n) - model.a
        rhs = np.broadcast_to(model.b[:, None], (zz.size, n, 1))
        with np.errstate(all="ignore"):
            x = np.linalg.solve(m, rhs)[..., 0]
        out[lo : lo + 2048] = -(x @ model.c + model.d)
    return out


def closed_loop_poles(model: LoopModel) -> np.ndarray:
    """Eigenvalues of the loop closed at loop gain 1 (w = u)."""
    return np.linalg.eigvals(model.a + np.outer(model.b, model.c) / (1.0 - model.d))


def transmission_zeros(model: LoopModel) -> np.ndarray:
    """Finite zeros of C (zI - A)^-1 B + D (generalised eigenvalues of the system pencil)."""
    import scipy.linalg

    n = model.a.shape[0]
    pencil = np.block([[model.a, model.b[:, None]], [model.c[None, :], np.array([[model.d]])]])
    mass = np.zeros((n + 1, n + 1))
    mass[:n, :n] = np.eye(n)
    zeros = scipy.linalg.eigvals(pencil, mass)
    return zeros[np.isfinite(zeros)]


def frequency_grid(model: LoopModel, points: int = 4000) -> np.ndarray:
    """Log-spaced frequencies on (0, pi/Ts] (rad/s), dense around every pole and zero near
    the unit circle (open and closed loop), where L, S and T change fast."""
    top = math.pi / model.ts
    grid = [np.geomspace(1e-3, top, points)]
    for p in np.concatenate(
        [np.linalg.eigvals(model.a), closed_loop_poles(model), transmission_zeros(model)]
    ):
        w = abs(np.angle(p)) / model.ts
        width = abs(1.0 - abs(p)) / model.ts
        if not (1e-3 < w < top) or width > 0.2 * w:
            continue
        offsets = max(width, 1e-9 * w) * np.geomspace(1e-2, 1e4, 150)
        grid.append(w + np.concatenate([-offsets, [0.0], offsets]))
    grid = np.unique(np.concatenate(grid))
    return grid[(grid > 0) & (grid <= top)]


# ------------------------------------------------------------------------------ margins
def _crossings(grid, values, ok, refine):
    """The zeros of ``values`` where ``ok`` holds: grid points where it is exactly 0, and
    ``refine(lo, hi)`` on every grid interval where it changes sign, ``ok`` at both ends."""
    change = np.sign(values[:-1]) * np.sign(values[1:]) < 0
    idx = np.flatnonzero(change & ok[:-1] & ok[1:])
    refined = [refine(grid[i], grid[i + 1]) for i in idx]
    return np.sort(np.concatenate([refined, grid[(values == 0) & ok]]))


def _peak(grid, fun):
    """(max of fun, its frequency): the grid maximum refined by a bounded scalar search."""
    import scipy.optimize

    values = fun(grid)
    i = int(np.nanargmax(values))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    if hi > lo:
        res = scipy.optimize.minimize_scalar(
            lambda w: -fun(np.array([w]))[0],
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-10 * hi},
        )
        if -res.fun > values[i]:
            return float(-res.fun), float(res.x)
    return float(values[i]), float(grid[i])


def _finite(x):
    return None if x is None or not math.isfinite(x) else float(x)


def _db(factor):
    return None if factor is None else 20.0 * math.log10(factor)


def loop_margins(model: LoopModel) -> dict:
    """The margins of one `LoopModel` (docs/margins.md); an infinite margin is None.

    First the closed loop (w = u): ``stable`` and ``unstable_poles`` (|z| >= 1, or > 1 for an
    inert state); an unstable loop gets no margins. Else, each the worst over all crossovers
    on 0 < w <= pi/Ts: ``gain_margin_upper`` / ``_lower`` (factors K on u, with ``_db`` and
    the frequency ``_at_rad_s``), ``phase_margin_deg``, ``delay_margin_samples`` / ``_ms``
    (the smallest extra delay at u, in control periods / ms, that reaches -1), the symmetric
    disk margin ``disk_margin_alpha`` with the gain range ``disk_gain_range`` and phase
    ``disk_phase_deg`` it guarantees, ``ms`` = max |S| and ``mt`` = max |T|; and every
    crossover frequency (rad/s).
    """
    import scipy.optimize

    poles = closed_loop_poles(model)
    unstable = int(np.sum(np.abs(poles) >= 1.0) + np.sum(np.abs(model.inert_poles) > 1.0))
    out = {"mass_ratio": model.mass_ratio, "stable": unstable == 0, "unstable_poles": unstable}
    if unstable:
        return out
    ts, top = model.ts, math.pi / model.ts
    grid = frequency_grid(model)
    loop = loop_transfer(model, grid)

    def at(w):
        return loop_transfer(model, [w])[0]

    def root(fun):
        return lambda lo, hi: scipy.optimize.brentq(fun, lo, hi, xtol=1e-12 * hi, rtol=1e-14)

    with np.errstate(all="ignore"):
        log_mag = np.log(np.abs(loop))
        phase = np.angle(-loop)  # 0 where L crosses the negative real axis
    # gain crossovers |L| = 1, phase crossovers L < 0 (-L real positive; the Nyquist
    # frequency counts when L(-1) < 0: the Nyquist curve crosses the axis there too)
    w_gain = _crossings(grid, log_mag, np.isfinite(log_mag), root(lambda w: np.log(abs(at(w)))))
    w_phase = _crossings(grid, phase, np.abs(phase) < math.pi / 2, root(lambda w: np.angle(-at(w))))
    if grid[-1] == top and np.real(loop[-1]) < 0:
        w_phase = np.append(w_phase, top)
    l_phase, l_gain = loop_transfer(model, w_phase), loop_transfer(model, w_gain)
    factors = 1.0 / np.abs(l_phase)  # the loop gain K with K L = -1 at each phase crossover
    up, low = factors > 1.0, factors < 1.0
    upper = (factors[up].min(), w_phase[up][np.argmin(factors[up])]) if up.any() else None
    lower = (factors[low].max(), w_phase[low][np.argmax(factors[low])]) if low.any() else None
    out["gain_margin_upper"] = None if upper is None else float(upper[0])
    out["gain_margin_upper_db"] = _db(out["gain_margin_upper"])
    out["gain_margin_upper_at_rad_s"] = None if upper is None else float(upper[1])
    out["gain_margin_lower"] = None if lower is None else float(lower[0])
    out["gain_margin_lower_db"] = _db(out["gain_margin_lower"])
    out["gain_margin_lower_at_rad_s"] = None if lower is None else float(lower[1])

    pm = np.degrees(np.angle(-l_gain))  # in (-180, 180]
    delay = np.mod(np.angle(-l_gain), 2 * math.pi) / w_gain / ts  # control periods
    i_pm = int(np.argmin(np.abs(pm))) if pm.size else None
    i_dm = int(np.argmin(delay)) if delay.size else None
    out["phase_margin_deg"] = None if i_pm is None else float(pm[i_pm])
    out["phase_margin_at_rad_s"] = None if i_pm is None else float(w_gain[i_pm])
    out["delay_margin_samples"] = None if i_dm is None else float(delay[i_dm])
    out["delay_margin_ms"] = None if i_dm is None else float(delay[i_dm] * ts * 1e3)
    out["delay_margin_at_rad_s"] = None if i_dm is None else float(w_gain[i_dm])

    def sensitivity(w):
        with np.errstate(all="ignore"):
            s = 1.0 / (1.0 + loop_transfer(model, w))
        return np.where(np.isfinite(s), s, 0.0)  # L infinite (a pole on |z| = 1): S = 0

    balanced, w_disk = _peak(grid, lambda w: np.abs(sensitivity(w) - 0.5))
    alpha = 1.0 / balanced
    out["disk_margin_alpha"] = alpha
    out["disk_gain_range"] = [
        max((2.0 - alpha) / (2.0 + alpha), 0.0),
        _finite((2.0 + alpha) / (2.0 - alpha)) if alpha < 2.0 else None,
    ]
    out["disk_phase_deg"] = math.degrees(2.0 * math.atan(alpha / 2.0))
    out["disk_margin_at_rad_s"] = w_disk
    out["ms"], out["ms_at_rad_s"] = _peak(grid, lambda w: np.abs(sensitivity(w)))
    out["mt"], out["mt_at_rad_s"] = _peak(grid, lambda w: np.abs(1.0 - sensitivity(w)))
    out["gain_crossovers_rad_s"] = [float(w) for w in w_gain]
    out["phase_crossovers_rad_s"] = [float(w) for w in w_phase]
    return out


def margins(
    controller="pid",
    gains=None,
    mass_ratios=(1.0,),
    *,
    plant: Plant = PAPER_PLANT,
    substeps: int = DEFAULT_SUBSTEPS,
) -> list[dict]:
    """`loop_margins` of every mass ratio (see `loop_models` for the model)."""
    models = loop_models(controller, gains, mass_ratios, plant=plant, substeps=substeps)
    return [loop_margins(m) for m in models]

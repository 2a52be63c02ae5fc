"""The closed loop written as a NumPy loop over time, vectorised over a batch of mass ratios.

This is what a user would otherwise write: one Python iteration per control period, every
operation an array operation over the batch. It implements the same model as
`flexarm_jax.simulate` (docs/model.md) for the configurations the benchmarks use:

* scenario ``tracking`` (impact pulse) or ``sine`` (constant tip mass ``mass_ratio x m0``);
* controller SM-ADRC, gain law eq. 24, surface s = eta e1 + e2, sign ``exact`` or ``smooth``;
* inner loop ``pd``, friction ``exact`` | ``smooth`` | ``off``, any substeps, optional vmax.

Anything else raises ValueError naming the field. The arithmetic follows the JAX code
operation by operation (including XLA's rewrite of a division by the constant S / Ts into a
multiplication by Ts / S), so float64 results agree with JAX to rounding.

`prepare` builds a `Problem` (constants plus the precomputed reference and disturbance
samples) that the numba loop (`benchmarks/numba_loop.py`) shares.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from flexarm_jax.controllers import SMADRC
from flexarm_jax.params import PAPER_CONFIG, PAPER_PLANT, PlantParams, SimConfig
from flexarm_jax.scenarios import PulseDisturbance, QuinticReference, Scenario, SineDisturbance

METRICS = (
    "iae",
    "iae_6_7",
    "max_abs_error",
    "max_abs_voltage",
    "rms_voltage",
    "tv_u",
    "kappa_final",
    "diverged",
    "t_diverged",
    "iae_bounded",
    "time_saturated",
)

FRICTION_CODES = {"exact": 0, "smooth": 1, "off": 2}


class Problem(NamedTuple):
    """Everything one loop needs, as plain floats and NumPy arrays (units as in docs/model.md).

    ``r, dr, ddr``: reference at t_0..t_N (rad, rad/s, rad/s^2), shape (N + 1,).
    ``d``: disturbance at the substep times (rad), shape (N, S). ``params``: the float
    constants (see `PARAM_NAMES`) as an array of the working dtype.
    """

    n_steps: int
    substeps: int
    friction: int
    smooth_sign: bool
    use_vmax: bool
    r: np.ndarray
    dr: np.ndarray
    ddr: np.ndarray
    d: np.ndarray
    t: np.ndarray
    in_window: np.ndarray
    params: np.ndarray


PARAM_NAMES = (
    "ts",
    "h",
    "n",
    "J",
    "v",
    "kmot",
    "gamma",
    "m0",
    "L",
    "c",
    "am",
    "wc",
    "wo",
    "bhat",
    "eta",
    "lam",
    "eps",
    "vmax",
    "div_threshold",
    "bound",
    "zero",
    "one",
    "two",
    "three",
)
P = {name: i for i, name in enumerate(PARAM_NAMES)}


def _quintic(t, t0, tm):
    """Mirror of `flexarm_jax.scenarios._quintic` (same operation order)."""
    x = np.clip((t - t0) / tm, 0.0, 1.0)
    inside = (t > t0) & (t < t0 + tm)
    x2 = x * x
    q = (x2 * x) * (10.0 - 15.0 * x + 6.0 * x2)
    omx = 1.0 - x
    dq = np.where(inside, 30.0 * x2 * (omx * omx) / tm, 0.0)
    ddq = np.where(inside, 60.0 * x * omx * (1.0 - 2.0 * x) / (tm * tm), 0.0)
    return q, dq, ddq


def reference_samples(ref: QuinticReference, t):
    """(r, dr, ddr) of the quintic out-and-back reference at the times t (rad, rad/s, rad/s^2)."""
    r0, d0, dd0 = _quintic(t, ref.t_out, ref.move_time)
    r1, d1, dd1 = _quintic(t, ref.t_back, ref.move_time)
    a = ref.amplitude
    return a * (r0 - r1), a * (d0 - d1), a * (dd0 - dd1)


def disturbance_samples(dist, t):
    """d(t) in rad for a `PulseDisturbance` or `SineDisturbance`."""
    if isinstance(dist, PulseDisturbance):
        return np.where((t >= dist.t_on) & (t < dist.t_off), dist.amplitude, 0.0)
    if isinstance(dist, SineDisturbance):
        return dist.amplitude * np.sin(dist.angular_frequency * t)
    raise ValueError(f"scenario.disturbance must be a pulse or a sine; got {type(dist).__name__}")


def _check_supported(controller, scenario, config):
    if not isinstance(controller, SMADRC):
        raise ValueError(f"controller must be SMADRC; got {type(controller).__name__}")
    if controller.gain_law != "eq24":
        raise ValueError(f"controller.gain_law must be 'eq24'; got {controller.gain_law!r}")
    if controller.surface != "eta_e1_plus_e2":
        raise ValueError(f"controller.surface must be 'eta_e1_plus_e2'; got {controller.surface!r}")
    if not isinstance(scenario, Scenario) or not isinstance(scenario.reference, QuinticReference):
        raise ValueError("scenario must be a Scenario with the quintic reference")
    mp = scenario.mass_profile
    if not (hasattr(mp, "value") and float(np.asarray(mp.value)) == 1.0):
        raise ValueError("scenario.mass_profile must be constant 1 (tracking or sine)")
    if config.inner_loop != "pd":
        raise ValueError(f"config.inner_loop must be 'pd'; got {config.inner_loop!r}")


def prepare(
    controller,
    gains,
    scenario: Scenario,
    *,
    plant: PlantParams = PAPER_PLANT,
    config: SimConfig = PAPER_CONFIG,
    n_steps: int | None = None,
    dtype=np.float64,
) -> Problem:
    """Constants and precomputed signals for `simulate_numpy` / `numba_loop.simulate_numba`.

    ``n_steps`` (control periods) defaults to round(duration / Ts).
    """
    _check_supported(controller, scenario, config)
    gains = controller.make_gains(gains) if gains is not None else controller.default_gains()
    ts, s = config.ts, config.substeps
    n = scenario.n_steps(ts) if n_steps is None else int(n_steps)
    if n < 1:
        raise ValueError(f"n_steps must be >= 1; got {n_steps!r}")
    # t = (k S + j) / (S / Ts); XLA rewrites the division by that constant into a
    # multiplication by its reciprocal, which is what is mirrored here.
    inv_rate = 1.0 / (s / ts)
    dt = np.dtype(dtype).type
    k = np.arange(n + 1)
    t = (k * s).astype(dtype) * dt(inv_rate)
    r, dr, ddr = reference_samples(scenario.reference, t)
    kk = (np.arange(n)[:, None] * s + np.arange(s)[None, :]).astype(dtype)
    d = disturbance_samples(scenario.disturbance, kk * dt(inv_rate))
    k_lo = math.floor(6.0 / ts + 1e-9) + 1
    k_hi = math.floor(7.0 / ts + 1e-9)
    in_window = (k >= k_lo) & (k <= k_hi)
    values = {
        "ts": ts,
        "h": ts / s,
        "n": plant.gear_ratio,
        "J": plant.motor_inertia,
        "v": plant.viscous_friction,
        "kmot": plant.motor_constant,
        "gamma": plant.coulomb_friction,
        "m0": plant.nominal_tip_mass,
        "L": plant.link_length,
        "c": plant.link_stiffness,
        "am": plant.inner_loop_pole,
        "wc": gains.wc,
        "wo": gains.wo,
        "bhat": gains.bhat,
        "eta": gains.eta,
        "lam": gains.lam,
        "eps": controller.eps,
        "vmax": 0.0 if config.vmax is None else config.vmax,
        "div_threshold": config.divergence_threshold,
        "bound": config.error_bound,
        "zero": 0.0,
        "one": 1.0,
        "two": 2.0,
        "three": 3.0,
    }
    params = np.array([float(values[name]) for name in PARAM_NAMES], dtype=dtype)
    cast = [np.ascontiguousarray(a, dtype=dtype) for a in (r, dr, ddr, d, t)]
    return Problem(
        n,
        s,
        FRICTION_CODES[config.friction],
        controller.sign == "smooth",
        config.vmax is not None,
        *cast,
        in_window,
        params,
    )


def simulate_numpy(problem: Problem, mass_ratios, *, trace: bool = False) -> dict:
    """Run the batch (shape (B,)) with one Python iteration per control period.

    Returns a dict of NumPy arrays of shape (B,) with the fields of `flexarm_jax.Metrics`;
    with ``trace`` also "theta_t", "u", "voltage" of shape (N, B) (the applied values, as in
    `flexarm_jax.Trace`).
    """
    p = {name: problem.params[i] for i, name in enumerate(PARAM_NAMES)}
    dtype = problem.params.dtype
    m = np.asarray(mass_ratios, dtype=dtype).ravel()
    if m.size == 0 or not (np.all(np.isfinite(m)) and np.all(m > 0)):
        raise ValueError("mass_ratios must be a non-empty array of finite values > 0")
    ts, h, n, J, v, kmot = p["ts"], p["h"], p["n"], p["J"], p["v"], p["kmot"]
    c, am, wc, wo, bhat, eta, lam = p["c"], p["am"], p["wc"], p["wo"], p["bhat"], p["eta"], p["lam"]
    vmax, bound = p["vmax"], p["bound"]
    # XLA rewrites x / constant as x * (1 / constant); Ts and B are compile-time constants.
    inv_ts, inv_bound = p["one"] / ts, p["one"] / bound
    r_all, dr_all, ddr_all, d_all, t_all = problem.r, problem.dr, problem.ddr, problem.d, problem.t
    # Constants, in the order the JAX code builds them (traced parameters, not folded).
    w0sq = c / (m * p["m0"] * (p["L"] * p["L"]))
    hw0sq = h * w0sq
    k1c, k2c = wc * wc, p["two"] * wc
    b1, b2, b3 = p["three"] * wo, p["three"] * (wo * wo), wo * wo * wo
    bm = kmot / J
    km1, km2 = am * am, p["two"] * am
    kn = kmot * n
    denom = p["one"] + h * v / J
    lam_f = (h * p["gamma"] / J) / denom
    zeros = np.zeros_like(m)
    thm, wm, tht, wt = zeros.copy(), zeros.copy(), zeros.copy(), zeros.copy()
    z1, z2, z3 = zeros.copy(), zeros.copy(), zeros.copy()
    thr_prev = zeros.copy()
    acc = {name: zeros.copy() for name in METRICS}
    acc["t_diverged"] -= 1.0
    diverged = np.zeros(m.shape, bool)
    n_good = zeros.copy()
    u_prev = zeros.copy()
    rec = {"theta_t": [], "u": [], "voltage": []} if trace else None
    for k in range(problem.n_steps):
        r, dr, ddr = r_all[k], dr_all[k], ddr_all[k]
        coup = c * (thm / n - tht)
        y = thm / n - coup / c
        # SM-ADRC (eqs. 22, 24) with the ESO state predicted at the previous sample.
        u0 = k1c * (r - z1) + k2c * (dr - z2)
        e2 = z2 - dr
        s = eta * (z1 - r) + e2
        kappa = lam * np.abs(b3 * (y - z1)) + (np.abs(u0) + np.abs(eta * e2 - ddr))
        sgn = np.tanh(s / p["eps"]) if problem.smooth_sign else np.sign(s)
        u = (u0 - z3 - kappa * sgn) / bhat
        ep = y - z1
        nz1 = z1 + ts * (z2 + b1 * ep)
        nz2 = z2 + ts * (z3 + b2 * ep + bhat * u)
        nz3 = z3 + ts * (b3 * ep)
        # Inner PD loop with coupling decoupling (docs/model.md#inner-loop).
        thr = n * u
        dthr = (thr - thr_prev) * inv_ts if k > 0 else zeros
        vc = (km1 * (thr - thm) + km2 * (dthr - wm)) / bm + v * wm / kmot
        v_raw = vc + coup / kn
        volt = np.clip(v_raw, -vmax, vmax) if problem.use_vmax else v_raw
        # Plant substeps (docs/model.md#time-stepping), voltage held.
        pthm, pwm, ptht, pwt = thm, wm, tht, wt
        for j in range(problem.substeps):
            cp = c * (pthm / n - ptht)
            tau = kmot * volt - cp / n
            wf = (pwm + h * tau / J) / denom
            if problem.friction == 0:
                pwm = wf - np.clip(wf, -lam_f, lam_f)
            elif problem.friction == 1:
                pwm = wf - lam_f * np.tanh(wf / lam_f)
            else:
                pwm = wf
            pthm = pthm + h * pwm
            pwt = pwt + hw0sq * (pthm / n - ptht - d_all[k, j])
            ptht = ptht + h * pwt
        # Sample k + 1: error, divergence and metrics (docs/model.md#metrics).
        e = r_all[k + 1] - ptht
        finite = np.isfinite(pthm) & np.isfinite(pwm) & np.isfinite(ptht) & np.isfinite(pwt)
        finite &= np.isfinite(nz1) & np.isfinite(nz2) & np.isfinite(nz3) & np.isfinite(thr)
        bad = ~finite | ~(np.abs(e) <= p["div_threshold"])
        good = ~diverged & ~bad
        newly = ~diverged & bad
        ae = np.abs(np.where(good, e, 0.0))
        u_g = np.where(good, u, u_prev)
        v_g = np.where(good, volt, 0.0)
        acc["iae"] += ts * ae
        if problem.in_window[k + 1]:
            acc["iae_6_7"] += ts * ae
        acc["max_abs_error"] = np.maximum(acc["max_abs_error"], ae)
        acc["max_abs_voltage"] = np.maximum(acc["max_abs_voltage"], np.abs(v_g))
        acc["rms_voltage"] += v_g * v_g
        n_good += good
        if k > 0:
            acc["tv_u"] += np.where(good, np.abs(u_g - u_prev), 0.0)
        u_prev = u_g
        acc["kappa_final"] = np.where(good, kappa, acc["kappa_final"])
        diverged |= bad
        acc["t_diverged"] = np.where(newly, t_all[k + 1], acc["t_diverged"])
        acc["iae_bounded"] += ts * np.where(good, bound * np.tanh(ae * inv_bound), bound)
        if problem.use_vmax:
            acc["time_saturated"] += np.where(good & (np.abs(v_raw) >= vmax), ts, 0.0)
        thm, wm = np.where(good, pthm, thm), np.where(good, pwm, wm)
        tht, wt = np.where(good, ptht, tht), np.where(good, pwt, wt)
        z1, z2, z3 = np.where(good, nz1, z1), np.where(good, nz2, z2), np.where(good, nz3, z3)
        thr_prev = np.where(good, thr, thr_prev)
        if trace:
            rec["theta_t"].append(tht)
            rec["u"].append(u_g)
            rec["voltage"].append(v_g)
    acc["rms_voltage"] = np.sqrt(acc["rms_voltage"] / np.maximum(n_good, 1.0))
    acc["diverged"] = diverged
    if trace:
        acc.update({name: np.stack(values) for name, values in rec.items()})
    return acc

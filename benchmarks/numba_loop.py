"""The closed loop as a numba-compiled loop: `prange` over the batch, a scalar time loop inside.

Same model, configurations and operation order as `benchmarks/numpy_loop.py` (whose `prepare`
builds the `Problem` used here). Each thread runs whole trajectories; with the default
``fastmath=False`` LLVM does not contract a * b + c into fused multiply-adds (XLA's CPU backend
always does, which is why float64 results agree with JAX to rounding, not bit for bit).

numba is a dev-only dependency (``pip install -e .[dev]``).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy_loop import METRICS, PARAM_NAMES, Problem

_I = {name: i for i, name in enumerate(PARAM_NAMES)}
# Indices into the parameter array, as compile-time constants for numba.
TS, H, N, J, V, KMOT, GAMMA, M0, L = (
    _I[k] for k in ("ts", "h", "n", "J", "v", "kmot", "gamma", "m0", "L")
)
C, AM, WC, WO, BHAT, ETA, LAM, EPS = (
    _I[k] for k in ("c", "am", "wc", "wo", "bhat", "eta", "lam", "eps")
)
VMAX, DIV, BOUND, ZERO, ONE, TWO, THREE = (
    _I[k] for k in ("vmax", "div_threshold", "bound", "zero", "one", "two", "three")
)
N_METRICS = len(METRICS)


@numba.njit(parallel=True, cache=False)
def _batch_kernel(
    p,
    masses,
    r_all,
    dr_all,
    ddr_all,
    d_all,
    t_all,
    in_window,
    n_steps,
    substeps,
    friction,
    smooth_sign,
    use_vmax,
    out,
):
    """Fill out[b, :] with the metrics (order of `METRICS`) of run b; all floats in p.dtype."""
    ts, h, n, jm, v, kmot = p[TS], p[H], p[N], p[J], p[V], p[KMOT]
    c, am, wc, wo, bhat, eta, lam = p[C], p[AM], p[WC], p[WO], p[BHAT], p[ETA], p[LAM]
    zero, one, two, three = p[ZERO], p[ONE], p[TWO], p[THREE]
    vmax, bound, div_thr, eps = p[VMAX], p[BOUND], p[DIV], p[EPS]
    inv_ts, inv_bound = one / ts, one / bound
    k1c, k2c = wc * wc, two * wc
    b1, b2, b3 = three * wo, three * (wo * wo), wo * wo * wo
    bm = kmot / jm
    km1, km2 = am * am, two * am
    kn = kmot * n
    denom = one + h * v / jm
    lam_f = (h * p[GAMMA] / jm) / denom
    for b in numba.prange(masses.shape[0]):
        w0sq = c / (masses[b] * p[M0] * (p[L] * p[L]))
        hw0sq = h * w0sq
        thm = wm = tht = wt = zero
        z1 = z2 = z3 = zero
        thr_prev = zero
        iae = iae67 = max_e = max_v = sum_v2 = tv_u = kappa_f = iae_b = t_sat = zero
        n_good = zero
        u_prev = zero
        t_div = -one
        diverged = False
        for k in range(n_steps):
            if diverged:
                iae_b += ts * bound
                continue
            r, dr, ddr = r_all[k], dr_all[k], ddr_all[k]
            coup = c * (thm / n - tht)
            y = thm / n - coup / c
            u0 = k1c * (r - z1) + k2c * (dr - z2)
            e2 = z2 - dr
            s = eta * (z1 - r) + e2
            kappa = lam * abs(b3 * (y - z1)) + (abs(u0) + abs(eta * e2 - ddr))
            if smooth_sign:
                sgn = np.tanh(s / eps)
            else:
                sgn = np.sign(s)
            u = (u0 - z3 - kappa * sgn) / bhat
            ep = y - z1
            nz1 = z1 + ts * (z2 + b1 * ep)
            nz2 = z2 + ts * (z3 + b2 * ep + bhat * u)
            nz3 = z3 + ts * (b3 * ep)
            thr = n * u
            dthr = (thr - thr_prev) * inv_ts if k > 0 else zero
            vc = (km1 * (thr - thm) + km2 * (dthr - wm)) / bm + v * wm / kmot
            v_raw = vc + coup / kn
            volt = v_raw
            if use_vmax:
                volt = min(max(v_raw, -vmax), vmax)
            pthm, pwm, ptht, pwt = thm, wm, tht, wt
            for j in range(substeps):
                cp = c * (pthm / n - ptht)
                tau = kmot * volt - cp / n
                wf = (pwm + h * tau / jm) / denom
                if friction == 0:
                    pwm = wf - min(max(wf, -lam_f), lam_f)
                elif friction == 1:
                    pwm = wf - lam_f * np.tanh(wf / lam_f)
                else:
                    pwm = wf
                pthm = pthm + h * pwm
                pwt = pwt + hw0sq * (pthm / n - ptht - d_all[k, j])
                ptht = ptht + h * pwt
            e = r_all[k + 1] - ptht
            finite = (
                np.isfinite(pthm)
                and np.isfinite(pwm)
                and np.isfinite(ptht)
                and np.isfinite(pwt)
                and np.isfinite(nz1)
                and np.isfinite(nz2)
                and np.isfinite(nz3)
                and np.isfinite(thr)
            )
            if not finite or not (abs(e) <= div_thr):
                diverged = True
                t_div = t_all[k + 1]
                iae_b += ts * bound
                continue
            ae = abs(e)
            iae += ts * ae
            if in_window[k + 1]:
                iae67 += ts * ae
            max_e = max(max_e, ae)
            max_v = max(max_v, abs(volt))
            sum_v2 += volt * volt
            n_good += one
            if k > 0:
                tv_u += abs(u - u_prev)
            u_prev = u
            kappa_f = kappa
            iae_b += ts * (bound * np.tanh(ae * inv_bound))
            if use_vmax and abs(v_raw) >= vmax:
                t_sat += ts
            thm, wm, tht, wt = pthm, pwm, ptht, pwt
            z1, z2, z3 = nz1, nz2, nz3
            thr_prev = thr
        out[b, 0] = iae
        out[b, 1] = iae67
        out[b, 2] = max_e
        out[b, 3] = max_v
        out[b, 4] = np.sqrt(sum_v2 / max(n_good, one))
        out[b, 5] = tv_u
        out[b, 6] = kappa_f
        out[b, 7] = one if diverged else zero
        out[b, 8] = t_div
        out[b, 9] = iae_b
        out[b, 10] = t_sat


def set_threads(n: int) -> int:
    """Use n numba threads (at most the number numba was started with); returns the number."""
    n = max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    return n


def simulate_numba(problem: Problem, mass_ratios) -> dict:
    """Run the batch (shape (B,)) in parallel over runs; returns metrics as in `simulate_numpy`.

    The first call for a dtype compiles the kernel (seconds); later calls reuse it.
    """
    dtype = problem.params.dtype
    m = np.ascontiguousarray(np.asarray(mass_ratios, dtype=dtype).ravel())
    if m.size == 0 or not (np.all(np.isfinite(m)) and np.all(m > 0)):
        raise ValueError("mass_ratios must be a non-empty array of finite values > 0")
    out = np.empty((m.size, N_METRICS), dtype=dtype)
    _batch_kernel(
        problem.params,
        m,
        problem.r,
        problem.dr,
        problem.ddr,
        problem.d,
        problem.t,
        problem.in_window,
        problem.n_steps,
        problem.substeps,
        problem.friction,
        problem.smooth_sign,
        problem.use_vmax,
        out,
    )
    metrics = {name: out[:, i].copy() for i, name in enumerate(METRICS)}
    metrics["diverged"] = metrics["diverged"] > 0
    return metrics

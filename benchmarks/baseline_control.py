"""Baseline a control engineer might reach for: python-control's `input_output_response`.

The closed loop (plant with the semi-implicit Coulomb step, inner PD loop, SM-ADRC) is written
as one discrete-time `control.NonlinearIOSystem` with ``dt = Ts`` whose update function is
plain Python on scalars; the reference and the disturbance are its inputs. python-control
then steps it one sample at a time. One run of the ``tracking`` scenario
(docs/model.md#scenarios), paper preset, substeps 1, no voltage limit, exact or smooth sign,
any friction mode.

python-control is an optional dev dependency (``pip install control``); `available()` says
whether it is installed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy_loop import PARAM_NAMES, Problem

_STATE = ("thm", "wm", "tht", "wt", "z1", "z2", "z3", "thr_prev", "started")


def available() -> bool:
    """True if python-control can be imported."""
    try:
        import control  # noqa: F401
    except ImportError:
        return False
    return True


def closed_loop_system(problem: Problem, mass_ratio: float):
    """The closed loop as a discrete-time `control.NonlinearIOSystem` (inputs r, dr, ddr, d).

    State: motor angle and speed, tip angle and speed, ESO z1..z3, previous motor-side reference
    and a started flag. Output: the tip angle (rad).
    """
    import control

    if problem.substeps != 1 or problem.use_vmax:
        raise ValueError("the python-control baseline supports substeps = 1 and vmax = None only")
    p = {name: float(problem.params[i]) for i, name in enumerate(PARAM_NAMES)}
    ts, h, n, J, v, kmot = p["ts"], p["h"], p["n"], p["J"], p["v"], p["kmot"]
    c, am, wc, wo, bhat, eta, lam = p["c"], p["am"], p["wc"], p["wo"], p["bhat"], p["eta"], p["lam"]
    w0sq = c / (mass_ratio * p["m0"] * (p["L"] * p["L"]))
    b1, b2, b3 = 3.0 * wo, 3.0 * wo * wo, wo * wo * wo
    bm = kmot / J
    denom = 1.0 + h * v / J
    lam_f = (h * p["gamma"] / J) / denom
    friction, smooth, eps = problem.friction, problem.smooth_sign, p["eps"]

    def control_law(x, w):
        thm, wm, tht, _, z1, z2, z3, thr_prev, started = x
        r, dr, ddr, _ = w
        coup = c * (thm / n - tht)
        y = thm / n - coup / c
        u0 = wc * wc * (r - z1) + 2.0 * wc * (dr - z2)
        e2 = z2 - dr
        s = eta * (z1 - r) + e2
        kappa = lam * abs(b3 * (y - z1)) + abs(u0) + abs(eta * e2 - ddr)
        sgn = math.tanh(s / eps) if smooth else float(np.sign(s))
        u = (u0 - z3 - kappa * sgn) / bhat
        thr = n * u
        dthr = started * (thr - thr_prev) / ts
        volt = (am * am * (thr - thm) + 2.0 * am * (dthr - wm)) / bm + v * wm / kmot
        return y, u, thr, volt + coup / (kmot * n)

    def update(t, x, w, params):
        thm, wm, tht, wt, z1, z2, z3, _, _ = x
        y, u, thr, volt = control_law(x, w)
        ep = y - z1
        z = (z1 + ts * (z2 + b1 * ep), z2 + ts * (z3 + b2 * ep + bhat * u), z3 + ts * b3 * ep)
        tau = kmot * volt - c * (thm / n - tht) / n
        wf = (wm + h * tau / J) / denom
        if friction == 0:
            wm = wf - min(max(wf, -lam_f), lam_f)
        elif friction == 1:
            wm = wf - lam_f * math.tanh(wf / lam_f)
        else:
            wm = wf
        thm = thm + h * wm
        wt = wt + h * w0sq * (thm / n - tht - w[3])
        tht = tht + h * wt
        return np.array([thm, wm, tht, wt, *z, thr, 1.0])

    def output(t, x, w, params):
        return x[2:3]

    return control.nlsys(
        update,
        output,
        inputs=("r", "dr", "ddr", "d"),
        outputs=("tip",),
        states=_STATE,
        dt=ts,
        name="flexarm_closed_loop",
    )


def simulate_control(problem: Problem, mass_ratio: float = 1.0) -> dict:
    """One run with `control.input_output_response`; IAE and max |e| in rad s and rad."""
    import control

    sys = closed_loop_system(problem, mass_ratio)
    n = problem.n_steps
    ts = float(problem.params[PARAM_NAMES.index("ts")])
    t = np.arange(n + 1) * ts
    d = np.append(problem.d[:, 0], problem.d[-1, 0])
    w = np.vstack([problem.r, problem.dr, problem.ddr, d])
    resp = control.input_output_response(sys, t, w, np.zeros(len(_STATE)))
    tip = np.asarray(resp.outputs).reshape(-1)
    e = problem.r[1:] - tip[1:]
    return {"iae": float(ts * np.sum(np.abs(e))), "max_abs_error": float(np.max(np.abs(e)))}

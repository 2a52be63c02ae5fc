"""Independent NumPy/Python float64 reference implementation of the closed-loop
flexible-arm simulation defined in docs/model.md ("paper preset").

Written independently of the JAX package, to cross-check it in tests.  Only
numpy and the standard library are used.  The step loop is plain Python: one
control period at a time, with the plant substeps nested inside.

Choices where docs/model.md leaves room (see also the docstring of
``simulate_reference``):

* omega0 used by the DOB nominal model is sqrt(c / (m0 L^2)) computed from the
  parameters (56.9388 rad^2/s^2), not b_hat = 56.94, and it does not follow
  ``mass_ratio`` (it is the *nominal* model).
* The mass profile is interpolated linearly in log(ratio) (geometric between
  knots), clamped to the first/last knot value outside [0, 15] s.
* For the ``e1_plus_eta_e2`` surface only ``s`` changes; kappa keeps the
  eq. 24 / eq. 31 / constant form.
* eq31: f_hat = z3 and fdot_hat-terms are replaced; both use the observer state
  predicted at the previous sample (before this sample's ESO update), like z1 in
  fdot_hat = b3 (y - z1).
* Time stamps: t_k = k * ts (integer k), substep tt = t_k + j * h.  The impact
  pulse test is 6.0 <= tt < 6.1 in floating point (6100 * 1e-3 evaluates to
  6.1000000000000005, so samples k = 6000..6099 are inside for ts = 1e-3, S = 1).
  IAE(6,7) uses 6 < t_k <= 7 on the float t_k.
* Divergence: checked on e_k for k = 1..N; the first bad sample and everything
  after it are dropped.  With zero good samples, sums are 0 and max/rms/kappa_final
  are nan.
"""

import math
import time

import numpy as np

# ---------------------------------------------------------------- parameters
J = 6.87e-5
V_VISC = 1.041e-3
K_MOTOR = 0.21
GAMMA_COUL = 119.7e-3
M0 = 0.05
L_LINK = 0.7
C_STIFF = 1.395
A_M = 300.0
T_FINAL = 15.0

OMEGA0_SQ_NOM = C_STIFF / (M0 * L_LINK**2)

PAPER_GAINS = {
    "kp": 1.3,
    "ki": 6.02,
    "kd": 0.26,
    "wq": 40.0,
    "wc": 5.0,
    "wo": 40.0,
    "bhat": 56.94,
    "eta": 5.0,
    "lam": 0.02,
    "lam2": 0.02,
    "kappa0": 1.0,
}

# reference
REF_A = 0.5
REF_T1 = 1.0
REF_T2 = 8.0
REF_TM = 2.0

# impact pulse
PULSE_AMP = math.pi / 180.0
PULSE_T0 = 6.0
PULSE_T1 = 6.1

# mass profile knots
MASS_T = np.array([0.0, 2.0, 2.5, 5.0, 5.5, 9.0, 9.5, 12.0, 12.5, 15.0])
MASS_R = np.array([1.0, 1.0, 0.1, 0.1, 18.0, 18.0, 4.0, 4.0, 0.1, 0.1])


# ---------------------------------------------------------------- reference
def _quintic(x):
    """q, dq/dx, d2q/dx2 for x already clipped to [0, 1] (arrays)."""
    q = x**3 * (10.0 - 15.0 * x + 6.0 * x**2)
    dq = 30.0 * x**2 - 60.0 * x**3 + 30.0 * x**4
    ddq = 60.0 * x - 180.0 * x**2 + 120.0 * x**3
    return q, dq, ddq


def reference(t):
    """r, dr, ddr at times t (array).  Derivatives of q vanish at x = 0 and 1,
    so evaluating them at the clipped x gives the exact piecewise derivatives."""
    t = np.asarray(t, dtype=np.float64)
    x1 = np.clip((t - REF_T1) / REF_TM, 0.0, 1.0)
    x2 = np.clip((t - REF_T2) / REF_TM, 0.0, 1.0)
    q1, dq1, ddq1 = _quintic(x1)
    q2, dq2, ddq2 = _quintic(x2)
    r = REF_A * (q1 - q2)
    dr = REF_A * (dq1 - dq2) / REF_TM
    ddr = REF_A * (ddq1 - ddq2) / REF_TM**2
    return r, dr, ddr


def mass_profile(t):
    """Ratio to m0, log-linear between knots, constant outside."""
    t = np.asarray(t, dtype=np.float64)
    return np.exp(np.interp(t, MASS_T, np.log(MASS_R)))


def _pulse(tt):
    return np.where((tt >= PULSE_T0) & (tt < PULSE_T1), PULSE_AMP, 0.0)


def _scenario_arrays(scenario, mass_ratio, tt):
    """omega0(tt)^2 and d(tt) for the substep time array tt."""
    if scenario == "tracking":
        m = mass_ratio * M0 * np.ones_like(tt)
        d = _pulse(tt)
    elif scenario == "sine":
        m = mass_ratio * M0 * np.ones_like(tt)
        d = 0.1 * np.sin(np.pi * tt)
    elif scenario == "varying-mass":
        m = mass_ratio * mass_profile(tt) * M0
        d = _pulse(tt)
    else:
        raise ValueError(f"unknown scenario {scenario!r}")
    w2 = C_STIFF / (m * L_LINK**2)
    return w2, d


# ---------------------------------------------------------------- helpers
def _sign_exact(s):
    if s > 0.0:
        return 1.0
    if s < 0.0:
        return -1.0
    if s == 0.0:
        return 0.0
    return float("nan")


# ---------------------------------------------------------------- simulation
def simulate_reference(
    controller,
    gains,
    scenario="tracking",
    mass_ratio=1.0,
    *,
    n_steps=None,
    ts=1e-3,
    substeps=1,
    friction="exact",
    vmax=None,
    gear_ratio=50.0,
    sign="exact",
    eps=0.01,
    gain_law="eq24",
    surface="eta_e1_plus_e2",
    divergence_threshold=10.0,
) -> dict:
    if controller not in ("pid", "pid-dob", "adrc", "sm-adrc"):
        raise ValueError(f"unknown controller {controller!r}")
    if friction not in ("exact", "smooth", "off"):
        raise ValueError(f"unknown friction {friction!r}")
    if sign not in ("exact", "smooth"):
        raise ValueError(f"unknown sign {sign!r}")
    if gain_law not in ("eq24", "eq31", "constant"):
        raise ValueError(f"unknown gain_law {gain_law!r}")
    if surface not in ("eta_e1_plus_e2", "e1_plus_eta_e2"):
        raise ValueError(f"unknown surface {surface!r}")

    g = dict(PAPER_GAINS)
    if gains:
        g.update({key: float(val) for key, val in gains.items()})

    ts = float(ts)
    S = int(substeps)
    h = ts / S
    n = float(gear_ratio)
    N = round(T_FINAL / ts) if n_steps is None else int(n_steps)
    mass_ratio = float(mass_ratio)

    # --- time grids (integer k, never accumulated)
    k_all = np.arange(N + 1, dtype=np.float64)
    t_all = k_all * ts  # t_0 .. t_N
    r_all, dr_all, ddr_all = reference(t_all)
    tt = t_all[:N, None] + np.arange(S, dtype=np.float64)[None, :] * h  # (N, S)
    w2_arr, d_arr = _scenario_arrays(scenario, mass_ratio, tt)
    w2_list = w2_arr.tolist()
    d_list = d_arr.tolist()
    r_list = r_all.tolist()
    dr_list = dr_all.tolist()
    ddr_list = ddr_all.tolist()
    t_list = t_all.tolist()

    # --- constants
    bm = K_MOTOR / J
    km1 = A_M**2
    km2 = 2.0 * A_M
    denom = 1.0 + h * V_VISC / J
    lam_f = (h * GAMMA_COUL / J) / denom
    hJ = h / J
    c = C_STIFF
    kmot = K_MOTOR
    v = V_VISC
    use_vmax = vmax is not None
    vmax_f = float(vmax) if use_vmax else 0.0

    kp, ki, kd = g["kp"], g["ki"], g["kd"]
    wq = g["wq"]
    wc, wo, bhat = g["wc"], g["wo"], g["bhat"]
    eta, lam1, lam2, kappa0 = g["eta"], g["lam"], g["lam2"], g["kappa0"]
    k1 = wc * wc
    k2 = 2.0 * wc
    b1 = 3.0 * wo
    b2 = 3.0 * wo * wo
    b3 = wo**3
    w0n2 = OMEGA0_SQ_NOM
    wq2 = wq * wq

    # --- states
    thm = wm = tht = wt = 0.0
    I = 0.0
    e_prev = 0.0
    qa1 = qa2 = qb1 = qb2 = 0.0
    z1 = z2 = z3 = 0.0
    thr_prev = 0.0

    out_t, out_ref, out_tht, out_thm, out_e = [], [], [], [], []
    out_u, out_v, out_kappa = [], [], []
    diverged = False
    t_div = float("nan")

    is_pid = controller == "pid"
    is_dob = controller == "pid-dob"
    is_adrc = controller == "adrc"
    exact_sign = sign == "exact"
    surf_std = surface == "eta_e1_plus_e2"

    for k in range(N):
        r = r_list[k]
        dr = dr_list[k]
        # ---- sensors at t_k (ideal)
        coup = c * (thm / n - tht)  # strain gauge
        y = thm / n - coup / c  # tip angle from the strain gauge
        kappa = 0.0
        # ---- outer loop
        if is_pid or is_dob:
            e = r - y
            I += ts * e
            D = 0.0 if k == 0 else (e - e_prev) / ts
            e_prev = e
            u = kp * e + ki * I + kd * D
            if is_dob:
                qpy = (wq2 / w0n2) * ((w0n2 - wq2) * qa1 - 2.0 * wq * qa2 + y)
                dhat = qpy - wq2 * qb1
                u = u - dhat
                qa1, qa2 = qa1 + ts * qa2, qa2 + ts * (-wq2 * qa1 - 2.0 * wq * qa2 + y)
                qb1, qb2 = qb1 + ts * qb2, qb2 + ts * (-wq2 * qb1 - 2.0 * wq * qb2 + u)
        else:
            u0 = k1 * (r - z1) + k2 * (dr - z2)
            if is_adrc:
                u = (u0 - z3) / bhat
            else:
                ddr = ddr_list[k]
                e1 = z1 - r
                e2 = z2 - dr
                s = eta * e1 + e2 if surf_std else e1 + eta * e2
                if gain_law == "eq24":
                    fdot_hat = b3 * (y - z1)
                    kappa = lam1 * abs(fdot_hat) + abs(u0) + abs(eta * e2 - ddr)
                elif gain_law == "eq31":
                    kappa = lam2 * abs(z3) + abs(u0) + abs(eta * e2 - ddr)
                else:
                    kappa = kappa0
                sg = _sign_exact(s) if exact_sign else math.tanh(s / eps)
                u = (u0 - z3 - kappa * sg) / bhat
            ep = y - z1
            z1, z2, z3 = (
                z1 + ts * (z2 + b1 * ep),
                z2 + ts * (z3 + b2 * ep + bhat * u),
                z3 + ts * b3 * ep,
            )
        # ---- inner loop
        thr = n * u
        dthr = 0.0 if k == 0 else (thr - thr_prev) / ts
        thr_prev = thr
        Vc = (km1 * (thr - thm) + km2 * (dthr - wm)) / bm + v * wm / kmot
        V = Vc + coup / (kmot * n)
        if use_vmax:
            if V > vmax_f:
                V = vmax_f
            elif V < -vmax_f:
                V = -vmax_f
        # ---- plant substeps (ZOH V)
        w2row = w2_list[k]
        drow = d_list[k]
        kV = kmot * V
        for j in range(S):
            cp = c * (thm / n - tht)
            tau = kV - cp / n
            wf = (wm + hJ * tau) / denom
            if friction == "exact":
                if wf > lam_f:
                    wm = wf - lam_f
                elif wf < -lam_f:
                    wm = wf + lam_f
                elif wf != wf:  # nan propagates
                    wm = wf
                else:
                    wm = 0.0
            elif friction == "smooth":
                wm = wf - lam_f * math.tanh(wf / lam_f)
            else:
                wm = wf
            thm += h * wm
            wt += h * w2row[j] * (thm / n - tht - drow[j])
            tht += h * wt
        # ---- sample k+1
        r1 = r_list[k + 1]
        e1s = r1 - tht
        if not math.isfinite(e1s) or abs(e1s) > divergence_threshold:
            diverged = True
            t_div = t_list[k + 1]
            break
        out_t.append(t_list[k + 1])
        out_ref.append(r1)
        out_tht.append(tht)
        out_thm.append(thm / n)
        out_e.append(e1s)
        out_u.append(u)
        out_v.append(V)
        out_kappa.append(kappa)

    t_a = np.array(out_t, dtype=np.float64)
    e_a = np.array(out_e, dtype=np.float64)
    u_a = np.array(out_u, dtype=np.float64)
    v_a = np.array(out_v, dtype=np.float64)
    kap_a = np.array(out_kappa, dtype=np.float64)
    nan = float("nan")
    Ng = len(out_t)
    abs_e = np.abs(e_a)
    mask67 = (t_a > 6.0) & (t_a <= 7.0)
    return {
        "t": t_a,
        "ref": np.array(out_ref, dtype=np.float64),
        "theta_t": np.array(out_tht, dtype=np.float64),
        "theta_m": np.array(out_thm, dtype=np.float64),
        "error": e_a,
        "u": u_a,
        "voltage": v_a,
        "kappa": kap_a,
        "iae": float(ts * abs_e.sum()),
        "iae_6_7": float(ts * abs_e[mask67].sum()),
        "max_abs_error": float(abs_e.max()) if Ng else nan,
        "max_abs_voltage": float(np.abs(v_a).max()) if Ng else nan,
        "rms_voltage": float(np.sqrt(np.mean(v_a**2))) if Ng else nan,
        "tv_u": float(np.abs(np.diff(u_a)).sum()) if Ng > 1 else 0.0,
        "kappa_final": float(kap_a[-1]) if Ng else nan,
        "diverged": bool(diverged),
        "t_diverged": float(t_div),
    }


if __name__ == "__main__":
    ctrls = ("pid", "pid-dob", "adrc", "sm-adrc")
    for scen in ("tracking", "sine"):
        res = {}
        for ctrl in ctrls:
            t0 = time.perf_counter()
            out = simulate_reference(ctrl, {}, scen)
            dt = time.perf_counter() - t0
            res[ctrl] = out
            print(
                f"{scen:9s} {ctrl:8s} IAE={out['iae']:.6g} IAE(6,7)={out['iae_6_7']:.6g} "
                f"max|e|={out['max_abs_error']:.4g} max|V|={out['max_abs_voltage']:.4g} "
                f"rmsV={out['rms_voltage']:.4g} TV(u)={out['tv_u']:.4g} "
                f"kappa_end={out['kappa_final']:.3g} diverged={out['diverged']} "
                f"({dt * 1e3:.0f} ms)"
            )
        sm = res["sm-adrc"]["iae"]
        print(
            f"{scen:9s} IAE ratios to SM-ADRC: "
            + ", ".join(f"{c}={res[c]['iae'] / sm:.3g}" for c in ctrls[:3])
        )
    for ctrl in ("adrc", "sm-adrc"):
        for mr in (0.1, 4.0):
            out = simulate_reference(ctrl, {}, "tracking", mr)
            print(
                f"tracking  {ctrl:8s} mass_ratio={mr}: IAE={out['iae']:.6g} "
                f"diverged={out['diverged']} t_div={out['t_diverged']}"
            )
    for ctrl in ("adrc", "sm-adrc"):
        out = simulate_reference(ctrl, {}, "varying-mass")
        print(
            f"varying   {ctrl:8s}: IAE={out['iae']:.6g} max|e|={out['max_abs_error']:.4g} "
            f"diverged={out['diverged']} t_div={out['t_diverged']}"
        )

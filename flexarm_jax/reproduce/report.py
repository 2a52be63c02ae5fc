"""The analysis of the runs (tables, verdicts per variant) and the markdown report."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from .article import ARTICLE_SINE_MAX_ERROR, CONTROLLER_ORDER, NAMES, VERDICT_CODES
from .claims import CLAIM_TEXT, fmt, judge_claims, ranking_score, val
from .figures import PRESET_TEXT, SIGN_LABEL
from .runs import (
    CASES,
    CHATTER_CUTOFF_HZ,
    CONTROLLER_RUNS,
    SIGN_LAWS,
    STEADY_WINDOW,
    Variant,
    claims_table,
    mass_key,
    table3,
)


# ------------------------------------------------------------------------------ analysis
def combos(presets: Sequence[str]) -> list[tuple[str, str]]:
    """(preset, sign law) pairs, paper first."""
    return [(p, s) for p in presets for s in SIGN_LAWS]


def combo_label(preset: str, sign: str) -> str:
    return f"{preset}, {'sign' if sign == 'exact' else 'tanh'}"


def analyse(runs: Mapping, presets: Sequence[str], variants: Sequence[Variant], criteria) -> dict:
    """Table 3, claims (baseline) and the verdicts and check outcomes under every variant."""
    out = {"table3": {}, "claims": {}, "verdicts": {}, "checks": {}}
    for p, s in combos(presets):
        out["table3"].setdefault(p, {})[s] = table3(runs, p, s)
    for v in variants:
        for p, s in combos(presets):
            claims = judge_claims(claims_table(runs, v.name, p, s), criteria)
            if v.name == "baseline":
                out["claims"].setdefault(p, {})[s] = claims
            node = out["verdicts"].setdefault(v.name, {}).setdefault(p, {})
            node[s] = {str(c["id"]): c["verdict"] for c in claims}
            cnode = out["checks"].setdefault(v.name, {}).setdefault(p, {})
            cnode[s] = {
                str(c["id"]): [
                    {"name": ch["name"], "passed": ch["passed"], "detail": ch["detail"]}
                    for ch in c["checks"]
                ]
                for c in claims
            }
    return out


# ------------------------------------------------------------------------------- report
def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    def esc(x):
        return str(x).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(esc(h) for h in header) + " |"]
    lines.append("|" + "|".join("---" for _ in header) + "|")
    lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _m(results, preset, scenario, mk, controller, sign):
    return results["runs"][preset][scenario][mk][controller][sign]


def _claim_title(cid: int) -> str:
    return f"{cid}. {CLAIM_TEXT[cid]}"


def render_summary(results: Mapping) -> str:
    """The verdict matrix: one row per claim, one column per preset and sign law."""
    presets = results["meta"]["presets"]
    cols = combos(presets)
    rows = []
    for cid in CLAIM_TEXT:
        rows.append(
            [_claim_title(cid)] + [results["verdicts"]["baseline"][p][s][str(cid)] for p, s in cols]
        )
    return _table(["claim", *(combo_label(p, s) for p, s in cols)], rows)


def render_claims_detail(results: Mapping, preset: str, sign: str) -> str:
    rows = []
    for c in results["claims"][preset][sign]:
        checks = "; ".join(
            ("yes: " if ch["passed"] else "NO: ")
            + ch["name"]
            + (f" [{ch['detail']}]" if ch["detail"] else "")
            for ch in c["checks"]
        )
        rows.append([str(c["id"]), c["article"], c["measured"], checks, f"**{c['verdict']}**"])
    return _table(["#", "the article says", "we measured", "checks", "verdict"], rows)


def render_table3(results: Mapping, preset: str, sign: str) -> str:
    t3 = results["table3"][preset][sign]
    rows = []
    for c in CONTROLLER_ORDER:
        r = t3[c]
        name = NAMES[c] + (SIGN_LABEL[sign] if c == "sm-adrc" else "")
        if r["diverged"]:
            name += " (diverged)"
        rows.append(
            [
                name,
                fmt(r["iae"]),
                fmt(r["iae_ratio"], 3),
                f"{r['iae_article_ratio']:.2f} ({r['iae_article']:.2f})",
                fmt(r["iae_6_7"]),
                fmt(r["iae_6_7_ratio"], 3),
                f"{r['iae_6_7_article_ratio']:.2f} ({r['iae_6_7_article']:.4f})",
            ]
        )
    header = [
        "controller",
        "IAE 0-15 s (rad s)",
        "ratio to SM-ADRC",
        "article ratio (Table 3 value)",
        "IAE 6-7 s (rad s)",
        "ratio to SM-ADRC",
        "article ratio (Table 3 value)",
    ]
    return _table(header, rows)


def render_actuation(results: Mapping) -> str:
    rows = []
    for p in results["meta"]["presets"]:
        for c, s in CONTROLLER_RUNS:
            m = _m(results, p, "tracking", "1", c, s)
            rows.append(
                [
                    p,
                    NAMES[c] + SIGN_LABEL[s],
                    val(m, "max_abs_voltage"),
                    fmt(m["rms_voltage"]),
                    fmt(m["time_saturated"], 3),
                    fmt(m["tv_u"]),
                    fmt(m.get("u_hf_rms_steady"), 3),
                    fmt(m.get("voltage_hf_rms_steady"), 3),
                    fmt(m.get("kappa_steady"), 3),
                ]
            )
    header = [
        "preset",
        "controller",
        "max abs V (V)",
        "RMS V (V)",
        "time at the limit (s)",
        "TV of u (rad)",
        "u above 20 Hz, last 2 s (rad RMS)",
        "V above 20 Hz, last 2 s (V RMS)",
        "kappa, mean of last 2 s",
    ]
    return _table(header, rows)


def render_runs(results: Mapping, preset: str) -> str:
    rows = []
    for scen, ratio in CASES:
        mk = mass_key(ratio)
        for c, s in CONTROLLER_RUNS:
            m = _m(results, preset, scen, mk, c, s)
            rows.append(
                [
                    scen,
                    mk,
                    NAMES[c] + SIGN_LABEL[s],
                    fmt(m["iae"]),
                    fmt(m["iae_6_7"]),
                    fmt(m["max_abs_error"]),
                    fmt(m["max_abs_voltage"]),
                    fmt(m["tv_u"]),
                    "-" if not m["diverged"] else fmt(m["t_diverged"], 4),
                ]
            )
    header = [
        "scenario",
        "m / m0",
        "controller",
        "IAE (rad s)",
        "IAE 6-7 s (rad s)",
        "max abs e (rad)",
        "max abs V (V)",
        "TV of u (rad)",
        "diverged at (s)",
    ]
    return _table(header, rows)


def render_sensitivity(results: Mapping) -> str:
    presets = results["meta"]["presets"]
    cols = combos(presets)
    verdicts = results["verdicts"]
    base = verdicts["baseline"]
    rows = []
    for vname, vinfo in results["variants"].items():
        cells, changes = [], []
        for p, s in cols:
            letters = []
            for cid in CLAIM_TEXT:
                v = verdicts[vname][p][s][str(cid)]
                b = base[p][s][str(cid)]
                code = VERDICT_CODES[v]
                if v != b:
                    letters.append(f"**{code}**")
                    changes.append(f"claim {cid} ({combo_label(p, s)}): {b} -> {v}")
                else:
                    letters.append(code)
            cells.append(" ".join(letters))
        if vname == "baseline":
            change_text = "(reference row)"
        else:
            change_text = "; ".join(changes) if changes else "none"
        rows.append([vinfo["label"], *cells, change_text])
    header = ["assumption", *(combo_label(p, s) for p, s in cols), "verdicts that change"]
    return _table(header, rows)


def _check_outcomes(results, vname, preset, sign, cid):
    return results["checks"][vname][preset][sign][str(cid)]


def render_contradictions(results: Mapping) -> str:
    """For every check that fails under the defaults: where, by how much, and which of the
    tested assumptions (if any) make it pass."""
    presets = results["meta"]["presets"]
    cols = combos(presets)
    lines = []
    for cid in CLAIM_TEXT:
        base_checks = {(p, s): _check_outcomes(results, "baseline", p, s, cid) for p, s in cols}
        n_checks = len(next(iter(base_checks.values())))
        failing = [i for i in range(n_checks) if any(not base_checks[c][i]["passed"] for c in cols)]
        if not failing:
            continue
        verdict_text = ", ".join(
            f"{results['verdicts']['baseline'][p][s][str(cid)]} ({combo_label(p, s)})"
            for p, s in cols
        )
        lines.append(f"**Claim {cid}** - {verdict_text}.")
        for i in failing:
            name = base_checks[cols[0]][i]["name"]
            where = [
                combo_label(p, s)
                + (
                    f": {base_checks[(p, s)][i]['detail']}"
                    if base_checks[(p, s)][i]["detail"]
                    else ""
                )
                for p, s in cols
                if not base_checks[(p, s)][i]["passed"]
            ]
            fixes = []
            for vname, vinfo in results["variants"].items():
                if vname == "baseline":
                    continue
                fixed = [
                    combo_label(p, s)
                    for p, s in cols
                    if not base_checks[(p, s)][i]["passed"]
                    and _check_outcomes(results, vname, p, s, cid)[i]["passed"]
                ]
                if fixed:
                    fixes.append(f"{vinfo['label']} ({', '.join(fixed)})")
            fix_text = (
                "passes under: " + "; ".join(fixes)
                if fixes
                else "no tested assumption makes it pass"
            )
            lines.append(f"- fails: *{name}* - {'; '.join(where)}. {fix_text}.")
        lines.append("")
    notes = _mechanism_notes(results)
    if notes:
        lines.append("What the runs say about the causes:")
        lines.append("")
        lines += [f"- {n}" for n in notes]
    return "\n".join(lines) if lines else "Every check passes under the defaults."


def _sens_run(results, vname, preset, scen, mk, controller, sign):
    try:
        return results["sensitivity_runs"][vname][preset][scen][mk][controller][sign]
    except KeyError:
        return None


def _mechanism_notes(results: Mapping) -> list[str]:
    """Plain statements about causes, each printed only when the runs support it."""
    notes = []
    presets = results["meta"]["presets"]
    p0 = presets[0]
    ex = _m(results, p0, "tracking", "1", "sm-adrc", "exact")
    sm = _m(results, p0, "tracking", "1", "sm-adrc", "smooth")
    if ex["max_abs_voltage"] > 10.0 * max(sm["max_abs_voltage"], 1e-9):
        text = (
            f"Voltage: with the exact sign the SM term kappa sgn(s)/b_hat switches u each time s "
            f"changes sign; the PD inner loop (a_m = 300 rad/s) turns these steps of n u into "
            f"voltage peaks of {fmt(ex['max_abs_voltage'])} V at nominal mass ({p0} preset; "
            f"tanh: {fmt(sm['max_abs_voltage'])} V, TV of u {fmt(ex['tv_u'])} vs "
            f"{fmt(sm['tv_u'])} rad)."
        )
        if "realistic" in presets:
            rex = _m(results, "realistic", "tracking", "1", "sm-adrc", "exact")
            text += (
                f" Under the 10 V limit the exact-sign run sits at the limit for "
                f"{fmt(rex['time_saturated'], 3)} s and its IAE is {fmt(rex['iae'])} rad s "
                f"(no limit: {fmt(ex['iae'])})."
            )
        notes.append(text)
    ideal = _sens_run(results, "ideal-inner", p0, "tracking", "1", "sm-adrc", "exact")
    if (
        ideal is not None
        and ex.get("kappa_steady") is not None
        and ideal.get("kappa_steady") is not None
        and ex["kappa_steady"] > 100.0 * max(ideal["kappa_steady"], 1e-300)
    ):
        notes.append(
            f"Inner loop: kappa does not settle to zero with the PD inner loop and the exact "
            f"sign (mean of the last 2 s {fmt(ex['kappa_steady'], 3)}, u above 20 Hz "
            f"{fmt(ex.get('u_hf_rms_steady'), 3)} rad RMS); with the ideal inner loop it falls "
            f"to {fmt(ideal['kappa_steady'], 3)} (u above 20 Hz "
            f"{fmt(ideal.get('u_hf_rms_steady'), 3)} rad). The residual switching comes from "
            f"what the ideal loop removes (PD motor loop, motor inertia, Coulomb friction)."
        )
    sine = {
        c: _m(results, p0, "sine", "1", c, "none" if c != "sm-adrc" else "exact")
        for c in CONTROLLER_ORDER
    }
    if not any(m["diverged"] for m in sine.values()):
        factors = {
            c: sine[c]["max_abs_error"] / ARTICLE_SINE_MAX_ERROR[c] for c in CONTROLLER_ORDER
        }
        notes.append(
            "Sine disturbance: our max |e| are "
            + ", ".join(f"{NAMES[c]} {factors[c]:.1f}x" for c in CONTROLLER_ORDER)
            + " the article's values (the model reads the article's '0.1 sin(pi t)' torque "
            "disturbance as d = 0.1 sin(pi t) rad at the tip and assumes its reference curve), "
            "so only the ordering and the factors between controllers are compared. "
            "PID+DOB comes closest to SM-ADRC "
            f"({sine['pid-dob']['max_abs_error'] / sine['sm-adrc']['max_abs_error']:.2f}x); the "
            "article's DOB filter is not given (assumed: wq = 40 rad/s)."
        )
    for sign in SIGN_LAWS:
        vm_ideal = _sens_run(results, "ideal-inner", p0, "varying-mass", "1", "sm-adrc", sign)
        vm_pd = _m(results, p0, "varying-mass", "1", "sm-adrc", sign)
        if vm_ideal is not None and vm_pd["diverged"] and not vm_ideal["diverged"]:
            notes.append(
                f"Inner loop (claim 4): with the ideal inner loop SM-ADRC{SIGN_LABEL[sign]} "
                f"survives the varying mass (IAE {fmt(vm_ideal['iae'])} rad s); with the PD "
                f"inner loop it diverges at t = {fmt(vm_pd['t_diverged'], 3)} s. The motor "
                f"loop, not the outer-loop law alone, decides this claim."
            )
    text = _sens_run(results, "surface-text", p0, "tracking", "1", "sm-adrc", "exact")
    pid = _m(results, p0, "tracking", "1", "pid", "none")
    if text is not None and ranking_score(text, "iae") > pid["iae"]:
        notes.append(
            f"Sliding surface: with the text's s = e1 + eta e2, SM-ADRC (sign) tracks worse than "
            f"PID at nominal mass (IAE {val(text, 'iae')} vs {fmt(pid['iae'])} rad s). The "
            f"article's eqs. 24 and 27 only hold for s = eta e1 + e2 (docs/model.md#controllers), "
            f"and only that form gives SM-ADRC the lead the article reports."
        )
    sm01 = [
        (v, p, s)
        for v in results["variants"]
        for p in presets
        for s in SIGN_LAWS
        if _sm_run(results, v, p, "tracking", "0.1", s) is not None
    ]
    if sm01 and all(_sm_run(results, v, p, "tracking", "0.1", s)["diverged"] for v, p, s in sm01):
        adrc = _m(results, p0, "tracking", "0.1", "adrc", "none")
        tested = [
            v for v in results["variants"] if v != "baseline" and "sm-adrc" in _affects(results, v)
        ]
        notes.append(
            "Stability at 0.1 m0: the link's control gain is b = c/(m L^2) = 10 b_hat there. "
            + (
                f"ADRC diverges (at t = {fmt(adrc['t_diverged'], 3)} s) as the article says, "
                if adrc["diverged"]
                else f"ADRC stays stable (IAE {fmt(adrc['iae'])} rad s), unlike the article; "
            )
            + "but SM-ADRC with the paper gains diverges too, under every preset and sign law "
            + (
                "and every tested assumption ("
                + "; ".join(results["variants"][v]["label"] for v in tested)
                + ")"
                if tested
                else "(no other assumption was tested)"
            )
            + (
                ": neither sampling nor the inner loop nor the voltage limit explains the "
                "difference"
                if {"ts0.1ms", "ideal-inner"} <= set(tested) and "realistic" in presets
                else ""
            )
            + ". The SM term, divided by the same b_hat, is amplified by the same factor 10 "
            "and does not restore the stability margin with these gains."
        )
    return notes


def _affects(results, vname):
    return results["variants"][vname]["affects"]


def _sm_run(results, vname, preset, scen, mk, sign):
    if vname == "baseline":
        return _m(results, preset, scen, mk, "sm-adrc", sign)
    return _sens_run(results, vname, preset, scen, mk, "sm-adrc", sign)


def render_report(results: Mapping) -> str:
    """The whole markdown report from the results dict (as written to results.json)."""
    meta = results["meta"]
    presets = meta["presets"]
    cr = results["criteria"]
    parts = [
        "# Reproducing Wang et al. (2021), SM-ADRC for a flexible arm: which claims hold",
        "",
        f"Generated by `{meta['command']}` (flexarm-jax {meta['version']}, JAX {meta['jax']}, "
        f"{meta['dtype']}, {meta['n_runs']} simulations of {meta['duration']:g} s in "
        f"{meta['wall_s']:.0f} s). Do not edit by hand: `make reproduce` regenerates this file, "
        f"`{meta['results_file']}` (every run's metrics) and the figures.",
        "",
        "Model: the paper preset of docs/model.md (the article's plant, inner PD loop and "
        "controllers with the paper gains; "
        "ideal sensors; exact stick/slip Coulomb friction; Ts = 1 ms, one plant step per "
        "period). Presets: **paper** = no voltage limit; **realistic** = |V| <= 10 V. SM-ADRC "
        f"is run with the exact sign law (**sign**) and with tanh(s/eps), eps = {meta['eps']:g} "
        "(**tanh**). The article's reference curve, gear ratio and DOB filter are not given; "
        "the choices of docs/model.md are used and their influence is measured below.",
        "",
        "## Verdicts",
        "",
        render_summary(results),
        "",
        "R = reproduced (every check passes), P = partly, N = not reproduced (no check passes). "
        "The checks behind each verdict are listed in *Claims in detail*.",
        "",
        "## Where the runs contradict the article, and why",
        "",
        render_contradictions(results),
        "",
        "## Table 3 analogue (tracking at nominal mass, impact at 6 s)",
        "",
        "The article's Table 3 has unstated units and a different reference curve, so only the "
        "ratios to SM-ADRC are comparable.",
        "",
    ]
    for p, s in combos(presets):
        parts += [f"**{combo_label(p, s)}**", "", render_table3(results, p, s), ""]
    parts += ["## Claims in detail", ""]
    for p, s in combos(presets):
        parts += [f"### {PRESET_TEXT[p]}, SM-ADRC with {'sign' if s == 'exact' else 'tanh'}", ""]
        parts += [render_claims_detail(results, p, s), ""]
    parts += [
        "## Sensitivity of the verdicts to the assumptions",
        "",
        "Each row reruns every scenario with one assumption changed (the controllers it does "
        "not affect keep their baseline runs). Cells list the verdicts of claims 1-5 (R / P / "
        "N); a bold letter differs from the defaults' row. With the ideal inner loop the "
        "motor (and so its voltage) is not simulated, so the 10 V limit has no effect there.",
        "",
        render_sensitivity(results),
        "",
        "## Actuation and chattering (not shown in the article)",
        "",
        "Tracking at nominal mass. 'Above 20 Hz' is the RMS of the part of the signal above "
        "20 Hz over the last 2 s (the reference is at rest from 10 s): smooth laws give ~1e-11.",
        "",
        render_actuation(results),
        "",
        "## Figures",
        "",
    ]
    for f in results["figures"]:
        parts += [f"![{f['caption']}](figures/{f['file']})", "", f"*{f['caption']}*", ""]
    parts += ["## Every run (the defaults)", ""]
    for p in presets:
        parts += [f"**{PRESET_TEXT[p]}**", "", render_runs(results, p), ""]
    parts += [
        "## How the article's words were turned into checks",
        "",
        f"- IAE ratios 'match' within +-{cr['ratio_tolerance']:.0%} of the article's; rankings "
        "must match exactly; a diverged run ranks last.",
        f"- 'At least double' the rejection: every other controller's max |e| >= "
        f"{cr['rejection_factor']:g}x SM-ADRC's.",
        "- 'Unstable' / 'stable': the run diverges (|e| > 10 rad or a non-finite state) or not "
        "within the horizon.",
        f"- 'Nearly unchanged': the tip angle stays within {cr['unchanged_deviation']:g} rad "
        "(10 % of the move) of the nominal-mass run at every sample.",
        f"- ADRC 'oscillates': it diverges, or the total variation of its error is >= "
        f"{cr['oscillation_factor']:g}x that of its nominal-mass run.",
        f"- kappa 'near zero at steady state': its mean over the last {STEADY_WINDOW:g} s is <= "
        f"{cr['kappa_fraction']:.0%} of its peak; a diverged run fails.",
        f"- 'Does not chatter': the RMS of u above {CHATTER_CUTOFF_HZ:g} Hz over the last "
        f"{STEADY_WINDOW:g} s is <= {cr['chatter_rms']:g} rad.",
        "- A claim is *reproduced* when all its checks pass, *not reproduced* when none does, "
        "*partly* otherwise.",
        "",
    ]
    return "\n".join(parts)

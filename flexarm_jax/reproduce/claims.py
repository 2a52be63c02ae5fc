"""The claim logic: `judge_claims`, a pure function from a metrics table to verdicts."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

from ..errors import ValidationError
from .article import (
    ARTICLE_IAE_RANKING,
    ARTICLE_SINE_RANKING,
    CONTROLLER_ORDER,
    NAMES,
    NOT_REPRODUCED,
    OTHERS,
    PARTLY,
    REPRODUCED,
    article_ratios,
    ranking,
)


# --------------------------------------------------------------------------- claim logic
class Criteria(NamedTuple):
    """How the article's words are turned into tests (all stated in the report).

    Attributes:
      ratio_tolerance: a measured IAE ratio "matches" the article's if within this relative
        distance (0.25 = +-25 %); the reference curve differs, so only ratios are compared.
      rejection_factor: "at least double" the disturbance rejection: every other controller's
        max |e| under the sine disturbance is >= this factor times SM-ADRC's.
      unchanged_deviation: rad; "nearly unchanged" tip trajectory: the largest distance between
        the tip angle at mass ratio m and at nominal mass stays below this (0.05 rad is 10 % of
        the 0.5 rad move).
      oscillation_factor: ADRC "oscillates" with the varying mass if it diverges or the total
        variation of its error is >= this factor times that of its nominal-mass tracking run.
      kappa_fraction: kappa is "near zero" at steady state if its mean over the steady window is
        <= this fraction of its peak over the run.
      chatter_rms: rad; u "chatters" at steady state if the RMS of its part above 20 Hz (5x the
        fastest link mode) over the last 2 s exceeds this (gearbox angle; 1 microradian is far
        below any encoder resolution, while smooth laws give ~1e-11 rad).
    """

    ratio_tolerance: float = 0.25
    rejection_factor: float = 2.0
    unchanged_deviation: float = 0.05
    oscillation_factor: float = 2.0
    kappa_fraction: float = 0.05
    chatter_rms: float = 1e-6


DEFAULT_CRITERIA = Criteria()

CLAIM_TEXT = {
    1: (
        "Nominal mass, tracking + impact: SM-ADRC has the lowest IAE over 0-15 s and 6-7 s; "
        "PID/SM-ADRC = 2.83, PID+DOB/SM-ADRC = 2.80, ADRC/SM-ADRC = 3.22 (0-15 s)."
    ),
    2: (
        "Sine disturbance, max |e|: PID 0.041, PID+DOB 0.021, ADRC 0.028, SM-ADRC 0.010 rad "
        '("at least double" the rejection).'
    ),
    3: "ADRC is unstable at 0.1 m0; SM-ADRC stays stable and nearly unchanged at 0.1 m0 and 4 m0.",
    4: "With the mass varying in [0.1, 18] m0, ADRC oscillates; SM-ADRC stays stable and best.",
    5: "kappa converges to near zero at steady state (Fig. 9), so the law does not chatter there.",
}


def _run(table, scenario, mass, controller):
    try:
        return table[scenario][mass][controller]
    except KeyError:
        raise ValidationError(
            f"metrics table lacks the run {scenario}/{mass}/{controller} needed by the claims"
        ) from None


def _diverged(m) -> bool:
    return bool(m.get("diverged", False))


def ranking_score(m, key) -> float:
    """A metric for ranking: +inf for a diverged run or a missing/non-finite value."""
    value = m.get(key)
    if _diverged(m) or value is None or not math.isfinite(float(value)):
        return math.inf
    return float(value)


def fmt(x, digits=4) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, bool):
        return str(x)
    x = float(x)
    if math.isinf(x):
        return "inf"
    if math.isnan(x):
        return "nan"
    if x != 0 and (abs(x) < 10 ** -(digits - 1) or abs(x) >= 10**5):
        return f"{x:.{max(digits - 2, 1)}e}"
    return f"{x:.{digits}g}"


def val(m, key, unit="") -> str:
    if _diverged(m):
        t = m.get("t_diverged")
        return f"diverged (t = {fmt(t, 3)} s)" if t is not None else "diverged"
    return fmt(m.get(key)) + (f" {unit}" if unit else "")


def _check(name, passed, detail=""):
    return {"name": name, "passed": bool(passed), "detail": detail}


def _verdict(checks) -> str:
    passed = [c["passed"] for c in checks]
    if all(passed):
        return REPRODUCED
    if not any(passed):
        return NOT_REPRODUCED
    return PARTLY


def _lowest(values: Mapping[str, float], who="sm-adrc") -> bool:
    mine = values[who]
    return math.isfinite(mine) and all(mine < v for c, v in values.items() if c != who)


def _claim1(table, cr: Criteria):
    runs = {c: _run(table, "tracking", "1", c) for c in CONTROLLER_ORDER}
    iae = {c: ranking_score(runs[c], "iae") for c in CONTROLLER_ORDER}
    iae67 = {c: ranking_score(runs[c], "iae_6_7") for c in CONTROLLER_ORDER}
    art = article_ratios("iae")
    ratios = {c: iae[c] / iae["sm-adrc"] if iae["sm-adrc"] > 0 else math.inf for c in OTHERS}
    ratio_ok = all(
        math.isfinite(ratios[c]) and abs(ratios[c] / art[c] - 1.0) <= cr.ratio_tolerance
        for c in OTHERS
    )
    order = ranking(iae) if all(math.isfinite(v) for v in iae.values()) else ()
    rank_text = " < ".join(NAMES[c] for c in order) if order else "n/a (a run diverged)"
    checks = [
        _check(
            "SM-ADRC has the lowest IAE over 0-15 s",
            _lowest(iae),
            "lowest: " + NAMES[min(CONTROLLER_ORDER, key=lambda c: iae[c])],
        ),
        _check(
            "SM-ADRC has the lowest IAE over 6-7 s",
            _lowest(iae67),
            "lowest: " + NAMES[min(CONTROLLER_ORDER, key=lambda c: iae67[c])],
        ),
        _check(
            "IAE ranking over 0-15 s as in the article ("
            + " < ".join(NAMES[c] for c in ARTICLE_IAE_RANKING)
            + ")",
            order == ARTICLE_IAE_RANKING,
            rank_text,
        ),
        _check(
            f"IAE ratios to SM-ADRC within +-{cr.ratio_tolerance:.0%} of the article's",
            ratio_ok,
            ", ".join(f"{NAMES[c]} {fmt(ratios[c], 3)} (article {art[c]:.2f})" for c in OTHERS),
        ),
    ]
    measured = (
        "IAE 0-15 s: "
        + ", ".join(f"{NAMES[c]} {val(runs[c], 'iae')}" for c in CONTROLLER_ORDER)
        + " rad s; ratios "
        + "/".join(fmt(ratios[c], 3) for c in OTHERS)
        + "; IAE 6-7 s: "
        + ", ".join(f"{NAMES[c]} {val(runs[c], 'iae_6_7')}" for c in CONTROLLER_ORDER)
    )
    return measured, checks


def _claim2(table, cr: Criteria):
    runs = {c: _run(table, "sine", "1", c) for c in CONTROLLER_ORDER}
    emax = {c: ranking_score(runs[c], "max_abs_error") for c in CONTROLLER_ORDER}
    sm = emax["sm-adrc"]
    factors = {c: emax[c] / sm if sm > 0 else math.inf for c in OTHERS}
    order = ranking(emax) if all(math.isfinite(v) for v in emax.values()) else ()
    checks = [
        _check(
            "SM-ADRC has the lowest max |e|",
            _lowest(emax),
            ", ".join(f"{NAMES[c]} {fmt(emax[c], 3)}" for c in CONTROLLER_ORDER),
        ),
        _check(
            f"every other controller's max |e| >= {cr.rejection_factor:g}x SM-ADRC's",
            math.isfinite(sm) and all(factors[c] >= cr.rejection_factor for c in OTHERS),
            ", ".join(f"{NAMES[c]} {fmt(factors[c], 3)}x" for c in OTHERS),
        ),
        _check(
            "max |e| ranking as in the article ("
            + " < ".join(NAMES[c] for c in ARTICLE_SINE_RANKING)
            + ")",
            order == ARTICLE_SINE_RANKING,
            " < ".join(NAMES[c] for c in order) if order else "n/a (a run diverged)",
        ),
    ]
    measured = (
        "max |e|: "
        + ", ".join(f"{NAMES[c]} {val(runs[c], 'max_abs_error')}" for c in CONTROLLER_ORDER)
        + " rad"
    )
    return measured, checks


def _stable(m) -> bool:
    return not _diverged(m)


def _unchanged(m, cr: Criteria) -> bool:
    dev = m.get("max_dev_from_nominal")
    return _stable(m) and dev is not None and float(dev) <= cr.unchanged_deviation


def _claim3(table, cr: Criteria):
    adrc01 = _run(table, "tracking", "0.1", "adrc")
    sm = {m: _run(table, "tracking", m, "sm-adrc") for m in ("0.1", "4")}
    lim = f"{cr.unchanged_deviation:g} rad"
    checks = [
        _check(
            "ADRC unstable at 0.1 m0",
            _diverged(adrc01),
            val(adrc01, "max_abs_error", "rad"),
        ),
        _check(
            "SM-ADRC stable at 0.1 m0",
            _stable(sm["0.1"]),
            val(sm["0.1"], "iae", "rad s IAE"),
        ),
        _check("SM-ADRC stable at 4 m0", _stable(sm["4"]), val(sm["4"], "iae", "rad s IAE")),
        _check(
            f"SM-ADRC nearly unchanged at 0.1 m0 (tip within {lim} of the nominal-mass run)",
            _unchanged(sm["0.1"], cr),
            val(sm["0.1"], "max_dev_from_nominal", "rad"),
        ),
        _check(
            f"SM-ADRC nearly unchanged at 4 m0 (tip within {lim} of the nominal-mass run)",
            _unchanged(sm["4"], cr),
            val(sm["4"], "max_dev_from_nominal", "rad"),
        ),
    ]
    measured = (
        f"ADRC at 0.1 m0: {val(adrc01, 'max_abs_error', 'rad max |e|')}; SM-ADRC at 0.1 m0: "
        f"{val(sm['0.1'], 'max_dev_from_nominal', 'rad from nominal')}, at 4 m0: "
        f"{val(sm['4'], 'max_dev_from_nominal', 'rad from nominal')}; IAE at 0.1/1/4 m0: "
        + ", ".join(
            NAMES[c]
            + " "
            + "/".join(val(_run(table, "tracking", m, c), "iae") for m in ("0.1", "1", "4"))
            for c in CONTROLLER_ORDER
        )
    )
    return measured, checks


def _claim4(table, cr: Criteria):
    runs = {c: _run(table, "varying-mass", "1", c) for c in CONTROLLER_ORDER}
    adrc, adrc_nom = runs["adrc"], _run(table, "tracking", "1", "adrc")
    tv, tv_nom = adrc.get("tv_error"), adrc_nom.get("tv_error")
    osc_ratio = (
        float(tv) / float(tv_nom) if tv is not None and tv_nom is not None and tv_nom > 0 else None
    )
    oscillates = _diverged(adrc) or (osc_ratio is not None and osc_ratio >= cr.oscillation_factor)
    iae = {c: ranking_score(runs[c], "iae") for c in CONTROLLER_ORDER}
    checks = [
        _check(
            f"ADRC oscillates (diverges, or TV of e >= {cr.oscillation_factor:g}x its nominal run)",
            oscillates,
            val(adrc, "max_abs_error", "rad max |e|")
            if _diverged(adrc)
            else f"TV ratio {fmt(osc_ratio, 3)}",
        ),
        _check(
            "SM-ADRC stable",
            _stable(runs["sm-adrc"]),
            val(runs["sm-adrc"], "iae", "rad s IAE"),
        ),
        _check(
            "SM-ADRC has the lowest IAE",
            _lowest(iae),
            "lowest: " + NAMES[min(CONTROLLER_ORDER, key=lambda c: iae[c])]
            if any(math.isfinite(v) for v in iae.values())
            else "every run diverged",
        ),
    ]
    measured = (
        "IAE: "
        + ", ".join(f"{NAMES[c]} {val(runs[c], 'iae')}" for c in CONTROLLER_ORDER)
        + " rad s"
    )
    return measured, checks


def _kappa_near_zero(m, cr: Criteria) -> bool:
    ks, kmax = m.get("kappa_steady"), m.get("kappa_max")
    if not _stable(m) or ks is None or kmax is None:
        return False
    return float(ks) <= cr.kappa_fraction * float(kmax)


def _chatters(m, cr: Criteria) -> bool:
    rms = m.get("u_hf_rms_steady")
    if not _stable(m) or rms is None:
        return True
    return float(rms) > cr.chatter_rms


def _kappa_text(m) -> str:
    if _diverged(m):
        return val(m, "kappa_steady")
    return f"{fmt(m.get('kappa_steady'), 3)} of peak {fmt(m.get('kappa_max'), 3)}"


def _claim5(table, cr: Criteria):
    nominal = _run(table, "tracking", "1", "sm-adrc")
    robust = {
        "0.1 m0": _run(table, "tracking", "0.1", "sm-adrc"),
        "4 m0": _run(table, "tracking", "4", "sm-adrc"),
        "varying mass": _run(table, "varying-mass", "1", "sm-adrc"),
    }
    frac = f"{cr.kappa_fraction:.0%}"
    chatter = _chatters(nominal, cr)
    checks = [
        _check(
            f"kappa near zero at steady state, nominal mass (mean of the last window <= {frac} "
            "of its peak)",
            _kappa_near_zero(nominal, cr),
            _kappa_text(nominal),
        ),
        _check(
            "kappa near zero at steady state in every robustness run (0.1 m0, 4 m0, varying mass)",
            all(_kappa_near_zero(m, cr) for m in robust.values()),
            "; ".join(f"{k}: {_kappa_text(m)}" for k, m in robust.items()),
        ),
        _check(
            "no chattering of u at steady state, nominal mass",
            not chatter,
            f"u above 20 Hz: {fmt(nominal.get('u_hf_rms_steady'), 3)} rad RMS (limit "
            f"{cr.chatter_rms:g}); V above 20 Hz: "
            f"{fmt(nominal.get('voltage_hf_rms_steady'), 3)} V RMS",
        ),
    ]
    measured = (
        f"steady-state kappa, nominal: {_kappa_text(nominal)}; "
        + "; ".join(f"{k}: {_kappa_text(m)}" for k, m in robust.items())
        + f"; at steady state u above 20 Hz {fmt(nominal.get('u_hf_rms_steady'), 3)} rad RMS, "
        f"V above 20 Hz {fmt(nominal.get('voltage_hf_rms_steady'), 3)} V RMS; max |V| over "
        f"the run {val(nominal, 'max_abs_voltage', 'V')}"
    )
    return measured, checks


_CLAIMS = {1: _claim1, 2: _claim2, 3: _claim3, 4: _claim4, 5: _claim5}


def judge_claims(table: Mapping, criteria: Criteria = DEFAULT_CRITERIA) -> list[dict]:
    """Verdicts on the article's five claims (`CLAIM_TEXT`) from one metrics table (pure).

    Args:
      table: ``table[scenario][mass_key][controller] -> metrics`` for one preset and one SM-ADRC
        sign law; scenario in "tracking" (mass keys "0.1", "1", "4"), "sine" and "varying-mass"
        (mass key "1"); controller in "pid", "pid-dob", "adrc", "sm-adrc". A metrics mapping
        has the `Metrics` fields (``diverged``, ``iae``, ``iae_6_7``, ``max_abs_error``, ...)
        plus the trace-derived ``max_dev_from_nominal``, ``tv_error``, ``kappa_max``,
        ``kappa_steady``, ``u_hf_rms_steady``, ``voltage_hf_rms_steady``; None means
        "not available" (e.g. steady-state values of a diverged run) and fails the check.
      criteria: the thresholds that turn the article's words into tests.

    Returns:
      One dict per claim: ``id``, ``article``, ``measured`` (text with the numbers), ``checks``
      (name, passed, detail) and ``verdict`` ("reproduced" if every check passes, "not
      reproduced" if none does, else "partly").
    """
    out = []
    for cid, fn in _CLAIMS.items():
        measured, checks = fn(table, criteria)
        out.append(
            {
                "id": cid,
                "article": CLAIM_TEXT[cid],
                "measured": measured,
                "checks": checks,
                "verdict": _verdict(checks),
            }
        )
    return out


def verdict_codes(claims: Sequence[Mapping]) -> dict[int, str]:
    """{claim id: verdict} of a `judge_claims` result."""
    return {c["id"]: c["verdict"] for c in claims}

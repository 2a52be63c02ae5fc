"""`flexarm reproduce`: rerun the article's simulations and judge each of its claims (SPEC 7-9).

Every SPEC 7 scenario (tracking at tip-mass ratios 0.1, 1 and 4, sine disturbance, varying mass)
is run for the four controllers with the paper gains, SM-ADRC with both sign laws (exact sign
and tanh(s / eps)), under the paper preset (no voltage limit) and the realistic preset
(|V| <= 10 V). The same set is rerun under each assumption SPEC marks as a choice (gear ratio,
sliding-surface form, DOB filter bandwidth, ideal vs PD inner loop, plant substeps; plus a
10x faster sample time) to show which verdicts depend on it.

Batching: all runs that share a `SimConfig` are one vmapped `jax.lax.scan`; the controller
choice, scenario signals, mass ratio, gains and plant parameters are batched leaves. The three
scenarios are written as one scenario pytree (an impact pulse plus a sine disturbance, and the
log-linear mass profile raised to a weight: 1 for varying mass, 0 for a constant one); with the
amplitude of the absent disturbance at 0, every signal equals `make_scenario`'s to rounding
(tested). The controllers are one `MultiController` whose traced index picks the one applied,
so each preset / inner-loop / sampling combination is a single compilation.

Outputs (``--out DIR``): ``DIR/results.json`` (every run's metrics, the tables, the verdicts),
``DIR/report.md`` (or ``DIR/reproduction.md`` when DIR is named ``docs``) and ``DIR/figures/``.

The verdict logic, `judge_claims`, is a pure function from a metrics table to verdicts.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from .errors import ValidationError

# ------------------------------------------------------------------------- article numbers
CONTROLLER_ORDER = ("pid", "pid-dob", "adrc", "sm-adrc")
OTHERS = ("pid", "pid-dob", "adrc")
NAMES = {"pid": "PID", "pid-dob": "PID+DOB", "adrc": "ADRC", "sm-adrc": "SM-ADRC"}

#: Table 3 of the article (unstated units; compare ratios, SPEC 8).
ARTICLE_TABLE3 = {
    "iae": {"pid": 338.7690, "pid-dob": 335.5991, "adrc": 385.8804, "sm-adrc": 119.9095},
    "iae_6_7": {"pid": 6.5293, "pid-dob": 3.4917, "adrc": 3.9336, "sm-adrc": 1.4116},
}
#: Section 4.1: maximum tracking error under the sine disturbance, rad.
ARTICLE_SINE_MAX_ERROR = {"pid": 0.041, "pid-dob": 0.021, "adrc": 0.028, "sm-adrc": 0.010}


def article_ratios(metric: str) -> dict[str, float]:
    """The article's ratio of each controller's Table 3 entry to SM-ADRC's."""
    row = ARTICLE_TABLE3[metric]
    return {c: row[c] / row["sm-adrc"] for c in CONTROLLER_ORDER}


def _ranking(values: Mapping[str, float]) -> tuple[str, ...]:
    return tuple(sorted(values, key=lambda c: values[c]))


ARTICLE_IAE_RANKING = _ranking(ARTICLE_TABLE3["iae"])
ARTICLE_SINE_RANKING = _ranking(ARTICLE_SINE_MAX_ERROR)

REPRODUCED, PARTLY, NOT_REPRODUCED = "reproduced", "partly", "not reproduced"
VERDICT_CODES = {REPRODUCED: "R", PARTLY: "P", NOT_REPRODUCED: "N"}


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


def _score(m, key) -> float:
    """A metric for ranking: +inf for a diverged run or a missing/non-finite value."""
    value = m.get(key)
    if _diverged(m) or value is None or not math.isfinite(float(value)):
        return math.inf
    return float(value)


def _fmt(x, digits=4) -> str:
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


def _val(m, key, unit="") -> str:
    if _diverged(m):
        t = m.get("t_diverged")
        return f"diverged (t = {_fmt(t, 3)} s)" if t is not None else "diverged"
    return _fmt(m.get(key)) + (f" {unit}" if unit else "")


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
    iae = {c: _score(runs[c], "iae") for c in CONTROLLER_ORDER}
    iae67 = {c: _score(runs[c], "iae_6_7") for c in CONTROLLER_ORDER}
    art = article_ratios("iae")
    ratios = {c: iae[c] / iae["sm-adrc"] if iae["sm-adrc"] > 0 else math.inf for c in OTHERS}
    ratio_ok = all(
        math.isfinite(ratios[c]) and abs(ratios[c] / art[c] - 1.0) <= cr.ratio_tolerance
        for c in OTHERS
    )
    ranking = _ranking(iae) if all(math.isfinite(v) for v in iae.values()) else ()
    rank_text = " < ".join(NAMES[c] for c in ranking) if ranking else "n/a (a run diverged)"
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
            ranking == ARTICLE_IAE_RANKING,
            rank_text,
        ),
        _check(
            f"IAE ratios to SM-ADRC within +-{cr.ratio_tolerance:.0%} of the article's",
            ratio_ok,
            ", ".join(f"{NAMES[c]} {_fmt(ratios[c], 3)} (article {art[c]:.2f})" for c in OTHERS),
        ),
    ]
    measured = (
        "IAE 0-15 s: "
        + ", ".join(f"{NAMES[c]} {_val(runs[c], 'iae')}" for c in CONTROLLER_ORDER)
        + " rad s; ratios "
        + "/".join(_fmt(ratios[c], 3) for c in OTHERS)
        + "; IAE 6-7 s: "
        + ", ".join(f"{NAMES[c]} {_val(runs[c], 'iae_6_7')}" for c in CONTROLLER_ORDER)
    )
    return measured, checks


def _claim2(table, cr: Criteria):
    runs = {c: _run(table, "sine", "1", c) for c in CONTROLLER_ORDER}
    emax = {c: _score(runs[c], "max_abs_error") for c in CONTROLLER_ORDER}
    sm = emax["sm-adrc"]
    factors = {c: emax[c] / sm if sm > 0 else math.inf for c in OTHERS}
    ranking = _ranking(emax) if all(math.isfinite(v) for v in emax.values()) else ()
    checks = [
        _check(
            "SM-ADRC has the lowest max |e|",
            _lowest(emax),
            ", ".join(f"{NAMES[c]} {_fmt(emax[c], 3)}" for c in CONTROLLER_ORDER),
        ),
        _check(
            f"every other controller's max |e| >= {cr.rejection_factor:g}x SM-ADRC's",
            math.isfinite(sm) and all(factors[c] >= cr.rejection_factor for c in OTHERS),
            ", ".join(f"{NAMES[c]} {_fmt(factors[c], 3)}x" for c in OTHERS),
        ),
        _check(
            "max |e| ranking as in the article ("
            + " < ".join(NAMES[c] for c in ARTICLE_SINE_RANKING)
            + ")",
            ranking == ARTICLE_SINE_RANKING,
            " < ".join(NAMES[c] for c in ranking) if ranking else "n/a (a run diverged)",
        ),
    ]
    measured = (
        "max |e|: "
        + ", ".join(f"{NAMES[c]} {_val(runs[c], 'max_abs_error')}" for c in CONTROLLER_ORDER)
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
        _check("ADRC unstable at 0.1 m0", _diverged(adrc01), _val(adrc01, "max_abs_error", "rad")),
        _check("SM-ADRC stable at 0.1 m0", _stable(sm["0.1"]), _val(sm["0.1"], "iae", "rad s IAE")),
        _check("SM-ADRC stable at 4 m0", _stable(sm["4"]), _val(sm["4"], "iae", "rad s IAE")),
        _check(
            f"SM-ADRC nearly unchanged at 0.1 m0 (tip within {lim} of the nominal-mass run)",
            _unchanged(sm["0.1"], cr),
            _val(sm["0.1"], "max_dev_from_nominal", "rad"),
        ),
        _check(
            f"SM-ADRC nearly unchanged at 4 m0 (tip within {lim} of the nominal-mass run)",
            _unchanged(sm["4"], cr),
            _val(sm["4"], "max_dev_from_nominal", "rad"),
        ),
    ]
    measured = (
        f"ADRC at 0.1 m0: {_val(adrc01, 'max_abs_error', 'rad max |e|')}; SM-ADRC at 0.1 m0: "
        f"{_val(sm['0.1'], 'max_dev_from_nominal', 'rad from nominal')}, at 4 m0: "
        f"{_val(sm['4'], 'max_dev_from_nominal', 'rad from nominal')}; IAE at 0.1/1/4 m0: "
        + ", ".join(
            NAMES[c]
            + " "
            + "/".join(_val(_run(table, "tracking", m, c), "iae") for m in ("0.1", "1", "4"))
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
    iae = {c: _score(runs[c], "iae") for c in CONTROLLER_ORDER}
    checks = [
        _check(
            f"ADRC oscillates (diverges, or TV of e >= {cr.oscillation_factor:g}x its nominal run)",
            oscillates,
            _val(adrc, "max_abs_error", "rad max |e|")
            if _diverged(adrc)
            else f"TV ratio {_fmt(osc_ratio, 3)}",
        ),
        _check(
            "SM-ADRC stable", _stable(runs["sm-adrc"]), _val(runs["sm-adrc"], "iae", "rad s IAE")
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
        + ", ".join(f"{NAMES[c]} {_val(runs[c], 'iae')}" for c in CONTROLLER_ORDER)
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
        return _val(m, "kappa_steady")
    return f"{_fmt(m.get('kappa_steady'), 3)} of peak {_fmt(m.get('kappa_max'), 3)}"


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
            f"u above 20 Hz: {_fmt(nominal.get('u_hf_rms_steady'), 3)} rad RMS (limit "
            f"{cr.chatter_rms:g}); V above 20 Hz: "
            f"{_fmt(nominal.get('voltage_hf_rms_steady'), 3)} V RMS",
        ),
    ]
    measured = (
        f"steady-state kappa, nominal: {_kappa_text(nominal)}; "
        + "; ".join(f"{k}: {_kappa_text(m)}" for k, m in robust.items())
        + f"; at steady state u above 20 Hz {_fmt(nominal.get('u_hf_rms_steady'), 3)} rad RMS, "
        f"V above 20 Hz {_fmt(nominal.get('voltage_hf_rms_steady'), 3)} V RMS; max |V| over "
        f"the run {_val(nominal, 'max_abs_voltage', 'V')}"
    )
    return measured, checks


_CLAIMS = {1: _claim1, 2: _claim2, 3: _claim3, 4: _claim4, 5: _claim5}


def judge_claims(table: Mapping, criteria: Criteria = DEFAULT_CRITERIA) -> list[dict]:
    """Verdicts on the five claims of SPEC 9 from one metrics table (a pure function).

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


# --------------------------------------------------------------------------- run layout
CASES = (
    ("tracking", 1.0),
    ("tracking", 0.1),
    ("tracking", 4.0),
    ("sine", 1.0),
    ("varying-mass", 1.0),
)
CONTROLLER_RUNS = (
    ("pid", "none"),
    ("pid-dob", "none"),
    ("adrc", "none"),
    ("sm-adrc", "exact"),
    ("sm-adrc", "smooth"),
)
SIGN_LAWS = ("exact", "smooth")
PRESET_NAMES = ("paper", "realistic")
PRESET_VMAX = {"paper": None, "realistic": 10.0}
STEADY_WINDOW = 2.0  # s: the last STEADY_WINDOW seconds of a run are its "steady state"


def mass_key(ratio: float) -> str:
    return f"{ratio:g}"


@dataclasses.dataclass(frozen=True)
class Variant:
    """One set of modelling assumptions (SPEC marks each as a choice); baseline = SPEC defaults.

    ``affects``: the controllers whose runs change under it (the others reuse the baseline).
    """

    name: str
    label: str
    gear_ratio: float = 50.0
    surface: str = "eta_e1_plus_e2"
    wq: float = 40.0
    inner_loop: str = "pd"
    substeps: int = 1
    ts: float = 1e-3
    affects: tuple[str, ...] = CONTROLLER_ORDER


VARIANTS = (
    Variant(
        "baseline", "SPEC defaults: n = 50, s = eta e1 + e2, wq = 40 rad/s, PD inner loop, S = 1"
    ),
    Variant("n20", "gear ratio n = 20", gear_ratio=20.0),
    Variant("n100", "gear ratio n = 100", gear_ratio=100.0),
    Variant(
        "surface-text",
        "surface s = e1 + eta e2 (the article's text)",
        surface="e1_plus_eta_e2",
        affects=("sm-adrc",),
    ),
    Variant("wq20", "DOB filter wq = 20 rad/s", wq=20.0, affects=("pid-dob",)),
    Variant("wq80", "DOB filter wq = 80 rad/s", wq=80.0, affects=("pid-dob",)),
    Variant("ideal-inner", "ideal inner loop (gearbox angle = u)", inner_loop="ideal"),
    Variant("substeps10", "S = 10 plant substeps per period", substeps=10),
    Variant("ts0.1ms", "Ts = 0.1 ms (near continuous time; beyond SPEC's list)", ts=1e-4),
)
VARIANT_NAMES = tuple(v.name for v in VARIANTS)


class Job(NamedTuple):
    preset: str
    variant: Variant
    controller: str
    sign: str
    scenario: str
    mass_ratio: float


def make_jobs(presets: Sequence[str], variants: Sequence[Variant]) -> list[Job]:
    """Every run: preset x variant x (controller, sign law) affected x SPEC 7 case."""
    jobs = []
    for preset in presets:
        for variant in variants:
            for controller, sign in CONTROLLER_RUNS:
                if controller not in variant.affects:
                    continue
                for scenario, ratio in CASES:
                    jobs.append(Job(preset, variant, controller, sign, scenario, ratio))
    return jobs


# Every (controller, sign law, surface) the runs need; one `MultiController` holds them all.
MEMBERS = (
    ("pid", "none", None),
    ("pid-dob", "none", None),
    ("adrc", "none", None),
    ("sm-adrc", "exact", "eta_e1_plus_e2"),
    ("sm-adrc", "smooth", "eta_e1_plus_e2"),
    ("sm-adrc", "exact", "e1_plus_eta_e2"),
    ("sm-adrc", "smooth", "e1_plus_eta_e2"),
)


def member_of(job: Job) -> tuple:
    """The `MEMBERS` entry (controller, sign law, surface) a job runs."""
    surface = job.variant.surface if job.controller == "sm-adrc" else None
    return (job.controller, job.sign, surface)


def _group_key(job: Job):
    """The static part of a run (one compiled function): preset and the SimConfig fields."""
    v = job.variant
    return (job.preset, v.inner_loop, v.substeps, v.ts)


class MultiGains(NamedTuple):
    """Gains of a `MultiController`: which member drives the plant, and every member's gains."""

    index: Any
    members: tuple


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MultiController:
    """Several controllers in one pytree; the traced ``gains.index`` picks the one applied.

    Every member steps each period (its cost is a few scalar operations), the selected member's
    u and kappa are returned unchanged, and the states of the members not selected are reset to
    zero every period, so they stay finite and never touch the plant. Runs of different
    controllers thus share one compiled, vmapped simulation (the index is a batched leaf).
    """

    members: tuple

    name = "multi"

    def init(self, gains: MultiGains):
        return tuple(c.init(g) for c, g in zip(self.members, gains.members, strict=True))

    def step(self, gains: MultiGains, state, y, reference, ts):
        import jax.numpy as jnp

        us, kappas, states = [], [], []
        for i, (c, g, s) in enumerate(zip(self.members, gains.members, state, strict=True)):
            u, new, info = c.step(g, s, y, reference, ts)
            on = gains.index == i
            us.append(u)
            kappas.append(info["kappa"])
            states.append(jax.tree.map(lambda a, on=on: jnp.where(on, a, jnp.zeros_like(a)), new))
        index = jnp.asarray(gains.index, jnp.int32)
        u = jax.lax.select_n(index, *us)
        kappa = jax.lax.select_n(index, *kappas)
        return u, tuple(states), {"kappa": kappa}


def make_multi_controller(members: Sequence[tuple], eps: float) -> MultiController:
    """A `MultiController` of ``members`` (entries of `MEMBERS`; SM-ADRC with tanh width eps)."""
    from .controllers import make_controller

    built = []
    for controller, sign, surface in members:
        options = {"sign": sign, "eps": eps, "surface": surface} if sign != "none" else {}
        built.append(make_controller(controller, **options))
    return MultiController(tuple(built))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _WeightedMassProfile:
    """exp(weight * log-profile(t)): the varying-mass profile (weight 1) or exactly 1 (weight 0)."""

    profile: Any
    weight: Any

    def __call__(self, t):
        import jax.numpy as jnp

        return jnp.exp(self.weight * jnp.interp(t, self.profile.times, self.profile.log_ratios))


class ScenarioParams(NamedTuple):
    """The batched numbers of one SPEC 7 scenario: pulse and sine amplitudes (rad), mass weight."""

    pulse: Any
    sine: Any
    mass_weight: Any


def scenario_params(name: str) -> ScenarioParams:
    """`ScenarioParams` of "tracking", "sine" or "varying-mass" (SPEC 7 amplitudes)."""
    from .scenarios import PulseDisturbance, SineDisturbance

    if name not in ("tracking", "sine", "varying-mass"):
        raise ValidationError(f"scenario must be tracking, sine or varying-mass; got {name!r}")
    pulse = PulseDisturbance().amplitude if name != "sine" else 0.0
    sine = SineDisturbance().amplitude if name == "sine" else 0.0
    return ScenarioParams(pulse, sine, 1.0 if name == "varying-mass" else 0.0)


def unified_scenario(params: ScenarioParams, duration: float):
    """A `Scenario` in the common pytree shape; the same samples as `make_scenario`."""
    from .scenarios import (
        VARYING_MASS_RATIOS,
        VARYING_MASS_TIMES,
        LogLinearMassProfile,
        PulseDisturbance,
        QuinticReference,
        Scenario,
        SineDisturbance,
        SumSignal,
    )

    profile = LogLinearMassProfile.from_knots(VARYING_MASS_TIMES, VARYING_MASS_RATIOS)
    disturbance = SumSignal(
        PulseDisturbance(amplitude=params.pulse), SineDisturbance(amplitude=params.sine)
    )
    return Scenario(
        reference=QuinticReference(),
        disturbance=disturbance,
        mass_profile=_WeightedMassProfile(profile, params.mass_weight),
        duration=duration,
        name="reproduce",
    )


def _simulate_params(controller, gains, params, mass_ratio, plant, config, duration):
    from .simulate import _simulate

    scenario = unified_scenario(params, duration)
    return _simulate(controller, gains, scenario, mass_ratio, plant, config, True)


_batch_simulate = jax.jit(
    jax.vmap(_simulate_params, in_axes=(None, 0, 0, 0, 0, None, None)), static_argnums=(5, 6)
)

MAX_SAMPLES_PER_CALL = 4_000_000  # batch x samples per vmapped call (bounds the trace memory)


def _stack(items):
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


def run_group(jobs: Sequence[Job], duration: float, eps: float) -> list[tuple[dict, dict]]:
    """Run jobs sharing one static model as vmapped batches; (metrics, trace) per job.

    One `MultiController` holds the controllers the jobs use, so the whole group is one
    compiled function. Metrics are `metrics_to_dict` of the run (the trace-derived values are
    added by `run_all`); the trace is a dict of NumPy arrays.
    """
    from .params import PlantParams, SimConfig
    from .simulate import metrics_to_dict

    preset, inner_loop, substeps, ts = _group_key(jobs[0])
    if any(_group_key(j) != _group_key(jobs[0]) for j in jobs):
        raise ValueError("run_group: every job must share preset, inner loop, substeps and ts")
    config = SimConfig(ts=ts, substeps=substeps, vmax=PRESET_VMAX[preset], inner_loop=inner_loop)
    members = [m for m in MEMBERS if any(member_of(j) == m for j in jobs)]
    controller = make_multi_controller(members, eps)
    n_steps = round(duration / ts)
    size = max(1, min(len(jobs), MAX_SAMPLES_PER_CALL // max(n_steps, 1)))
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(np.float64))
    out = []
    for start in range(0, len(jobs), size):
        chunk = list(jobs[start : start + size])
        n_real = len(chunk)
        chunk += [chunk[-1]] * (size - n_real)  # pad: one compiled shape per group
        gains, plants = [], []
        for job in chunk:
            member_gains = tuple(
                c.make_gains({"wq": job.variant.wq} if c.name == "pid-dob" else {})
                for c in controller.members
            )
            member_gains = jax.tree.map(lambda x: np.asarray(x, dtype), member_gains)
            gains.append(MultiGains(np.int32(members.index(member_of(job))), member_gains))
            plants.append(PlantParams(gear_ratio=job.variant.gear_ratio))
        params = _stack([scenario_params(job.scenario) for job in chunk])
        params = jax.tree.map(lambda x: x.astype(dtype), params)
        masses = np.array([job.mass_ratio for job in chunk], dtype)
        plants = jax.tree.map(lambda x: x.astype(dtype), _stack(plants))
        res = _batch_simulate(
            controller, _stack(gains), params, masses, plants, config, float(duration)
        )
        res = jax.device_get(res)
        for i in range(n_real):
            metrics = metrics_to_dict(res.metrics, i)
            trace = {k: np.asarray(getattr(res.trace, k)[i]) for k in res.trace._fields}
            out.append((metrics, trace))
    return out


CHATTER_CUTOFF_HZ = 20.0  # Hz: 5x the fastest link mode (3.8 Hz at 0.1 m0)


def high_frequency_rms(x: np.ndarray, ts: float, cutoff_hz: float = CHATTER_CUTOFF_HZ) -> float:
    """RMS of the part of x above ``cutoff_hz`` (linear trend removed, Hann window), x's unit."""
    x = np.asarray(x, float)
    n = x.size
    if n < 4:
        return 0.0
    k = np.arange(n)
    x = x - np.polyval(np.polyfit(k, x, 1), k)
    w = np.hanning(n)
    spectrum = np.fft.rfft(x * w)
    f = np.fft.rfftfreq(n, ts)
    weight = np.full(f.size, 2.0)  # one-sided spectrum: interior bins count twice ...
    weight[0] = 1.0
    if n % 2 == 0:
        weight[-1] = 1.0  # ... DC and the Nyquist bin once (Parseval)
    high = f > cutoff_hz
    power = np.sum(weight[high] * np.abs(spectrum[high]) ** 2) / (n * np.sum(w**2))
    return float(np.sqrt(power))


def derived_metrics(trace: Mapping[str, np.ndarray], nominal: Mapping | None = None) -> dict:
    """Values the claims need that `Metrics` does not carry, from one run's trace.

    ``tv_error`` (rad): total variation of e over the valid samples (an oscillation measure).
    ``kappa_max``: peak SM gain; ``kappa_steady``: its mean over the last STEADY_WINDOW s.
    ``u_hf_rms_steady`` (rad) and ``voltage_hf_rms_steady`` (V): RMS of u and of the motor
    voltage above CHATTER_CUTOFF_HZ over that window (chattering; ~1e-12 for a smooth law).
    ``u_tv_steady`` (rad): total variation of u over the window.
    ``max_dev_from_nominal`` (rad): max |tip(m) - tip(nominal m)| when a nominal trace is
    given. Steady-state values and deviations are None for a diverged run.
    """
    valid = np.asarray(trace["valid"], bool)
    stable = bool(valid.all())
    e = np.asarray(trace["error"])[valid]
    out = {"tv_error": float(np.sum(np.abs(np.diff(e)))) if e.size > 1 else 0.0}
    kappa = np.asarray(trace["kappa"])[valid]
    out["kappa_max"] = float(np.max(kappa)) if kappa.size else 0.0
    t = np.asarray(trace["t"])
    steady = t > t[-1] - STEADY_WINDOW - 1e-9 if t.size else np.zeros(0, bool)
    if stable and steady.sum() >= 4:
        ts = float(t[1] - t[0])
        u = np.asarray(trace["u"])[steady]
        out["kappa_steady"] = float(np.mean(np.asarray(trace["kappa"])[steady]))
        out["u_tv_steady"] = float(np.sum(np.abs(np.diff(u))))
        out["u_hf_rms_steady"] = high_frequency_rms(u, ts)
        out["voltage_hf_rms_steady"] = high_frequency_rms(np.asarray(trace["voltage"])[steady], ts)
    else:
        out.update(
            kappa_steady=None, u_tv_steady=None, u_hf_rms_steady=None, voltage_hf_rms_steady=None
        )
    if nominal is not None:
        nom_valid = np.asarray(nominal["valid"], bool)
        if stable and nom_valid.all():
            dev = np.abs(np.asarray(trace["theta_t"]) - np.asarray(nominal["theta_t"]))
            out["max_dev_from_nominal"] = float(np.max(dev)) if dev.size else 0.0
        else:
            out["max_dev_from_nominal"] = None
    return out


TRACE_KEEP = ("t", "ref", "theta_t", "u", "voltage", "kappa", "error", "mass_ratio", "valid")


def run_all(
    presets: Sequence[str],
    variants: Sequence[Variant],
    duration: float,
    eps: float,
    log=None,
) -> tuple[dict, dict]:
    """Every job, one vmapped batch per static model; returns (runs, baseline traces).

    ``runs[variant][preset][scenario][mass_key][controller][sign] -> metrics``;
    ``traces[(preset, scenario, mass_key, controller, sign)] -> trace`` (baseline only).
    """
    jobs = make_jobs(presets, variants)
    groups: dict = {}
    for job in jobs:
        groups.setdefault(_group_key(job), []).append(job)
    runs: dict = {}
    traces: dict = {}
    for gi, (key, group) in enumerate(groups.items(), 1):
        t0 = time.perf_counter()
        results = run_group(group, duration, eps)
        nominal = {}
        for job, (_, trace) in zip(group, results, strict=True):
            if job.scenario == "tracking" and job.mass_ratio == 1.0:
                nominal[(job.preset, job.variant.name, job.controller, job.sign)] = trace
        for job, (metrics, trace) in zip(group, results, strict=True):
            nom = None
            if job.scenario == "tracking":
                nom = nominal.get((job.preset, job.variant.name, job.controller, job.sign))
            metrics.update(derived_metrics(trace, nom))
            metrics["mass_ratio"] = job.mass_ratio
            node = runs.setdefault(job.variant.name, {}).setdefault(job.preset, {})
            node = node.setdefault(job.scenario, {}).setdefault(mass_key(job.mass_ratio), {})
            node.setdefault(job.controller, {})[job.sign] = metrics
            if job.variant.name == "baseline":
                tkey = (
                    job.preset,
                    job.scenario,
                    mass_key(job.mass_ratio),
                    job.controller,
                    job.sign,
                )
                traces[tkey] = {k: trace[k] for k in TRACE_KEEP}
        if log:
            preset, inner, sub, ts = key
            log(
                f"[{gi}/{len(groups)}] preset={preset} inner loop={inner} S={sub} Ts={ts:g} s: "
                f"{len(group)} runs in {time.perf_counter() - t0:.1f} s"
            )
    return runs, traces


def claims_table(runs: Mapping, variant: str, preset: str, sign: str) -> dict:
    """The `judge_claims` input for one variant/preset/sign law (unaffected controllers reuse
    the baseline runs)."""
    table: dict = {}
    for scenario, ratio in CASES:
        mk = mass_key(ratio)
        row = table.setdefault(scenario, {}).setdefault(mk, {})
        for controller in CONTROLLER_ORDER:
            s = sign if controller == "sm-adrc" else "none"
            node = runs.get(variant, {}).get(preset, {}).get(scenario, {}).get(mk, {})
            if controller not in node:
                node = runs["baseline"][preset][scenario][mk]
            row[controller] = node[controller][s]
    return table


def table3(runs: Mapping, preset: str, sign: str) -> dict:
    """IAE over 0-15 s and 6-7 s per controller with the ratio to SM-ADRC and the article's."""
    out = {}
    base = runs["baseline"][preset]["tracking"]["1"]
    ms = {c: base[c][sign if c == "sm-adrc" else "none"] for c in CONTROLLER_ORDER}
    for metric in ("iae", "iae_6_7"):
        art = article_ratios(metric)
        sm = ms["sm-adrc"][metric]
        for c in CONTROLLER_ORDER:
            row = out.setdefault(c, {})
            row[metric] = ms[c][metric]
            row[f"{metric}_ratio"] = ms[c][metric] / sm if sm > 0 else None
            row[f"{metric}_article"] = ARTICLE_TABLE3[metric][c]
            row[f"{metric}_article_ratio"] = art[c]
            row["diverged"] = ms[c]["diverged"]
    return out


# ------------------------------------------------------------------------------ figures
SIGN_LABEL = {"none": "", "exact": " (sign)", "smooth": " (tanh)"}
SIGN_STYLE = {"none": "-", "exact": "-", "smooth": "--"}
PRESET_TEXT = {
    "paper": "paper preset (no voltage limit)",
    "realistic": "realistic preset (|V| <= 10 V)",
}


def _curves(traces, preset, scenario, mk, runs=CONTROLLER_RUNS):
    from .plotting import Curve

    return [
        Curve(c, NAMES[c] + SIGN_LABEL[s], traces[(preset, scenario, mk, c, s)], SIGN_STYLE[s])
        for c, s in runs
        if (preset, scenario, mk, c, s) in traces
    ]


def make_figures(traces: Mapping, preset: str, figdir: str, duration: float) -> list[dict]:
    """The article's Figs. 3-9 and the actuation figure for one preset; [{file, caption}]."""
    from . import plotting
    from .plotting import Curve

    os.makedirs(figdir, exist_ok=True)
    impact = 6.0 if duration > 6.0 else None
    where = PRESET_TEXT[preset]
    figs = []

    def add(fname, caption):
        figs.append({"file": fname, "caption": caption, "preset": preset})

    name = f"fig3_tracking_{preset}.png"
    plotting.plot_tracking(
        _curves(traces, preset, "tracking", "1"),
        os.path.join(figdir, name),
        f"Fig. 3 analogue: tracking at nominal mass, impact at 6 s - {where}",
        impact,
    )
    add(
        name,
        f"Fig. 3 analogue: tip trajectories and tracking errors at nominal tip mass, "
        f"1 deg impact pulse at 6 s; {where}.",
    )
    name = f"fig4_sine_{preset}.png"
    plotting.plot_tracking(
        _curves(traces, preset, "sine", "1"),
        os.path.join(figdir, name),
        f"Fig. 4 analogue: sine disturbance d = 0.1 sin(pi t) rad - {where}",
    )
    add(name, f"Fig. 4 analogue: tracking under the sine disturbance; {where}.")
    name = f"fig5_6_mass_ratios_{preset}.png"
    columns = [
        (f"tip mass {m} m0", _curves(traces, preset, "tracking", m)) for m in ("0.1", "1", "4")
    ]
    plotting.plot_mass_ratios(
        columns,
        os.path.join(figdir, name),
        f"Figs. 5-6 analogue: tip mass 0.1, 1 and 4 m0 - {where}",
        impact,
    )
    add(
        name,
        f"Figs. 5-6 analogue: trajectories (top) and errors (bottom) at 0.1, 1 and 4 m0; {where}.",
    )
    name = f"fig7_8_varying_mass_{preset}.png"
    plotting.plot_varying_mass(
        _curves(traces, preset, "varying-mass", "1"),
        os.path.join(figdir, name),
        f"Figs. 7-8 analogue: tip mass varying in [0.1, 18] m0 - {where}",
        impact,
    )
    add(
        name,
        f"Figs. 7-8 analogue: mass profile, trajectories and errors with the varying tip "
        f"mass; {where}.",
    )
    name = f"fig9_kappa_{preset}.png"
    panels = []
    for sign in SIGN_LAWS:
        curves = []
        for (scen, mk), style in zip(
            (("tracking", "0.1"), ("tracking", "1"), ("tracking", "4"), ("varying-mass", "1")),
            ("-", "--", ":", "-."),
            strict=True,
        ):
            key = (preset, scen, mk, "sm-adrc", sign)
            if key in traces:
                label = f"{mk} m0" if scen == "tracking" else "varying mass"
                curves.append(Curve("sm-adrc", label, traces[key], style))
        panels.append((f"SM-ADRC{SIGN_LABEL[sign]}", curves))
    plotting.plot_kappa(
        panels, os.path.join(figdir, name), f"Fig. 9 analogue: SM gain kappa - {where}"
    )
    add(
        name,
        f"Fig. 9 analogue: the SM gain kappa over time for the robustness runs, both sign "
        f"laws (log scale); {where}.",
    )
    name = f"actuation_{preset}.png"
    width = min(0.05, 0.01 * duration)
    z0 = 0.16 * duration
    chatter = traces.get((preset, "tracking", "1", "sm-adrc", "exact"))
    if chatter is not None and np.asarray(chatter["valid"]).any():
        good = np.asarray(chatter["valid"], bool)
        peak = np.argmax(np.where(good, np.abs(chatter["voltage"]), -1.0))
        z0 = max(0.0, float(chatter["t"][peak]) - width / 2)  # centred on the largest |V|
    plotting.plot_actuation(
        _curves(traces, preset, "tracking", "1"),
        os.path.join(figdir, name),
        f"Not in the article: command u and motor voltage V at nominal mass - {where}",
        zoom=(z0, z0 + width),
        vmax=PRESET_VMAX[preset],
    )
    add(
        name,
        f"Not in the article: outer-loop command u and motor voltage V per controller at "
        f"nominal mass, with a zoom on the steady state where chattering shows; {where}.",
    )
    return figs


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
    return _table(["claim (SPEC 9)", *(combo_label(p, s) for p, s in cols)], rows)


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
                _fmt(r["iae"]),
                _fmt(r["iae_ratio"], 3),
                f"{r['iae_article_ratio']:.2f} ({r['iae_article']:.2f})",
                _fmt(r["iae_6_7"]),
                _fmt(r["iae_6_7_ratio"], 3),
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
                    _val(m, "max_abs_voltage"),
                    _fmt(m["rms_voltage"]),
                    _fmt(m["time_saturated"], 3),
                    _fmt(m["tv_u"]),
                    _fmt(m.get("u_hf_rms_steady"), 3),
                    _fmt(m.get("voltage_hf_rms_steady"), 3),
                    _fmt(m.get("kappa_steady"), 3),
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
                    _fmt(m["iae"]),
                    _fmt(m["iae_6_7"]),
                    _fmt(m["max_abs_error"]),
                    _fmt(m["max_abs_voltage"]),
                    _fmt(m["tv_u"]),
                    "-" if not m["diverged"] else _fmt(m["t_diverged"], 4),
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
    """For every check that fails under the SPEC defaults: where, by how much, and which of the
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
    return "\n".join(lines) if lines else "Every check passes under the SPEC defaults."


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
            f"voltage peaks of {_fmt(ex['max_abs_voltage'])} V at nominal mass ({p0} preset; "
            f"tanh: {_fmt(sm['max_abs_voltage'])} V, TV of u {_fmt(ex['tv_u'])} vs "
            f"{_fmt(sm['tv_u'])} rad)."
        )
        if "realistic" in presets:
            rex = _m(results, "realistic", "tracking", "1", "sm-adrc", "exact")
            text += (
                f" Under the 10 V limit the exact-sign run sits at the limit for "
                f"{_fmt(rex['time_saturated'], 3)} s and its IAE is {_fmt(rex['iae'])} rad s "
                f"(no limit: {_fmt(ex['iae'])})."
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
            f"sign (mean of the last 2 s {_fmt(ex['kappa_steady'], 3)}, u above 20 Hz "
            f"{_fmt(ex.get('u_hf_rms_steady'), 3)} rad RMS); with the ideal inner loop it falls "
            f"to {_fmt(ideal['kappa_steady'], 3)} (u above 20 Hz "
            f"{_fmt(ideal.get('u_hf_rms_steady'), 3)} rad). The residual switching comes from "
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
            + " the article's values (SPEC reads the article's '0.1 sin(pi t)' torque "
            "disturbance as d = 0.1 sin(pi t) rad at the tip and assumes its reference curve), "
            "so only the ordering and the factors between controllers are compared. "
            "PID+DOB comes closest to SM-ADRC "
            f"({sine['pid-dob']['max_abs_error'] / sine['sm-adrc']['max_abs_error']:.2f}x); the "
            "article's DOB filter is not given (SPEC assumes wq = 40 rad/s)."
        )
    for sign in SIGN_LAWS:
        vm_ideal = _sens_run(results, "ideal-inner", p0, "varying-mass", "1", "sm-adrc", sign)
        vm_pd = _m(results, p0, "varying-mass", "1", "sm-adrc", sign)
        if vm_ideal is not None and vm_pd["diverged"] and not vm_ideal["diverged"]:
            notes.append(
                f"Inner loop (claim 4): with the ideal inner loop SM-ADRC{SIGN_LABEL[sign]} "
                f"survives the varying mass (IAE {_fmt(vm_ideal['iae'])} rad s); with the PD "
                f"inner loop it diverges at t = {_fmt(vm_pd['t_diverged'], 3)} s. The motor "
                f"loop, not the outer-loop law alone, decides this claim."
            )
    text = _sens_run(results, "surface-text", p0, "tracking", "1", "sm-adrc", "exact")
    pid = _m(results, p0, "tracking", "1", "pid", "none")
    if text is not None and _score(text, "iae") > pid["iae"]:
        notes.append(
            f"Sliding surface: with the text's s = e1 + eta e2, SM-ADRC (sign) tracks worse than "
            f"PID at nominal mass (IAE {_val(text, 'iae')} vs {_fmt(pid['iae'])} rad s). The "
            f"article's eqs. 24 and 27 only hold for s = eta e1 + e2 (SPEC 6), and only that "
            f"form gives SM-ADRC the lead the article reports."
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
                f"ADRC diverges (at t = {_fmt(adrc['t_diverged'], 3)} s) as the article says, "
                if adrc["diverged"]
                else f"ADRC stays stable (IAE {_fmt(adrc['iae'])} rad s), unlike the article; "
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
        "Model: SPEC (the article's plant, inner PD loop and controllers with the paper gains; "
        "ideal sensors; exact stick/slip Coulomb friction; Ts = 1 ms, one plant step per "
        "period). Presets: **paper** = no voltage limit; **realistic** = |V| <= 10 V. SM-ADRC "
        f"is run with the exact sign law (**sign**) and with tanh(s/eps), eps = {meta['eps']:g} "
        "(**tanh**). The article's reference curve, gear ratio and DOB filter are not given; "
        "SPEC's choices are used and their influence is measured below.",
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
        "ratios to SM-ADRC are comparable (SPEC 8).",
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
        "Each row reruns every scenario with one SPEC choice changed (the controllers it does "
        "not affect keep their baseline runs). Cells list the verdicts of claims 1-5 (R / P / "
        "N); a bold letter differs from the SPEC-default row. With the ideal inner loop the "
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
    parts += ["## Every run (SPEC defaults)", ""]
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


# ----------------------------------------------------------------------------------- CLI
def _version() -> str:
    try:
        from . import __version__

        return __version__
    except ImportError:  # pragma: no cover
        return "unknown"


def report_file_name(out_dir: str, report_name: str | None = None) -> str:
    """The report's file name: ``report_name``, else reproduction.md in a folder named docs
    (``make reproduce`` writes docs/reproduction.md), else report.md."""
    if report_name:
        if os.path.basename(report_name) != report_name or not report_name.endswith(".md"):
            raise ValidationError(
                f"--report-name must be a file name ending in .md; got {report_name!r}"
            )
        return report_name
    docs = os.path.basename(os.path.normpath(out_dir)) == "docs"
    return "reproduction.md" if docs else "report.md"


def reproduce(
    out_dir: str,
    presets: Sequence[str] = PRESET_NAMES,
    variants: Sequence[Variant] = VARIANTS,
    duration: float = 15.0,
    eps: float = 0.01,
    report_name: str | None = None,
    criteria: Criteria = DEFAULT_CRITERIA,
    command: str = "flexarm reproduce",
    log=None,
) -> dict:
    """Run everything, write results.json, the report and the figures; return a summary."""
    from .cli import write_json_atomic

    t0 = time.perf_counter()
    if variants[0].name != "baseline":
        raise ValidationError("variants must start with the baseline")
    report_name = report_file_name(out_dir, report_name)
    os.makedirs(out_dir, exist_ok=True)
    figdir = os.path.join(out_dir, "figures")
    runs, traces = run_all(presets, variants, duration, eps, log=log)
    analysis = analyse(runs, presets, variants, criteria)
    if log:
        log(f"simulations done in {time.perf_counter() - t0:.1f} s; drawing figures")
    figures = []
    for p in presets:
        figures += make_figures(traces, p, figdir, duration)
    results = {
        "meta": {
            "command": command,
            "version": _version(),
            "jax": jax.__version__,
            "dtype": str(np.dtype(jax.dtypes.canonicalize_dtype(np.float64))),
            "presets": list(presets),
            "sign_laws": list(SIGN_LAWS),
            "duration": duration,
            "eps": eps,
            "cases": [{"scenario": s, "mass_ratio": r} for s, r in CASES],
            "n_runs": len(make_jobs(presets, variants)),
            "results_file": "results.json",
            "keys": "runs[preset][scenario][mass_ratio][controller][sign_law]; sign_law 'none' "
            "for controllers without one",
        },
        "criteria": criteria._asdict(),
        "runs": runs["baseline"],
        "table3": analysis["table3"],
        "claims": analysis["claims"],
        "verdicts": analysis["verdicts"],
        "checks": analysis["checks"],
        "variants": {
            v.name: {
                "label": v.label,
                "affects": list(v.affects),
                "gear_ratio": v.gear_ratio,
                "surface": v.surface,
                "wq": v.wq,
                "inner_loop": v.inner_loop,
                "substeps": v.substeps,
                "ts": v.ts,
            }
            for v in variants
        },
        "sensitivity_runs": {k: r for k, r in runs.items() if k != "baseline"},
        "figures": figures,
    }
    results["meta"]["wall_s"] = time.perf_counter() - t0
    report = render_report(results)
    results_path = os.path.join(out_dir, "results.json")
    report_path = os.path.join(out_dir, report_name)
    write_json_atomic(results_path, results)
    tmp = f"{report_path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(report)
    os.replace(tmp, report_path)
    return {
        "out": out_dir,
        "report": report_path,
        "results": results_path,
        "figures": [os.path.join(figdir, f["file"]) for f in figures],
        "runs": results["meta"]["n_runs"],
        "wall_s": round(time.perf_counter() - t0, 2),
        "verdicts": analysis["verdicts"]["baseline"],
    }


def parse_variants(text: str) -> tuple[Variant, ...]:
    """'all' | 'none' | comma list of variant names -> variants (baseline always first)."""
    text = text.strip()
    if text == "all":
        return VARIANTS
    if text in ("none", "baseline", ""):
        return VARIANTS[:1]
    names = [x.strip() for x in text.split(",") if x.strip()]
    unknown = [n for n in names if n not in VARIANT_NAMES]
    if unknown:
        raise ValidationError(
            f"--variants: unknown variant {unknown[0]!r}; allowed: all, none or a comma list of "
            + ", ".join(VARIANT_NAMES[1:])
        )
    return VARIANTS[:1] + tuple(v for v in VARIANTS[1:] if v.name in names)


MIN_DURATION = 0.1


def cmd_reproduce(args):
    if args.duration < MIN_DURATION:
        raise ValidationError(f"--duration must be >= {MIN_DURATION:g} s; got {args.duration!r}")
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    presets = PRESET_NAMES if args.preset == "both" else (args.preset,)
    variants = parse_variants(args.variants)
    command = (
        "flexarm reproduce " + " ".join(sys.argv[2:])
        if sys.argv[1:2] == ["reproduce"]
        else "flexarm reproduce"
    )

    def log(msg):
        print(f"[reproduce] {msg}", file=sys.stderr, flush=True)

    summary = reproduce(
        args.out,
        presets=presets,
        variants=variants,
        duration=args.duration,
        eps=args.eps,
        report_name=args.report_name,
        command=command.strip(),
        log=log,
    )
    log(
        f"wrote {summary['report']}, {summary['results']} and {len(summary['figures'])} figures "
        f"in {summary['wall_s']:.1f} s"
    )
    print(json.dumps(summary))


def register(sub):
    from .cli import positive_float

    p = sub.add_parser(
        "reproduce",
        help="rerun the article's simulations; write figures, Table 3 and a verdict per claim",
    )
    p.add_argument("--out", default="results/reproduce", help="output folder")
    p.add_argument("--preset", choices=("paper", "realistic", "both"), default="both")
    p.add_argument(
        "--duration", type=positive_float("--duration"), default=15.0, help="horizon, s (SPEC: 15)"
    )
    p.add_argument(
        "--variants",
        default="all",
        help="sensitivity variants: all, none, or a comma list of " + ", ".join(VARIANT_NAMES[1:]),
    )
    p.add_argument(
        "--eps", type=positive_float("--eps"), default=0.01, help="tanh width of the smooth sign"
    )
    p.add_argument(
        "--report-name",
        default=None,
        help="report file name (default: reproduction.md when --out is a folder named docs, "
        "else report.md)",
    )
    p.add_argument("--float32", action="store_true", help="simulate in float32 (default float64)")
    p.set_defaults(func=cmd_reproduce)

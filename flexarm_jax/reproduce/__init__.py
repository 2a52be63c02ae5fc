"""`flexarm reproduce`: rerun the article's simulations and judge each of its claims
(docs/reproduction.md).

Every scenario of docs/model.md#scenarios (tracking at tip-mass ratios 0.1, 1 and 4, sine
disturbance, varying mass) is run for the four controllers with the paper gains, SM-ADRC with
both sign laws (exact sign and tanh(s / eps)), under the paper preset (no voltage limit) and
the realistic preset (|V| <= 10 V). The same set is rerun under each assumed choice of
docs/model.md (gear ratio, sliding-surface form, DOB filter bandwidth, ideal vs PD inner loop,
plant substeps; plus a 10x faster sample time) to show which verdicts depend on it.

Batching: all runs that share a `SimConfig` are one vmapped `jax.lax.scan`; the controller
choice, scenario signals, mass ratio, gains and plant parameters are batched leaves. The three
scenarios come from `scenarios.stack_scenarios`, the one batched scenario shape the tuner and
`flexarm stress` use too (an impact pulse plus a sine disturbance, the absent one at amplitude 0,
and a log-linear mass profile, all ratios 1 for a constant mass): every signal equals
`make_scenario`'s (tested in tests/test_scenarios.py). What every run of a batch shares is
compiled in as constants (`scenarios.split_stacked`); only the pulse and sine amplitudes and the
mass profile's log-ratios are per-run leaves. The controllers are one `MultiController` whose
traced index picks the one applied, so each preset / inner-loop / sampling combination is a
single compilation.

Outputs (``--out DIR``): ``DIR/results.json`` (every run's metrics, the tables, the verdicts),
``DIR/report.md`` (or ``DIR/reproduction.md`` when DIR is named ``docs``) and ``DIR/figures/``.

The verdict logic, `judge_claims`, is a pure function from a metrics table to verdicts.
"""

from __future__ import annotations

from .article import (
    ARTICLE_IAE_RANKING,
    ARTICLE_SINE_MAX_ERROR,
    ARTICLE_SINE_RANKING,
    ARTICLE_TABLE3,
    CONTROLLER_ORDER,
    NAMES,
    NOT_REPRODUCED,
    OTHERS,
    PARTLY,
    REPRODUCED,
    VERDICT_CODES,
    article_ratios,
)
from .claims import CLAIM_TEXT, DEFAULT_CRITERIA, Criteria, judge_claims, verdict_codes
from .cli import MIN_DURATION, cmd_reproduce, parse_variants, register, report_file_name, reproduce
from .figures import PRESET_TEXT, SIGN_LABEL, SIGN_STYLE, make_figures
from .report import (
    analyse,
    combo_label,
    combos,
    render_actuation,
    render_claims_detail,
    render_contradictions,
    render_report,
    render_runs,
    render_sensitivity,
    render_summary,
    render_table3,
)
from .runs import (
    CASES,
    CHATTER_CUTOFF_HZ,
    CONTROLLER_RUNS,
    MAX_SAMPLES_PER_CALL,
    MEMBERS,
    PRESET_NAMES,
    PRESET_VMAX,
    SIGN_LAWS,
    STEADY_WINDOW,
    TRACE_KEEP,
    VARIANT_NAMES,
    VARIANTS,
    Job,
    MultiController,
    MultiGains,
    Variant,
    claims_table,
    derived_metrics,
    high_frequency_rms,
    make_jobs,
    make_multi_controller,
    mass_key,
    member_of,
    run_all,
    run_group,
    table3,
)

__all__ = [
    "ARTICLE_IAE_RANKING",
    "ARTICLE_SINE_MAX_ERROR",
    "ARTICLE_SINE_RANKING",
    "ARTICLE_TABLE3",
    "CASES",
    "CHATTER_CUTOFF_HZ",
    "CLAIM_TEXT",
    "CONTROLLER_ORDER",
    "CONTROLLER_RUNS",
    "DEFAULT_CRITERIA",
    "MAX_SAMPLES_PER_CALL",
    "MEMBERS",
    "MIN_DURATION",
    "NAMES",
    "NOT_REPRODUCED",
    "OTHERS",
    "PARTLY",
    "PRESET_NAMES",
    "PRESET_TEXT",
    "PRESET_VMAX",
    "REPRODUCED",
    "SIGN_LABEL",
    "SIGN_LAWS",
    "SIGN_STYLE",
    "STEADY_WINDOW",
    "TRACE_KEEP",
    "VARIANTS",
    "VARIANT_NAMES",
    "VERDICT_CODES",
    "Criteria",
    "Job",
    "MultiController",
    "MultiGains",
    "Variant",
    "analyse",
    "article_ratios",
    "claims_table",
    "cmd_reproduce",
    "combo_label",
    "combos",
    "derived_metrics",
    "high_frequency_rms",
    "judge_claims",
    "make_figures",
    "make_jobs",
    "make_multi_controller",
    "mass_key",
    "member_of",
    "parse_variants",
    "register",
    "render_actuation",
    "render_claims_detail",
    "render_contradictions",
    "render_report",
    "render_runs",
    "render_sensitivity",
    "render_summary",
    "render_table3",
    "report_file_name",
    "reproduce",
    "run_all",
    "run_group",
    "table3",
    "verdict_codes",
]

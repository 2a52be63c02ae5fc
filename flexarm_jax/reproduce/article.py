"""The article's published numbers (Table 3, the sine-disturbance errors) and verdict names."""

from __future__ import annotations

from collections.abc import Mapping

# ------------------------------------------------------------------------- article numbers
CONTROLLER_ORDER = ("pid", "pid-dob", "adrc", "sm-adrc")
OTHERS = ("pid", "pid-dob", "adrc")
NAMES = {"pid": "PID", "pid-dob": "PID+DOB", "adrc": "ADRC", "sm-adrc": "SM-ADRC"}

#: Table 3 of the article (unstated units; compare ratios: docs/model.md#metrics).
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


def ranking(values: Mapping[str, float]) -> tuple[str, ...]:
    return tuple(sorted(values, key=lambda c: values[c]))


ARTICLE_IAE_RANKING = ranking(ARTICLE_TABLE3["iae"])
ARTICLE_SINE_RANKING = ranking(ARTICLE_SINE_MAX_ERROR)

REPRODUCED, PARTLY, NOT_REPRODUCED = "reproduced", "partly", "not reproduced"
VERDICT_CODES = {REPRODUCED: "R", PARTLY: "P", NOT_REPRODUCED: "N"}

"""Shared plotting conventions: one colour and label per controller, headless backend."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

CONTROLLER_COLORS = {
    "pid": "#1f77b4",
    "pid-dob": "#2ca02c",
    "adrc": "#ff7f0e",
    "sm-adrc": "#d62728",
}
CONTROLLER_LABELS = {"pid": "PID", "pid-dob": "PID+DOB", "adrc": "ADRC", "sm-adrc": "SM-ADRC"}

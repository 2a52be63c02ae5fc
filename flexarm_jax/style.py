"""How plots and reports show a controller: its label and colour, by registry name.

`register_style` adds a controller of your own; an unregistered one is shown by its name, in
grey.
"""

from __future__ import annotations

CONTROLLER_LABELS: dict[str, str] = {
    "pid": "PID",
    "pid-dob": "PID+DOB",
    "adrc": "ADRC",
    "sm-adrc": "SM-ADRC",
}
CONTROLLER_COLORS: dict[str, str] = {
    "pid": "#1f77b4",
    "pid-dob": "#2ca02c",
    "adrc": "#ff7f0e",
    "sm-adrc": "#d62728",
}
DEFAULT_COLOR = "#7f7f7f"


def register_style(name: str, label: str, color: str = DEFAULT_COLOR) -> None:
    """Show controller ``name`` as ``label`` in ``color`` (a matplotlib colour)."""
    CONTROLLER_LABELS[name] = label
    CONTROLLER_COLORS[name] = color


def controller_label(name: str) -> str:
    return CONTROLLER_LABELS.get(name, name)


def controller_color(name: str) -> str:
    return CONTROLLER_COLORS.get(name, DEFAULT_COLOR)

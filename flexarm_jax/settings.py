"""Validated settings: frozen dataclasses whose fields carry their type and range.

A field made by `setting` records its kind (float, int, bool, str, or a list of those) and its
range or choices; `section` builds the dataclass from a TOML table, and `check_value` checks
one value. Bad input raises `ConfigError` naming the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math


class ConfigError(ValueError):
    """A bad setting: the message names the key and the allowed range."""


def setting(kind="float", lo=None, hi=None, *, lo_open=False, choices=None):
    """A setting's type and range (its default is in default.toml)."""
    return dataclasses.field(
        metadata={"kind": kind, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices}
    )


def check_value(where: str, key: str, value, meta: dict):
    """``value`` checked against a setting's ``meta`` (kind, range, choices), normalised
    (lists become tuples, ints of float settings floats); ConfigError otherwise."""
    kind, choices = meta["kind"], meta["choices"]
    choices = choices() if callable(choices) else choices
    lo, hi, lo_open = meta["lo"], meta["hi"], meta["lo_open"]
    integer = kind in ("int", "ints")
    show = (lambda x: f"{x:d}") if integer else (lambda x: f"{x:g}")
    rng = "" if lo is None else f" in {'(' if lo_open else '['}{show(lo)}, {show(hi)}]"

    def number(v):
        ok = isinstance(v, int) if integer else isinstance(v, int | float)
        ok = ok and not isinstance(v, bool) and math.isfinite(v)
        if ok and lo is not None:
            ok = lo <= v <= hi and not (lo_open and v == lo)
        if not ok:
            what = "an integer" if integer else "a finite number"
            raise ConfigError(f"{where} {key} must be {what}{rng}; got {v!r}")
        return int(v) if integer else float(v)

    if kind in ("float", "int"):
        return number(value)
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} {key} must be true or false; got {value!r}")
        return value
    if kind == "str":
        if value not in choices:
            raise ConfigError(f"{where} {key} must be one of {', '.join(choices)}; got {value!r}")
        return value
    if not isinstance(value, list | tuple):
        what = f"from {', '.join(choices)}" if kind == "strs" else f"of numbers{rng}"
        raise ConfigError(f"{where} {key} must be a list {what}; got {value!r}")
    if kind in ("floats", "ints"):
        return tuple(number(v) for v in value)
    for v in value:
        if v not in choices:
            raise ConfigError(f"{where} {key}: each must be one of {', '.join(choices)}; got {v!r}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where} {key} must not repeat an entry; got {list(value)!r}")
    return tuple(value)


def section(cls, data: dict, where: str):
    """``cls`` from the table ``data`` (``where``: its name in messages), every key checked."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table; got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; allowed: {', '.join(fields)}")
    return cls(**{k: check_value(where, k, v, fields[k].metadata) for k, v in data.items()})

"""The accumulated metrics equal their definitions (docs/model.md#metrics) applied to the
recorded trace.

The engine accumulates the metrics inside the scan (no stored trajectory); here they are
recomputed from the trace of the same run with plain NumPy, including a run that diverges
(metrics up to the last good sample) and one that saturates the voltage limit.
"""

from __future__ import annotations

import numpy as np
import pytest

import flexarm_jax as fj

TS = 1e-3
VMAX = 10.0


def recipe(trace, config: fj.SimConfig) -> dict:
    """The metrics from the trace: sums over the valid samples t_1..t_N."""
    t = np.asarray(trace.t)
    valid = np.asarray(trace.valid, bool)
    e = np.where(valid, np.asarray(trace.error), 0.0)
    v = np.where(valid, np.asarray(trace.voltage), 0.0)
    u = np.asarray(trace.u)
    ae = np.abs(e)
    window = (t > 6.0 + 1e-9) & (t <= 7.0 + 1e-9)
    b = config.error_bound
    du = np.abs(np.diff(u))
    good = np.flatnonzero(valid)
    return {
        "iae": TS * ae.sum(),
        "iae_6_7": TS * ae[window].sum(),
        "max_abs_error": ae.max(),
        "max_abs_voltage": np.abs(v).max(),
        "rms_voltage": np.sqrt(np.sum(v**2) / max(valid.sum(), 1)),
        "tv_u": du[valid[1:]].sum(),
        "kappa_final": float(np.asarray(trace.kappa)[good[-1]]) if good.size else 0.0,
        "diverged": not valid.all(),
        "t_diverged": float(t[~valid][0]) if not valid.all() else -1.0,
        "iae_bounded": TS * np.sum(np.where(valid, b * np.tanh(ae / b), b)),
        "time_saturated": TS * np.sum(valid & (np.abs(v) >= VMAX * (1 - 1e-12))),
    }


@pytest.mark.parametrize(
    "name, mass_ratio, diverges, saturates",
    [("pid", 1.0, False, False), ("sm-adrc", 4.0, False, True), ("adrc", 0.1, True, True)],
)
def test_accumulated_metrics_follow_the_recipe_on_the_trace(name, mass_ratio, diverges, saturates):
    config = fj.SimConfig(vmax=VMAX)
    res = fj.simulate(
        fj.make_controller(name), None, "tracking", mass_ratio, config=config, trace=True
    )
    expected = recipe(res.trace, config)
    assert bool(res.metrics.diverged) == expected["diverged"] == diverges
    assert (expected["time_saturated"] > 0.1) == saturates  # the limit really acts (or not)
    for key, value in expected.items():
        got = np.asarray(getattr(res.metrics, key))
        np.testing.assert_allclose(got, value, rtol=1e-10, atol=1e-12, err_msg=key)

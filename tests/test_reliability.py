"""API errors a user can act on, and finite metrics for every input.

The property test draws random gain sets (log-uniform in boxes 10x wider than the tuning
boxes on each side), tip-mass ratios in [0.05, 30] and runs every controller with and without
the voltage limit, in one batched call per (controller, limit), over a short move.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax.errors import ValidationError
from flexarm_jax.scenarios import ConstantSignal, PulseDisturbance, QuinticReference
from flexarm_jax.simulate import run_closed_loop

TS = fj.PAPER_CONFIG.ts
# a fast move (0.5 rad in 0.1 s, out and back), a disturbance pulse and 0.4 s of horizon
QUICK = fj.Scenario(
    reference=QuinticReference(amplitude=0.5, t_out=0.02, t_back=0.2, move_time=0.1),
    disturbance=PulseDisturbance(t_on=0.3, t_off=0.32),
    mass_profile=ConstantSignal(1.0),
    duration=0.4,
)
# a PID+DOB gain set whose DOB bandwidth lies beyond the Euler range 1/Ts, at mass ratio 28.9
ISSUE_DOB = {"kp": 0.894, "ki": 0.0236, "kd": 0.00151, "wq": 1007.0}  # wq in rad/s


# ------------------------------------------------------------------------- shapes and errors
def test_batched_gains_without_the_flag_name_the_leaf():
    gains = fj.ADRCGains(wc=np.array([3.0, 5.0]))
    with pytest.raises(ValidationError, match=r"gain wc has shape \(2,\).*gains_batched=True"):
        fj.simulate_batch("adrc", gains, QUICK, [1.0, 2.0])
    with pytest.raises(ValidationError, match=r"gain wc has shape \(2,\)"):
        fj.simulate("adrc", gains, QUICK, 1.0)
    with pytest.raises(ValidationError, match="mass_ratio must be a scalar"):
        fj.simulate("adrc", None, QUICK, [1.0, 2.0])


def test_gains_batched_broadcasts_scalar_leaves_and_a_single_mass():
    """SMADRCGains with lam2 / kappa0 left at their scalar defaults, and one shared mass."""
    gains = fj.SMADRCGains(wc=np.array([3.0, 5.0, 8.0]), wo=np.array([30.0, 40.0, 60.0]))
    batch = fj.simulate_batch("sm-adrc", gains, QUICK, [2.0], gains_batched=True).metrics
    assert batch.iae.shape == (3,)
    for i in range(3):
        one = fj.simulate("sm-adrc", {"wc": gains.wc[i], "wo": gains.wo[i]}, QUICK, 2.0).metrics
        assert float(batch.iae[i]) == pytest.approx(float(one.iae), rel=1e-12)
    with pytest.raises(ValidationError, match=r"gain wo has shape \(2,\).*scalar \(shared\)"):
        fj.simulate_batch(
            "sm-adrc", gains._replace(wo=np.ones(2)), QUICK, [1.0], gains_batched=True
        )
    with pytest.raises(ValidationError, match="mass_ratios has 2 values but the batched gains 3"):
        fj.simulate_batch("sm-adrc", gains, QUICK, [1.0, 2.0], gains_batched=True)


def test_dob_bandwidth_beyond_the_euler_range_is_rejected_with_the_range():
    msg = r"gain wq = 1007 rad/s .* allowed 0 < wq < 1/Ts = 1000 rad/s"
    with pytest.raises(ValidationError, match=msg):
        fj.simulate("pid-dob", ISSUE_DOB, QUICK, 28.9, config=fj.REALISTIC_CONFIG)
    with pytest.raises(ValidationError, match="gain wq = 1007"):
        fj.simulate_batch(
            "pid-dob",
            fj.PIDDOBGains(wq=np.array([40.0, 1007.0])),
            QUICK,
            [1.0, 1.0],
            gains_batched=True,
        )
    # a faster sample time allows it
    ok = fj.simulate("pid-dob", ISSUE_DOB, QUICK, 28.9, config=fj.SimConfig(ts=5e-4, vmax=10.0))
    assert np.isfinite(float(ok.metrics.tv_u))


def test_the_issue_dob_case_has_finite_metrics_when_gains_are_traced():
    """Traced gains (the tuner's path) cannot be checked. In float32 (the default precision) this
    run's command grows until its total variation tv_u would overflow to inf while the state
    stays finite (the 10 V limit holds the plant back); the overflowing command counts as the
    divergence, so every metric stays finite."""
    ctrl = fj.PIDDOB()
    run = jax.jit(run_closed_loop, static_argnums=(5, 6))
    with jax.enable_x64(False):
        gains = jax.tree.map(lambda g: jnp.asarray(g, jnp.float32), ctrl.make_gains(ISSUE_DOB))
        scen = fj.make_scenario("tracking")
        m = run(ctrl, gains, scen, 28.9, fj.PAPER_PLANT, fj.REALISTIC_CONFIG, False).metrics
        assert m.tv_u.dtype == jnp.float32
    for name, value in m._asdict().items():
        assert np.isfinite(float(value)), name
    assert bool(m.diverged) and 7.0 < float(m.t_diverged) < 8.0
    assert float(m.max_abs_error) < 1.0  # flagged by the command, not by the tracking error


# ------------------------------------------------------------------- finite metrics, property
def _wide_box(controller):
    """Log-uniform sampling box 10x wider on each side than the tuning box, inside the range
    the controller accepts at TS."""
    box = {}
    for name in controller.gain_names:
        a, b = controller.default_bounds[name]
        box[name] = (a / 10.0, b * 10.0)
    if "wq" in box:
        box["wq"] = (box["wq"][0], min(box["wq"][1], 0.999 / TS))
    return box


def _finite_metrics_over_random_inputs(n, seed):
    rng = np.random.default_rng(seed)
    bad, diverged = [], []
    for name in fj.CONTROLLERS:
        ctrl = fj.make_controller(name)
        box = _wide_box(ctrl)
        for vmax in (None, 10.0):
            gains = ctrl.gains_type(
                **{g: np.exp(rng.uniform(math.log(a), math.log(b), n)) for g, (a, b) in box.items()}
            )
            masses = np.exp(rng.uniform(math.log(0.05), math.log(30.0), n))
            cfg = fj.SimConfig(vmax=vmax)
            m = fj.simulate_batch(ctrl, gains, QUICK, masses, gains_batched=True, config=cfg)
            for metric, value in m.metrics._asdict().items():
                value = np.asarray(value, float)
                for i in np.flatnonzero(~np.isfinite(value))[:3]:
                    row = {g: float(getattr(gains, g)[i]) for g in ctrl.gain_names}
                    bad.append((name, vmax, metric, float(masses[i]), row))
            diverged.append(np.asarray(m.metrics.diverged))
    assert not bad, bad[:5]
    diverged = np.concatenate(diverged)
    assert diverged.any() and not diverged.all()  # the draws cover both kinds of run


def test_every_metric_finite_over_random_gains_masses_and_controllers():
    _finite_metrics_over_random_inputs(256, seed=0)


def test_every_metric_finite_over_ten_thousand_random_inputs():
    _finite_metrics_over_random_inputs(10_000, seed=1)

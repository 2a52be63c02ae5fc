"""Gradients of IAE with respect to every gain: reverse mode vs central finite differences."""

import jax
import numpy as np
import pytest
from jax.test_util import check_grads

import flexarm_jax as fj

SMOOTH = fj.SimConfig(friction="smooth")
TRACKING = fj.make_scenario("tracking")

CASES = [
    (fj.PID(), ("kp", "ki", "kd")),
    (fj.PIDDOB(), ("kp", "ki", "kd", "wq")),
    (fj.ADRC(), ("wc", "wo", "bhat")),
    (fj.SMADRC(sign="smooth", eps=0.01), ("wc", "wo", "bhat", "eta", "lam")),
    (fj.SMADRC(sign="smooth", eps=0.01, gain_law="eq31"), ("lam2",)),
    (fj.SMADRC(sign="smooth", eps=0.01, gain_law="constant"), ("kappa0",)),
]


def _iae(controller):
    def f(gains):
        return fj.simulate(controller, gains, TRACKING, 1.0, config=SMOOTH).metrics.iae

    return jax.jit(f)


@pytest.mark.parametrize("controller,names", CASES, ids=lambda c: getattr(c, "name", None))
def test_gradient_matches_central_differences(controller, names):
    """Full 15 s horizon, float64, smooth sign and friction: relative error < 1e-4."""
    f = _iae(controller)
    gains = controller.default_gains()
    grad = jax.grad(f)(gains)
    for name in names:
        g0 = getattr(gains, name)
        h = 1e-6 * abs(g0)  # |e| has kinks at zero crossings: keep the step small
        up = float(f(gains._replace(**{name: g0 + h})))
        down = float(f(gains._replace(**{name: g0 - h})))
        fd = (up - down) / (2 * h)
        ad = float(getattr(grad, name))
        assert abs(ad) > 0, name
        assert abs(ad - fd) <= 1e-4 * abs(fd), (name, ad, fd)


def test_check_grads_short_horizon():
    """jax.test_util.check_grads (forward and reverse mode) on a 2 s run of SM-ADRC."""
    controller = fj.SMADRC(sign="smooth", eps=0.05)
    scenario = fj.make_scenario("tracking", duration=2.0)

    def f(wc, wo, bhat):
        g = fj.SMADRCGains(wc=wc, wo=wo, bhat=bhat)
        return fj.simulate(controller, g, scenario, 1.0, config=SMOOTH).metrics.iae

    check_grads(f, (5.0, 40.0, 56.94), order=1, modes=("fwd", "rev"), eps=1e-4, rtol=1e-3)


def test_grad_of_other_metrics_and_mass_ratio():
    controller = fj.ADRC()
    scenario = fj.make_scenario("tracking", duration=3.0)

    def f(gains, mass_ratio):
        m = fj.simulate(controller, gains, scenario, mass_ratio, config=SMOOTH).metrics
        return m.rms_voltage + m.max_abs_error + m.tv_u

    g, dm = jax.grad(f, argnums=(0, 1))(controller.default_gains(), 1.5)
    assert all(np.isfinite(float(x)) and float(x) != 0 for x in g)
    h = 1e-6
    fd = (f(controller.default_gains(), 1.5 + h) - f(controller.default_gains(), 1.5 - h)) / (2 * h)
    assert float(dm) == pytest.approx(float(fd), rel=1e-4)


@pytest.mark.parametrize("name", ["pid", "pid-dob", "adrc", "sm-adrc"])
def test_exact_modes_differentiate_without_nan(name):
    controller = fj.make_controller(name)

    def f(gains):
        return fj.simulate(controller, gains, TRACKING, 1.0).metrics.iae

    grad = jax.grad(f)(controller.default_gains())
    assert all(np.isfinite(float(x)) for x in grad)


def _mean_iae(controller, scenario, config, masses=(0.5, 1.0, 3.0)):
    """gains -> mean IAE of a `simulate_batch` over ``masses``."""

    def f(gains):
        res = fj.simulate_batch(controller, gains, scenario, np.array(masses), config=config)
        return res.metrics.iae.mean()

    return f


def _batch_sums_in_loops(jaxpr, batch, in_loop=False):
    """reduce_sum equations over a leading axis of length ``batch`` inside scan/while bodies."""
    n = 0
    for eqn in jaxpr.eqns:
        if (
            in_loop
            and eqn.primitive.name == "reduce_sum"
            and 0 in eqn.params["axes"]
            and eqn.invars[0].aval.shape[:1] == (batch,)
        ):
            n += 1
        loop = in_loop or eqn.primitive.name in ("scan", "while")
        for param in eqn.params.values():
            for sub in param if isinstance(param, list | tuple) else [param]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    n += _batch_sums_in_loops(inner, batch, loop)
    return n


def test_checkpointed_gradient_sums_the_shared_gains_cotangents_after_the_loop():
    """With SimConfig(checkpoint=True) (reverse mode) simulate_batch gives each run its own copy
    of the shared gains: the backward pass then sums the gains' cotangents over the batch once,
    after the loop, not every period (O11). Without it there are per-period batch sums."""
    controller = fj.SMADRC(sign="smooth", eps=0.05)
    scenario = fj.make_scenario("tracking", duration=0.25)

    def grad_jaxpr(config):
        f = _mean_iae(controller, scenario, config)
        return jax.make_jaxpr(jax.grad(f))(controller.default_gains()).jaxpr

    assert _batch_sums_in_loops(grad_jaxpr(SMOOTH), 3) > 0
    ckpt = fj.SimConfig(friction="smooth", checkpoint=True)
    assert _batch_sums_in_loops(grad_jaxpr(ckpt), 3) == 0


def test_checkpointed_scan_and_forward_mode_give_the_reverse_gradient():
    """SimConfig(checkpoint=True) (jax.checkpoint on chunks of 100 periods; 2.05 s = 20
    chunks + 50 periods) and forward mode (jacfwd over the gains) give the plain reverse-mode
    gradient of the mean IAE of a batch; the checkpointed scan's trace is the plain one."""
    controller = fj.SMADRC(sign="smooth", eps=0.05)
    scenario = fj.make_scenario("tracking", duration=2.05)

    def loss(config):
        return _mean_iae(controller, scenario, config)

    gains = controller.default_gains()
    plain = jax.grad(loss(SMOOTH))(gains)
    ckpt_config = fj.SimConfig(friction="smooth", checkpoint=True)
    ckpt = jax.jit(jax.grad(loss(ckpt_config)))(gains)
    fwd = jax.jacfwd(loss(SMOOTH))(gains)
    assert float(loss(ckpt_config)(gains)) == float(loss(SMOOTH)(gains))
    for name in gains._fields:
        ref = float(getattr(plain, name))
        assert abs(ref) > 0 or name in ("lam2", "kappa0"), name  # unused by the eq. 24 law
        assert float(getattr(ckpt, name)) == pytest.approx(ref, rel=1e-9, abs=1e-14), name
        assert float(getattr(fwd, name)) == pytest.approx(ref, rel=1e-9, abs=1e-14), name
    for duration in (0.05, 2.0, 2.05):  # no whole chunk, no remainder, both
        sc = fj.make_scenario("tracking", duration=duration)
        trace = fj.simulate(controller, gains, sc, 3.0, config=SMOOTH, trace=True).trace
        trace_ckpt = fj.simulate(controller, gains, sc, 3.0, config=ckpt_config, trace=True)
        assert trace.t.shape == (round(duration * 1000),)
        for a, b in zip(trace, trace_ckpt.trace, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

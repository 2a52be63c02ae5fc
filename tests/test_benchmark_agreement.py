"""The benchmark's NumPy and numba loops against the shipped JAX simulator, and the calls the
benchmark times (benchmarks/shipped.py) against `simulate_batch`: float64, short horizons, 1e-9.

Short horizons because the exact-friction / exact-sign closed loop amplifies rounding
differences (XLA contracts a * b + c into FMAs, NumPy and numba do not): over the full 15 s even
JAX against itself with the mass ratio moved by one ulp differs by up to ~1e-1 in IAE for some
masses (measured in benchmarks/run.py and reported in docs/performance.md).
"""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax.controllers import SMADRC
from flexarm_jax.params import SimConfig
from flexarm_jax.tuning.evaluate import SCORE_METRICS

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks"))

import numpy_loop
import shipped

TOL = 1e-9
MASSES = np.array([0.2, 0.5, 1.0, 3.0, 18.0])

CASES = {
    "exact": (SMADRC(sign="exact"), SimConfig(), 3.0),
    "smooth-vmax-substeps": (
        SMADRC(sign="smooth", eps=0.05),
        SimConfig(friction="smooth", vmax=10.0, substeps=2),
        2.5,
    ),
    "off-diverging": (
        SMADRC(sign="exact"),
        SimConfig(friction="off", divergence_threshold=0.02),
        2.5,
    ),
}


def max_dev(metrics, jax_metrics):
    """max over runs and metrics of |a - b| / max(|b|, 1) (the metrics ``metrics`` has)."""
    worst = 0.0
    for name in numpy_loop.METRICS:
        if name not in metrics:  # a metrics selection
            continue
        a = np.asarray(metrics[name], float)
        b = np.asarray(getattr(jax_metrics, name), float)
        assert a.shape == b.shape, name
        worst = max(worst, float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1.0))))
    return worst


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    controller, config, duration = CASES[request.param]
    scenario = fj.make_scenario("tracking", duration)
    ref = fj.simulate_batch(controller, None, scenario, MASSES, config=config).metrics
    problem = numpy_loop.prepare(controller, None, scenario, config=config)
    return request.param, problem, ref


def test_numpy_loop_matches_jax(case):
    name, problem, ref = case
    out = numpy_loop.simulate_numpy(problem, MASSES)
    assert max_dev(out, ref) <= TOL
    if name == "off-diverging":
        assert np.all(out["diverged"]) and np.all(out["t_diverged"] > 1.0)


def test_numba_loop_matches_jax(case):
    numba_loop = pytest.importorskip("numba_loop", reason="numba is a dev dependency")
    name, problem, ref = case
    out = numba_loop.simulate_numba(problem, MASSES)
    assert max_dev(out, ref) <= TOL
    if name == "exact":
        assert not np.any(out["diverged"]) and out["iae"].min() > 0


def test_numpy_loop_detects_a_changed_gain():
    """The comparison is sensitive: a 1e-6 relative change of one gain is seen."""
    controller, config, duration = CASES["exact"]
    scenario = fj.make_scenario("tracking", duration)
    ref = fj.simulate_batch(controller, None, scenario, MASSES, config=config).metrics
    gains = controller.default_gains()._replace(wc=5.0 * (1 + 1e-6))
    out = numpy_loop.simulate_numpy(numpy_loop.prepare(controller, gains, scenario), MASSES)
    assert max_dev(out, ref) > 10 * TOL


def test_prepare_rejects_unsupported_options():
    scenario = fj.make_scenario("tracking", 1.0)
    with pytest.raises(ValueError, match="controller must be SMADRC"):
        numpy_loop.prepare(fj.ADRC(), None, scenario)
    with pytest.raises(ValueError, match="gain_law"):
        numpy_loop.prepare(SMADRC(gain_law="eq31"), None, scenario)
    with pytest.raises(ValueError, match="mass_profile"):
        numpy_loop.prepare(SMADRC(), None, fj.make_scenario("varying-mass", 1.0))
    with pytest.raises(ValueError, match="inner_loop"):
        numpy_loop.prepare(SMADRC(), None, scenario, config=SimConfig(inner_loop="ideal"))
    problem = numpy_loop.prepare(SMADRC(), None, scenario)
    with pytest.raises(ValueError, match="mass_ratios"):
        numpy_loop.simulate_numpy(problem, [1.0, -2.0])


# ------------------------------------------------------------------ the benchmark's calls
@pytest.fixture(scope="module")
def short_reference():
    controller, config, _ = CASES["smooth-vmax-substeps"]
    scenario = fj.make_scenario("tracking", 1.6)
    ref = fj.simulate_batch(controller, None, scenario, MASSES, config=config).metrics
    return controller, config, scenario, ref


@pytest.mark.parametrize("variant", shipped.FORWARD_VARIANTS)
def test_benchmarked_forward_calls_are_the_shipped_engine(short_reference, variant):
    controller, config, scenario, ref = short_reference
    out = shipped.forward_call(variant, controller, scenario, config, MASSES, chunk_size=2)()
    out = out if isinstance(out, dict) else out._asdict()
    if variant == shipped.SCORED:  # only what the tuner reads
        assert sorted(out) == sorted(SCORE_METRICS)
    assert max_dev(out, ref) <= TOL
    np.testing.assert_allclose(shipped.iae_of(out), np.asarray(ref.iae), rtol=TOL)


def test_benchmarked_gradients_agree(short_reference):
    controller, config, scenario, _ = short_reference
    masses = jnp.asarray(MASSES[:3])
    gains = controller.default_gains()
    values, grads = [], []
    for variant in shipped.GRADIENT_VARIANTS:
        f, loss = shipped.gradient_function(variant, controller, scenario, config, masses)
        value, grad = f(gains)
        values.append(float(value))
        grads.append(np.array([float(x) for x in jax.tree.leaves(grad)]))
        assert float(value) == pytest.approx(float(loss(gains)), rel=1e-12)
    assert np.all(np.isfinite(grads[0])) and np.any(grads[0] != 0)
    for g in grads[1:]:
        np.testing.assert_allclose(g, grads[0], rtol=1e-9, atol=1e-14)

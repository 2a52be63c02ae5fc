"""No recompilation when only gains, masses or eps change (trace counts and compilations)."""

import jax
import jax.numpy as jnp
import numpy as np
from helpers import compilations

import flexarm_jax as fj
from flexarm_jax.controllers import SMADRC
from flexarm_jax.simulate import run_closed_loop

SCENARIO = fj.make_scenario("tracking", 0.0517)  # a horizon no other test compiles


def scaled_gains(controller, scale):
    return jax.tree.map(lambda g: jnp.asarray(g * scale), controller.default_gains())


def test_counted_traces_of_the_scan():
    """A Python counter inside the traced function: one trace for many gains/masses/eps."""
    traces = []

    def counted(controller, gains, masses):
        traces.append(1)
        run = jax.vmap(
            lambda m: (
                run_closed_loop(
                    controller, gains, SCENARIO, m, fj.PAPER_PLANT, fj.PAPER_CONFIG, False
                ).metrics.iae
            )
        )
        return run(masses)

    f = jax.jit(counted)
    for scale, eps in ((1.0, 0.01), (1.2, 0.03), (0.8, 0.2)):
        controller = SMADRC(sign="smooth", eps=eps)
        masses = jnp.asarray([0.5 * scale, scale, 2.0 * scale])
        f(controller, scaled_gains(controller, scale), masses).block_until_ready()
    assert len(traces) == 1
    # A static option does retrace: the counter sees it.
    f(SMADRC(sign="exact"), scaled_gains(SMADRC(), 1.0), masses).block_until_ready()
    assert len(traces) == 2


def test_simulate_does_not_recompile_for_python_float_gains_and_masses():
    fj.simulate("sm-adrc", {"wc": 5.0}, SCENARIO, 1.0)
    first = compilations()
    for gains, mass in (({"wc": 6.5, "eta": 3.0}, 0.4), (None, 7.0), ({"lam": 0.05}, 2.0)):
        fj.simulate("sm-adrc", gains, SCENARIO, mass)
    assert compilations() == first
    fj.simulate(SMADRC(sign="smooth"), None, SCENARIO, 1.0)  # a static option recompiles
    assert compilations() > first


def test_simulate_batch_does_not_recompile_for_new_gains_and_masses():
    fj.simulate_batch("sm-adrc", None, SCENARIO, [1.0, 2.0])
    first = compilations()
    fj.simulate_batch("sm-adrc", {"wc": 7.0}, SCENARIO, np.array([0.3, 9.0]))
    fj.simulate_batch("sm-adrc", {"wo": 30.0, "bhat": 50.0}, SCENARIO, (4.0, 5.0))
    assert compilations() == first


def test_constant_model_does_not_recompile_for_new_gains_masses_or_equal_scenarios():
    """The constant model (used by the sweep) keys its program on the scenario's and plant's
    values: new gains, masses and an equal, newly built scenario reuse it."""
    fj.simulate_batch("sm-adrc", None, SCENARIO, [1.0, 2.0], constant_model=True)
    first = compilations()
    for scale in (1.0, 1.3, 0.7):
        sc = fj.make_scenario("tracking", 0.0517)
        gains = {"wc": 5.0 * scale, "wo": 40.0 * scale}
        fj.simulate_batch("sm-adrc", gains, sc, [scale, 2.0], constant_model=True)
    assert compilations() == first


def test_simulate_does_not_recompile_for_numpy_scalars():
    """simulate() converts gains and mass_ratio to one dtype: Python, NumPy and JAX scalars
    share one compiled entry."""
    fj.simulate("sm-adrc", {"wc": 5.5}, SCENARIO, 1.5)
    first = compilations()
    fj.simulate("sm-adrc", {"wc": np.float64(5.5)}, SCENARIO, np.float64(1.5))
    fj.simulate("sm-adrc", {"wc": jnp.float64(5.5)}, SCENARIO, jnp.float64(1.5))
    assert compilations() == first

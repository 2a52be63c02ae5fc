"""Shared test helpers: the linearised one-period map of the real simulator."""

import re

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import flexarm_jax as fj
from flexarm_jax.simulate import initial_loop_state, one_period


def _started(loop):
    """The loop state after the first sample: derivative terms active."""
    one = jnp.ones(())
    loop = loop._replace(inner=loop.inner._replace(started=one))
    ctrl = loop.controller
    if hasattr(ctrl, "started"):
        ctrl = ctrl._replace(started=one)
    if hasattr(ctrl, "pid"):
        ctrl = ctrl._replace(pid=ctrl.pid._replace(started=one))
    return loop._replace(controller=ctrl)


def one_period_jacobian(controller, gains, mass_ratio, config, scenario=None):
    """Jacobian of the discrete one-period map around rest (reference 0 for t < 1 s)."""
    scenario = scenario or fj.make_scenario("tracking")
    x0, unravel = ravel_pytree(_started(initial_loop_state(controller, gains)))

    def step(x):
        new, _ = one_period(
            controller,
            gains,
            scenario,
            mass_ratio,
            fj.PAPER_PLANT,
            config,
            unravel(x),
            jnp.int32(1),
        )
        return ravel_pytree(new)[0]

    return np.asarray(jax.jacfwd(step)(x0))


def continuous_poles(jacobian, ts):
    """Continuous-time equivalents log(z)/Ts of the discrete eigenvalues, dropping z = 0 and 1."""
    z = np.linalg.eigvals(jacobian).astype(complex)
    keep = (np.abs(z) > 1e-9) & (np.abs(z - 1.0) > 1e-12)
    return np.log(z[keep]) / ts


# XLA compilations in this process so far (JAX's monitoring event of every backend compile):
# a block of work that compiles nothing adds none.
_COMPILES = [0]


def _count_compile(event: str, duration: float, **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
        _COMPILES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_count_compile)


def compilations() -> int:
    """How many XLA programs this process has compiled so far."""
    return _COMPILES[0]


# A tiny tuner configuration in which every stage runs in seconds (a 2.5 s benchmark of two
# mass ratios and the varying-mass run, a judge at S = 4 and 8 with a 3-ratio grid), the ideal
# model unless a test asks for requirements.
TINY_TUNING = {
    "benchmark": {"duration": 2.5, "mass_ratios": [0.5, 4.0]},
    "screen": {"candidates": 40, "keep": 6, "second_round": 0.5, "substeps": 1},
    "margin": {"copies": 1, "substeps": 2},
    "polish": {"starts": 2, "steps": 2, "copies": 2},
    "search": {"runs": 60, "starts": 2, "popsize": 4},
    "refine": {"steps": 1},
    "continuation": {"eps": [1e-3, 1e-2]},
    "judge": {"pool": 2, "substeps": [4, 8], "grid_points": 3},
    "requirements": {
        "loop_gain": [],
        "loop_delay": [],
        "delay_samples": [],
        "stiffness": [],
        "gain_error": 0.0,
        "report": False,  # no check against the default requirements (tests/tuning/test_pipeline)
    },
}


def tiny_tuning(**over):
    """The tiny configuration with some sections or keys replaced."""
    from flexarm_jax.tuning import config_from_dict

    data = dict(TINY_TUNING)
    for key, value in over.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return config_from_dict(data)


def without_history(text: str) -> bool:
    """A user-facing page cites no spec section (the project's docs define everything) and
    no development session."""
    return re.search(r"\bSPEC\s*\d|\bsession\s*\d", text, re.IGNORECASE) is None


def metrics_equal(a, b) -> bool:
    """Two metrics tuples equal bit for bit."""
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b, strict=True))


def metrics_close(a, b, rtol=1e-9) -> bool:
    """Two metrics tuples equal to the last bits: XLA:CPU's multi-output fusion (the tests' and
    the commands' setting, `flexarm_jax.host`) fuses a batch and a single run differently."""
    for name, x, y in zip(a._fields, a, b, strict=True):
        np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), rtol, 1e-15, name)
    return True

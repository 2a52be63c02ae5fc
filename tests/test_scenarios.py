"""`stack_scenarios` / `batchable_scenario`: the one batching of the built-in scenarios that the
tuner, `flexarm stress` and `flexarm reproduce` share, sample what `make_scenario` samples."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexarm_jax import reproduce as rp
from flexarm_jax.scenarios import (
    SCENARIOS,
    VARYING_MASS_RATIOS,
    batchable_scenario,
    join_stacked,
    make_scenario,
    split_stacked,
    stack_scenarios,
    substep_sampler,
)

DURATION = 15.0
# the 1 ms sample grid, plus times between samples and right at / around every signal edge
GRID = np.unique(
    np.concatenate(
        [
            np.arange(0.0, DURATION + 5e-4, 1e-3),
            np.linspace(-0.5, DURATION + 0.5, 3001),
            np.array([1.0, 3.0, 6.0, 6.1, 8.0, 10.0, 2.0, 2.5, 5.0, 5.5, 9.0, 9.5, 12.0, 12.5]),
        ]
    )
)


def _samples(scenario, t):
    r, dr, ddr = scenario.reference(t)
    return {
        "r": r,
        "dr": dr,
        "ddr": ddr,
        "disturbance": scenario.disturbance(t),
        "mass": scenario.mass_profile(t),
    }


def _host(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), tree)


@pytest.mark.parametrize("name", SCENARIOS)
def test_batchable_scenario_samples_equal_make_scenario(name):
    t = jnp.asarray(GRID)
    want = _samples(make_scenario(name, DURATION), t)
    got = _samples(_host(batchable_scenario(name, DURATION)), t)
    for key, value in want.items():
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(value), err_msg=key)
    assert float(np.ptp(np.asarray(want["r"]))) == pytest.approx(0.5)  # a non-trivial check
    if name == "sine":
        assert float(np.max(np.asarray(got["disturbance"]))) == pytest.approx(0.1, rel=1e-6)
    if name == "varying-mass":
        assert float(np.max(np.asarray(got["mass"]))) == pytest.approx(18.0)


def test_stacked_entries_sample_like_make_scenario_under_vmap():
    """Entry i of the stack (a leading axis on every leaf, as the batched runs use it) gives
    the samples of make_scenario(names[i]); one pytree shape serves every scenario."""
    names = ["varying-mass", "tracking", "sine", "tracking", "varying-mass"]
    stacked = _host(stack_scenarios(names, DURATION))
    assert stacked.duration == DURATION
    t = jnp.asarray(GRID)
    got = jax.vmap(lambda sc: _samples(sc, t))(stacked)
    for i, name in enumerate(names):
        want = _samples(make_scenario(name, DURATION), t)
        for key, value in want.items():
            np.testing.assert_array_equal(
                np.asarray(got[key][i]), np.asarray(value), err_msg=f"{name} {key}"
            )
    shapes = {jax.tree.structure(batchable_scenario(n, DURATION)) for n in SCENARIOS}
    assert len(shapes) == 1


@pytest.mark.parametrize("name", SCENARIOS)
def test_batchable_substep_samplers_match_make_scenario(name):
    """The substep recurrences (disturbance and mass, S = 10) agree with make_scenario's."""
    n, ts = 10, 1e-3
    ref, got = make_scenario(name, DURATION), _host(batchable_scenario(name, DURATION))
    for k in (0, 1999, 2000, 2250, 5499, 6000, 6099, 6100, 9000, 14999):
        t0, t1 = jnp.float64(k * ts), jnp.float64((k + 1) * ts)
        tt = t0 + jnp.arange(n) * (ts / n)
        for field in ("disturbance", "mass_profile"):
            values = []
            for scenario in (ref, got):
                carry, step = substep_sampler(getattr(scenario, field), t0, t1, n)
                out = []
                for j in range(n):
                    v, carry = step(carry, tt[j])
                    out.append(float(v))
                values.append(out)
            np.testing.assert_allclose(values[1], values[0], rtol=1e-12, atol=1e-15)


def test_split_stacked_keeps_only_what_differs_and_joins_back():
    names = ["sine", "tracking", "varying-mass", "sine"]
    stacked = stack_scenarios(names, DURATION)
    shared, varying, values = split_stacked(stacked)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(stacked)]
    assert [paths[i] for i in varying] == [
        ".disturbance.first.amplitude",
        ".disturbance.second.amplitude",
        ".mass_profile.log_ratios",
    ]
    assert all(v.shape[0] == len(names) for v in values)
    for i in range(len(names)):
        entry = join_stacked(shared, varying, tuple(v[i] for v in values))
        want = jax.tree.map(lambda x, i=i: x[i], stacked)
        assert jax.tree.structure(entry) == jax.tree.structure(want)
        for a, b in zip(jax.tree.leaves(entry), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(a, b)
    # one scenario only: nothing varies, the whole scenario is shared
    assert split_stacked(stack_scenarios(["sine", "sine"]))[1] == ()


def test_reproduce_batches_with_stack_scenarios():
    """`flexarm reproduce` has no scenario batching of its own any more."""
    assert not hasattr(rp, "unified_scenario") and not hasattr(rp, "ScenarioParams")
    with pytest.raises(Exception, match="scenario must be one of"):
        stack_scenarios(["tracking", "bogus"])


def test_batched_mass_profile_keeps_float64_knots_when_made_under_float32():
    """The tuner's float64 judge uses scenarios stacked while float32 is the default: the
    varying-mass knots must not have been rounded to float32 on the way."""
    with jax.enable_x64(False):
        stacked = stack_scenarios(["tracking", "varying-mass"])
    logs = np.asarray(stacked.mass_profile.log_ratios)
    assert logs.dtype == np.float64
    np.testing.assert_array_equal(logs[1], np.log(np.asarray(VARYING_MASS_RATIOS, float)))
    np.testing.assert_array_equal(logs[0], np.zeros(len(VARYING_MASS_RATIOS)))

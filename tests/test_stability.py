"""Linearised stability: spectral radius at the paper gains, jacfwd vs finite differences,
fixed point, CLI rows, and the linear-vs-simulated agreement classification."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from flexarm_jax import cli
from flexarm_jax.controllers import make_controller
from flexarm_jax.stability import (
    AGREE_STABLE,
    AGREE_UNSTABLE,
    LIN_UNSTABLE_SIM_BOUNDED,
    agreement_markdown,
    closed_loop_jacobian,
    compare_with_simulation,
    finite_difference_jacobian,
    linear_stability,
    stability_rows,
    step_map,
)


def test_adrc_paper_gains_unstable_at_0p1_stable_at_1():
    res = linear_stability("adrc", None, [0.1, 1.0])
    assert res.spectral_radius[0] > 1.0 and not res.stable[0]
    assert res.spectral_radius[1] < 1.0 and res.stable[1]
    # the dominant mode at 0.1 m0 is an oscillation (complex pair), at 1 m0 a slow real pole
    assert res.dominant_frequency[0] > 10.0 and res.growth_rate[0] > 0 > res.growth_rate[1]


def test_rest_is_a_fixed_point_and_state_layout():
    step, x, unravel = step_map("pid-dob", None, 0.5)
    np.testing.assert_array_equal(np.asarray(step(x)), np.asarray(x))
    loop = unravel(x)
    assert float(loop.inner.started) == 1.0 and float(loop.controller.pid.started) == 1.0
    assert x.shape == (4 + 8 + 2,)  # plant, PID+DOB (PID with its derivative filter + 4), inner


CONTROLLER_CASES = [
    ("pid", {}, 1.0),
    ("pid-dob", {}, 0.1),
    ("adrc", {}, 0.1),
    ("sm-adrc", {"gain_law": "constant", "eps": 0.05}, 4.0),
]


@pytest.mark.parametrize(
    "name, options, mass", CONTROLLER_CASES, ids=[c[0] for c in CONTROLLER_CASES]
)
def test_jacobian_matches_finite_differences_at_rest(name, options, mass):
    ctrl = make_controller(name, **options)
    jac, x = closed_loop_jacobian(ctrl, None, mass)
    step, x_rest, _ = step_map(ctrl, None, mass)
    np.testing.assert_array_equal(np.asarray(x), np.asarray(x_rest))
    fd = finite_difference_jacobian(step, x_rest)
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(np.asarray(jac), fd, rtol=1e-6, atol=1e-7 * scale)
    assert scale > 1.0  # not a trivially zero map


def test_jacobian_matches_finite_differences_off_rest():
    # SM-ADRC eq. 24, smooth sign, at a perturbed state: the robust term is active (nonlinear)
    ctrl = make_controller("sm-adrc", sign="smooth", eps=0.05)
    step, x_rest, _ = step_map(ctrl, None, 1.0)
    rng = np.random.default_rng(0)
    x = np.asarray(x_rest) + 1e-2 * rng.standard_normal(x_rest.shape)
    jac, _ = closed_loop_jacobian(ctrl, None, 1.0, state=x)
    fd = finite_difference_jacobian(step, x, rel_step=1e-7, abs_step=1e-8)
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(np.asarray(jac), fd, rtol=1e-5, atol=1e-6 * scale)
    jac_rest, _ = closed_loop_jacobian(ctrl, None, 1.0)
    assert np.max(np.abs(np.asarray(jac) - np.asarray(jac_rest))) > 1e-3 * scale


def test_sm_term_is_second_order_at_rest():
    masses = [0.1, 1.0, 18.0]
    adrc = linear_stability("adrc", None, masses).spectral_radius
    sm = linear_stability("sm-adrc", None, masses).spectral_radius
    np.testing.assert_allclose(sm, adrc, rtol=1e-12)
    const = linear_stability(make_controller("sm-adrc", gain_law="constant"), None, masses)
    assert np.max(np.abs(const.spectral_radius - adrc)) > 1e-4


def test_jacobian_uses_traced_gains():
    """One compiled Jacobian serves both gain sets (the gains are traced, not baked in), and each
    spectral radius is that gain set's own: it equals the one of a finite-difference Jacobian
    of the one-period map built for those gains (`step_map`, an independent jit)."""
    from flexarm_jax import stability

    linear_stability("adrc", {"wo": 30.0}, [0.1])
    compiled = stability._jacobian_batch._cache_size()
    rho = {}
    for wo in (20.0, 40.0):
        rho[wo] = linear_stability("adrc", {"wo": wo}, [0.1]).spectral_radius[0]
        step, x_rest, _ = step_map("adrc", {"wo": wo}, 0.1)
        fd = finite_difference_jacobian(step, x_rest)
        assert rho[wo] == pytest.approx(np.max(np.abs(np.linalg.eigvals(fd))), rel=1e-6)
    assert stability._jacobian_batch._cache_size() == compiled
    assert abs(rho[20.0] - rho[40.0]) > 1e-3


def test_stability_errors():
    with pytest.raises(ValueError, match="mass_ratios must be finite and > 0"):
        linear_stability("adrc", None, [0.0])
    with pytest.raises(ValueError, match="gain wo must be > 0"):
        linear_stability("adrc", {"wo": -1.0}, [1.0])
    with pytest.raises(ValueError, match="long_duration must be a time"):
        compare_with_simulation(("adrc",), [1.0], long_duration=-1.0)


def test_cli_stability_rows(capsys, tmp_path):
    fig = tmp_path / "rho.png"
    argv = ["stability", "--controller", "adrc", "--mass-ratios", "0.1,1", "--plot", str(fig)]
    assert cli.main(argv) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [set(r) for r in rows] == [{"mass_ratio", "spectral_radius", "stable"}] * 2
    assert [r["stable"] for r in rows] == [False, True]
    assert rows == stability_rows("adrc", None, [0.1, 1.0])
    assert fig.stat().st_size > 10_000
    assert (
        cli.main(["stability", "--controller", "all", "--mass-ratio-range", "0.1", "1", "3"]) == 0
    )
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 12 and rows[0]["controller"] == "pid"
    np.testing.assert_allclose(rows[2]["mass_ratio"], 1.0)


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--mass-ratio-range", "1", "0.1", "3"], "HI must be >= LO"),
        (["--controller", "all", "--gains", "wc=3"], "--gains needs a single --controller"),
        (["--controller", "pid", "--gains", "wc=3"], "unknown gain 'wc' for controller pid"),
        (["--mass-ratios", "0.1,-1"], "--mass-ratios must be finite and > 0"),
    ],
)
def test_cli_stability_errors(argv, msg, capsys):
    assert cli.main(["stability", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


def test_agreement_classification():
    rep = compare_with_simulation(
        ("adrc",), [0.05, 1.0, 25.0], duration=3.0, long_duration=6.0, mesh=None
    )
    cats = [r["category"] for r in rep["rows"]]
    # 0.05 m0: rho 1.028, diverges fast; 1 m0: stable; 25 m0: rho 1.0003 (e-folding 3 s)
    assert cats == [AGREE_UNSTABLE, AGREE_STABLE, LIN_UNSTABLE_SIM_BOUNDED]
    slow = rep["rows"][2]
    assert "growth too slow" in slow["reason"] and slow["diagnostics"]["actual"][0] is False
    assert rep["counts"]["adrc"][AGREE_STABLE] == 1
    text = agreement_markdown(rep)
    assert "| adrc | 1 | 1 | 1 | 0 | 66.7% |" in text and "25-25" in text
    assert jnp.isfinite(slow["growth_rate"])

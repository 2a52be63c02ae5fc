"""What is tuned (`tuning.targets`): targets, the log-gain box, tuned coordinates."""

import numpy as np
import pytest
from conftest import CASES, SHORT

from flexarm_jax.tuning import Case, GainSpace, Model, config_from_dict, evaluate, target_names
from flexarm_jax.tuning.targets import build_controller, target_label, tuning_spec


def test_targets_include_a_boundary_layer_variant_and_the_option_targets():
    names = target_names()
    assert {"pid", "pid-dob", "adrc", "sm-adrc", "sm-adrc-bl", "pid-df", "pid-dob-df"} <= set(names)
    bl = GainSpace.default("sm-adrc-bl")
    assert bl.names[-1] == "eps" and "eps" in bl.free
    assert "eps" not in GainSpace.default("sm-adrc").names
    assert GainSpace.default("pid-df").free[-1] == "derivative_filter"
    assert target_label("sm-adrc") == "SM-ADRC (exact sign)"
    assert target_label("sm-adrc-bl") == "SM-ADRC (boundary layer)"
    assert target_label("pid-df") == "PID (derivative filter tuned)"
    # the frozen gains of the default law are not tuned
    assert not {"lam2", "kappa0"} & set(GainSpace.default("sm-adrc").free)


def test_a_ratio_gain_is_tuned_as_the_product_and_decoded_back():
    """SM-ADRC tunes lam as lam * wo by default: theta holds log(lam wo), the registry's box
    bounds the product, and every decoding gives lam back; ``ratios = {}`` gives log(lam)."""
    sp = config_from_dict({}).gains["sm-adrc"]
    i = sp.free.index("lam")
    assert sp.ratios == (("lam", "wo"),)
    assert (sp.lower[i], sp.upper[i]) == tuning_spec("sm-adrc").ratios["lam"][1] == (0.3, 30.0)
    g = {"wc": 2.4, "wo": 486.0, "bhat": 2467.0, "eta": 1.22, "lam": 0.006}
    theta = sp.encode(g)
    assert theta[i] == pytest.approx(np.log(0.006 * 486.0), rel=1e-12)
    back = sp.gains_dict(theta)
    assert all(back[k] == pytest.approx(v, rel=1e-12) for k, v in g.items())
    full = np.asarray(sp.full_vector(theta))
    assert full[sp.names.index("lam")] == pytest.approx(0.006, rel=1e-12)
    np.testing.assert_allclose(sp.from_log_gains(sp.log_gains(theta)), theta, atol=1e-12)
    raw = GainSpace.default("sm-adrc", ratios={})
    assert raw.ratios == () and (raw.lower[i], raw.upper[i]) == (1e-5, 1.0)
    np.testing.assert_allclose(sp.log_gains(theta), raw.encode(g), atol=1e-12)
    # with wo frozen there is no product to tune
    frozen_wo = config_from_dict({"gains": {"sm-adrc": {"free": ["wc", "bhat", "eta", "lam"]}}})
    assert frozen_wo.gains["sm-adrc"].ratios == ()
    own = GainSpace.default("sm-adrc", ratios={"bhat": "wo"}, bounds={"bhat": (0.1, 100.0)})
    assert own.upper[own.free.index("bhat")] == 100.0


def test_a_gain_offset_is_an_error_of_the_gains_whatever_the_coordinates():
    """A case's ``gain_offset`` is a log-gain error: with lam tuned as lam * wo, offsetting wo
    must not move lam. The offset run equals the run of the perturbed gains themselves."""
    sp = config_from_dict({}).gains["sm-adrc"]
    g = {"wc": 4.0, "wo": 120.0, "lam": 0.01}
    d = np.zeros(sp.dim)
    d[sp.free.index("wo")] = 0.2
    offset = (Case("tracking", 1.0, gain_offset=tuple(d)),)
    moved = {**g, "wo": 120.0 * np.exp(0.2)}
    model = Model(substeps=2)
    a = evaluate(sp, sp.encode(g)[None], offset, model, duration=SHORT)
    b = evaluate(sp, sp.encode(moved)[None], (Case("tracking", 1.0),), model, duration=SHORT)
    np.testing.assert_allclose(a.iae, b.iae, rtol=1e-9)
    assert "gains x1.22 at most" in offset[0].label


def test_the_gradient_model_smooths_the_sign_and_widens_thin_layers():
    """Law "smooth": tanh(s / eps) for an exact-sign target; a boundary-layer target keeps its
    own layer, widened to sqrt(eps^2 + smooth_eps^2) (the deployed law at that width)."""
    sm = GainSpace.default("sm-adrc")
    ctrl, _ = build_controller("sm-adrc", sm.full_vector(sm.encode()), "smooth", 0.01)
    assert ctrl.sign == "smooth" and float(ctrl.eps) == 0.01
    ctrl, _ = build_controller("sm-adrc", sm.full_vector(sm.encode()), "deployed", 0.01)
    assert ctrl.sign == "exact"
    bl = GainSpace.default("sm-adrc-bl")
    thin = bl.encode({"eps": 1e-4})
    floored = bl.encode({"eps": float(np.hypot(1e-4, 0.01))})
    smooth = evaluate(bl, thin[None], CASES, Model(law="smooth", substeps=2), duration=SHORT)
    deployed = evaluate(bl, floored[None], CASES, Model(substeps=2), duration=SHORT)
    np.testing.assert_allclose(smooth.iae, deployed.iae, rtol=1e-9)
    as_is = evaluate(bl, thin[None], CASES, Model(substeps=2), duration=SHORT)
    assert not np.allclose(as_is.iae, smooth.iae, rtol=1e-6)

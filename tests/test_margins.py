"""`flexarm margins` (docs/margins.md): the loop broken at u, checked against an analytic loop,
against python-control 0.10.2 on the same matrices, against the eigenvalues of the simulator's
own one-period map with a loop gain or delay at u, and against simulation."""

from __future__ import annotations

import json
import math
import warnings

import control  # a test dependency (pyproject.toml: the test and dev extras)
import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax import cli
from flexarm_jax.errors import ValidationError
from flexarm_jax.margins import (
    SM_NOTE,
    LoopModel,
    closed_loop_poles,
    loop_margins,
    loop_models,
    loop_transfer,
)
from flexarm_jax.modal import ModalLink
from flexarm_jax.realism import realistic_plant
from flexarm_jax.scenarios import ConstantSignal
from flexarm_jax.stability import RestReference, closed_loop_jacobian

TS = 1e-3
CASES = {"pid": (1.0, 0.1), "adrc": (1.0, 0.1), "pid-dob": (1.0, 0.1), "sm-adrc": (1.0,)}
# critical loop gains at S = 50 (docs/benchmark.md#deployability-requirements)
PUBLISHED_CRITICAL_GAINS = {("pid", 1.0): 38.0, ("pid", 0.1): 3.80, ("adrc", 1.0): 5.06}
ENTRY_FIELDS = {
    "mass_ratio",
    "stable",
    "unstable_poles",
    "gain_margin_upper",
    "gain_margin_upper_db",
    "gain_margin_upper_at_rad_s",
    "gain_margin_lower",
    "gain_margin_lower_db",
    "gain_margin_lower_at_rad_s",
    "phase_margin_deg",
    "phase_margin_at_rad_s",
    "delay_margin_samples",
    "delay_margin_ms",
    "delay_margin_at_rad_s",
    "disk_margin_alpha",
    "disk_gain_range",
    "disk_phase_deg",
    "disk_margin_at_rad_s",
    "ms",
    "ms_at_rad_s",
    "mt",
    "mt_at_rad_s",
    "gain_crossovers_rad_s",
    "phase_crossovers_rad_s",
}


def _assert_same(a, b, rel=1e-9):
    """Equal JSON-like values: numbers to ``rel``, the rest exactly (nested lists and dicts)."""
    if isinstance(a, dict):
        assert set(a) == set(b)
        for key in a:
            _assert_same(a[key], b[key], rel)
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y, rel)
    elif isinstance(a, bool) or a is None:
        assert a is b or a == b
    else:
        assert a == pytest.approx(b, rel=rel)


@pytest.fixture(scope="module")
def models():
    """Every (controller, mass ratio) of CASES: one compiled Jacobian per controller."""
    return {
        (name, m.mass_ratio): m
        for name, ratios in CASES.items()
        for m in loop_models(name, None, ratios)
    }


@pytest.fixture(scope="module")
def rows(models):
    return {key: loop_margins(m) for key, m in models.items()}


# ------------------------------------------------------------------------- analytic loop
def test_a_discrete_integrator_has_its_analytic_margins():
    """L(z) = k / (z - 1): closed-loop pole 1 - k; L(-1) = -k/2 (gain margin 2/k, at the Nyquist
    frequency); |L| = 1 at theta = 2 asin(k/2) with phase margin pi/2 - theta/2; |S - 1/2| is
    largest at z = -1: alpha = 2 (2 - k) / (2 + k); Ms = 2 / (2 - k). No lower gain margin."""
    k = 0.5
    model = LoopModel(np.array([[1.0]]), np.array([1.0]), np.array([-k]), 0.0, TS, 1.0, ("x",))
    z = np.exp(1j * np.array([0.1, 1.0, 3.0]))
    np.testing.assert_allclose(loop_transfer(model, np.angle(z) / TS), k / (z - 1.0), rtol=1e-12)
    np.testing.assert_allclose(closed_loop_poles(model), [1.0 - k], rtol=1e-12)
    r = loop_margins(model)
    theta = 2.0 * math.asin(k / 2.0)
    pm = math.pi / 2.0 - theta / 2.0
    alpha = 2.0 * (2.0 - k) / (2.0 + k)
    assert r["stable"] and r["unstable_poles"] == 0
    assert r["gain_margin_upper"] == pytest.approx(2.0 / k, rel=1e-9)
    assert r["gain_margin_upper_db"] == pytest.approx(20 * math.log10(2.0 / k), rel=1e-9)
    assert r["gain_margin_upper_at_rad_s"] == pytest.approx(math.pi / TS, rel=1e-12)
    assert r["gain_margin_lower"] is None and r["gain_margin_lower_db"] is None
    assert r["phase_margin_deg"] == pytest.approx(math.degrees(pm), rel=1e-9)
    assert r["phase_margin_at_rad_s"] == pytest.approx(theta / TS, rel=1e-9)
    assert r["delay_margin_samples"] == pytest.approx(pm / theta, rel=1e-9)
    assert r["delay_margin_ms"] == pytest.approx(pm / theta * TS * 1e3, rel=1e-9)
    assert r["disk_margin_alpha"] == pytest.approx(alpha, rel=1e-6)
    assert r["disk_gain_range"] == pytest.approx([0.25, 4.0], rel=1e-6)  # = the gain margin
    assert r["disk_phase_deg"] == pytest.approx(math.degrees(2 * math.atan(alpha / 2)), rel=1e-6)
    assert r["ms"] == pytest.approx(2.0 / (2.0 - k), rel=1e-6)
    assert r["mt"] == pytest.approx(1.0, rel=1e-6)  # |T| -> 1 at w -> 0
    # a delay of D samples: stable for D < delay margin, unstable beyond (z^D (z - 1) + k = 0)
    for delay in (2, 3):
        roots = np.roots([1.0, -1.0] + [0.0] * (delay - 1) + [k])
        assert (np.max(np.abs(roots)) < 1.0) == (delay < r["delay_margin_samples"])
    unstable = loop_margins(model._replace(c=np.array([-2.5])))  # pole at 1 - 2.5 = -1.5
    assert unstable == {"mass_ratio": 1.0, "stable": False, "unstable_poles": 1}
    # a state outside the loop: bounded at |z| = 1 (a constant), unstable beyond
    assert loop_margins(model._replace(inert_poles=np.array([1.0, 0.0])))["stable"]
    assert loop_margins(model._replace(inert_poles=np.array([1.2])))["unstable_poles"] == 1


# ------------------------------------------------------------------------ python-control
def _control_grid(loop):
    """Log-spaced frequencies below pi/Ts, dense around the open- and closed-loop poles near
    the unit circle (python-control's own poles), where L changes fast."""
    top = math.pi / loop.dt
    grid = [np.geomspace(1e-2, top, 5000)]
    for p in np.concatenate([control.poles(loop), control.poles(control.feedback(loop, 1))]):
        w = abs(np.angle(p)) / loop.dt
        if 1e-2 < w < top:
            offsets = max(abs(1 - abs(p)) / loop.dt, 1e-9 * w) * np.geomspace(1e-2, 1e3, 100)
            grid.append(w + np.concatenate([-offsets, offsets]))
    grid = np.unique(np.concatenate(grid))
    return grid[(grid > 0) & (grid < top)]


@pytest.mark.parametrize(
    "key", [("pid", 1.0), ("pid", 0.1), ("adrc", 1.0), ("pid-dob", 1.0), ("pid-dob", 0.1)]
)
def test_margins_agree_with_python_control_on_the_same_matrices(key, models, rows):
    """python-control's frequency response of ss(A, B, -C, -D, Ts) on its own grid (an FRD: its
    polynomial method is numerically unreliable for these loops, and its default grid misses
    the link resonance), its stability_margins(returnall=True) and disk_margins."""
    _agrees_with_python_control(models[key], rows[key])


def _agrees_with_python_control(model, mine):
    loop = control.ss(model.a, model.b[:, None], -model.c[None, :], [[-model.d]], model.ts)
    omega = _control_grid(loop)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, _, w180, wc, _ = control.stability_margins(control.frd(loop, omega), returnall=True)
        alpha, _, _ = control.disk_margins(loop, omega, skew=0.0)
    inside = np.array(mine["phase_crossovers_rad_s"]) < math.pi / model.ts
    np.testing.assert_allclose(np.array(mine["phase_crossovers_rad_s"])[inside], w180, rtol=1e-3)
    np.testing.assert_allclose(mine["gain_crossovers_rad_s"], wc, rtol=1e-3)
    assert mine["gain_margin_upper"] == pytest.approx(np.min(gm[gm > 1]), rel=0.01)
    if mine["gain_margin_lower"] is None:
        assert not np.any(gm < 1)
    else:
        assert mine["gain_margin_lower"] == pytest.approx(np.max(gm[gm < 1]), rel=0.01)
    worst = np.argmin(np.abs(pm))
    assert mine["phase_margin_deg"] == pytest.approx(pm[worst], rel=0.01)
    assert mine["phase_margin_at_rad_s"] == pytest.approx(wc[worst], rel=0.01)
    delay = np.min(np.radians(np.mod(pm, 360.0)) / wc) / model.ts
    assert mine["delay_margin_samples"] == pytest.approx(delay, rel=0.01)
    assert mine["disk_margin_alpha"] == pytest.approx(alpha, rel=0.01)
    z = np.exp(1j * omega * model.ts)
    sens = np.abs(control.feedback(1, loop)(z))
    comp = np.abs(control.feedback(loop, 1)(z))
    assert mine["ms"] == pytest.approx(np.max(sens), rel=0.01)
    assert mine["mt"] == pytest.approx(np.max(comp), rel=0.01)


def test_sm_adrc_margins_are_those_of_its_linear_part(models, rows):
    adrc, sm = models[("adrc", 1.0)], models[("sm-adrc", 1.0)]
    for x, y in zip(adrc[:4], sm[:4], strict=True):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-12, atol=1e-12)
    _assert_same(rows[("sm-adrc", 1.0)], rows[("adrc", 1.0)])


# ------------------------------------------------- the simulator's own one-period map
def _growth_rates(name, mass_ratio, loop_gain=1.0, gains=None, base=None):
    """ln |eigenvalue| / Ts (1/s, decreasing) of the simulator's closed-loop one-period map
    (`stability`'s Jacobian at rest, friction off, S = 50) with the loop gain K at u on the
    plant ``base`` (default: the article's); states that influence no other (the first-sample
    flags, the unused derivative-filter state, the modal link's root-torque gains) left out.
    (A loop delay's ring buffer is not time-invariant: its Jacobian is not the loop's.)"""
    plant = realistic_plant(base, loop_gain=loop_gain)
    config = fj.SimConfig(substeps=50)
    jac = np.asarray(closed_loop_jacobian(name, gains, mass_ratio, plant=plant, config=config)[0])
    keep = np.ones(len(jac), bool)
    while True:
        off = np.abs(jac[np.ix_(keep, keep)]) * (1 - np.eye(keep.sum()))
        inert = off.sum(axis=0) == 0
        if not inert.any():
            break
        keep[np.flatnonzero(keep)[inert]] = False
    eig = np.linalg.eigvals(jac[np.ix_(keep, keep)])
    return np.sort(np.log(np.abs(eig)) / TS)[::-1], eig


def _delayed_loop_growth_rate(model, delay):
    """ln of the spectral radius / Ts of the broken loop closed through a chain of ``delay``
    unit delays (w_k = u_{k-D}): a time-domain check of the frequency-domain delay margin."""
    n = model.a.shape[0]
    a = np.zeros((n + delay, n + delay))
    a[:n, :n] = model.a
    if delay == 0:
        a[:n, :n] += np.outer(model.b, model.c)
    else:
        a[:n, n + delay - 1] = model.b  # the oldest entry drives the inner loop
        a[n, :n] = model.c  # u_k enters the chain
        a[n + 1 :, n : n + delay - 1] = np.eye(delay - 1)
    return math.log(np.max(np.abs(np.linalg.eigvals(a)))) / TS


@pytest.mark.parametrize("key", [("pid", 0.1), ("adrc", 1.0)])
def test_margins_bound_the_simulated_loop_with_a_loop_gain(key, models, rows):
    """With `realistic_plant(loop_gain=K)` the simulator's own loop is stable at K = 1 (and has
    the poles of the broken loop closed), at 0.998 x gain_margin_upper and at 2 x
    gain_margin_lower, unstable at 1.002 x and 0.5 x; the broken loop closed through D unit
    delays is stable at D = floor(delay_margin_samples), unstable at ceil."""
    name, m = key
    r = rows[key]
    rates, eig = _growth_rates(name, m)
    assert rates[0] < 0
    assert all(np.min(np.abs(eig - p)) < 1e-9 for p in closed_loop_poles(models[key]))
    gm = r["gain_margin_upper"]
    assert _growth_rates(name, m, 0.998 * gm)[0][0] < 0 < _growth_rates(name, m, 1.002 * gm)[0][0]
    lower = r["gain_margin_lower"]  # at the link resonance: the loop fails only near K = 0
    assert _growth_rates(name, m, 2.0 * lower)[0][0] < 0 < _growth_rates(name, m, 0.5 * lower)[0][0]
    dm = r["delay_margin_samples"]
    model = models[key]
    assert _delayed_loop_growth_rate(model, 0) == pytest.approx(rates[0], rel=1e-6)
    assert _delayed_loop_growth_rate(model, math.floor(dm)) < 0
    assert _delayed_loop_growth_rate(model, math.ceil(dm)) > 0


# ---------------------------------------------------------------------- the modal link
# slow PID gains whose loop is stable on the two-mode link with 2 % modal damping (linearised
# at rest, friction off); the paper gains are not (docs/modal.md)
MODAL_GAINS = {"kp": 0.2, "ki": 0.1, "kd": 0.0}
MODAL_PLANT = ModalLink(beam_mass=0.05, modes=2, modal_damping=0.02)


@pytest.fixture(scope="module")
def modal_models():
    return loop_models("pid", MODAL_GAINS, [1.0, 0.1], plant=MODAL_PLANT)


def test_modal_margins_tend_to_the_article_s_as_the_beam_mass_vanishes(rows):
    """One mode: every margin's difference to the article's loop falls in proportion to the
    beam mass (1e-6 -> 1e-8 kg), the upper gain margin's most (it sits at 590 rad/s, where the
    gauge's g_1 - 1 = O(m_b / m) leak of the hub angle weighs most: 1 % at 1e-6 kg)."""
    fields = ("gain_margin_upper", "phase_margin_deg", "delay_margin_samples")
    fields += ("disk_margin_alpha", "ms", "mt", "gain_margin_lower")
    diffs = {}
    for beam in (1e-6, 1e-8):
        models = loop_models("pid", None, [1.0, 0.1], plant=ModalLink(beam_mass=beam, modes=1))
        assert models[0].states[:4] == (
            "plant.thm",
            "plant.wm",
            "plant.deflection[0]",
            "plant.rate[0]",
        )
        for m in models:
            r, ref = loop_margins(m), rows[("pid", m.mass_ratio)]
            assert r["stable"]
            diffs[beam, m.mass_ratio] = np.array([abs(r[f] / ref[f] - 1) for f in fields])
    for ratio in (1.0, 0.1):
        small, tiny = diffs[1e-6, ratio], diffs[1e-8, ratio]
        assert 3e-3 < small[0] < 3e-2
        assert np.all(tiny < 2e-4) and tiny[0] == pytest.approx(small[0] / 100, rel=0.05)
        assert np.all(tiny <= small / 30 + 1e-9)


def test_modal_state_names_cover_every_mode():
    models = loop_models("pid", MODAL_GAINS, [1.0], plant=ModalLink(modes=3, modal_damping=0.02))
    assert {f"plant.deflection[{i}]" for i in range(3)} <= set(models[0].states)
    assert {f"plant.rate[{i}]" for i in range(3)} <= set(models[0].states)
    assert not any("root_gain" in s for s in models[0].states)  # constant at a fixed mass


@pytest.mark.parametrize("index", [0, 1])
def test_modal_margins_agree_with_python_control_on_the_same_matrices(modal_models, index):
    model = modal_models[index]
    mine = loop_margins(model)
    # five gain crossovers: the loop rises through 1 at both modes' resonances
    assert mine["stable"] and len(mine["gain_crossovers_rad_s"]) == 5
    _agrees_with_python_control(model, mine)


def test_modal_margins_bound_the_simulator_s_own_loop_on_the_modal_link(modal_models):
    """The simulator's closed-loop map on the modal link with `realistic_plant(modal link,
    loop_gain=K)`: its poles at K = 1 contain those of the broken loop closed; stable at 0.998
    x the upper gain margin and unstable at 1.002 x."""
    model = modal_models[0]
    r = loop_margins(model)
    kw = {"gains": MODAL_GAINS, "base": MODAL_PLANT}
    rates, eig = _growth_rates("pid", 1.0, **kw)
    assert rates[0] < 0
    assert all(np.min(np.abs(eig - p)) < 1e-9 for p in closed_loop_poles(model))
    gm = r["gain_margin_upper"]
    assert 1.0 < gm < 100.0
    below, above = (
        _growth_rates("pid", 1.0, 0.998 * gm, **kw),
        _growth_rates("pid", 1.0, 1.002 * gm, **kw),
    )
    assert below[0][0] < 0 < above[0][0]
    # the paper PID is unstable on this link (two real poles outside the unit circle)
    paper = loop_margins(loop_models("pid", None, [1.0], plant=MODAL_PLANT)[0])
    assert paper == {"mass_ratio": 1.0, "stable": False, "unstable_poles": 2}


def test_cli_margins_on_the_modal_link(capsys, modal_models):
    argv = ["margins", "--controller", "pid", "--gains", "kp=0.2,ki=0.1,kd=0", "--plant", "modal"]
    argv += ["--beam-mass", "0.05", "--modes", "2", "--modal-damping", "0.02", "--x64"]
    assert cli.main([*argv, "--mass-ratio", "1", "--mass-ratio", "0.1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["plant"] == {
        "name": "modal",
        "gear_ratio": 50.0,
        "beam_mass": 0.05,
        "modes": 2,
        "modal_damping": 0.02,
    }
    for entry, model in zip(out["margins"], modal_models, strict=True):
        assert set(entry) == ENTRY_FIELDS
        _assert_same(entry, json.loads(json.dumps(loop_margins(model))))
    for bad, words in (
        (["--plant", "flexible-link", "--beam-mass", "0.05"], ("--beam-mass", "--plant modal")),
        (["--plant", "modal", "--modes", "5"], ("--modes", "1 .. 4")),
        (["--plant", "modal", "--beam-mass", "0"], ("--beam-mass", "> 0")),
        (["--plant", "modal", "--modal-damping", "1"], ("--modal-damping", "[0, 1)")),
    ):
        assert cli.main(["margins", *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and all(w in err for w in words), err


def test_an_unstable_loop_is_reported_with_its_unstable_poles(rows):
    """Paper ADRC at m = 0.1: a growing oscillation (`tests/test_stability.py`)."""
    r = rows[("adrc", 0.1)]
    rates, _ = _growth_rates("adrc", 0.1)
    assert r == {"mass_ratio": 0.1, "stable": False, "unstable_poles": int(np.sum(rates > 0))}
    assert r["unstable_poles"] == 2  # one complex pair


def test_critical_loop_gains_of_the_paper_gains(rows):
    """The published critical loop gains at S = 50; ADRC's 5.06 is 0.13 % above the loop's
    5.0535, where the simulator's own loop already grows (slowly: e-folding ~40 s)."""
    for key, published in PUBLISHED_CRITICAL_GAINS.items():
        assert rows[key]["gain_margin_upper"] == pytest.approx(published, rel=2e-3), key
    assert rows[("adrc", 1.0)]["gain_margin_upper"] == pytest.approx(5.0535, abs=5e-4)
    assert 0.01 < _growth_rates("adrc", 1.0, loop_gain=5.06)[0][0] < 0.05


# ---------------------------------------------------------------------------- simulation
SIM_MAX_DELAY = 8  # one loop-delay buffer size: one compiled program for every run


def _diverges(name, mass_ratio, gain, duration, delay=0):
    """A 0.5 rad reference step from rest, friction off, no voltage limit, S = 50: the
    nonlinear simulator run as a linear model, with the loop gain K and delay D at u."""
    scenario = fj.Scenario(
        reference=RestReference(0.5),
        disturbance=ConstantSignal(0.0),
        mass_profile=ConstantSignal(1.0),
        duration=duration,
        name="step",
    )
    config = fj.SimConfig(substeps=50, friction="off", vmax=None, forward_only=True)
    plant = realistic_plant(loop_gain=gain, loop_delay=delay, max_loop_delay=SIM_MAX_DELAY)
    return bool(
        fj.simulate(name, None, scenario, mass_ratio, plant=plant, config=config).metrics.diverged
    )


def _bisect_loop_gain(name, mass_ratio, duration, lo=1.0, hi=100.0, ratio=1.01):
    assert not _diverges(name, mass_ratio, lo, duration) and _diverges(
        name, mass_ratio, hi, duration
    )
    while hi / lo > ratio:
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if _diverges(name, mass_ratio, mid, duration) else (mid, hi)
    return math.sqrt(lo * hi)


def test_bisecting_the_loop_gain_in_simulation_finds_the_gain_margin(rows):
    """PID at m = 1 and 0.1 (one compiled program): diverged vs stable within 10 s. At m = 0.1
    the loop delay of the simulator diverges from D = ceil(delay_margin_samples) on."""
    for key in (("pid", 1.0), ("pid", 0.1)):
        found = _bisect_loop_gain(*key, duration=10.0)
        assert found == pytest.approx(rows[key]["gain_margin_upper"], rel=0.02), key
    dm = rows[("pid", 0.1)]["delay_margin_samples"]
    assert math.ceil(dm) <= SIM_MAX_DELAY
    assert not _diverges("pid", 0.1, 1.0, 10.0, delay=math.floor(dm))
    assert _diverges("pid", 0.1, 1.0, 10.0, delay=math.ceil(dm))


# ----------------------------------------------------------------------------------- CLI
def test_cli_prints_one_json_object_and_writes_the_plots(capsys, tmp_path, rows):
    bode, nyquist = tmp_path / "bode.png", tmp_path / "nyquist.png"
    argv = ["margins", "--controller", "pid", "--mass-ratio", "1", "--mass-ratio", "0.1"]
    assert cli.main([*argv, "--bode", str(bode), "--nyquist", str(nyquist)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"controller", "gains", "plant", "substeps", "ts", "dtype", "margins"}
    assert out["plant"] == {"name": "flexible-link", "gear_ratio": 50.0}
    assert out["controller"] == "pid" and out["substeps"] == 50 and out["ts"] == TS
    assert out["gains"] == {"kp": 1.3, "ki": 6.02, "kd": 0.26} and out["dtype"] == "float64"
    assert [e["mass_ratio"] for e in out["margins"]] == [1.0, 0.1]
    for entry in out["margins"]:
        assert set(entry) == ENTRY_FIELDS
        _assert_same(entry, rows[("pid", entry["mass_ratio"])])
    assert bode.stat().st_size > 20_000 and nyquist.stat().st_size > 20_000
    assert cli.main(["margins", "--controller", "sm-adrc"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["note"] == SM_NOTE and "second order" in out["note"]
    _assert_same(out["margins"][0], rows[("sm-adrc", 1.0)])
    assert (
        cli.main(["margins", "--controller", "adrc", "--mass-ratio", "1", "--mass-ratio", "0.1"])
        == 0
    )
    entry = json.loads(capsys.readouterr().out)["margins"][1]
    assert entry == {"mass_ratio": 0.1, "stable": False, "unstable_poles": 2}


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--mass-ratio", "0"], ("--mass-ratio", "> 0")),
        (["--mass-ratio-range", "1", "0.1", "3"], ("--mass-ratio-range", "HI must be >= LO")),
        (["--mass-ratio-range", "0.1", "1", "0"], ("--mass-ratio-range COUNT", ">= 1")),
        (["--mass-ratio", "1", "--mass-ratio-range", "1", "2", "2"], ("not both",)),
        (["--substeps", "0"], ("--substeps", ">= 1")),
        (["--controller", "adrc", "--gains", "wo=-1"], ("gain wo", "> 0")),
        (["--controller", "pid-dob", "--gains", "wq=2000"], ("wq", "1/Ts")),
        (["--controller", "pid", "--gains", "wc=3"], ("unknown gain 'wc'",)),
        (["--bode", "plot.pdf"], ("--bode", ".png")),
        (["--nyquist", "plot"], ("--nyquist", ".png")),
        (["--controller", "lqr"], ("--controller",)),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(argv, words, capsys):
    assert cli.main(["margins", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("flexarm: error:") and "\n" not in err
    for w in words:
        assert w in err


def test_a_plant_with_sensor_memory_or_delay_buffers_is_refused():
    with pytest.raises(ValidationError, match="plant must have ideal sensors"):
        loop_models("pid", None, [1.0], plant=realistic_plant(loop_delay=2))

"""The modal link (docs/modal.md): the beam's frequency equation and mode shapes against the
published roots and an independent finite-element model, the table against root finding, the
massless one-mode limit against the article's plant, energy conservation, batching, gradients
and `flexarm modes`."""

from __future__ import annotations

import dataclasses
import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import flexarm_jax as fj
from flexarm_jax import cli
from flexarm_jax.errors import ValidationError
from flexarm_jax.modal import ModalLink, describe_modes, stack_modal_links
from flexarm_jax.modal_beam import (
    TABLE_MU,
    frequency_equation,
    interpolate,
    modal_quantities,
    mode_shapes,
)
from flexarm_jax.plant import PLANTS

MB = 0.05  # kg, the default beam
SHORT = fj.make_scenario("tracking", duration=2.5)
SHORT_CFG = fj.SimConfig(substeps=5, friction="smooth")
# slow PID gains that survive the two-mode link with 2 % damping (the paper gains do not)
SLOW_PID = {"kp": 0.2, "ki": 1.0, "kd": 0.0}
DAMPED = ModalLink(modes=2, modal_damping=0.02)


# ------------------------------------------------------------------------- the beam alone
def test_roots_and_root_torque_gains_are_the_published_ones():
    roots = {0.1: (1.723, 4.400), 1.0: (1.248, 4.031), 18.0: (0.637, 3.933)}
    gains = {0.1: (1.12, -9.8), 1.0: (1.03, -35.7)}
    for mu, (x1, x2) in roots.items():
        q = modal_quantities(mu, 4)
        np.testing.assert_allclose(q.beta_l[:2], [x1, x2], atol=6e-4)
        # they are roots (relative to the size of the equation's terms) and no root is missed:
        # the equation changes sign on a fine grid exactly once near each of them
        x = q.beta_l
        assert np.all(np.abs(frequency_equation(x, mu)) < 1e-9 * (1 + mu * x) * np.cosh(x))
        grid = np.linspace(1e-6, x[-1] + 1.0, 200001)
        f = frequency_equation(grid, mu)
        changes = grid[1:][np.sign(f[1:]) != np.sign(f[:-1])]
        np.testing.assert_allclose(changes, x, atol=1e-4)
        if mu in gains:
            g1, g2 = gains[mu]
            assert q.root_torque_gain[0] == pytest.approx(g1, abs=0.005)
            assert q.root_torque_gain[1] == pytest.approx(g2, abs=0.05)


@pytest.mark.parametrize("mu", [0.1, 1.0, 18.0])
def test_mode_shapes_are_mass_normalised_and_root_moment_is_omega2_gamma(mu):
    """int rho phi_i phi_j + m phi_i(L) phi_j(L) = delta_ij and EI phi_i''(0) = omega_i^2 gamma_i
    (psi_i''(0) = x_i^4 Gamma_i in units of xi = x / L), by an independent quadrature."""
    s = mode_shapes(mu, 4)
    xi, w = np.polynomial.legendre.leggauss(200)
    xi, w = 0.5 * (xi + 1), 0.5 * w
    psi = s.shape(xi)
    tip = s.shape(1.0)
    gram = (psi * w) @ psi.T + mu * np.outer(tip, tip)
    np.testing.assert_allclose(gram, np.eye(4), atol=1e-10)
    gamma = psi @ (w * xi) + mu * tip
    np.testing.assert_allclose(s.curvature(0.0), s.beta_l**4 * gamma, rtol=1e-7)
    assert np.all(np.abs(s.curvature(1.0)) < 1e-8 * np.cosh(s.beta_l))  # no moment at the tip
    # the tip participations sum to 1 over all modes (4 of them: to 2 %, the rest is small)
    assert 0.98 < np.sum(s.tip_participation) <= 1.0 + 1e-12


def test_static_compliance_converges_to_the_cantilever():
    """sum_i phi_i(L)^2 / omega_i^2 -> L^3 / (3 EI): 1.5 % below at N = 1, 0.13 % at N = 2."""
    plant = ModalLink(modes=4)
    length, ei = plant.link_length, plant.flexural_rigidity
    s = mode_shapes(0.1 * plant.nominal_tip_mass / MB, 4)
    omega = np.array(describe_modes(plant, [0.1])[0]["omega"])
    tip = s.tip / math.sqrt(MB)  # phi_i(L), 1/sqrt(kg)
    ratio = np.cumsum(tip**2 / omega**2) / (length**3 / (3 * ei))
    assert 1 - ratio[0] == pytest.approx(0.0147, abs=0.0005)
    assert 1 - ratio[1] == pytest.approx(0.00131, abs=0.00005)
    assert np.all(np.diff(ratio) > 0) and 0 < 1 - ratio[3] < 1e-4


def _fe_matrices(mass_ratio, elements=40):
    """Euler-Bernoulli beam elements (cubic Hermite, consistent mass) of the 0.05 kg beam,
    clamped root, lumped tip mass: stiffness K, mass M and the nodal deflections of a unit hub
    rotation (dofs: deflection and slope of nodes 1..elements)."""
    plant = ModalLink()
    length, ei = plant.link_length, plant.flexural_rigidity
    le, rho = length / elements, MB / length
    k = (ei / le**3) * np.array(
        [
            [12, 6 * le, -12, 6 * le],
            [6 * le, 4 * le**2, -6 * le, 2 * le**2],
            [-12, -6 * le, 12, -6 * le],
            [6 * le, 2 * le**2, -6 * le, 4 * le**2],
        ]
    )
    m = (rho * le / 420) * np.array(
        [
            [156, 22 * le, 54, -13 * le],
            [22 * le, 4 * le**2, 13 * le, -3 * le**2],
            [54, 13 * le, 156, -22 * le],
            [-13 * le, -3 * le**2, -22 * le, 4 * le**2],
        ]
    )
    size = 2 * (elements + 1)
    kk, mm = np.zeros((size, size)), np.zeros((size, size))
    for e in range(elements):
        sl = slice(2 * e, 2 * e + 4)
        kk[sl, sl] += k
        mm[sl, sl] += m
    mm[-2, -2] += mass_ratio * plant.nominal_tip_mass
    rigid = np.zeros(size - 2)
    rigid[0::2] = le * np.arange(1, elements + 1)
    rigid[1::2] = 1.0
    return kk[2:, 2:], mm[2:, 2:], rigid  # clamped: no root deflection or slope


def _finite_elements(mass_ratio):
    """The finite-element model's frequencies (rad/s), tip participations and root-torque
    gains, from its mass-normalised modes."""
    plant = ModalLink()
    kk, mm, rigid = _fe_matrices(mass_ratio)
    lam, vec = scipy.linalg.eigh(kk, mm)  # vec.T mm vec = I
    gamma = rigid @ mm @ vec
    tip = vec[-2]
    length = plant.link_length
    return np.sqrt(lam), gamma * tip / length, lam * gamma * length / (tip * plant.link_stiffness)


@pytest.mark.parametrize("ratio", [0.1, 1.0, 18.0])
def test_finite_element_model_agrees_on_the_first_two_modes(ratio):
    omega_fe, pi_fe, g_fe = _finite_elements(ratio)
    row = describe_modes(ModalLink(modes=2), [ratio])[0]
    np.testing.assert_allclose(row["omega"], omega_fe[:2], rtol=1e-3)
    np.testing.assert_allclose(row["tip_participation"], pi_fe[:2], rtol=1e-3)
    np.testing.assert_allclose(row["root_torque_gain"], g_fe[:2], rtol=1e-3)
    # the plant's table gives the same frequencies
    np.testing.assert_allclose(ModalLink(modes=2).omega(ratio), omega_fe[:2], rtol=1e-3)


def _fe_motor_run(plant, mass_ratio, voltage, h, samples, every):
    """The motor (friction: viscous only) driving the finite-element beam, the voltage held over
    each step h, integrated exactly (matrix exponential): the tip angle and the gauge's
    reconstruction thm/n - coup/c every ``every`` steps, coup = n k V - n^2 v thh' - J n^2 thh''
    (the hub's balance)."""
    kk, mm, rigid = _fe_matrices(mass_ratio)
    n, j, v, k = plant.gear_ratio, plant.motor_inertia, plant.viscous_friction, plant.motor_constant
    size = len(rigid) + 1  # hub angle thh, then the beam's relative dofs
    mass = np.zeros((size, size))
    mass[0, 0] = j * n**2 + rigid @ mm @ rigid
    mass[0, 1:] = mass[1:, 0] = mm @ rigid
    mass[1:, 1:] = mm
    stiff, damp = np.zeros((size, size)), np.zeros((size, size))
    stiff[1:, 1:], damp[0, 0] = kk, n**2 * v
    inv = np.linalg.inv(mass)
    a = np.block([[np.zeros((size, size)), np.eye(size)], [-inv @ stiff, -inv @ damp]])
    aug = np.zeros((2 * size + 1, 2 * size + 1))
    aug[: 2 * size, : 2 * size] = a * h
    aug[size : 2 * size, -1] = inv[:, 0] * n * k * h
    step = scipy.linalg.expm(aug)
    x, tip, gauge = np.zeros(2 * size), [], []
    for i in range(samples * every):
        x = step[: 2 * size, : 2 * size] @ x + step[: 2 * size, -1] * voltage[i]
        if (i + 1) % every == 0:
            q, qd = x[:size], x[size:]
            acc = inv @ (np.eye(size)[0] * n * k * voltage[i] - stiff @ q - damp @ qd)
            coup = n * k * voltage[i] - n**2 * v * qd[0] - j * n**2 * acc[0]
            tip.append(q[0] + q[-2] / plant.link_length)
            gauge.append(q[0] - coup / plant.link_stiffness)
    return np.array(tip), np.array(gauge)


@functools.partial(jax.jit, static_argnames=("config",))
def _driven(plant, voltage, mass_ratio, config):
    """The plant driven by a voltage held over each substep: tip angle and measured tip angle
    after every substep."""
    h = config.ts / config.substeps

    def step(s, v):
        s = plant.substep(config, s, v, mass_ratio, 0.0, h)
        return s, (plant.tip_angle(s), plant.measure(s).tip_angle)

    return jax.lax.scan(step, plant.init(), voltage)[1]


def test_motor_driven_link_agrees_with_a_finite_element_simulation():
    """0.5 sin(60 t) V for 0.5 s (60 rad/s, near mode 2) at tip mass m0, friction off except
    the viscous term: the tip angle and the strain gauge's reconstruction of it agree with the
    finite-element model, closer with more modes. The gauge overstates the tip by ~50 %."""
    cfg = fj.SimConfig(substeps=50, friction="off")
    h, every, samples = cfg.ts / cfg.substeps, cfg.substeps, 500
    voltage = 0.5 * np.sin(60.0 * h * np.arange(samples * every))
    tip_fe, gauge_fe = _fe_motor_run(ModalLink(), 1.0, voltage, h, samples, every)
    assert np.max(np.abs(gauge_fe)) > 1.4 * np.max(np.abs(tip_fe))
    errors = []
    for modes in (2, 4):
        tip, gauge = (
            np.asarray(a)[every - 1 :: every]
            for a in _driven(ModalLink(modes=modes, coulomb_friction=0.0), voltage, 1.0, cfg)
        )
        pairs = ((tip, tip_fe), (gauge, gauge_fe))
        errors.append([np.max(np.abs(a - b)) / np.max(np.abs(b)) for a, b in pairs])
    (_, gauge2), (tip4, gauge4) = errors
    assert tip4 < 2e-4 and gauge4 < 3e-3
    assert gauge2 < 0.03 and gauge4 < gauge2 / 3


def test_table_agrees_with_root_finding():
    rng = np.random.default_rng(1)
    lo, hi = TABLE_MU
    mus = np.concatenate([np.exp(rng.uniform(np.log(1e-3), np.log(1e10), 60)), [lo, hi]])
    beyond = np.array([1e-7, 1e-6, 3e10, 1e12, 1e13])
    table = jax.jit(jax.vmap(lambda mu: interpolate(mu, 4)))
    for points, tol in ((mus, 1e-6), (beyond, 1e-4)):
        q = modal_quantities(points, 4)
        x4, pi, g = (np.asarray(a) for a in table(jnp.asarray(points)))
        np.testing.assert_allclose(x4, q.beta_l**4, rtol=tol)
        np.testing.assert_allclose(pi, q.tip_participation, rtol=tol)
        np.testing.assert_allclose(g, q.root_torque_gain, rtol=tol)


def test_first_frequency_tends_to_the_article_omega0():
    """omega_1 -> sqrt(c / (m L^2)) as the beam's mass -> 0, by about (33/140) m_b / (2 m)."""
    for ratio in (0.1, 1.0, 18.0):
        omega0 = math.sqrt(fj.PAPER_PLANT.omega0_squared(ratio))
        m = ratio * fj.PAPER_PLANT.nominal_tip_mass
        for mb in (1e-5, 1e-6, 1e-7):
            plant = ModalLink(beam_mass=mb, modes=1)
            for omega1 in (describe_modes(plant, [ratio])[0]["omega"][0], plant.omega(ratio)[0]):
                rel = 1 - float(omega1) / omega0
                assert rel == pytest.approx((33 / 140) * mb / (2 * m), rel=0.01)


# ------------------------------------------------------------------- the plant in the loop
@pytest.mark.parametrize("scenario", ["tracking", "varying-mass"])
def test_one_mode_massless_limit_is_the_article_plant(scenario):
    """Paper PID, friction off, S = 10, float64, 15 s: the IAE difference to the article's
    plant falls in proportion to the beam mass, below 1e-6 relative at 1e-9 kg."""
    cfg = fj.SimConfig(substeps=10, friction="off")
    ref = float(fj.simulate("pid", None, scenario, 1.0, config=cfg).metrics.iae)
    masses = np.array([1e-4, 1e-6, 1e-9])
    plants = stack_modal_links([ModalLink(beam_mass=b, modes=1) for b in masses])
    res = fj.simulate_batch(
        "pid", None, scenario, [1.0], plant=plants, plants_batched=True, config=cfg
    )
    assert not np.any(res.metrics.diverged)
    rel = np.abs(np.asarray(res.metrics.iae) / ref - 1)
    assert rel[0] / rel[1] == pytest.approx(100.0, rel=0.05)
    assert rel[2] < 1e-6 and rel[2] < rel[1] / 100
    assert rel[0] > 1e-7  # the beam's mass does change the result


def test_one_mode_massless_limit_with_the_ideal_inner_loop_is_the_article_plant():
    cfg = fj.SimConfig(substeps=2, inner_loop="ideal")
    ref = float(fj.simulate("adrc", None, SHORT, 1.0, config=cfg).metrics.iae)
    plant = ModalLink(beam_mass=1e-9, modes=1)
    res = fj.simulate("adrc", None, SHORT, 1.0, plant=plant, config=cfg).metrics
    assert float(res.iae) == pytest.approx(ref, rel=1e-7)


def test_coupling_torque_and_tip_angle_of_the_massless_link_are_the_article_ones():
    plant = ModalLink(beam_mass=1e-9, modes=1)
    state = plant.init()._replace(
        thm=jnp.asarray(2.0), deflection=jnp.asarray([0.01]), rate=jnp.asarray([0.3])
    )
    thh, tht = 2.0 / plant.gear_ratio, 2.0 / plant.gear_ratio + 0.01
    assert float(plant.tip_angle(state)) == pytest.approx(tht, rel=1e-15)
    coup = float(plant.coupling_torque(state))
    assert coup == pytest.approx(plant.link_stiffness * (thh - tht), rel=1e-7)
    meas = plant.measure(state)
    assert float(meas.tip_angle) == pytest.approx(tht, rel=1e-7)


@functools.partial(jax.jit, static_argnames=("config", "chunk"))
def _substeps(plant, state, ratio, disturbance, config, chunk):
    """30 x ``chunk`` substeps of the plant alone (held input 0): the final state and the
    energy after each chunk."""
    h = config.ts / config.substeps

    def inner(s, _):
        return plant.substep(config, s, 0.0, ratio, disturbance, h), None

    def outer(s, _):
        s, _ = jax.lax.scan(inner, s, None, length=chunk)
        return s, plant.energy(s, ratio)

    return jax.lax.scan(outer, state, None, length=30)


def _free_run(plant, ratio, seconds, config, disturbance=0.0):
    """The plant alone (no voltage) over ``seconds`` from a deflected, rotating state: its
    initial energy, its energy at 30 instants and the final state."""
    state = plant.init()._replace(
        wm=jnp.asarray(2.0), deflection=0.01 * 0.3 ** jnp.arange(plant.modes)
    )
    chunk = round(seconds * config.substeps / config.ts) // 30
    final, energy = _substeps(plant, state, ratio, disturbance, config=config, chunk=chunk)
    return float(plant.energy(state, ratio)), np.asarray(energy), final


def test_energy_is_conserved_without_friction_damping_and_voltage():
    """Three modes (two integrated exactly), tip mass 0.1 m0, 15 s at S = 200: constant to 1e-3.
    (The article's update is not symplectic: the energy drifts by O(h), 0.2 % at S = 50 from this
    state, as on the massless one-mode link.)"""
    plant = ModalLink(modes=3, viscous_friction=0.0, coulomb_friction=0.0)
    cfg = fj.SimConfig(substeps=200, friction="off")
    e0, energy, _ = _free_run(plant, 0.1, 15.0, cfg)
    assert np.max(np.abs(energy / e0 - 1)) < 1e-3
    # the modes carry energy and exchange it (not a trivially constant state)
    damped = dataclasses.replace(plant, modal_damping=0.02)
    e0_d, energy_d, _ = _free_run(damped, 0.1, 15.0, cfg)
    assert e0_d == e0 and energy_d[-1] < 0.9 * e0


def test_static_deflection_under_a_tip_force_is_the_article_d():
    """Hub held (ideal inner loop at u = 0), heavily damped, constant d: the tip settles at
    -d (sum_i pi_i / g_i = the static compliance, 0.13 % short with two modes) and the root
    moment at c d sum_i pi_i (the moment F L of the tip force F = -c d / L)."""
    plant = ModalLink(modes=2, modal_damping=0.5)
    cfg = fj.SimConfig(substeps=2, inner_loop="ideal", friction="off")
    _, _, final = _free_run(plant, 0.1, 4.0, cfg, disturbance=0.02)
    q = modal_quantities(0.1 * plant.nominal_tip_mass / MB, 2)
    tip = float(plant.tip_angle(final)) - float(final.thm) / plant.gear_ratio
    assert tip == pytest.approx(-0.02 * np.sum(q.tip_participation / q.root_torque_gain), rel=1e-6)
    assert tip == pytest.approx(-0.02, rel=2e-3)
    coup = float(plant.coupling_torque(final))
    assert coup == pytest.approx(plant.link_stiffness * 0.02 * np.sum(q.tip_participation), 1e-6)


def test_stiff_high_modes_of_a_very_light_beam_are_integrated_exactly():
    """A 1e-8 kg beam with 4 modes at S = 5: omega_4 h is about 200 (an explicit update would
    explode); the high modes barely participate, so the run is the article's."""
    plant = ModalLink(beam_mass=1e-8, modes=4)
    assert float(plant.omega(1.0)[3]) * SHORT_CFG.ts / SHORT_CFG.substeps > 150
    ref = float(fj.simulate("pid", None, SHORT, 1.0, config=SHORT_CFG).metrics.iae)
    res = fj.simulate("pid", None, SHORT, 1.0, plant=plant, config=SHORT_CFG).metrics
    assert not bool(res.diverged)
    assert float(res.iae) == pytest.approx(ref, rel=1e-8)


def test_a_real_beam_changes_the_loop_and_the_paper_pid_does_not_survive_it():
    cfg = fj.SimConfig(substeps=5, friction="smooth")
    article = fj.simulate("pid", None, SHORT, 1.0, config=cfg).metrics
    modal = fj.simulate("pid", None, SHORT, 1.0, plant=ModalLink(), config=cfg).metrics
    assert not bool(article.diverged) and bool(modal.diverged)
    slow = fj.simulate("pid", SLOW_PID, SHORT, 1.0, plant=DAMPED, config=cfg).metrics
    assert not bool(slow.diverged)


def test_vmap_over_beam_masses_mass_ratios_and_gains_equals_a_loop():
    masses = [0.015, 0.05, 0.11]
    plants = [dataclasses.replace(DAMPED, beam_mass=b) for b in masses]
    batch = fj.simulate_batch(
        "pid",
        SLOW_PID,
        SHORT,
        [1.0],
        plant=stack_modal_links(plants),
        plants_batched=True,
        config=SHORT_CFG,
    ).metrics
    loop = [fj.simulate("pid", SLOW_PID, SHORT, 1.0, plant=p, config=SHORT_CFG) for p in plants]
    for name in ("iae", "max_abs_error", "rms_voltage", "diverged"):
        want = [float(getattr(r.metrics, name)) for r in loop]
        np.testing.assert_allclose(getattr(batch, name), want, rtol=1e-12, err_msg=name)
    assert len(set(np.asarray(batch.iae).tolist())) == 3  # the beam mass matters
    # over mass ratios, and gains batched per run
    ratios = np.array([0.5, 1.0, 4.0])
    gains = fj.PIDGains(kp=jnp.array([0.1, 0.2, 0.2]), ki=jnp.full(3, 1.0), kd=jnp.zeros(3))
    gb = fj.simulate_batch(
        "pid", gains, SHORT, ratios, gains_batched=True, plant=DAMPED, config=SHORT_CFG
    ).metrics
    one = fj.simulate("pid", SLOW_PID, SHORT, 4.0, plant=DAMPED, config=SHORT_CFG).metrics
    assert float(gb.iae[2]) == pytest.approx(float(one.iae), rel=1e-12)
    assert float(gb.iae[1]) == pytest.approx(float(loop[1].metrics.iae), rel=1e-12)


def test_gradient_wrt_a_gain_and_the_beam_mass_matches_finite_differences():
    def iae(kp, beam_mass):
        plant = dataclasses.replace(DAMPED, beam_mass=beam_mass)
        gains = {**SLOW_PID, "kp": kp}
        return fj.simulate("pid", gains, SHORT, 1.0, plant=plant, config=SHORT_CFG).metrics.iae

    grad = jax.grad(iae, argnums=(0, 1))(0.2, MB)
    for i, x in enumerate((0.2, MB)):
        step = 1e-4 * x
        args = [0.2, MB]
        args[i] = x + step
        up = float(iae(*args))
        args[i] = x - step
        fd = (up - float(iae(*args))) / (2 * step)
        assert float(grad[i]) == pytest.approx(fd, rel=1e-6)
        assert abs(fd) > 1e-3


def test_parameters_are_validated_with_their_range():
    with pytest.raises(ValidationError, match=r"modes must be an integer in 1 \.\. 4; got 5"):
        ModalLink(modes=5)
    cases = {
        "beam_mass": (0.0, "beam_mass must be finite and > 0"),
        "modal_damping": (1.0, r"modal_damping must be finite and >= 0 and < 1"),
        "link_stiffness": (-1.0, "link_stiffness must be finite and > 0"),
        "coulomb_friction": (float("nan"), "coulomb_friction must be finite and >= 0"),
    }
    for field, (value, message) in cases.items():
        with pytest.raises(ValidationError, match=message):
            fj.simulate("pid", None, SHORT, 1.0, plant=ModalLink(**{field: value}))
    with pytest.raises(ValidationError, match="mass_ratios must be finite and > 0"):
        describe_modes(ModalLink(), [1.0, -2.0])
    assert PLANTS["modal"] is ModalLink


# ------------------------------------------------------------------------------- the CLI
def test_cli_modes_prints_the_modal_parameters(capsys, tmp_path):
    plot = tmp_path / "modes.png"
    argv = ["modes", "--beam-mass", "0.05", "--modes", "3", "--plot", str(plot)]
    assert cli.main([*argv, "--mass-ratio", "0.1", "--mass-ratio", "1", "--mass-ratio", "18"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["beam_mass"] == 0.05 and out["modes"] == 3
    rows = out["mass_ratios"]
    assert [r["mass_ratio"] for r in rows] == [0.1, 1.0, 18.0]
    keys = {"mass_ratio", "omega", "beta_L", "tip_participation", "root_torque_gain", "omega0"}
    assert all(set(r) == keys for r in rows)
    assert all(len(r[k]) == 3 for r in rows for k in keys - {"mass_ratio", "omega0"})
    assert rows[1]["beta_L"][:2] == pytest.approx([1.248, 4.031], abs=6e-4)
    assert rows[1]["omega0"] == pytest.approx(fj.nominal_omega0())
    assert 67 < rows[2]["omega"][1] < rows[1]["omega"][1] < rows[0]["omega"][1] < 85
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main(["modes", "--mass-ratio-range", "0.1", "18", "5"]) == 0
    rows = json.loads(capsys.readouterr().out)["mass_ratios"]
    assert len(rows) == 5 and rows[-1]["mass_ratio"] == pytest.approx(18.0)
    assert len(rows[0]["omega"]) == 2  # default: two modes


@pytest.mark.parametrize(
    "argv, option",
    [
        (["--modes", "0"], "--modes"),
        (["--modes", "5"], "--modes"),
        (["--beam-mass", "0"], "--beam-mass"),
        (["--mass-ratio", "-1"], "--mass-ratio"),
        (["--mass-ratio-range", "1", "0.1", "3"], "--mass-ratio-range"),
        (["--mass-ratio", "1", "--mass-ratio-range", "0.1", "1", "3"], "--mass-ratio-range"),
        (["--plot", "modes.jpg"], "--plot"),
    ],
)
def test_cli_modes_bad_input_exits_2_naming_the_option(argv, option, capsys):
    assert cli.main(["modes", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and option in err


def test_cli_simulate_takes_the_modal_plant_and_its_options(capsys):
    argv = ["simulate", "--plant", "modal", "--beam-mass", "0.11", "--modes", "2"]
    argv += ["--modal-damping", "0.02", "--controller", "pid", "--gains", "kp=0.2,ki=1,kd=0"]
    argv += ["--duration", "2.5", "--substeps", "5", "--friction", "smooth", "--x64"]
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    plant = dataclasses.replace(DAMPED, beam_mass=0.11)
    ref = fj.simulate("pid", SLOW_PID, SHORT, 1.0, plant=plant, config=SHORT_CFG).metrics
    assert out["iae"] == pytest.approx(float(ref.iae), rel=1e-12)
    for bad, option in (
        (["--plant", "flexible-link", "--beam-mass", "0.1"], "--beam-mass"),
        (["--plant", "modal", "--modal-damping", "1"], "--modal-damping"),
        (["--plant", "modal", "--modes", "7"], "--modes"),
        (["--plant", "modal", "--encoder-counts", "-1"], "--encoder-counts"),
    ):
        assert cli.main(["simulate", *bad]) == 2
        assert option in capsys.readouterr().err

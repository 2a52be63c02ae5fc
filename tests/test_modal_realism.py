"""Realism options on the modal link (docs/modal.md#realism-options-on-the-modal-link): neutral
options are the bare link bit for bit, a stiffness scale is a stiffer beam read with the
nominal c, a loop gain is scaled PID gains, mixed batches equal single runs, and the tuner's
cases and the CLI wrap the modal link."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import metrics_close, metrics_equal

import flexarm_jax as fj
from flexarm_jax import cli
from flexarm_jax.errors import ValidationError
from flexarm_jax.modal import ModalLink, stack_modal_links
from flexarm_jax.plant import Measurement, Plant
from flexarm_jax.realism import RealisticPlant, check_base, realistic_plant, stack_plants

MB = 0.05  # kg, the default beam
SHORT = fj.make_scenario("tracking", duration=2.5)
SHORT_CFG = fj.SimConfig(substeps=5, friction="smooth")
# slow PID gains that survive the two-mode link with 2 % damping (the paper gains do not)
SLOW_PID = {"kp": 0.2, "ki": 1.0, "kd": 0.0}
DAMPED = ModalLink(modes=2, modal_damping=0.02)


# -------------------------------------------------------------- realism on the modal link


@pytest.mark.parametrize("name, gains", [("pid", SLOW_PID), ("adrc", None)])
def test_neutral_realism_options_on_the_modal_link_are_the_bare_link_bit_for_bit(name, gains):
    scenario = fj.make_scenario("varying-mass", duration=2.5)
    ref = fj.simulate(name, gains, scenario, 0.3, plant=DAMPED, config=SHORT_CFG).metrics
    for plant in (
        realistic_plant(DAMPED),
        realistic_plant(DAMPED, max_delay=3, seed=5),
        realistic_plant(DAMPED, loop_gain=1.0, loop_delay=0, max_loop_delay=2),
    ):
        got = fj.simulate(name, gains, scenario, 0.3, plant=plant, config=SHORT_CFG).metrics
        assert metrics_equal(got, ref)
    masses = [0.015, 0.05, 0.11]
    bare = stack_modal_links([dataclasses.replace(DAMPED, beam_mass=b) for b in masses])
    wrapped = stack_plants(
        [realistic_plant(dataclasses.replace(DAMPED, beam_mass=b), max_delay=2) for b in masses]
    )
    kw = {"plants_batched": True, "config": SHORT_CFG}
    ref = fj.simulate_batch(name, gains, scenario, [0.3], plant=bare, **kw).metrics
    metrics_close(fj.simulate_batch(name, gains, scenario, [0.3], plant=wrapped, **kw).metrics, ref)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _StifferLink(ModalLink):
    """A modal link whose true c is ``link_stiffness`` while its gauge reconstruction uses
    ``nominal_stiffness``: what a stiffness mismatch on the modal link must be."""

    nominal_stiffness: float = 1.395

    def measure(self, state):
        coup = -self.link_stiffness * jnp.sum(state.root_gain * state.deflection)
        tip = state.thm / self.gear_ratio - coup / self.nominal_stiffness
        return Measurement(state.thm, state.wm, coup, tip)


@pytest.mark.parametrize("scale", [0.9, 1.1])
def test_a_stiffness_scale_on_the_modal_link_is_a_stiffer_beam_read_with_the_nominal_c(scale):
    c = DAMPED.link_stiffness
    true = _StifferLink(modes=2, modal_damping=0.02, link_stiffness=scale * c, nominal_stiffness=c)
    plant = realistic_plant(DAMPED, stiffness_scale=scale)
    # every modal frequency scales with sqrt(scale): EI = c L / 3 is scaled
    np.testing.assert_allclose(
        np.asarray(plant.true_plant().omega(0.5)), math.sqrt(scale) * DAMPED.omega(0.5), 1e-14
    )
    state = plant.init()
    state = state._replace(
        plant=state.plant._replace(thm=jnp.float64(0.4), deflection=jnp.array([0.01, -1e-4]))
    )
    g = np.asarray(state.plant.root_gain)
    coup = -scale * c * (g[0] * 0.01 - g[1] * 1e-4)
    meas = plant.measure(state)
    assert float(meas.coupling_torque) == pytest.approx(coup, rel=1e-14)
    assert float(meas.tip_angle) == pytest.approx(0.4 / 50 - coup / c, rel=1e-14)
    assert float(plant.tip_angle(state)) == pytest.approx(0.4 / 50 + 0.01 - 1e-4, rel=1e-14)
    a = fj.simulate("pid", SLOW_PID, SHORT, 0.5, plant=plant, config=SHORT_CFG, trace=True)
    b = fj.simulate("pid", SLOW_PID, SHORT, 0.5, plant=true, config=SHORT_CFG, trace=True)
    for x, y in zip(a.metrics, b.metrics, strict=True):
        assert float(x) == pytest.approx(float(y), rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(
        np.asarray(a.trace.theta_t), np.asarray(b.trace.theta_t), 1e-12, 1e-15
    )
    nominal = fj.simulate("pid", SLOW_PID, SHORT, 0.5, plant=DAMPED, config=SHORT_CFG).metrics
    assert abs(float(a.metrics.iae) / float(nominal.iae) - 1) > 1e-4  # the mismatch acts


@pytest.mark.parametrize("gain", [0.5, 2.0])
def test_a_loop_gain_on_the_modal_link_equals_pid_with_its_gains_scaled(gain):
    """PID is linear in its gains, so a loop gain K at u on the modal link gives the run of the
    bare modal link under K x the gains: the same errors and voltages (the limit active)."""
    config = fj.SimConfig(substeps=5, friction="smooth", vmax=0.3)
    scaled = {k: gain * v for k, v in SLOW_PID.items()}
    a = fj.simulate(
        "pid",
        SLOW_PID,
        SHORT,
        plant=realistic_plant(DAMPED, loop_gain=gain),
        config=config,
        trace=True,
    )
    b = fj.simulate("pid", scaled, SHORT, plant=DAMPED, config=config, trace=True)
    for name in ("iae", "max_abs_error", "max_abs_voltage", "rms_voltage", "time_saturated"):
        x, y = float(getattr(a.metrics, name)), float(getattr(b.metrics, name))
        assert x == pytest.approx(y, rel=1e-9, abs=1e-15), name
    assert float(b.metrics.time_saturated) > 0.01  # the limit was active
    np.testing.assert_allclose(np.asarray(a.trace.error), np.asarray(b.trace.error), 1e-9, 1e-13)
    np.testing.assert_allclose(gain * np.asarray(a.trace.u), np.asarray(b.trace.u), 1e-9, 1e-13)


def test_a_batch_of_modal_links_with_mixed_realism_equals_single_runs():
    settings = [
        (0.015, {}),
        (0.05, {"encoder_counts": 4096, "gauge_noise": 1e-3, "delay_samples": 1, "seed": 3}),
        (0.05, {"stiffness_scale": 1.1, "inertia_scale": 0.8, "friction_scale": 2.0}),
        (0.11, {"loop_gain": 0.5, "loop_delay": 2, "stream": 1}),
        (0.11, {"gauge_noise": 1e-3, "delay_samples": 2, "seed": 3}),
    ]
    plants = [realistic_plant(dataclasses.replace(DAMPED, beam_mass=b), **o) for b, o in settings]
    batch = fj.simulate_batch(
        "pid",
        SLOW_PID,
        SHORT,
        [1.0],
        plant=stack_plants(plants),
        plants_batched=True,
        config=SHORT_CFG,
    ).metrics
    assert len(set(np.asarray(batch.iae).tolist())) == len(settings)
    for i, plant in enumerate(plants):
        one = fj.simulate("pid", SLOW_PID, SHORT, plant=plant, config=SHORT_CFG).metrics
        metrics_close(jax.tree.map(lambda x, i=i: x[i], batch), one)
    with pytest.raises(ValidationError, match="modes must match"):
        stack_plants([plants[0], realistic_plant(ModalLink(modes=3))])
    with pytest.raises(ValidationError, match="one class"):
        stack_plants([plants[0], realistic_plant()])


def test_realism_wraps_only_plants_with_the_motor_and_link_fields():
    @dataclasses.dataclass(frozen=True)
    class Bare(Plant):
        def init(self):
            return ()

        def measure(self, state):
            return ()

        def actuate(self, config, inner, meas, u, ts):
            return u, 0.0, 0.0, inner

        def substep(self, config, state, hold, mass_ratio, d, h):
            return state

        def tip_angle(self, state):
            return 0.0

        def motor_angle(self, state):
            return 0.0

    check_base(ModalLink())
    with pytest.raises(ValidationError, match=r"Bare lacks motor_inertia, .*coupling_torque"):
        realistic_plant(Bare(), gauge_noise=1e-3)
    with pytest.raises(ValidationError, match="base must be a plant without realism"):
        realistic_plant(realistic_plant(ModalLink()), delay_samples=1)
    with pytest.raises(ValidationError, match="beam_mass must be finite and > 0"):
        fj.simulate("pid", None, SHORT, plant=realistic_plant(ModalLink(beam_mass=-1.0)))
    assert isinstance(realistic_plant(ModalLink(), loop_gain=2.0), RealisticPlant)


def test_the_tuner_s_cases_with_realism_wrap_the_modal_link():
    from flexarm_jax.tuning.evaluate import Case, case_arrays

    noisy = (("gauge_noise", 1e-3), ("seed", 1))
    cases = [
        Case("tracking", 1.0, realism=noisy, plant="modal"),
        Case("tracking", 0.3, stiffness=1.1, plant="modal"),
    ]
    _, ratios, plant = case_arrays(cases, 2.5)
    assert isinstance(plant, RealisticPlant) and isinstance(plant.base, ModalLink)
    np.testing.assert_array_equal(ratios, [1.0, 0.3])
    c = ModalLink().link_stiffness
    np.testing.assert_array_equal(plant.base.link_stiffness, [c, 1.1 * c])
    np.testing.assert_array_equal(plant.base.beam_mass, [MB, MB])
    np.testing.assert_array_equal(plant.gauge_noise, [1e-3, 0.0])
    np.testing.assert_array_equal(plant.seed, [1, 0])


def test_cli_realism_options_wrap_the_modal_link_in_every_command(capsys):
    common = ["--controller", "pid", "--gains", "kp=0.2,ki=1,kd=0", "--plant", "modal"]
    common += ["--modal-damping", "0.02", "--duration", "2.5", "--substeps", "5"]
    common += ["--friction", "smooth", "--x64", "--gauge-noise", "1e-3", "--seed", "2"]
    common += ["--stiffness-scale", "1.1", "--loop-delay", "1"]
    plant = realistic_plant(DAMPED, gauge_noise=1e-3, seed=2, stiffness_scale=1.1, loop_delay=1)
    ref = fj.simulate("pid", SLOW_PID, SHORT, 1.0, plant=plant, config=SHORT_CFG).metrics
    bare = fj.simulate("pid", SLOW_PID, SHORT, 1.0, plant=DAMPED, config=SHORT_CFG).metrics
    assert float(ref.iae) != float(bare.iae)
    for argv in (
        ["simulate", *common],
        ["grad", *common],
        ["sweep", *common, "--mass-ratios", "1", "--no-progress", "--devices", "1"],
    ):
        assert cli.main(argv) == 0, argv[0]
        out = json.loads(capsys.readouterr().out)
        iae = (out[0] if isinstance(out, list) else out)["iae"]
        assert iae == pytest.approx(float(ref.iae), rel=1e-9), argv[0]

"""The extension points, shown from outside the library: a fifth controller and a second plant
defined in this file only, run through `simulate`, `simulate_batch`, a sweep, the CLI's
evaluation path and a short tuning run (docs/architecture.md has the recipes)."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax import cli
from flexarm_jax.controllers import CONTROLLERS, Controller, register_controller
from flexarm_jax.plant import PLANTS, Plant, coulomb_step, float_zero, register_plant
from flexarm_jax.sweep import grid_axis, sweep_grid

SHORT = 2.5  # s: the start of the move (1 s) and the first mass change (2 s)
W0SQ = fj.PAPER_PLANT.omega0_squared(1.0)  # rad^2/s^2, nominal link


# ------------------------------------------------------------- a fifth controller: PD + FF
class PDFFGains(NamedTuple):
    """PD on the tip error plus feed-forward: u = r + kff ddr + kp e + kd de/dt (rad, s)."""

    kp: float = 0.5
    kd: float = 0.1
    kff: float = 1.0 / W0SQ  # s^2: inverts the nominal link w0^2 / (s^2 + w0^2)


class PDState(NamedTuple):
    e_prev: jax.Array  # rad
    started: jax.Array  # 0 at k = 0 (no derivative yet)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PDFF(Controller):
    """A plain PD with reference and acceleration feed-forward (not in the library)."""

    name = "pd-ff"
    label = "PD+FF"
    color = "#9467bd"
    gains_type = PDFFGains
    default_bounds: ClassVar[dict] = {"kp": (0.05, 5.0), "kd": (0.01, 1.0), "kff": (1e-3, 0.1)}

    def init(self, gains):
        return PDState(float_zero(), float_zero())

    def step(self, gains, state, y, reference, ts):
        r, _, ddr = reference
        e = r - y
        de = state.started * (e - state.e_prev) / ts
        u = r + gains.kff * ddr + gains.kp * e + gains.kd * de
        return u, PDState(e, jnp.ones_like(state.started)), {"kappa": jnp.zeros_like(u)}


# --------------------------------------------------------- a second plant: the rigid link
class RigidState(NamedTuple):
    thm: jax.Array  # rad, motor side
    wm: jax.Array  # rad/s


class RigidMeasurement(NamedTuple):
    thm: jax.Array
    wm: jax.Array
    tip_angle: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RigidLink(Plant):
    """The rigid-link limit (c -> inf) of the article's arm: the tip angle is thm / n and the
    tip mass m = ratio m0 adds m L^2 / n^2 to the motor inertia. The inner PD loop places a
    double pole at a_m for the nominal mass (no coupling torque to decouple). The disturbance
    d is ignored (it is a link deflection, zero for a rigid link)."""

    motor_inertia: float = 6.87e-5
    viscous_friction: float = 1.041e-3
    motor_constant: float = 0.21
    coulomb_friction: float = 119.7e-3
    nominal_tip_mass: float = 0.05
    link_length: float = 0.7
    gear_ratio: float = 50.0
    inner_loop_pole: float = 300.0
    include_tip_mass: bool = dataclasses.field(default=True, metadata={"static": True})

    name: ClassVar[str] = "rigid-link"
    cli_options: ClassVar[tuple[str, ...]] = ("gear_ratio",)

    def inertia(self, mass_ratio):
        """Motor-side inertia J + m L^2 / n^2, kg m^2."""
        load = mass_ratio * self.nominal_tip_mass * self.link_length**2 / self.gear_ratio**2
        return self.motor_inertia + (load if self.include_tip_mass else 0.0)

    def init(self):
        return RigidState(float_zero(), float_zero())

    def measure(self, state):
        return RigidMeasurement(state.thm, state.wm, state.thm / self.gear_ratio)

    def actuate(self, config, inner, meas, u, ts):
        a = self.inner_loop_pole
        acc = a**2 * (self.gear_ratio * u - meas.thm) - 2.0 * a * meas.wm
        v_raw = (self.inertia(1.0) * acc + self.viscous_friction * meas.wm) / self.motor_constant
        v = v_raw if config.vmax is None else jnp.clip(v_raw, -config.vmax, config.vmax)
        return v, v, v_raw, inner

    def substep(self, config, state, hold, mass_ratio, d, h):
        J = self.inertia(mass_ratio)
        denom = 1.0 + h * self.viscous_friction / J
        wf = (state.wm + h * self.motor_constant * hold / J) / denom
        wm = coulomb_step(wf, (h * self.coulomb_friction / J) / denom, config.friction)
        return RigidState(state.thm + h * wm, wm)

    def tip_angle(self, state):
        return state.thm / self.gear_ratio

    def motor_angle(self, state):
        return state.thm / self.gear_ratio


@pytest.fixture
def registered(monkeypatch):
    """PD+FF and the rigid link registered for this test only (the registries are restored)."""
    monkeypatch.setitem(CONTROLLERS, PDFF.name, PDFF)
    monkeypatch.setitem(PLANTS, RigidLink.name, RigidLink)
    register_controller(PDFF)
    register_plant(RigidLink)
    yield
    assert CONTROLLERS[PDFF.name] is PDFF


def _scenario(name="tracking"):
    return fj.make_scenario(name, duration=SHORT)


# ------------------------------------------------------------------------------- the tests
def test_new_controller_runs_on_the_article_plant_and_its_feed_forward_acts():
    cfg = fj.SimConfig(substeps=2)
    with_ff = fj.simulate(PDFF(), None, _scenario(), 1.0, config=cfg, trace=True)
    without = fj.simulate(PDFF(), {"kff": 0.0}, _scenario(), 1.0, config=cfg)
    m = fj.metrics_to_dict(with_ff.metrics)
    assert not m["diverged"] and all(math.isfinite(v) for v in m.values() if v is not None)
    # inverting the nominal link dynamics tracks the quintic move (0.5 rad, 1-3 s) to < 1 mrad
    assert m["max_abs_error"] < 1e-3
    assert float(with_ff.metrics.iae) < 0.2 * float(without.metrics.iae)
    np.testing.assert_array_equal(with_ff.trace.kappa, 0.0)
    # differentiable through the new controller
    grad = jax.grad(lambda g: fj.simulate(PDFF(), g, _scenario(), 1.0, config=cfg).metrics.iae)(
        PDFFGains()
    )
    assert all(np.isfinite(float(x)) and float(x) != 0.0 for x in grad)


def test_new_plant_runs_every_controller_and_its_mass_enters_the_dynamics():
    cfg = fj.SimConfig(substeps=5, vmax=10.0)
    rigid = RigidLink()
    for name in ("pid", "sm-adrc"):
        res = fj.simulate(name, None, _scenario(), 1.0, plant=rigid, config=cfg, trace=True)
        assert not bool(res.metrics.diverged), name
        # a rigid link: the tip is where the gearbox is (the engine reads the plant's angles)
        np.testing.assert_array_equal(res.trace.theta_t, res.trace.theta_m)
    flex = fj.simulate("pid", None, _scenario(), 1.0, config=cfg)
    rig = fj.simulate("pid", None, _scenario(), 1.0, plant=rigid, config=cfg)
    assert float(rig.metrics.iae) != float(flex.metrics.iae)
    heavy = fj.simulate("pid", None, _scenario(), 30.0, plant=rigid, config=cfg)
    assert float(heavy.metrics.iae) != float(rig.metrics.iae)
    # without the limit, a 30x tip mass needs more voltage for the same move
    free = fj.SimConfig(substeps=5)
    runs = [fj.simulate("pid", None, _scenario(), r, plant=rigid, config=free) for r in (1, 30)]
    rms = [float(r.metrics.rms_voltage) for r in runs]
    assert rms[1] > 1.5 * rms[0]
    # a static mode of the plant recompiles and changes the result
    light = RigidLink(include_tip_mass=False)
    res = fj.simulate("pid", None, _scenario(), 30.0, plant=light, config=cfg)
    assert float(res.metrics.iae) != float(heavy.metrics.iae)


def test_rigid_link_inner_loop_is_the_double_pole_it_is_designed_for():
    """Gearbox step response of the rigid plant alone: 1 - (1 + a t) e^(-a t) (friction off)."""
    plant, cfg = RigidLink(), fj.SimConfig(friction="off", substeps=1)
    h, u = 1e-5, 0.1
    state, inner = plant.init(), plant.init_inner()
    angles = []
    for _ in range(2000):  # 20 ms; the voltage is recomputed every substep here
        meas = plant.measure(state)
        hold, _, _, inner = plant.actuate(cfg, inner, meas, u, h)
        state = plant.substep(cfg, state, hold, 1.0, 0.0, h)
        angles.append(float(plant.motor_angle(state)))
    t = h * np.arange(1, 2001)
    a = plant.inner_loop_pole
    np.testing.assert_allclose(angles, u * (1 - (1 + a * t) * np.exp(-a * t)), atol=2e-4 * u * 10)


def test_new_controller_and_plant_together_batched_and_swept():
    cfg = fj.SimConfig(substeps=2)
    ratios = np.array([0.5, 1.0, 4.0])
    rigid = RigidLink()
    batch = fj.simulate_batch(PDFF(), None, _scenario(), ratios, plant=rigid, config=cfg)
    loop = [fj.simulate(PDFF(), None, _scenario(), r, plant=rigid, config=cfg) for r in ratios]
    for name in fj.Metrics._fields:
        np.testing.assert_allclose(
            getattr(batch.metrics, name),
            [float(getattr(r.metrics, name)) for r in loop],
            rtol=1e-12,
            err_msg=name,
        )
    # gains batched too
    gains = PDFFGains(kp=jnp.array([0.2, 0.5, 1.0]), kd=jnp.full(3, 0.1), kff=jnp.full(3, 0.0))
    gb = fj.simulate_batch(
        PDFF(), gains, _scenario(), ratios, gains_batched=True, plant=rigid, config=cfg
    )
    one = fj.simulate(PDFF(), {"kp": 1.0, "kff": 0.0}, _scenario(), 4.0, plant=rigid, config=cfg)
    assert float(gb.metrics.iae[2]) == pytest.approx(float(one.metrics.iae), rel=1e-12)
    # a sweep over a gain grid of the new controller on the new plant
    res = sweep_grid(
        PDFF(),
        None,
        _scenario(),
        [1.0, 4.0],
        [grid_axis("kp", 0.2, 1.0, 3)],
        plant=rigid,
        config=cfg,
        mesh=None,
    )
    assert res.metrics["iae"].shape == (1, 2, 3)
    assert res.cases[0]["controller"] == "pd-ff"
    ref = fj.simulate(PDFF(), {"kp": 1.0}, _scenario(), 4.0, plant=rigid, config=cfg)
    assert float(res.metrics["iae"][0, 1, 2]) == pytest.approx(float(ref.metrics.iae), rel=1e-9)


def test_cli_evaluation_path_accepts_the_registered_controller_and_plant(registered, capsys):
    argv = ["--controller", "pd-ff", "--plant", "rigid-link", "--duration", "2.5"]
    assert cli.main(["simulate", *argv, "--gains", "kp=1.0,kff=0", "--mass-ratio", "4"]) == 0
    out = json.loads(capsys.readouterr().out)
    ref = fj.simulate(
        PDFF(), {"kp": 1.0, "kff": 0.0}, fj.make_scenario("tracking", 2.5), 4.0, plant=RigidLink()
    )
    assert out["controller"] == "pd-ff" and out["gains"]["kp"] == 1.0
    assert out["iae"] == pytest.approx(float(ref.metrics.iae), rel=1e-12)
    # a gain the new controller does not have is a user error (exit 2, one line)
    assert cli.main(["simulate", *argv, "--gains", "wc=3"]) == 2
    assert "unknown gain 'wc' for controller pd-ff" in capsys.readouterr().err
    assert cli.main(["sweep", *argv, "--mass-ratios", "0.5,4", "--no-progress"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["mass_ratio"] for r in rows] == [0.5, 4.0]


@pytest.mark.parametrize("plant", ["flexible-link", "rigid-link"])
def test_short_tuning_run_of_the_registered_controller(registered, plant):
    from flexarm_jax.tuning import config_from_dict, target_names, tune  # imported before
    from flexarm_jax.tuning.config import NO_REQUIREMENTS

    assert "pd-ff" in target_names()
    tiny = {
        "targets": ["pd-ff"],  # a controller registered after import is a valid target
        # a plant registered after import is a valid benchmark plant
        # (no voltage limit: under it the rigid link's stiff inner loop chatters on the limit
        # and its IAE moves by 0.1 % with the rounding of how it was compiled)
        "benchmark": {"duration": SHORT, "mass_ratios": [0.5, 4.0], "plant": plant, "vmax": 1e6},
        "screen": {"candidates": 16, "keep": 3, "second_round": 0.5, "substeps": 1},
        "margin": {"copies": 1, "substeps": 2},
        "polish": {"starts": 1, "steps": 1, "copies": 1},
        "search": {"runs": 8, "starts": 1, "popsize": 4},
        "refine": {"steps": 1},
        "judge": {"pool": 2, "substeps": [2, 4], "grid_points": 3},
        # the realism options wrap the article's kind of plant; no check for the report
        "requirements": {**NO_REQUIREMENTS, "report": False},
    }
    result = tune(config_from_dict(tiny), "pd-ff", seed=0, log=lambda s: None)
    gains = result["gains"]
    assert set(gains) == {"kp", "kd", "kff"}
    for name, (lo, hi) in PDFF.default_bounds.items():
        assert lo * (1 - 1e-9) <= gains[name] <= hi * (1 + 1e-9), name
    assert result["runs"] > 0
    # the judged IAE is that of the picked gains on the benchmark's plant (float64, S = 4)
    model = PLANTS[plant]()
    cfg = fj.SimConfig(substeps=4, vmax=1e6)
    judged = result["judge"]["iae"]["4"]
    for case, m in (("tracking m=0.5", 0.5), ("tracking m=4", 4.0)):
        ref = fj.simulate(PDFF(), gains, _scenario(), m, plant=model, config=cfg)
        assert judged[case] == pytest.approx(float(ref.metrics.iae), rel=1e-8), case


def test_tuning_realism_needs_the_article_plant(registered):
    from flexarm_jax.tuning import config_from_dict
    from flexarm_jax.tuning.config import ConfigError

    with pytest.raises(ConfigError, match="realism options wrap a Plant with the"):
        config_from_dict({"benchmark": {"plant": "rigid-link", "realism": ["rig"]}})


def test_registration_checks_what_tuning_needs():
    class NoBounds(PDFF):
        name = "no-bounds"
        default_bounds: ClassVar[dict] = {"kp": (0.1, 1.0)}

    with pytest.raises(ValueError, match="no default_bounds for gain 'kd'"):
        register_controller(NoBounds)
    with pytest.raises(TypeError):
        register_plant(PDFF)
    assert "no-bounds" not in CONTROLLERS

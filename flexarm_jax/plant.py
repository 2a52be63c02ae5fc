"""The plant extension point (`Plant`) and the article's flexible link (`PlantParams`).

A plant is everything below the outer controller: the mechanics and the actuator (for the
article's arm, the motor with its inner PD loop, docs/model.md#inner-loop). It is a pytree
value: its physical parameters are traced leaves (they can be vmapped and differentiated), its
mode switches are static fields or come from the static `SimConfig`. The engine
(`simulate.py`) only calls::

    state, inner = plant.init(), plant.init_inner()           # at rest
    meas = plant.measure(state)                               # meas.tip_angle -> controller
    hold, v, v_raw, inner = plant.actuate(config, inner, meas, u, ts)   # once per period
    state = plant.substep(config, state, hold, mass_ratio, d, h)        # S times per period
    plant.tip_angle(state), plant.motor_angle(state)           # error, trace

so a second plant is one new module with one `Plant` subclass (see docs/architecture.md).
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from .errors import ValidationError


def float_zero():
    """A scalar 0 in the default float dtype (float64 under x64, else float32)."""
    return jnp.zeros((), jax.dtypes.canonicalize_dtype(jnp.float64))


class Plant(abc.ABC):
    """Abstract plant (and actuator) driven by the one closed-loop engine.

    Subclasses are frozen dataclasses registered as pytrees
    (``@jax.tree_util.register_dataclass``); static fields are mode switches (changing one
    recompiles), the other fields are traced parameters. All angles in rad (link side),
    times in s, voltages in V. ``name`` is the plant's ``--plant`` name and ``cli_options``
    the fields set from the same-named ``flexarm`` options (see `register_plant`).
    """

    name: ClassVar[str] = ""
    cli_options: ClassVar[tuple[str, ...]] = ()

    @abc.abstractmethod
    def init(self) -> Any:
        """The plant state at rest (a pytree of scalars)."""

    def init_inner(self) -> Any:
        """The actuator (inner-loop) state at rest; default: no state."""
        return ()

    def check(self) -> None:
        """Raise ValidationError (naming the field and its allowed range) for concrete
        parameter values the plant cannot run; called by `simulate` / `simulate_batch`.
        Default: no check."""
        return None

    @abc.abstractmethod
    def measure(self, state) -> Any:
        """Sensor values at a sample: a NamedTuple with at least ``tip_angle`` (rad), the
        controller's measured output."""

    @abc.abstractmethod
    def actuate(self, config, inner, meas, u, ts):
        """The actuator at a sample for the outer command u (rad, gearbox angle).

        Returns (hold, voltage, voltage_raw, new inner state): ``hold`` is what `substep`
        receives over the period (any pytree); ``voltage`` (V, after the limit) and
        ``voltage_raw`` (V, before it) feed the voltage metrics (zeros if there is no motor).
        """

    @abc.abstractmethod
    def substep(self, config, state, hold, mass_ratio, d, h):
        """The state after one substep of length h (s) with the held input, the tip-mass ratio
        at that time (tip mass / nominal) and the disturbance d (rad) at that time."""

    @abc.abstractmethod
    def tip_angle(self, state):
        """The true controlled output (rad): the tracking error is reference - tip_angle."""

    @abc.abstractmethod
    def motor_angle(self, state):
        """The gearbox output angle (rad, link side), for the trace."""


# ----------------------------------------------------------------- the article's flexible link
class PlantState(NamedTuple):
    """Motor angle thm (rad, motor side), speed wm (rad/s), tip angle tht (rad), tip speed wt."""

    thm: jax.Array
    wm: jax.Array
    tht: jax.Array
    wt: jax.Array


class InnerLoopState(NamedTuple):
    """Previous motor-side reference thr_{k-1} (rad) and whether one exists (0 at k = 0)."""

    thr_prev: jax.Array
    started: jax.Array


class Measurement(NamedTuple):
    """Ideal sensors at t_k: motor angle and speed, coupling torque (strain gauge), tip angle."""

    thm: jax.Array
    wm: jax.Array
    coupling_torque: jax.Array
    tip_angle: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlantParams(Plant):
    """The article's arm: DC motor, gearbox and single-mode flexible link (Tables 1-2; SI units).

    Its modes (Coulomb friction law, inner loop "pd" or "ideal", voltage limit) are the static
    `SimConfig` fields.

    Attributes:
      motor_inertia: J, kg m^2.
      viscous_friction: v, N m s.
      motor_constant: k (electromechanical constant x amplifier gain), N m / V.
      coulomb_friction: Gamma_coul, N m (motor side).
      nominal_tip_mass: m0, kg.
      link_length: L, m.
      link_stiffness: c, N m (the table's value, not 3 EI / L).
      gear_ratio: n (not given in the article; assumed 50).
      inner_loop_pole: a_m, rad/s (double pole of the inner PD loop).
    """

    motor_inertia: float = 6.87e-5
    viscous_friction: float = 1.041e-3
    motor_constant: float = 0.21
    coulomb_friction: float = 119.7e-3
    nominal_tip_mass: float = 0.05
    link_length: float = 0.7
    link_stiffness: float = 1.395
    gear_ratio: float = 50.0
    inner_loop_pole: float = 300.0

    name: ClassVar[str] = "flexible-link"
    cli_options: ClassVar[tuple[str, ...]] = ("gear_ratio",)

    def omega0_squared(self, mass_ratio=1.0):
        """Squared natural frequency c / (m L^2) of the link for tip mass ratio x m0, rad^2/s^2."""
        return self.link_stiffness / (mass_ratio * self.nominal_tip_mass * self.link_length**2)

    def init(self) -> PlantState:
        z = float_zero()
        return PlantState(z, z, z, z)

    def init_inner(self) -> InnerLoopState:
        z = float_zero()
        return InnerLoopState(z, z)

    def coupling_torque(self, state: PlantState):
        """Gamma_coup = c (thm / n - tht), N m (link side): what the strain gauge measures."""
        return coupling_torque(self, state)

    def measure(self, state: PlantState) -> Measurement:
        return measure(self, state)

    def actuate(self, config, inner, meas, u, ts):
        """ "pd": the inner PD loop's voltage is held; "ideal": u is held (no motor, V = 0)."""
        if config.inner_loop == "pd":
            v, v_raw, inner = inner_loop_voltage(self, config, inner, meas, u, ts)
            return v, v, v_raw, inner
        v = v_raw = jnp.zeros_like(u)
        return u, v, v_raw, inner

    def substep(self, config, state, hold, mass_ratio, d, h):
        w0sq = self.omega0_squared(mass_ratio)
        if config.inner_loop == "pd":
            return plant_substep(self, config, state, hold, w0sq, d, h)
        return ideal_substep(self, state, hold, w0sq, d, h)

    def tip_angle(self, state: PlantState):
        return state.tht

    def motor_angle(self, state: PlantState):
        return state.thm / self.gear_ratio


PAPER_PLANT = PlantParams()


def nominal_omega0(plant: PlantParams | None = None) -> float:
    """Nominal natural frequency sqrt(c / (m0 L^2)) in rad/s (7.546 for the paper preset)."""
    p = plant or PAPER_PLANT
    return math.sqrt(p.link_stiffness / (p.nominal_tip_mass * p.link_length**2))


PLANTS: dict[str, type[Plant]] = {PlantParams.name: PlantParams}


def register_plant(cls: type[Plant]) -> type[Plant]:
    """Add a `Plant` subclass to `PLANTS` under ``cls.name`` (usable as a decorator): the CLI
    then accepts ``--plant NAME``."""
    if not (isinstance(cls, type) and issubclass(cls, Plant)):
        raise TypeError(f"register_plant needs a Plant subclass; got {cls!r}")
    if not cls.name:
        raise ValidationError(f"plant class {cls.__name__} declares no name")
    PLANTS[cls.name] = cls
    return cls


def make_plant(name: str, **options) -> Plant:
    """A plant by ``--plant`` name ("flexible-link", ...) with its parameters."""
    if name not in PLANTS:
        raise ValidationError(f"plant must be one of {', '.join(PLANTS)}; got {name!r}")
    return PLANTS[name](**options)


def coupling_torque(plant: PlantParams, state: PlantState):
    """Gamma_coup = c (thm / n - tht), N m (link side)."""
    return plant.link_stiffness * (state.thm / plant.gear_ratio - state.tht)


def measure(plant: PlantParams, state: PlantState) -> Measurement:
    """Ideal sensors; the tip angle is reconstructed from the strain gauge as thm/n - coup/c."""
    coup = coupling_torque(plant, state)
    tip = state.thm / plant.gear_ratio - coup / plant.link_stiffness
    return Measurement(state.thm, state.wm, coup, tip)


def coulomb_step(wf, lam, mode: str):
    """Implicit Coulomb friction on the free speed wf; lam = h Gamma_coul / J / (1 + h v / J).

    exact: sticks (returns 0) exactly when |wf| <= lam, else wf - lam sign(wf).
    smooth: wf - lam tanh(wf / lam) (differentiable). off: wf.
    """
    if mode == "exact":
        return wf - jnp.clip(wf, -lam, lam)
    if mode == "smooth":
        return wf - lam * jnp.tanh(wf / lam)
    return wf


def inner_loop_voltage(plant: PlantParams, config, inner: InnerLoopState, meas, u, ts):
    """Inner PD loop with damping compensation and coupling decoupling (eqs. 7, 10).

    Returns (V applied in volts, V before the limit, new InnerLoopState).
    """
    thr = plant.gear_ratio * u
    dthr = inner.started * (thr - inner.thr_prev) / ts
    a_m = plant.inner_loop_pole
    bm = plant.motor_constant / plant.motor_inertia
    vc = (a_m**2 * (thr - meas.thm) + 2.0 * a_m * (dthr - meas.wm)) / bm
    vc = vc + plant.viscous_friction * meas.wm / plant.motor_constant
    v_raw = vc + meas.coupling_torque / (plant.motor_constant * plant.gear_ratio)
    v = v_raw if config.vmax is None else jnp.clip(v_raw, -config.vmax, config.vmax)
    return v, v_raw, InnerLoopState(thr, jnp.ones_like(inner.started))


def motor_step(plant, config, thm, wm, voltage, coup, h):
    """The motor over one substep of length h (docs/model.md#time-stepping): viscous friction
    implicit, Coulomb friction by `coulomb_step`, then the angle with the new speed. ``plant``
    is any plant with the article's motor fields (`PlantParams`, `modal.ModalLink`); ``coup``
    is the coupling torque (N m, link side) at the start of the substep. Returns (thm, wm)."""
    n, J = plant.gear_ratio, plant.motor_inertia
    tau = plant.motor_constant * voltage - coup / n
    denom = 1.0 + h * plant.viscous_friction / J
    wf = (wm + h * tau / J) / denom
    lam = (h * plant.coulomb_friction / J) / denom
    wm = coulomb_step(wf, lam, config.friction)
    return thm + h * wm, wm


def plant_substep(plant: PlantParams, config, state: PlantState, voltage, w0sq, d, h):
    """One semi-implicit substep of length h (docs/model.md#time-stepping) with held voltage V,
    omega0^2 and d."""
    n = plant.gear_ratio
    coup = coupling_torque(plant, state)
    thm, wm = motor_step(plant, config, state.thm, state.wm, voltage, coup, h)
    wt = state.wt + h * w0sq * (thm / n - state.tht - d)
    tht = state.tht + h * wt
    return PlantState(thm, wm, tht, wt)


def ideal_substep(plant: PlantParams, state: PlantState, u, w0sq, d, h):
    """Ideal inner loop: the gearbox angle equals u (thm = n u), only the link is integrated."""
    n = plant.gear_ratio
    thm = n * u
    wt = state.wt + h * w0sq * (u - state.tht - d)
    return PlantState(thm, (thm - state.thm) / h, state.tht + h * wt, wt)

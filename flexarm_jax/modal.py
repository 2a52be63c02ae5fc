"""The modal link: the article's arm with a link that has its own mass and higher modes, a
second `Plant` beside `plant.PlantParams` (``--plant modal``; docs/modal.md,
docs/model.md#the-modal-link).

The link is a uniform Euler-Bernoulli beam (length L, flexural rigidity EI = c L / 3, mass
``beam_mass``) clamped to the gearbox output (hub angle thh = thm / n), with the point tip mass
m = ratio x m0 at its end, truncated to ``modes`` modes (`modal_beam`). The state keeps, per mode,
the modal tip deflection e_i = phi_i(L) q_i / L (rad) and its rate, so that

    tip angle  tht  = thh + sum_i e_i
    e_i'' + 2 zeta omega_i e_i' + omega_i^2 e_i = -pi_i thh'' - omega_i^2 (pi_i / g_i) d
    coupling   coup = -EI sum_i phi_i''(0) q_i = -c sum_i g_i e_i   (the root bending moment)

(the modal equation q_i'' + 2 zeta omega_i q_i' + omega_i^2 q_i = -gamma_i thh'' + phi_i(L) F
with the tip force F = -c d / L, times phi_i(L) / L; pi_i the tip participation, g_i the
root-torque gain). With one mode and a massless beam, omega_1^2 = c / (m L^2) and pi_1 = g_1 = 1:
the article's link. The motor, the inner loop and the sensors are the article's; the
controllers reconstruct the tip angle with the nominal c as y = thm / n - coup / c.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ValidationError
from .modal_beam import MAX_MODES, check_modes, interpolate, modal_quantities
from .plant import (
    InnerLoopState,
    Measurement,
    Plant,
    float_zero,
    inner_loop_voltage,
    motor_step,
    register_plant,
)


class ModalState(NamedTuple):
    """Motor angle thm (rad, motor side) and speed wm (rad/s); per mode (shape (modes,)) the
    tip deflection e_i = phi_i(L) q_i / L (rad) and its rate (rad/s); and the root-torque gains
    g_i of the last substep's tip mass, with which the strain gauge reads the root moment."""

    thm: jax.Array
    wm: jax.Array
    deflection: jax.Array
    rate: jax.Array
    root_gain: jax.Array


class ModalCoefficients(NamedTuple):
    """The modal parameters at one tip mass, each of shape (modes,): omega_i^2 (rad^2/s^2), the
    tip participation pi_i = gamma_i phi_i(L) / L and the root-torque gain
    g_i = EI phi_i''(0) L / (phi_i(L) c)."""

    omega_squared: jax.Array
    tip_participation: jax.Array
    root_torque_gain: jax.Array


# field: (lowest, lowest allowed, highest (exclusive) or None, what it is)
_RANGES = {
    "motor_inertia": (0.0, False, None, "motor inertia J, kg m^2"),
    "viscous_friction": (0.0, True, None, "viscous friction v, N m s"),
    "motor_constant": (0.0, False, None, "motor constant k, N m / V"),
    "coulomb_friction": (0.0, True, None, "Coulomb friction, N m"),
    "nominal_tip_mass": (0.0, False, None, "nominal tip mass m0, kg"),
    "link_length": (0.0, False, None, "link length L, m"),
    "link_stiffness": (0.0, False, None, "link stiffness c = 3 EI / L, N m"),
    "gear_ratio": (0.0, False, None, "gear ratio n"),
    "inner_loop_pole": (0.0, False, None, "inner-loop pole a_m, rad/s"),
    "beam_mass": (0.0, False, None, "the link's own mass, kg"),
    "modal_damping": (0.0, True, 1.0, "modal damping ratio zeta"),
}


def check_modal_field(name, value):
    """Raise ValidationError naming the field and its allowed range unless every element of the
    concrete ``value`` is in it (traced values are not checked)."""
    if isinstance(value, jax.core.Tracer):
        return
    lo, closed, hi, what = _RANGES[name]
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValidationError(f"{name} must be a number ({what}); got {value!r}") from None
    ok = np.all(np.isfinite(arr)) and np.all(arr >= lo if closed else arr > lo)
    if hi is not None:
        ok = ok and np.all(arr < hi)
    if not ok:
        bound = f"{'>=' if closed else '>'} {lo:g}" + ("" if hi is None else f" and < {hi:g}")
        raise ValidationError(f"{name} must be finite and {bound} ({what}); got {value!r}")


@register_plant
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModalLink(Plant):
    """The article's motor, gearbox and inner loop driving a link with its own mass (SI units).

    Attributes (the shared ones as in `PlantParams`):
      motor_inertia, viscous_friction, motor_constant, coulomb_friction, nominal_tip_mass,
      link_length, link_stiffness (c, N m: EI = c L / 3), gear_ratio, inner_loop_pole.
      beam_mass: m_b, the link's uniform mass, kg (an aluminium strip of this EI and L weighs
        about 0.05 kg, steel 0.11 kg); traced.
      modal_damping: zeta, the damping ratio of every mode, 0 <= zeta < 1; traced.
      modes: number of modes N, 1 .. 4 (static).

    Mode 1 is advanced as the article's link is (docs/model.md#time-stepping): semi-implicit
    Euler against the hub angle after the motor's update, whose stability limit is the article's
    (omega_1 never exceeds the massless link's sqrt(c / (m L^2))). Modes 2 .. N are integrated
    exactly over each substep (their omega_i h can be large for a light beam), driven by the
    hub's uniform acceleration over the substep (`advance_modes`).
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
    beam_mass: float = 0.05
    modal_damping: float = 0.0
    modes: int = dataclasses.field(default=2, metadata={"static": True})

    name: ClassVar[str] = "modal"
    cli_options: ClassVar[tuple[str, ...]] = ("gear_ratio", "beam_mass", "modes", "modal_damping")

    def __post_init__(self):
        check_modes(self.modes)

    def check(self) -> None:
        for name in _RANGES:
            check_modal_field(name, getattr(self, name))

    # ------------------------------------------------------------------- modal parameters
    @property
    def flexural_rigidity(self):
        """EI = c L / 3, N m^2 (so that the massless one-mode link has the article's c)."""
        return self.link_stiffness * self.link_length / 3.0

    def coefficients(self, mass_ratio) -> ModalCoefficients:
        """omega_i^2, pi_i and g_i at tip mass ratio x m0 (quasi-static, from the table)."""
        m = mass_ratio * self.nominal_tip_mass
        x4, pi, g = interpolate(m / self.beam_mass, self.modes)
        omega2 = x4 * self.flexural_rigidity / (self.beam_mass * self.link_length**3)
        return ModalCoefficients(omega2, pi, g)

    def omega(self, mass_ratio=1.0):
        """The modal frequencies omega_i at tip mass ratio x m0, rad/s, shape (modes,)."""
        return jnp.sqrt(self.coefficients(mass_ratio).omega_squared)

    def energy(self, state: ModalState, mass_ratio=1.0):
        """Mechanical energy, J: motor 1/2 J wm^2 plus per mode
        1/2 (c g_i / pi_i) ((e_i' + pi_i thh')^2 / omega_i^2 + e_i^2), i.e. 1/2 (q_i' + gamma_i
        thh')^2 + 1/2 omega_i^2 q_i^2. Constant without friction, damping, voltage and d."""
        om2, pi, g = self.coefficients(mass_ratio)
        wh = state.wm / self.gear_ratio
        stiffness = self.link_stiffness * g / pi
        modal = 0.5 * stiffness * ((state.rate + pi * wh) ** 2 / om2 + state.deflection**2)
        return 0.5 * self.motor_inertia * state.wm**2 + jnp.sum(modal)

    # --------------------------------------------------------------------------- protocol
    def init(self) -> ModalState:
        z = float_zero()
        zeros = jnp.zeros(self.modes, z.dtype)
        gain = self.coefficients(jnp.ones((), z.dtype)).root_torque_gain
        return ModalState(z, z, zeros, zeros, jnp.asarray(gain, z.dtype))

    def init_inner(self) -> InnerLoopState:
        z = float_zero()
        return InnerLoopState(z, z)

    def coupling_torque(self, state: ModalState):
        """The root bending moment coup = -c sum_i g_i e_i, N m (link side): what the strain
        gauge measures and the motor feels; c (thh - tht) for a massless one-mode link."""
        return -self.link_stiffness * jnp.sum(state.root_gain * state.deflection)

    def measure(self, state: ModalState) -> Measurement:
        """Ideal sensors; the tip angle is reconstructed with the nominal c: thm/n - coup/c."""
        coup = self.coupling_torque(state)
        tip = state.thm / self.gear_ratio - coup / self.link_stiffness
        return Measurement(state.thm, state.wm, coup, tip)

    def actuate(self, config, inner, meas, u, ts):
        """As the article's plant: "pd" holds the inner loop's voltage, "ideal" holds u."""
        if config.inner_loop == "pd":
            v, v_raw, inner = inner_loop_voltage(self, config, inner, meas, u, ts)
            return v, v, v_raw, inner
        v = v_raw = jnp.zeros_like(u)
        return u, v, v_raw, inner

    def substep(self, config, state: ModalState, hold, mass_ratio, d, h):
        """Motor first (with the root moment at the substep's start), then the modes against
        the new hub angle, all with the modal parameters at this substep's tip mass."""
        om2, pi, g = self.coefficients(mass_ratio)
        n = self.gear_ratio
        state = state._replace(root_gain=g)
        if config.inner_loop == "pd":
            coup = self.coupling_torque(state)
            thm, wm = motor_step(self, config, state.thm, state.wm, hold, coup, h)
            hub = (state.thm / n, state.wm / n, thm / n, wm / n, 0.0)
        else:  # ideal: the gearbox angle jumps to u and is held (no motor)
            thm = n * hold
            wm = (thm - state.thm) / h
            hub = (state.thm / n, 0.0, hold, 0.0, hold - state.thm / n)
        e, r = advance_modes(
            om2, pi, pi / g, self.modal_damping, state.deflection, state.rate, hub, d, h
        )
        return ModalState(thm, wm, e, r, g)

    def tip_angle(self, state: ModalState):
        return state.thm / self.gear_ratio + jnp.sum(state.deflection)

    def motor_angle(self, state: ModalState):
        return state.thm / self.gear_ratio


def advance_modes(om2, pi, static, zeta, e, r, hub, d, h):
    """The modal tip deflections e_i and rates r_i (rad, rad/s; the rates relative to the hub's
    speed) over one substep of length h.

    ``hub`` = (thh0, wh0, thh1, wh1, jump): the hub angle and speed before and after the
    motor's update (rad, rad/s) and the hub's jump at the start (rad: the ideal inner loop,
    whose hub is otherwise at rest; 0 for the motor). ``static`` = pi_i / g_i, the static tip
    deflection per unit d.

    Mode 1, in the absolute coordinates y = e + pi thh, v = r + pi thh' (a massless one-mode
    link: y = tht, v = wt): v += h omega^2 (pi thh1 - y - static d) (damping implicit), y += h v:
    the article's link update term for term. Modes 2..N: the hub's jump shifts e by -pi jump;
    over the substep the hub accelerates uniformly, a = (wh1 - wh0) / h (the motor torque is
    constant over it), so the mode is a damped oscillator about -pi a / omega^2 - static d,
    advanced exactly (a stiff mode follows it quasi-statically).
    """
    thh0, wh0, thh1, wh1, jump = hub
    om = jnp.sqrt(om2)
    c2 = 2.0 * zeta * om[:1] * h
    y = e[:1] + pi[:1] * thh0
    v = r[:1] + pi[:1] * wh0
    v = (v + h * om2[:1] * (pi[:1] * thh1 - y - static[:1] * d) + c2 * pi[:1] * wh1) / (1.0 + c2)
    y = y + h * v
    e1, r1 = y - pi[:1] * thh1, v - pi[:1] * wh1
    if e.shape[0] == 1:
        return e1, r1
    om2, om, pi, static = om2[1:], om[1:], pi[1:], static[1:]
    centre = -pi * (wh1 - wh0) / (h * om2) - static * d
    z, zd = e[1:] - pi * jump - centre, r[1:]
    a = zeta * om
    wd = om * jnp.sqrt(1.0 - zeta**2)
    decay = jnp.exp(-a * h)
    cos = jnp.cos(wd * h)
    sin_over = h * jnp.sinc(wd * h / math.pi)  # sin(wd h) / wd, finite at wd = 0
    z, zd = (
        decay * (z * cos + (zd + a * z) * sin_over),
        decay * (zd * cos - (om2 * z + a * zd) * sin_over),
    )
    return jnp.concatenate([e1, z + centre]), jnp.concatenate([r1, zd])


def describe_modes(plant: ModalLink, mass_ratios) -> list[dict]:
    """Per tip mass ratio (root finding in float64, not the table): "mass_ratio", "omega"
    (rad/s), "beta_L", "tip_participation" (gamma_i phi_i(L) / L), "root_torque_gain"
    (EI phi_i''(0) L / (phi_i(L) c)) per mode, and the article's one-spring "omega0"
    sqrt(c / (m L^2)) (rad/s). ``plant`` must hold concrete values (it is checked)."""
    from .simulate import check_mass_ratio

    plant.check()
    check_mass_ratio(mass_ratios, "mass_ratios")
    ratios = np.atleast_1d(np.asarray(mass_ratios, float))
    b, m0 = float(plant.beam_mass), float(plant.nominal_tip_mass)
    c, length = float(plant.link_stiffness), float(plant.link_length)
    q = modal_quantities(ratios * m0 / b, plant.modes)
    scale = math.sqrt(float(plant.flexural_rigidity) / (b * length**3))
    return [
        {
            "mass_ratio": float(r),
            "omega": [float(x) for x in q.beta_l[i] ** 2 * scale],
            "beta_L": [float(x) for x in q.beta_l[i]],
            "tip_participation": [float(x) for x in q.tip_participation[i]],
            "root_torque_gain": [float(x) for x in q.root_torque_gain[i]],
            "omega0": math.sqrt(c / (r * m0 * length**2)),
        }
        for i, r in enumerate(ratios)
    ]


def stack_modal_links(plants) -> ModalLink:
    """One `ModalLink` whose traced leaves have a leading axis (one entry per plant, all with the
    same ``modes``), for ``simulate_batch(..., plants_batched=True)``."""
    plants = list(plants)
    if not plants or len({p.modes for p in plants}) != 1:
        raise ValidationError("stack_modal_links needs one or more ModalLinks with equal modes")
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(np.float64))
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x, dtype) for x in xs]), *plants)


def modal_link(**fields) -> ModalLink:
    """A `ModalLink` with the given fields, its concrete values checked (ValidationError)."""
    plant = ModalLink(**fields)
    plant.check()
    return plant


__all__ = [
    "MAX_MODES",
    "ModalCoefficients",
    "ModalLink",
    "ModalState",
    "advance_modes",
    "check_modal_field",
    "describe_modes",
    "modal_link",
    "stack_modal_links",
]

"""Plant (SPEC 2-3) and inner PD motor loop (SPEC 5): pure functions on `PlantState`."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .params import PlantParams, SimConfig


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


def inner_loop_voltage(plant: PlantParams, config: SimConfig, inner: InnerLoopState, meas, u, ts):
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


def plant_substep(plant: PlantParams, config: SimConfig, state: PlantState, voltage, w0sq, d, h):
    """One semi-implicit substep of length h (SPEC 3) with held voltage V, omega0^2 and d."""
    n, J = plant.gear_ratio, plant.motor_inertia
    coup = coupling_torque(plant, state)
    tau = plant.motor_constant * voltage - coup / n
    denom = 1.0 + h * plant.viscous_friction / J
    wf = (state.wm + h * tau / J) / denom
    lam = (h * plant.coulomb_friction / J) / denom
    wm = coulomb_step(wf, lam, config.friction)
    thm = state.thm + h * wm
    wt = state.wt + h * w0sq * (thm / n - state.tht - d)
    tht = state.tht + h * wt
    return PlantState(thm, wm, tht, wt)


def ideal_substep(plant: PlantParams, state: PlantState, u, w0sq, d, h):
    """Ideal inner loop: the gearbox angle equals u (thm = n u), only the link is integrated."""
    n = plant.gear_ratio
    thm = n * u
    wt = state.wt + h * w0sq * (u - state.tht - d)
    return PlantState(thm, (thm - state.thm) / h, state.tht + h * wt, wt)

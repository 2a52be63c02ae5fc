"""Scenarios (docs/model.md#scenarios): reference trajectory, tip disturbance d(t) and tip-mass
profile.

Every signal is a small pytree with a ``__call__(t)``; their numbers are traced, so changing
an amplitude or a knot does not recompile. User signals can be given as sampled arrays
(`SampledSignal`, `SampledReference`) or as JAX-traceable functions of t (`FunctionSignal`,
`FunctionReference`, whose derivatives are taken exactly with forward-mode autodiff).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ValidationError

SCENARIOS = ("tracking", "sine", "varying-mass")

_dc = dataclasses.dataclass(frozen=True)


def _static(**kw):
    return dataclasses.field(metadata={"static": True}, **kw)


# ----------------------------------------------------------------------------- references
@jax.tree_util.register_dataclass
@_dc
class QuinticReference:
    """Rest-to-rest quintic out and back (assumed): r = A (q((t-t1)/Tm) - q((t-t2)/Tm)).

    q(x) = 10 x^3 - 15 x^4 + 6 x^5 with x clipped to [0, 1]. Units: rad, s.
    """

    amplitude: float = 0.5
    t_out: float = 1.0
    t_back: float = 8.0
    move_time: float = 2.0

    def __call__(self, t):
        """(r, dr/dt, d2r/dt2) at time t."""
        r0, d0, dd0 = _quintic(t, self.t_out, self.move_time)
        r1, d1, dd1 = _quintic(t, self.t_back, self.move_time)
        a = self.amplitude
        return a * (r0 - r1), a * (d0 - d1), a * (dd0 - dd1)


def _quintic(t, t0, tm):
    x = jnp.clip((t - t0) / tm, 0.0, 1.0)
    inside = (t > t0) & (t < t0 + tm)
    q = x**3 * (10.0 - 15.0 * x + 6.0 * x**2)
    dq = jnp.where(inside, 30.0 * x**2 * (1.0 - x) ** 2 / tm, 0.0)
    ddq = jnp.where(inside, 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / tm**2, 0.0)
    return q, dq, ddq


@jax.tree_util.register_dataclass
@_dc
class SampledReference:
    """Reference given as samples (linear interpolation; held constant outside the samples).

    Derivatives are precomputed by finite differences (`from_samples`) or given explicitly.
    """

    times: Any
    values: Any
    first_derivative: Any
    second_derivative: Any

    @classmethod
    def from_samples(cls, times, values):
        times, values = _check_samples("reference", times, values)
        d = np.gradient(values, times)
        dd = np.gradient(d, times)
        return cls(jnp.asarray(times), jnp.asarray(values), jnp.asarray(d), jnp.asarray(dd))

    def __call__(self, t):
        return (
            jnp.interp(t, self.times, self.values),
            jnp.interp(t, self.times, self.first_derivative),
            jnp.interp(t, self.times, self.second_derivative),
        )


@jax.tree_util.register_dataclass
@_dc
class FunctionReference:
    """Reference r(t) from a JAX-traceable function; dr and ddr by forward-mode autodiff."""

    fn: Callable = _static()

    def __call__(self, t):
        def dr(s):
            return jax.jvp(self.fn, (s,), (jnp.ones_like(s),))[1]

        r = self.fn(t)
        return r, dr(t), jax.jvp(dr, (t,), (jnp.ones_like(t),))[1]


# ---------------------------------------------------------------------------- disturbances
@jax.tree_util.register_dataclass
@_dc
class PulseDisturbance:
    """Impact pulse d(t) = amplitude for t_on <= t < t_off, else 0 (rad; d = F L / c)."""

    amplitude: float = math.pi / 180.0
    t_on: float = 6.0
    t_off: float = 6.1

    def __call__(self, t):
        return jnp.where((t >= self.t_on) & (t < self.t_off), self.amplitude, 0.0)

    def substep_sampler(self, t0, t1, n):
        """Constant over the period at its value at t0 (exact for edges on the sample grid)."""
        v = self(t0)
        return (), lambda c, tt: (v, c)


@jax.tree_util.register_dataclass
@_dc
class SineDisturbance:
    """d(t) = amplitude sin(angular_frequency t) (rad, rad/s)."""

    amplitude: float = 0.1
    angular_frequency: float = math.pi

    def __call__(self, t):
        return self.amplitude * jnp.sin(self.angular_frequency * t)

    def substep_sampler(self, t0, t1, n):
        """Rotation recurrence for sin(w t) on the n substeps of [t0, t1) (one sin/cos pair
        per period instead of one per substep)."""
        w, h = self.angular_frequency, (t1 - t0) / n
        c2 = 2.0 * jnp.cos(w * h)

        def step(carry, tt):  # Chebyshev: sin(x + wh) = 2 cos(wh) sin(x) - sin(x - wh)
            s_prev, s_cur = carry
            return self.amplitude * s_cur, (s_cur, c2 * s_cur - s_prev)

        return (jnp.sin(w * (t0 - h)), jnp.sin(w * t0)), step


@jax.tree_util.register_dataclass
@_dc
class ConstantSignal:
    """A constant signal (zero disturbance, or a constant mass-profile factor)."""

    value: float = 0.0

    def __call__(self, t):
        return jnp.zeros_like(t) + self.value


@jax.tree_util.register_dataclass
@_dc
class SampledSignal:
    """Signal from samples, linear interpolation, held constant outside the samples."""

    times: Any
    values: Any

    @classmethod
    def from_samples(cls, times, values, name="signal"):
        times, values = _check_samples(name, times, values)
        return cls(jnp.asarray(times), jnp.asarray(values))

    def __call__(self, t):
        return jnp.interp(t, self.times, self.values)


@jax.tree_util.register_dataclass
@_dc
class FunctionSignal:
    """Signal from a JAX-traceable function of t."""

    fn: Callable = _static()

    def __call__(self, t):
        return self.fn(t)


@jax.tree_util.register_dataclass
@_dc
class SumSignal:
    """d(t) = first(t) + second(t): e.g. one pytree structure for pulse and sine disturbances
    (zero amplitude where unused), so that different scenarios batch together."""

    first: Any
    second: Any

    def __call__(self, t):
        return self.first(t) + self.second(t)

    def substep_sampler(self, t0, t1, n):
        c1, f1 = substep_sampler(self.first, t0, t1, n)
        c2, f2 = substep_sampler(self.second, t0, t1, n)

        def step(carry, tt):
            a, n1 = f1(carry[0], tt)
            b, n2 = f2(carry[1], tt)
            return a + b, (n1, n2)

        return (c1, c2), step


# ------------------------------------------------------------------------------ mass profile
@jax.tree_util.register_dataclass
@_dc
class LogLinearMassProfile:
    """Tip-mass factor (ratio to m0), log-linear between knots, constant outside them."""

    times: Any
    log_ratios: Any

    @classmethod
    def from_knots(cls, times, ratios):
        times, ratios = _check_samples("mass_profile", times, ratios)
        if np.any(ratios <= 0):
            raise ValidationError("mass_profile ratios must be > 0")
        # NumPy float64 leaves: cast to JAX's precision where used, so that a float64 run
        # (the tuner's judge) sees the exact knots even if the profile is made under float32
        return cls(np.asarray(times, float), np.log(np.asarray(ratios, float)))

    def __call__(self, t):
        return jnp.exp(jnp.interp(t, self.times, self.log_ratios))

    def substep_sampler(self, t0, t1, n):
        """Geometric recurrence m_{j+1} = q m_j between the values at the period's edges:
        exact (to rounding) when no knot lies strictly inside (t0, t1), as for every knot on
        the sample grid; otherwise log-linear between the period's edges."""
        m0 = self(t0)
        q = (self(t1) / m0) ** (1.0 / n)
        return m0, lambda m, tt: (m, m * q)


VARYING_MASS_TIMES = (0.0, 2.0, 2.5, 5.0, 5.5, 9.0, 9.5, 12.0, 12.5, 15.0)
VARYING_MASS_RATIOS = (1.0, 1.0, 0.1, 0.1, 18.0, 18.0, 4.0, 4.0, 0.1, 0.1)


def substep_sampler(signal, t0, t1, n):
    """(carry, step) giving signal(tt) at the n substep times tt of the period [t0, t1):
    ``value, carry = step(carry, tt)``. Signals with a ``substep_sampler`` method supply a
    cheap recurrence (docs/substeps.md measures the difference);
    the rest are evaluated at tt."""
    method = getattr(signal, "substep_sampler", None)
    if method is not None:
        return method(t0, t1, n)
    return (), lambda carry, tt: (signal(tt), carry)


# ---------------------------------------------------------------------------------- scenario
@jax.tree_util.register_dataclass
@_dc
class Scenario:
    """Reference, disturbance d(t) (rad) and tip-mass factor m(t)/(mass_ratio m0).

    ``duration`` (s) and ``name`` are static. The tip mass of a run is
    ``mass_ratio * mass_profile(t) * m0``.
    """

    reference: Any = dataclasses.field(default_factory=QuinticReference)
    disturbance: Any = dataclasses.field(default_factory=PulseDisturbance)
    mass_profile: Any = dataclasses.field(default_factory=lambda: ConstantSignal(1.0))
    duration: float = _static(default=15.0)
    name: str = _static(default="custom")

    def n_steps(self, ts: float) -> int:
        """Number of control periods N = round(T / Ts)."""
        return round(self.duration / ts)


def make_scenario(name: str, duration: float = 15.0) -> Scenario:
    """One of the built-in scenarios (docs/model.md#scenarios): "tracking", "sine" or
    "varying-mass"."""
    if name not in SCENARIOS:
        raise ValidationError(f"scenario must be one of {', '.join(SCENARIOS)}; got {name!r}")
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise ValidationError(f"duration must be a finite time in s, > 0; got {duration!r}")
    if name == "sine":
        return Scenario(disturbance=SineDisturbance(), duration=duration, name=name)
    if name == "varying-mass":
        mass = LogLinearMassProfile.from_knots(VARYING_MASS_TIMES, VARYING_MASS_RATIOS)
        return Scenario(mass_profile=mass, duration=duration, name=name)
    return Scenario(duration=duration, name=name)


def _check_samples(name, times, values):
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    if times.ndim != 1 or times.shape != values.shape or times.size < 2:
        raise ValidationError(
            f"{name}: times and values must be 1-D arrays of the same length >= 2"
        )
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(values))):
        raise ValidationError(f"{name}: times and values must be finite")
    if np.any(np.diff(times) <= 0):
        raise ValidationError(f"{name}: times must be strictly increasing")
    return times, values


def batchable_scenario(name: str, duration: float = 15.0) -> Scenario:
    """`make_scenario(name)` in the one pytree structure every built-in scenario shares (pulse +
    sine disturbance with zero amplitude where unused, log-linear mass profile on the
    varying-mass knots), so that different scenarios stack into one batch (same signals)."""
    base = make_scenario(name, duration=duration)
    dist = base.disturbance
    if isinstance(dist, PulseDisturbance):
        dist = SumSignal(dist, SineDisturbance(amplitude=0.0))
    else:
        dist = SumSignal(PulseDisturbance(amplitude=0.0), dist)
    times = np.asarray(VARYING_MASS_TIMES, dtype=float)
    mass = base.mass_profile
    if isinstance(mass, ConstantSignal):
        mass = LogLinearMassProfile(times, np.full(times.shape, math.log(float(mass.value))))
    else:
        mass = LogLinearMassProfile(np.asarray(mass.times), np.asarray(mass.log_ratios))
    ref = jax.tree.map(np.asarray, base.reference)
    dist = jax.tree.map(np.asarray, dist)
    return Scenario(ref, dist, mass, duration=duration, name="batch")


def stack_scenarios(names, duration: float = 15.0) -> Scenario:
    """One Scenario whose leaves have a leading axis, entry i being `batchable_scenario(names[i])`
    (NumPy leaves; cast to JAX's precision when used). The one batching of the built-in
    scenarios: the tuner, `flexarm stress` and `flexarm reproduce` all use it."""
    names = list(names)
    unique = list(dict.fromkeys(names))
    index = np.array([unique.index(n) for n in names], int)
    scenarios = [batchable_scenario(n, duration) for n in unique]
    stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x, float) for x in xs]), *scenarios)
    return jax.tree.map(lambda x: x[index], stacked)


def split_stacked(stacked: Scenario) -> tuple[Scenario, tuple[int, ...], tuple]:
    """(shared, varying, values) of a `stack_scenarios` result: ``shared`` is its entry 0 (NumPy
    leaves), ``varying`` the positions (in `jax.tree.leaves` order) of the leaves that differ
    between entries and ``values`` those leaves, still stacked. `join_stacked` rebuilds entry i
    from ``shared`` and the rows i of ``values``; compiling ``shared`` in as constants (as
    `flexarm reproduce` does) lets XLA fold the arithmetic on what every entry shares."""
    leaves, treedef = jax.tree.flatten(stacked)
    leaves = [np.asarray(x) for x in leaves]
    varying = tuple(i for i, x in enumerate(leaves) if np.any(x != x[:1]))
    shared = jax.tree.unflatten(treedef, [x[0] for x in leaves])
    return shared, varying, tuple(leaves[i] for i in varying)


def join_stacked(shared: Scenario, varying: tuple[int, ...], values) -> Scenario:
    """``shared`` with its leaves at positions ``varying`` replaced by ``values`` (inverse of
    `split_stacked`, one entry or, under `jax.vmap`, a batch of them)."""
    leaves, treedef = jax.tree.flatten(shared)
    for i, value in zip(varying, values, strict=True):
        leaves[i] = value
    return jax.tree.unflatten(treedef, leaves)

"""The clamped Euler-Bernoulli beam with a point tip mass: frequencies, mode shapes and the
table of modal parameters over the mass ratio that the modal link (`modal.ModalLink`)
interpolates (docs/modal.md).

Everything here is dimensionless in xi = x / L and mu = tip mass / beam mass. Mode i has
x_i = beta_i L, the i-th root of

    1 + cos x cosh x + mu x (sinh x cos x - cosh x sin x) = 0,

frequency omega_i = x_i^2 sqrt(EI / (m_b L^3)), and the shape phi_i(x) = psi_i(x / L) / sqrt(m_b)
with psi_i(xi) = A_i [(cosh x xi - cos x xi) - sigma_i (sinh x xi - sin x xi)] normalised with the
tip mass, int_0^1 psi_i^2 dxi + mu psi_i(1)^2 = 1, and signed so that psi_i(1) > 0. From it:

- Gamma_i = int_0^1 xi psi_i dxi + mu psi_i(1) (gamma_i = L sqrt(m_b) Gamma_i);
- tip participation pi_i = gamma_i phi_i(L) / L = Gamma_i psi_i(1) (sums to 1 over all modes);
- root-torque gain g_i = EI phi_i''(0) L / (phi_i(L) c) = psi_i''(0) / (3 psi_i(1)) with
  c = 3 EI / L, the ratio the strain-gauge reconstruction assumes to be 1;
- EI phi_i''(0) = omega_i^2 gamma_i, i.e. psi_i''(0) = x_i^4 Gamma_i (the hub's moment balance).

Root finding and quadrature run in NumPy (float64, once); `interpolate` is the JAX side.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .errors import ValidationError

MAX_MODES = 4
# Cantilever roots (mu = 0) and clamped-pinned roots (mu -> inf, 0 first): x_i decreases from
# CANTILEVER[i] to PINNED[i] as mu grows, so each root is bracketed.
CANTILEVER = (1.8751040687119611, 4.6940911329741745, 7.8547574382376126, 10.995540734875467)
PINNED = (0.0, 3.9266023120479220, 7.0685827456287320, 10.210176122813031)
RAYLEIGH = 33.0 / 140.0  # beam mass fraction at the tip of the static shape: x_1^4 ~ 3/(mu + it)
TABLE_MU = (1e-5, 1e10)  # the table's nodes cover this range of mu (log-spaced)
TABLE_STEP = 0.05  # node spacing in ln(mu)
_GAUSS = np.polynomial.legendre.leggauss(64)
_XI, _W = 0.5 * (_GAUSS[0] + 1.0), 0.5 * _GAUSS[1]


def frequency_equation(x, mu):
    """1 + cos x cosh x + mu x (sinh x cos x - cosh x sin x) (zero at x = beta_i L)."""
    x = np.asarray(x, float)
    return 1.0 + np.cos(x) * np.cosh(x) + mu * x * (np.sinh(x) * np.cos(x) - np.cosh(x) * np.sin(x))


def check_mu(mu, name="mu"):
    """mu as a float64 array; ValidationError unless every value is finite and > 0."""
    arr = np.asarray(mu, float)
    if arr.size == 0 or not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
        raise ValidationError(f"{name} must be finite and > 0 (tip mass / beam mass); got {mu!r}")
    return arr


def check_modes(modes, name="modes"):
    """The number of modes: an integer in 1 .. MAX_MODES, else ValidationError."""
    if isinstance(modes, bool) or not isinstance(modes, int | np.integer):
        raise ValidationError(f"{name} must be an integer in 1 .. {MAX_MODES}; got {modes!r}")
    if not 1 <= modes <= MAX_MODES:
        raise ValidationError(f"{name} must be an integer in 1 .. {MAX_MODES}; got {modes!r}")
    return int(modes)


def beta_l(mu, modes=MAX_MODES):
    """The first ``modes`` roots x_i = beta_i L for each mu: shape mu.shape + (modes,).

    Bisection in each root's bracket (PINNED[i], CANTILEVER[i]) to float64 precision."""
    modes = check_modes(modes)
    mu = check_mu(mu)[..., None]
    lo = np.broadcast_to(np.array(PINNED[:modes]), (*mu.shape[:-1], modes)).copy()
    hi = np.broadcast_to(np.array(CANTILEVER[:modes]), lo.shape).copy()
    # f > 0 at the pinned end (f(0) = 2 for mode 1), < 0 at the cantilever end of the
    # brackets of odd modes, and the reverse for even ones: track the sign at lo
    sign_lo = np.where(np.arange(modes) % 2 == 0, 1.0, -1.0)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        up = np.sign(frequency_equation(mid, mu)) == sign_lo
        lo, hi = np.where(up, mid, lo), np.where(up, hi, mid)
    return 0.5 * (lo + hi)


def _sinh_minus_sin(y):
    """sinh y - sin y without cancellation at small y (series 2 (y^3/3! + y^7/7! + ...))."""
    y = np.asarray(y, float)
    small = np.abs(y) < 1.0
    ys = np.where(small, y, 0.0)
    series = 2.0 * (ys**3 / 6.0 + ys**7 / 5040.0 + ys**11 / 39916800.0 + ys**15 / 1.307674368e12)
    return np.where(small, series, np.sinh(y) - np.sin(y))


def _cosh_minus_cos(y):
    """cosh y - cos y = 2 sinh^2(y/2) + 2 sin^2(y/2) (no cancellation)."""
    return 2.0 * (np.sinh(0.5 * y) ** 2 + np.sin(0.5 * y) ** 2)


class ModeShapes(NamedTuple):
    """The mass-normalised mode shapes psi_i(xi) at one mu (arrays over the modes).

    ``beta_l`` x_i; ``sigma`` sigma_i; ``amplitude`` A_i; ``tip`` psi_i(1); ``gamma`` Gamma_i
    (by quadrature); ``mu`` the mass ratio."""

    mu: float
    beta_l: np.ndarray
    sigma: np.ndarray
    amplitude: np.ndarray
    tip: np.ndarray
    gamma: np.ndarray

    def shape(self, xi):
        """psi_i(xi), shape (modes,) + xi.shape (dimensionless; phi_i = psi_i / sqrt(m_b))."""
        y = self.beta_l.reshape((-1,) + (1,) * np.ndim(xi)) * np.asarray(xi, float)
        a, s = (v.reshape(y.shape[:1] + (1,) * np.ndim(xi)) for v in (self.amplitude, self.sigma))
        return a * (_cosh_minus_cos(y) - s * _sinh_minus_sin(y))

    def curvature(self, xi):
        """psi_i''(xi) (d^2/dxi^2; phi_i'' = psi_i'' / (L^2 sqrt(m_b)))."""
        x = self.beta_l.reshape((-1,) + (1,) * np.ndim(xi))
        y = x * np.asarray(xi, float)
        a, s = (v.reshape(y.shape[:1] + (1,) * np.ndim(xi)) for v in (self.amplitude, self.sigma))
        return a * x**2 * ((np.cosh(y) + np.cos(y)) - s * (np.sinh(y) + np.sin(y)))

    @property
    def tip_participation(self):
        """pi_i = Gamma_i psi_i(1) = gamma_i phi_i(L) / L."""
        return self.gamma * self.tip

    @property
    def root_torque_gain(self):
        """g_i = psi_i''(0) / (3 psi_i(1)) = EI phi_i''(0) L / (phi_i(L) c)."""
        return 2.0 * self.amplitude * self.beta_l**2 / (3.0 * self.tip)


def _unit_tip(x, mu):
    """psi_i(1) / A_i, in the form that does not cancel: 2 (cosh x sin x - cos x sinh x) /
    (sinh x + sin x) for mu < 1; for mu >= 1 (where that difference vanishes as x tends to a
    clamped-pinned root) the frequency equation's 2 (1 + cos x cosh x) / (mu x (sinh x + sin x))."""
    denom = np.sinh(x) + np.sin(x)
    direct = 2.0 * (np.cosh(x) * np.sin(x) - np.cos(x) * np.sinh(x)) / denom
    via_root = 2.0 * (1.0 + np.cos(x) * np.cosh(x)) / (np.maximum(mu, 1.0) * x * denom)
    return np.where(mu < 1.0, direct, via_root)


def mode_shapes(mu: float, modes: int = MAX_MODES) -> ModeShapes:
    """The first ``modes`` mass-normalised mode shapes at tip mass / beam mass = mu."""
    mu = float(check_mu(mu))
    x = beta_l(mu, modes)
    sigma = (np.cosh(x) + np.cos(x)) / (np.sinh(x) + np.sin(x))
    y = x[:, None] * _XI
    raw = _cosh_minus_cos(y) - sigma[:, None] * _sinh_minus_sin(y)
    tip = _unit_tip(x, mu)
    amplitude = np.sign(tip) / np.sqrt(raw**2 @ _W + mu * tip**2)
    gamma = amplitude * (raw @ (_W * _XI) + mu * tip)
    return ModeShapes(mu, x, sigma, amplitude, amplitude * tip, gamma)


class ModalQuantities(NamedTuple):
    """Dimensionless modal parameters over mu (arrays mu.shape + (modes,)): beta_i L, the tip
    participation pi_i and the root-torque gain g_i."""

    beta_l: np.ndarray
    tip_participation: np.ndarray
    root_torque_gain: np.ndarray


def modal_quantities(mu, modes: int = MAX_MODES) -> ModalQuantities:
    """beta_i L, pi_i and g_i by root finding, vectorised over mu (no quadrature: pi_i uses
    Gamma_i = psi_i''(0) / x_i^4 and the closed-form norm; `mode_shapes` checks both)."""
    mu_arr = check_mu(mu)
    x = beta_l(mu_arr, modes)
    m = mu_arr[..., None]
    tip = _unit_tip(x, m)
    norm2 = _norm_integral(x) + m * tip**2
    pi = 2.0 * tip / (x**2 * norm2)  # Gamma psi(1) = (2 A / x^2) (A tip), A^2 = 1 / norm2
    g = 2.0 * x**2 / (3.0 * tip)
    return ModalQuantities(x, pi, g)


def _norm_integral(x):
    """int_0^1 [(cosh x xi - cos x xi) - sigma (sinh x xi - sin x xi)]^2 dxi by quadrature."""
    sigma = (np.cosh(x) + np.cos(x)) / (np.sinh(x) + np.sin(x))
    y = x[..., None] * _XI
    raw = _cosh_minus_cos(y) - sigma[..., None] * _sinh_minus_sin(y)
    return raw**2 @ _W


# ---------------------------------------------------------------------------------- table
def _scaled(q: ModalQuantities, mu):
    """The tabulated forms, bounded and tending to constants at both ends of ln(mu): mode 1
    x^4 (mu + 33/140) / 3, pi, g; modes >= 2 x^4, pi (1 + mu), g / (1 + mu). Shape (3, ..., N)."""
    m = np.asarray(mu, float)[..., None]
    first = np.arange(q.beta_l.shape[-1]) == 0
    x4 = q.beta_l**4
    return np.stack(
        [
            np.where(first, x4 * (m + RAYLEIGH) / 3.0, x4),
            np.where(first, q.tip_participation, q.tip_participation * (1.0 + m)),
            np.where(first, q.root_torque_gain, q.root_torque_gain / (1.0 + m)),
        ]
    )


class ModalTable(NamedTuple):
    """Cubic Hermite table of the scaled modal parameters over s = ln(mu): nodes s0 + j ds,
    ``values`` and ``slopes`` (d/ds) of shape (nodes, 3, MAX_MODES)."""

    s0: float
    ds: float
    values: np.ndarray
    slopes: np.ndarray


@functools.lru_cache(maxsize=1)
def modal_table() -> ModalTable:
    """The table over mu in `TABLE_MU` (built once, about 0.1 s)."""
    lo, hi = (math.log(v) for v in TABLE_MU)
    n = round((hi - lo) / TABLE_STEP)
    s = lo + (hi - lo) * np.arange(n + 1) / n
    delta = 1e-4  # central difference in s: truncation ~1e-9, rounding ~1e-11
    vals = [_scaled(modal_quantities(np.exp(v)), np.exp(v)) for v in (s, s + delta, s - delta)]
    slopes = (vals[1] - vals[2]) / (2 * delta)
    return ModalTable(lo, (hi - lo) / n, np.moveaxis(vals[0], 1, 0), np.moveaxis(slopes, 1, 0))


def interpolate(mu, modes: int = MAX_MODES):
    """(beta_i L)^4, pi_i and g_i at tip mass / beam mass ``mu`` (a JAX scalar; traced and
    differentiable), each of shape (modes,), from `modal_table` (relative error < 1e-6 over
    `TABLE_MU`, tested against root finding). Outside the table the scaled forms continue
    linearly in mu below it and in 1/mu above it (their asymptotic forms)."""
    table = modal_table()
    dtype = jnp.result_type(mu, float)
    values = jnp.asarray(table.values[:, :, :modes], dtype)
    slopes = jnp.asarray(table.slopes[:, :, :modes], dtype)
    n = values.shape[0]
    mu = jnp.asarray(mu, dtype)
    s = jnp.log(mu)
    u = (s - table.s0) / table.ds
    j = jnp.clip(jnp.floor(u), 0, n - 2).astype(jnp.int32)
    t = jnp.clip(u - j, 0.0, 1.0)
    v0, v1, d0, d1 = values[j], values[j + 1], slopes[j] * table.ds, slopes[j + 1] * table.ds
    t2, t3 = t * t, t * t * t
    h00, h10, h01, h11 = 2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + t, 3 * t2 - 2 * t3, t3 - t2
    inside = h00 * v0 + h10 * d0 + h01 * v1 + h11 * d1
    mu_lo, mu_hi = (math.exp(table.s0), math.exp(table.s0 + (n - 1) * table.ds))
    below = values[0] + slopes[0] * (mu / mu_lo - 1.0)  # dF/dmu = F'(s) / mu
    above = values[-1] + slopes[-1] * (1.0 - mu_hi / mu)  # dF/d(1/mu) = -mu F'(s)
    scaled = jnp.where(mu < mu_lo, below, jnp.where(mu > mu_hi, above, inside))
    first = jnp.arange(modes) == 0
    x4 = jnp.where(first, 3.0 * scaled[0] / (mu + RAYLEIGH), scaled[0])
    pi = jnp.where(first, scaled[1], scaled[1] / (1.0 + mu))
    g = jnp.where(first, scaled[2], scaled[2] * (1.0 + mu))
    return x4, pi, g

"""Outer-loop controllers (docs/model.md#controllers): PID, PID+DOB, ADRC and SM-ADRC.

Each controller is a small pytree: its mode switches are static fields (changing them
recompiles), its continuous settings (e.g. the smoothing width ``eps``) are traced. Gains are a
separate NamedTuple pytree, the thing one differentiates. All controllers follow one protocol::

    state = controller.init(gains)
    u, state, info = controller.step(gains, state, y, reference, ts)

with ``y`` the measured tip angle (rad), ``reference = (r, dr, ddr)`` (rad, rad/s, rad/s^2),
``ts`` the sample time (s), ``u`` the commanded gearbox angle (rad) and ``info`` a dict with at
least ``"kappa"`` (the SM gain; 0 for controllers without it).
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ValidationError
from .plant import nominal_omega0

SIGN_LAWS = ("exact", "smooth", "surrogate")
GAIN_LAWS = ("eq24", "eq31", "constant")
SURFACES = ("eta_e1_plus_e2", "e1_plus_eta_e2")


def _static(default):
    return dataclasses.field(default=default, metadata={"static": True})


def _zeros(n):
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    return tuple(jnp.zeros((), dtype) for _ in range(n))


# ------------------------------------------------------------------------------------- gains
class PIDGains(NamedTuple):
    """PID gains on the tip error (Section 4.1): u = kp e + ki int(e) + kd de/dt."""

    kp: float = 1.3
    ki: float = 6.02
    kd: float = 0.26


class PIDDOBGains(NamedTuple):
    """PID gains plus the DOB filter bandwidth wq (rad/s) of Q(s) = wq^2 / (s + wq)^2 (assumed)."""

    kp: float = 1.3
    ki: float = 6.02
    kd: float = 0.26
    wq: float = 40.0


class ADRCGains(NamedTuple):
    """Linear ADRC: controller bandwidth wc, observer bandwidth wo (rad/s), b_hat (1/s^2)."""

    wc: float = 5.0
    wo: float = 40.0
    bhat: float = 56.94


class SMADRCGains(NamedTuple):
    """SM-ADRC: ADRC gains plus surface constant eta (1/s) and the SM gain-law parameters.

    lam is lambda1 of eq. 24; lam2 (eq. 31, default assumed 0.02) and kappa0 (constant kappa,
    default assumed 1.0) are only used by those gain laws.
    """

    wc: float = 5.0
    wo: float = 40.0
    bhat: float = 56.94
    eta: float = 5.0
    lam: float = 0.02
    lam2: float = 0.02
    kappa0: float = 1.0


# ------------------------------------------------------------------------------------ states
class PIDState(NamedTuple):
    integral: jax.Array  # rad s
    e_prev: jax.Array  # rad
    started: jax.Array  # 0 at k = 0 (no derivative yet), 1 afterwards
    d_filt: jax.Array  # rad/s: the low-pass filtered derivative (unused when the filter is off)


class DOBState(NamedTuple):
    pid: PIDState
    qa1: jax.Array
    qa2: jax.Array
    qb1: jax.Array
    qb2: jax.Array


class ESOState(NamedTuple):
    """Extended-state observer: z1 ~ y, z2 ~ dy/dt, z3 ~ total disturbance f."""

    z1: jax.Array
    z2: jax.Array
    z3: jax.Array


# Allowed ranges: (lower bound, whether the bound itself is allowed). Gains not listed: any finite.
GAIN_RANGES = {
    "wc": (0.0, False),
    "wo": (0.0, False),
    "bhat": (0.0, False),
    "eta": (0.0, False),
    "wq": (0.0, False),
    "lam": (0.0, True),
    "lam2": (0.0, True),
    "kappa0": (0.0, True),
}


def check_gain(name, value):
    """Raise ValueError naming the gain and its allowed range if a concrete value is invalid."""
    if isinstance(value, jax.core.Tracer):
        return
    try:
        arr = [float(v) for v in np.ravel(np.asarray(value, dtype=float))]
    except (TypeError, ValueError):
        raise ValidationError(f"gain {name} must be a number; got {value!r}") from None
    lo, inclusive = GAIN_RANGES.get(name, (None, True))
    for v in arr:
        if not math.isfinite(v):
            raise ValidationError(f"gain {name} must be finite; got {v!r}")
        if lo is not None and (v < lo or (v == lo and not inclusive)):
            rel = ">=" if inclusive else ">"
            raise ValidationError(f"gain {name} must be {rel} {lo:g}; got {v!r}")


class Controller(abc.ABC):
    """Abstract outer-loop controller (the protocol in the module docstring).

    Subclasses are frozen dataclasses registered as pytrees (static fields: modes; other
    fields: traced settings) and declare, as class attributes, their registry ``name``,
    ``gains_type`` (a NamedTuple with the paper defaults), ``default_bounds`` (the range of
    each gain a search may use) and whether they have a switching law (then also a traced
    ``eps`` and the `smoothed` / `surrogate` variants). `register_controller` makes one known
    to the CLI, sweeps and tuning; labels and colours (`style`), command-line options
    (`cli_common`) and tuning settings (`tuning.targets`) have registries of their own.
    """

    name: str = ""
    gains_type: type = NamedTuple
    # The range of each gain (absolute values) a search may use; tuning works on log-gains.
    default_bounds: ClassVar[dict] = {}
    # Whether the controller has a discontinuous switching law with a tanh(s/eps) variant.
    has_switching_law: bool = False

    def smoothed(self, eps):
        """The same controller with its switching law replaced by tanh(s / eps)."""
        raise TypeError(f"controller {self.name} has no switching law to smooth")

    def surrogate(self, eps):
        """The same controller simulating its exact switching law, differentiated as if it were
        tanh(s / eps) (a straight-through gradient along the exact trajectory)."""
        raise TypeError(f"controller {self.name} has no switching law")

    def check_gains(self, gains, ts):
        """Raise ValueError (naming the gain and its allowed range) for concrete gains that the
        controller's discretisation at sample time ts (s) cannot run; default: none."""
        return None

    @abc.abstractmethod
    def init(self, gains):
        """The controller state at rest (a pytree of scalars)."""

    @abc.abstractmethod
    def step(self, gains, state, y, reference, ts):
        """(u in rad, new state, info dict with at least "kappa") for the measured tip angle y
        (rad), reference (r, dr, ddr) and sample time ts (s)."""

    @property
    def gain_names(self) -> tuple[str, ...]:
        return self.gains_type._fields

    def default_gains(self):
        """The paper-preset gains (docs/model.md#parameters)."""
        return self.gains_type()

    def make_gains(self, values=None, **kwargs):
        """Gains from a mapping/keywords; unknown names raise, missing ones take the default."""
        if isinstance(values, self.gains_type):
            return values
        merged = dict(values or {}, **kwargs)
        unknown = sorted(set(merged) - set(self.gain_names))
        if unknown:
            raise ValidationError(
                f"unknown gain {unknown[0]!r} for controller {self.name}; "
                f"allowed: {', '.join(self.gain_names)}"
            )
        for key, val in merged.items():
            check_gain(key, val)
        return self.gains_type(**merged)


def _pid_step(gains, state: PIDState, e, ts, wd=0.0):
    """PID with the backward-difference derivative, low-pass filtered by wd / (s + wd)
    (backward Euler: Df_k = Df_{k-1} + a (D_k - Df_{k-1}), a = Ts wd / (1 + Ts wd)) when the
    filter bandwidth wd (rad/s) is > 0; wd = 0: the raw difference (bit for bit)."""
    integral = state.integral + ts * e
    raw = state.started * (e - state.e_prev) / ts
    wd = jnp.asarray(wd, raw.dtype)
    a = ts * wd / (1.0 + ts * wd)
    d_filt = state.d_filt + a * (raw - state.d_filt)
    deriv = jnp.where(wd > 0, d_filt, raw)
    u = gains.kp * e + gains.ki * integral + gains.kd * deriv
    return u, PIDState(integral, e, jnp.ones_like(state.started), d_filt)


def _check_derivative_filter(wd):
    if isinstance(wd, jax.core.Tracer):
        return
    arr = np.ravel(np.asarray(wd, dtype=float))
    if not (np.all(np.isfinite(arr)) and np.all(arr >= 0)):
        raise ValidationError(
            f"derivative_filter (--derivative-filter) must be finite and >= 0 (the derivative's "
            f"low-pass bandwidth in rad/s; 0 = raw difference); got {wd!r}"
        )


def eso_update(gains, z: ESOState, y, u, ts):
    """One forward-Euler step of the linear ESO (eq. 15), b = (3 wo, 3 wo^2, wo^3)."""
    wo = gains.wo
    ep = y - z.z1
    return ESOState(
        z.z1 + ts * (z.z2 + 3.0 * wo * ep),
        z.z2 + ts * (z.z3 + 3.0 * wo**2 * ep + gains.bhat * u),
        z.z3 + ts * (wo**3 * ep),
    )


def _adrc_u0(gains, z: ESOState, reference):
    r, dr, _ = reference
    return gains.wc**2 * (r - z.z1) + 2.0 * gains.wc * (dr - z.z2)


# ------------------------------------------------------------------------------- controllers
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PID(Controller):
    """PID on the tip error, backward-difference derivative (D = 0 at k = 0).

    ``derivative_filter`` (traced, rad/s): bandwidth wd of a first-order low-pass filter
    wd / (s + wd) on the derivative (beyond the article: a remedy for encoder quantisation and
    gauge noise, docs/benchmark.md#realism-options); 0 (default) = the article's raw
    difference, bit for bit.
    """

    derivative_filter: float = 0.0
    name = "pid"
    gains_type = PIDGains
    default_bounds: ClassVar[dict] = {"kp": (0.01, 200.0), "ki": (0.01, 500.0), "kd": (1e-3, 10.0)}

    def check_gains(self, gains, ts):
        _check_derivative_filter(self.derivative_filter)

    def init(self, gains) -> PIDState:
        return PIDState(*_zeros(4))

    def step(self, gains, state, y, reference, ts):
        u, state = _pid_step(gains, state, reference[0] - y, ts, self.derivative_filter)
        return u, state, {"kappa": jnp.zeros_like(u)}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PIDDOB(Controller):
    """PID plus a disturbance observer on the nominal link Pn = w0^2 / (s^2 + w0^2).

    ``omega0_nominal`` (rad/s) is the nominal natural frequency of the inverse model;
    ``derivative_filter`` as in `PID` (0 = raw difference).
    """

    omega0_nominal: float = dataclasses.field(default_factory=nominal_omega0)
    derivative_filter: float = 0.0
    name = "pid-dob"
    gains_type = PIDDOBGains
    default_bounds: ClassVar[dict] = {**PID.default_bounds, "wq": (0.1, 400.0)}

    def check_gains(self, gains, ts):
        """The forward-Euler Q filter has the double pole 1 - wq Ts: it is a low-pass filter
        only for 0 < wq < 1 / Ts (beyond, it rings at the Nyquist rate and the loop blows up)."""
        _check_derivative_filter(self.derivative_filter)
        wq = gains.wq
        if isinstance(wq, jax.core.Tracer):
            return
        top = float(np.max(np.asarray(wq, dtype=float)))
        if not top * ts < 1.0:
            raise ValidationError(
                f"gain wq = {top:g} rad/s is too high for the Euler-discretised DOB filter at "
                f"Ts = {ts:g} s: allowed 0 < wq < 1/Ts = {1.0 / ts:g} rad/s"
            )

    def init(self, gains) -> DOBState:
        return DOBState(PIDState(*_zeros(4)), *_zeros(4))

    def step(self, gains, state, y, reference, ts):
        e = reference[0] - y
        u_pid, pid = _pid_step(gains, state.pid, e, ts, self.derivative_filter)
        wq, w02 = gains.wq, self.omega0_nominal**2
        qpy = (wq**2 / w02) * ((w02 - wq**2) * state.qa1 - 2.0 * wq * state.qa2 + y)
        dhat = qpy - wq**2 * state.qb1
        u = u_pid - dhat
        new = DOBState(
            pid,
            state.qa1 + ts * state.qa2,
            state.qa2 + ts * (-(wq**2) * state.qa1 - 2.0 * wq * state.qa2 + y),
            state.qb1 + ts * state.qb2,
            state.qb2 + ts * (-(wq**2) * state.qb1 - 2.0 * wq * state.qb2 + u),
        )
        return u, new, {"kappa": jnp.zeros_like(u), "dhat": dhat}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ADRC(Controller):
    """Linear ADRC with the bandwidth-parameterised ESO (k1 = wc^2, k2 = 2 wc)."""

    name = "adrc"
    gains_type = ADRCGains
    default_bounds: ClassVar[dict] = {
        "wc": (0.1, 60.0),
        "wo": (1.0, 3000.0),
        "bhat": (0.5, 10000.0),
    }

    def init(self, gains) -> ESOState:
        return ESOState(*_zeros(3))

    def step(self, gains, state, y, reference, ts):
        u0 = _adrc_u0(gains, state, reference)
        u = (u0 - state.z3) / gains.bhat
        return u, eso_update(gains, state, y, u, ts), {"kappa": jnp.zeros_like(u), "u0": u0}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SMADRC(Controller):
    """ADRC plus the sliding-mode robust term (eqs. 22, 24): u = (u0 - z3 - kappa sgn(s)) / b_hat.

    Static options:
      sign: "exact" (sign, sgn(0) = 0), "smooth" (tanh(s / eps)) or "surrogate" (the exact sign,
        differentiated as tanh(s / eps)).
      gain_law: "eq24" (lam |dz3/dt| + |u0| + |eta e2 - ddr|), "eq31" (lam2 |z3| in place of the
        first term) or "constant" (kappa = kappa0).
      surface: "eta_e1_plus_e2" (s = eta e1 + e2, default) or "e1_plus_eta_e2" (the text's form).
    Traced: eps, the tanh width in units of s (rad/s) for the smooth sign.
    """

    eps: float = 0.01
    sign: str = _static("exact")
    gain_law: str = _static("eq24")
    surface: str = _static("eta_e1_plus_e2")
    name = "sm-adrc"
    gains_type = SMADRCGains
    default_bounds: ClassVar[dict] = {
        **ADRC.default_bounds,
        "eta": (0.05, 100.0),
        "lam": (1e-5, 1.0),
        "lam2": (1e-5, 1.0),
        "kappa0": (1e-4, 100.0),
    }
    has_switching_law = True

    def smoothed(self, eps):
        return dataclasses.replace(self, sign="smooth", eps=eps)

    def surrogate(self, eps):
        return dataclasses.replace(self, sign="surrogate", eps=eps)

    def __post_init__(self):
        for field, allowed in (
            ("sign", SIGN_LAWS),
            ("gain_law", GAIN_LAWS),
            ("surface", SURFACES),
        ):
            if getattr(self, field) not in allowed:
                raise ValidationError(
                    f"{field} must be one of {', '.join(allowed)}; got {getattr(self, field)!r}"
                )
        if isinstance(self.eps, int | float) and not (math.isfinite(self.eps) and self.eps > 0):
            raise ValidationError(f"eps must be finite and > 0 (tanh width); got {self.eps!r}")

    def init(self, gains) -> ESOState:
        return ESOState(*_zeros(3))

    def sliding_surface(self, gains, z: ESOState, reference):
        r, dr, _ = reference
        e1, e2 = z.z1 - r, z.z2 - dr
        if self.surface == "eta_e1_plus_e2":
            return gains.eta * e1 + e2, e2
        return e1 + gains.eta * e2, e2

    def step(self, gains, state, y, reference, ts):
        u0 = _adrc_u0(gains, state, reference)
        s, e2 = self.sliding_surface(gains, state, reference)
        ddr = reference[2]
        common = jnp.abs(u0) + jnp.abs(gains.eta * e2 - ddr)
        if self.gain_law == "eq24":
            fdot_hat = gains.wo**3 * (y - state.z1)
            kappa = gains.lam * jnp.abs(fdot_hat) + common
        elif self.gain_law == "eq31":
            kappa = gains.lam2 * jnp.abs(state.z3) + common
        else:
            kappa = gains.kappa0 * jnp.ones_like(u0)
        if self.sign == "exact":
            sgn = jnp.sign(s)
        elif self.sign == "smooth":
            sgn = jnp.tanh(s / self.eps)
        else:  # surrogate: the exact sign forward, the derivative of tanh(s / eps) backward
            smooth = jnp.tanh(s / self.eps)
            sgn = jax.lax.stop_gradient(jnp.sign(s) - smooth) + smooth
        u = (u0 - state.z3 - kappa * sgn) / gains.bhat
        return u, eso_update(gains, state, y, u, ts), {"kappa": kappa, "u0": u0, "s": s}


CONTROLLERS = {"pid": PID, "pid-dob": PIDDOB, "adrc": ADRC, "sm-adrc": SMADRC}


def register_controller(cls: type[Controller]) -> type[Controller]:
    """Add a `Controller` subclass to `CONTROLLERS` under ``cls.name`` (usable as a decorator):
    the CLI, sweeps and tuning then accept it by name. Every gain needs a default bound."""
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise TypeError(f"register_controller needs a Controller subclass; got {cls!r}")
    if not cls.name:
        raise ValidationError(f"controller class {cls.__name__} declares no name")
    missing = [g for g in cls.gains_type._fields if g not in cls.default_bounds]
    if missing:
        raise ValidationError(
            f"controller {cls.name} declares no default_bounds for gain {missing[0]!r}"
        )
    CONTROLLERS[cls.name] = cls
    return cls


def make_controller(name: str, **options):
    """A controller by CLI name ("pid", "pid-dob", "adrc", "sm-adrc", ...) with its options."""
    if name not in CONTROLLERS:
        raise ValidationError(f"controller must be one of {', '.join(CONTROLLERS)}; got {name!r}")
    return CONTROLLERS[name](**options)

"""What is tuned: a target (a controller, or its boundary-layer variant) and its log-gain box.

A target's parameter vector theta holds log(gain) of its free gains. For a controller with a
switching law (`Controller.has_switching_law`) there are two targets: ``<name>`` keeps the
exact law (the deployed and judged law is the exact sign), and ``<name>-bl`` deploys the
boundary-layer law tanh(s / eps) with ``eps`` a tuned gain (judged with its own eps). The
registry `TUNING` holds how each controller is tuned (`TuningSpec`): frozen gains, option
targets ``<name>-<suffix>`` that also tune a traced option (PID's ``pid-df``: its derivative
filter, rad/s) and gains searched as products.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..controllers import CONTROLLERS, make_controller
from ..errors import ValidationError
from ..style import controller_label

BL_SUFFIX = "-bl"
EPS = "eps"


class TuningSpec(NamedTuple):
    """How a controller is tuned by default.

    frozen: gains left at their initial values unless ``[gains.<target>] free`` names them
    (e.g. gains the default law does not use). option_targets: suffix -> (controller field,
    its box): targets ``<name>-<suffix>`` that also tune that traced option. ratios: gain ->
    (other gain, box of the product) that may be searched as log(gain x other) instead of
    log(gain) (``[gains.<target>] ratios``); default_ratios: those searched so by default.
    eps_box: the box of a boundary-layer width eps (rad/s), for a switching law.
    starts_from: (controller, gain, values): the target ``<name>`` continues that controller's
    pipeline from its judged gain sets, each with ``gain`` at every one of ``values`` (its own
    gains beyond that controller's), then searches and refines (PID+DOB from PID with a slow
    DOB, low wq).
    """

    frozen: tuple = ()
    option_targets: dict = {}  # noqa: RUF012 (a NamedTuple default, never mutated)
    ratios: dict = {}  # noqa: RUF012
    default_ratios: tuple = ()
    eps_box: tuple = (1e-4, 1.0)
    starts_from: tuple = ()


# With SM-ADRC's eq. 24 law the observer's z2 update has the error terms
# (3 - lam wo sgn(s) sgn(e)) wo^2 e (e = y - z1): lam wo > 3 can reverse the injection. The
# judged optima sit just below 3, an edge that is a diagonal in (log lam, log wo) and a plane of
# constant coordinate in (log(lam wo), log wo); below lam wo ~ 0.3 lies an ADRC-like basin
# about ten times worse, which the default box leaves out (docs/tuning.md).
_PID_FILTER = {"df": ("derivative_filter", (5.0, 5000.0))}
TUNING: dict[str, TuningSpec] = {
    "pid": TuningSpec(option_targets=_PID_FILTER),
    "pid-dob": TuningSpec(
        option_targets=_PID_FILTER, starts_from=("pid", "wq", (0.1, 0.2, 0.4, 0.8))
    ),
    "adrc": TuningSpec(),
    "sm-adrc": TuningSpec(
        frozen=("lam2", "kappa0"), ratios={"lam": ("wo", (0.3, 30.0))}, default_ratios=("lam",)
    ),
}


def register_tuning(name: str, spec: TuningSpec) -> None:
    """The tuning settings of a registered controller (by default: every gain free, no option
    targets, no ratios)."""
    if name not in CONTROLLERS:
        raise ValidationError(f"controller must be one of {', '.join(CONTROLLERS)}; got {name!r}")
    TUNING[name] = spec


def tuning_spec(name: str) -> TuningSpec:
    return TUNING.get(name, TuningSpec())


def target_names() -> tuple[str, ...]:
    """Every tunable target: each controller, plus ``<name>-bl`` for switching laws and
    ``<name>-<suffix>`` for each of its `Controller.option_targets` (e.g. ``pid-df``)."""
    names = []
    for name, cls in CONTROLLERS.items():
        names.append(name)
        if cls.has_switching_law:
            names.append(name + BL_SUFFIX)
        names.extend(f"{name}-{suffix}" for suffix in tuning_spec(name).option_targets)
    return tuple(names)


def default_targets() -> tuple[str, ...]:
    """What `make tune` tunes: each controller, plus ``<name>-bl`` (not the option targets)."""
    return tuple(t for t in target_names() if _parse(t)[2] is None)


def _parse(target: str):
    """(controller name, boundary layer?, (option field, bounds) or None) of a target."""
    if target not in target_names():
        raise ValueError(f"target must be one of {', '.join(target_names())}; got {target!r}")
    if target in CONTROLLERS:
        return target, False, None
    if target.endswith(BL_SUFFIX) and target[: -len(BL_SUFFIX)] in CONTROLLERS:
        return target[: -len(BL_SUFFIX)], True, None
    for name in CONTROLLERS:
        for suffix, option in tuning_spec(name).option_targets.items():
            if target == f"{name}-{suffix}":
                return name, False, option
    raise AssertionError(target)


def split_target(target: str) -> tuple[str, bool]:
    """(controller name, boundary layer?) of a target name."""
    name, bl, _ = _parse(target)
    return name, bl


def target_label(target: str) -> str:
    """ "SM-ADRC (exact sign)", "SM-ADRC (boundary layer)", "PID", "PID (derivative filter
    tuned)", ..."""
    name, bl, option = _parse(target)
    label = controller_label(name)
    if bl:
        return f"{label} (boundary layer)"
    if option:
        return f"{label} ({option[0].replace('_', ' ')} tuned)"
    return f"{label} (exact sign)" if CONTROLLERS[name].has_switching_law else label


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Log-gain box of one target (static, hashable).

    ``names``: every parameter of the target in order (the controller's gains, then ``eps``
    for a boundary-layer target); ``free`` the tuned ones, boxed to [lower, upper]; the others
    stay at ``initial``. ``ratios``: pairs (gain, other) of free gains whose tuned coordinate
    is log(gain * other), not log(gain); the box of such a gain bounds the product
    (`Controller.tuning_ratios`). theta holds the tuned coordinates; `log_gains` maps it to
    the log-gains (a linear map).
    """

    target: str
    names: tuple
    free: tuple
    initial: tuple
    lower: tuple
    upper: tuple
    ratios: tuple = ()

    def _other(self, name):
        """The gain that ``name`` is tuned as a product with (None: log(name) itself)."""
        return next((o for g, o in self.ratios if g == name), None)

    @classmethod
    def default(cls, target: str, free=None, bounds=None, initial=None, ratios=None) -> GainSpace:
        """The box of a target from its controller's declared bounds (overridable); ``ratios``
        {gain: other}: those gains tuned as products, boxed by the controller's
        `tuning_ratios` or by ``bounds`` (which then bound the product); None: the
        controller's `default_ratios` whose two gains are free ({}: none)."""
        name, bl, option = _parse(target)
        ctrl, spec = make_controller(name), tuning_spec(name)
        values = dict(ctrl.default_gains()._asdict())
        box = dict(ctrl.default_bounds)
        names = list(ctrl.gain_names)
        if bl:
            values[EPS] = float(ctrl.eps)
            box[EPS] = tuple(spec.eps_box)
            names.append(EPS)
        if option:  # starts at the box's top (e.g. the widest filter: nearly the raw law)
            field, box_of_option = option
            values[field], box[field] = float(box_of_option[1]), tuple(box_of_option)
            names.append(field)
        missing = [n for n in names if n not in box]
        if missing:
            raise ValueError(
                f"controller {name} declares no default_bounds for gain {missing[0]!r}: "
                "add it to the controller's default_bounds"
            )
        values.update(initial or {})
        if free is None:
            free = [n for n in names if n not in spec.frozen]
        free = tuple(n for n in names if n in free)
        if ratios is None:
            ratios = {
                g: spec.ratios[g][0]
                for g in spec.default_ratios
                if g in free and spec.ratios[g][0] in free
            }
            given = sorted(set(ratios) & set(bounds or {}))
            if given:  # lam's own box or the product's? The config must say.
                g = given[0]
                raise ValueError(
                    f"bounds.{g}: {name} tunes {g} as {g} * {ratios[g]} by default, so say "
                    f'which box this is: ratios = {{ {g} = "{ratios[g]}" }} (it bounds the '
                    f"product) or ratios = {{}} (it bounds {g})"
                )
        ratios = dict(ratios)
        for g, o in ratios.items():
            if g not in free or o not in free or o in ratios or g == o:
                raise ValueError(
                    f"ratio {g} * {o}: both gains must be free, and {o} not itself a ratio"
                )
            declared = spec.ratios.get(g)
            if declared and declared[0] == o:  # the controller's box of the product
                box[g] = tuple(declared[1])
            elif g not in (bounds or {}):
                raise ValueError(
                    f"ratio {g} * {o}: {name} declares no box for the product; give bounds.{g}"
                )
        box.update(bounds or {})
        return cls(
            target=target,
            names=tuple(names),
            free=free,
            initial=tuple(float(values[n]) for n in names),
            lower=tuple(float(box[n][0]) for n in free),
            upper=tuple(float(box[n][1]) for n in free),
            ratios=tuple((g, o) for g in free for o in [ratios.get(g)] if o),
        )

    @property
    def dim(self) -> int:
        return len(self.free)

    @property
    def log_lower(self) -> np.ndarray:
        return np.log(np.asarray(self.lower))

    @property
    def log_upper(self) -> np.ndarray:
        return np.log(np.asarray(self.upper))

    @property
    def log_width(self) -> np.ndarray:
        """The box's width in log-gains (theta = log_lower + u * log_width, u in [0, 1])."""
        return self.log_upper - self.log_lower

    def from_unit(self, u) -> np.ndarray:
        """theta for points u in [0, 1]^dim (log-uniform in the box)."""
        return self.log_lower + np.asarray(u) * self.log_width

    def to_unit(self, theta) -> np.ndarray:
        """u in [0, 1]^dim of log-gains ``theta`` (clipped to the box): `from_unit`'s inverse."""
        return np.clip((np.asarray(theta) - self.log_lower) / self.log_width, 0.0, 1.0)

    def encode(self, gains: dict | None = None) -> np.ndarray:
        """theta (float64) of a gains mapping (default: the initial gains), clipped to the box."""
        values = dict(zip(self.names, self.initial, strict=True))
        values.update(gains or {})
        logs = {n: np.log(float(values[n])) for n in self.names}
        return self.clip(self.from_log_gains(np.array([logs[n] for n in self.free])))

    def log_gains(self, theta) -> np.ndarray:
        """The free gains' log-values (..., dim) of tuned coordinates ``theta`` (..., dim)."""
        theta = np.asarray(theta, float)
        out = theta.copy()
        for g, o in self.ratios:
            out[..., self.free.index(g)] -= theta[..., self.free.index(o)]
        return out

    def from_log_gains(self, logs) -> np.ndarray:
        """`log_gains`' inverse (not clipped); also maps log-gain offsets to theta offsets."""
        logs = np.asarray(logs, float)
        out = logs.copy()
        for g, o in self.ratios:
            out[..., self.free.index(g)] += logs[..., self.free.index(o)]
        return out

    def clip(self, theta) -> np.ndarray:
        return np.clip(np.asarray(theta, float), self.log_lower, self.log_upper)

    def full_vector(self, theta):
        """Every parameter in `names` order, shape (..., len(names)), from theta (..., dim)."""
        theta = jnp.asarray(theta)
        cols = []
        for i, n in enumerate(self.names):
            if n in self.free:
                v = theta[..., self.free.index(n)]
                if self._other(n):
                    v = v - theta[..., self.free.index(self._other(n))]
                cols.append(jnp.exp(v))
            else:
                cols.append(jnp.full(theta.shape[:-1], self.initial[i], dtype=theta.dtype))
        return jnp.stack(cols, axis=-1)

    def to_dict(self) -> dict:
        """The ``[gains.<target>]`` table of this box (`config.gain_space` reads it back)."""
        return {
            "free": list(self.free),
            "bounds": {
                n: [lo, hi] for n, lo, hi in zip(self.free, self.lower, self.upper, strict=True)
            },
            "initial": dict(zip(self.names, self.initial, strict=True)),
            "ratios": dict(self.ratios),
        }

    def gains_dict(self, theta) -> dict:
        """Plain-Python parameters of one theta vector."""
        values = dict(zip(self.names, self.initial, strict=True))
        for n, v in zip(self.free, self.log_gains(theta), strict=True):
            values[n] = float(np.exp(v))
        return values


def build_controller(target: str, vector, law: str, smooth_eps=None):
    """(controller, gains) of one full parameter vector (traceable).

    law "deployed": the law the target deploys (exact sign, or tanh with the tuned eps);
    law "smooth": the gradient model, the switching law as tanh(s / smooth_eps). A
    boundary-layer target's gradient model widens its own layer to sqrt(eps^2 +
    smooth_eps^2): its thin layers (eps of 1e-3 rad/s and less) would otherwise give the
    chattering gradient of an exact sign.
    """
    name, bl, option = _parse(target)
    ctrl = make_controller(name)
    n = len(ctrl.gain_names)
    gains = ctrl.gains_type(*(vector[i] for i in range(n)))
    if option:
        ctrl = dataclasses.replace(ctrl, **{option[0]: vector[n]})
    if bl and law == "smooth":
        ctrl = ctrl.smoothed(jnp.sqrt(vector[n] ** 2 + jnp.asarray(smooth_eps) ** 2))
    elif bl:
        ctrl = ctrl.smoothed(vector[n])
    elif law == "smooth" and ctrl.has_switching_law:
        ctrl = ctrl.smoothed(smooth_eps)
    return ctrl, gains

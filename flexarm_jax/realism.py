"""Beyond the article: sensor quantisation and noise, computation delay, plant mismatch
([realism options](../docs/benchmark.md#realism-options)) and a loop gain and delay at the
outer command u ([deployability requirements](../docs/benchmark.md#deployability-requirements)),
as a `Plant` wrapper around the article's arm or the modal link (docs/modal.md).

`RealisticPlant` wraps a nominal plant (what the controllers and the inner loop know): any
`Plant` with the article's motor and link fields (``motor_inertia``, ``coulomb_friction``,
``link_stiffness``, ``gear_ratio``; a state with the motor angle ``thm`` and speed ``wm``) and a
``coupling_torque(state)`` method (N m): `plant.PlantParams` and `modal.ModalLink`.

- mismatch: the true plant that is integrated is the nominal one with its link stiffness c,
  motor inertia J and Coulomb friction Gamma_coul scaled (``stiffness_scale``,
  ``inertia_scale``, ``friction_scale``; on the modal link c scales EI = c L / 3, so every
  omega_i^2 and the root moment); the inner loop keeps the nominal values;
- sensors (`measure`): the motor encoder quantises the motor angle to multiples of
  2 pi / ``encoder_counts`` (0 = ideal) and the motor speed becomes the backward difference
  of the quantised angle; white Gaussian noise of standard deviation ``gauge_noise`` (N m) is
  added to the strain-gauge coupling torque, which the true plant produces
  (``true_plant().coupling_torque``) and the nominal c converts back into the tip angle;
- delay (`actuate`): the voltage computed from the samples at t_k is applied over
  [t_{k+D}, t_{k+D+1}) with D = ``delay_samples`` (0 V before), through a ring buffer of
  ``max_delay + 1`` entries kept in the actuator state;
- loop gain and delay at u (`actuate`, before the nominal inner loop): the inner loop receives
  K u_{k-D} with K = ``loop_gain`` and D = ``loop_delay`` control periods (0 before the first
  one), through a ring buffer of ``max_loop_delay + 1`` entries; the controller, its observer
  and its state keep their own u. These are margin requirements, not stress effects (they are
  not in `EFFECTS`, see `LOOP_OPTIONS`).

Every field but ``max_delay`` and ``max_loop_delay`` is traced: levels, scales, seeds and delays
of one batch share one compiled program and can be vmapped (a stack of variants is a
`RealisticPlant` whose leaves have a leading batch axis, see `stack_plants`). The noise of
sample k of a run is ``normal(fold_in(fold_in(PRNGKey(seed), stream), k))``: equal (seed,
stream) give equal noise whatever the controller or gains (common random numbers), `split_runs`
gives the runs of a batch independent streams. With every option at its neutral value the
results equal those of the nominal plant bit for bit (tested).

The sensor memory (sample index, previous quantised angle) lives in the plant state; `actuate`
hands its next value to `substep` inside the held input, so the engine is unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ValidationError
from .plant import PAPER_PLANT, Measurement, Plant, float_zero

MAX_DELAY = 100  # samples: the largest delay_samples accepted (buffer length per run)
SEED_LIMIT = 2**32
# what a wrapped plant must have: the fields the mismatch scales or the sensors read
BASE_FIELDS = ("motor_inertia", "coulomb_friction", "link_stiffness", "gear_ratio")


class Effect(NamedTuple):
    """One realism effect (docs/benchmark.md#realism-options): field, option name, label,
    neutral value, value "when on", stress levels, unit."""

    field: str
    option: str
    label: str
    neutral: float
    default_on: float | None
    levels: tuple
    unit: str


EFFECTS: dict[str, Effect] = {
    e.field: e
    for e in (
        Effect(
            "encoder_counts",
            "--encoder-counts",
            "motor encoder quantisation",
            0,
            4096,
            (16384, 4096, 1024),
            "counts/rev",
        ),
        Effect(
            "gauge_noise",
            "--gauge-noise",
            "strain-gauge noise",
            0.0,
            1e-3,
            (1e-4, 1e-3, 1e-2),
            "N m",
        ),
        Effect("delay_samples", "--delay-samples", "computation delay", 0, 1, (1, 2, 5), "samples"),
        Effect(
            "stiffness_scale",
            "--stiffness-scale",
            "link stiffness mismatch",
            1.0,
            None,
            (0.9, 0.97, 1.03, 1.1),
            "x c",
        ),
        Effect(
            "inertia_scale",
            "--inertia-scale",
            "motor inertia mismatch",
            1.0,
            None,
            (0.8, 1.25),
            "x J",
        ),
        Effect(
            "friction_scale",
            "--friction-scale",
            "Coulomb friction mismatch",
            1.0,
            None,
            (0.5, 2.0),
            "x Gamma_coul",
        ),
    )
}
# The combined "realistic rig": every sensor/delay effect at its "default when on" value
# (docs/benchmark.md#realism-options); the mismatches (no such default) stay neutral.
RIG = {f: e.default_on for f, e in EFFECTS.items() if e.default_on is not None}
NEUTRAL = {f: e.neutral for f, e in EFFECTS.items()}


class LoopOption(NamedTuple):
    """A loop option at the outer command u (docs/benchmark.md#deployability-requirements):
    field, option name, label, neutral value, unit. Not a stress effect."""

    field: str
    option: str
    label: str
    neutral: float
    unit: str


LOOP_OPTIONS: dict[str, LoopOption] = {
    o.field: o
    for o in (
        LoopOption("loop_gain", "--loop-gain", "loop gain at u", 1.0, "x u"),
        LoopOption("loop_delay", "--loop-delay", "loop delay at u", 0, "control periods"),
    )
}
OPTIONS = (*EFFECTS, *LOOP_OPTIONS)  # every realism option (without seed and stream)
NEUTRAL_OPTIONS = {**NEUTRAL, **{f: o.neutral for f, o in LOOP_OPTIONS.items()}}


def option_name(field: str) -> str:
    """The command-line option of a realism field ("loop_gain" -> "--loop-gain")."""
    if field in EFFECTS:
        return EFFECTS[field].option
    if field in LOOP_OPTIONS:
        return LOOP_OPTIONS[field].option
    return "--" + field.replace("_", "-")


def _static(default):
    return dataclasses.field(default=default, metadata={"static": True})


class RealState(NamedTuple):
    """The true plant's state plus the sensor memory: sample index k and the quantised motor
    angle of the previous sample (rad, motor side)."""

    plant: Any
    sample: jax.Array
    thm_prev: jax.Array


class RealMeasurement(NamedTuple):
    """What the sensors return at t_k (rad, rad/s, N m); ``wm`` is the ideal speed, which
    `actuate` replaces by the encoder difference ``thm_step / Ts`` when the encoder is on."""

    thm: jax.Array
    wm: jax.Array
    coupling_torque: jax.Array
    tip_angle: jax.Array
    thm_step: jax.Array
    sample: jax.Array


class RealHold(NamedTuple):
    """The applied (delayed) input plus the sensor memory for the next sample."""

    base: Any
    sample: jax.Array
    thm_prev: jax.Array


class RealInner(NamedTuple):
    """The nominal inner loop's state, the voltage delay ring buffer (hold, V, V before limit)
    and its write position, and the loop-delay ring buffer of K u (rad) and its position."""

    base: Any
    buffer: tuple
    pos: jax.Array
    loop_buffer: tuple
    loop_pos: jax.Array


def ring_delay(buffers: tuple, pos, values: tuple, delay, size: int):
    """Write ``values`` at slot ``pos`` of the ring ``buffers`` (each of length ``size``) and
    read the entries written ``delay`` calls earlier (0 until then). Returns (read values,
    new buffers, next position). One-hot masks, not a dynamic index: exact (one nonzero term),
    and XLA:CPU's multi-output fusion (`host`) aborts on a vmapped dynamic update-slice/gather."""
    slots = jnp.arange(size, dtype=jnp.int32)
    write = slots == pos
    buffers = tuple(jnp.where(write, x, b) for b, x in zip(buffers, values, strict=True))
    read = slots == jnp.mod(pos - delay, size)
    out = tuple(jnp.sum(jnp.where(read, b, 0.0)) for b in buffers)
    return out, buffers, jnp.mod(pos + 1, size)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RealisticPlant(Plant):
    """A plant (the article's arm or the modal link) with realistic sensors, delay, plant
    mismatch and a loop gain and delay at u (docs/benchmark.md#realism-options,
    docs/benchmark.md#deployability-requirements).

    Attributes:
      base: the nominal plant (what the controllers and the inner loop know), any plant that
        `check_base` accepts.
      encoder_counts: counts per motor revolution N; 0 = ideal encoder.
      gauge_noise: standard deviation of the strain-gauge noise, N m (0 = none).
      delay_samples: computation delay D in samples (0 .. max_delay), on the voltage.
      stiffness_scale, inertia_scale, friction_scale: true c, J, Gamma_coul / nominal.
      loop_gain: K (> 0): the inner loop receives K u; 1 = neutral.
      loop_delay: D in control periods (0 .. max_loop_delay): the inner loop receives K u from
        D periods earlier (0 before the first one); 0 = neutral.
      seed, stream: the noise key: fold_in(PRNGKey(seed), stream).
      max_delay: static length - 1 of the voltage delay buffer (0: no buffer at all).
      max_loop_delay: static length - 1 of the loop-delay buffer (0: no buffer at all).
    """

    base: Plant = PAPER_PLANT
    encoder_counts: Any = 0
    gauge_noise: Any = 0.0
    delay_samples: Any = 0
    stiffness_scale: Any = 1.0
    inertia_scale: Any = 1.0
    friction_scale: Any = 1.0
    loop_gain: Any = 1.0
    loop_delay: Any = 0
    seed: Any = 0
    stream: Any = 0
    max_delay: int = _static(0)
    max_loop_delay: int = _static(0)

    name: ClassVar[str] = "realistic"
    cli_options: ClassVar[tuple[str, ...]] = ()

    # --------------------------------------------------------------------------- helpers
    def true_plant(self) -> Plant:
        """The plant that is integrated: the nominal one (same class) with c, J and
        Gamma_coul scaled."""
        b = self.base
        return dataclasses.replace(
            b,
            link_stiffness=b.link_stiffness * self.stiffness_scale,
            motor_inertia=b.motor_inertia * self.inertia_scale,
            coulomb_friction=b.coulomb_friction * self.friction_scale,
        )

    def noise_key(self):
        seed = jnp.asarray(self.seed, jnp.uint32)
        return jax.random.fold_in(jax.random.PRNGKey(seed), jnp.asarray(self.stream, jnp.uint32))

    def gauge_noise_sample(self, k):
        """The unit-variance normal of sample k (before scaling by gauge_noise)."""
        dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
        return jax.random.normal(jax.random.fold_in(self.noise_key(), k), (), dtype)

    def quantise(self, thm):
        """thm rounded to a multiple of 2 pi / encoder_counts (unchanged when counts = 0)."""
        counts = jnp.asarray(self.encoder_counts, thm.dtype)
        on = counts > 0
        delta = (2.0 * math.pi) / jnp.where(on, counts, 1.0)
        return jnp.where(on, delta * jnp.round(thm / delta), thm)

    def check(self):
        """Raise ValidationError for a base plant that cannot be wrapped, for its own bad
        parameters and for concrete option values outside their allowed ranges."""
        check_base(self.base)
        self.base.check()
        check_realism(**{f: getattr(self, f) for f in (*OPTIONS, "seed", "stream")})
        for field, size in (("delay_samples", "max_delay"), ("loop_delay", "max_loop_delay")):
            value = getattr(self, field)
            if isinstance(value, jax.core.Tracer):
                continue
            d, top = np.max(np.asarray(value)), getattr(self, size)
            if d > top:
                raise ValidationError(
                    f"{field} must be <= {size} = {top} (the delay buffer); got {d}"
                )

    # --------------------------------------------------------------------------- protocol
    def init(self) -> RealState:
        return RealState(self.true_plant().init(), jnp.zeros((), jnp.int32), float_zero())

    def init_inner(self) -> RealInner:
        base = self.base.init_inner()
        dtype, pos = float_zero().dtype, jnp.zeros((), jnp.int32)
        buffer = () if self.max_delay == 0 else (jnp.zeros(self.max_delay + 1, dtype),) * 3
        size = self.max_loop_delay + 1
        loop_buffer = () if self.max_loop_delay == 0 else (jnp.zeros(size, dtype),)
        return RealInner(base, buffer, pos, loop_buffer, pos)

    def measure(self, state: RealState) -> RealMeasurement:
        ps = state.plant
        n = self.base.gear_ratio
        thm_q = self.quantise(ps.thm)
        coup_true = self.true_plant().coupling_torque(ps)
        coup = coup_true + self.gauge_noise * self.gauge_noise_sample(state.sample)
        tip = thm_q / n - coup / self.base.link_stiffness  # reconstructed with the nominal c
        return RealMeasurement(thm_q, ps.wm, coup, tip, thm_q - state.thm_prev, state.sample)

    def actuate(self, config, inner: RealInner, meas: RealMeasurement, u, ts):
        wm_encoder = jnp.where(meas.sample > 0, meas.thm_step / ts, 0.0)
        wm = jnp.where(jnp.asarray(self.encoder_counts) > 0, wm_encoder, meas.wm)
        nominal_meas = Measurement(meas.thm, wm, meas.coupling_torque, meas.tip_angle)
        received = self.loop_gain * u  # what the inner loop receives: K u_{k-D}
        loop_buffer, loop_pos = inner.loop_buffer, inner.loop_pos
        if self.max_loop_delay > 0:
            delay = jnp.clip(jnp.asarray(self.loop_delay, jnp.int32), 0, self.max_loop_delay)
            (received,), loop_buffer, loop_pos = ring_delay(
                loop_buffer, loop_pos, (received,), delay, self.max_loop_delay + 1
            )
        hold, v, v_raw, base_inner = self.base.actuate(
            config, inner.base, nominal_meas, received, ts
        )
        buffer, pos = inner.buffer, inner.pos
        if self.max_delay > 0:
            delay = jnp.clip(jnp.asarray(self.delay_samples, jnp.int32), 0, self.max_delay)
            (hold, v, v_raw), buffer, pos = ring_delay(
                buffer, pos, (hold, v, v_raw), delay, self.max_delay + 1
            )
        out = RealHold(hold, meas.sample + 1, meas.thm)
        return out, v, v_raw, RealInner(base_inner, buffer, pos, loop_buffer, loop_pos)

    def substep(self, config, state: RealState, hold: RealHold, mass_ratio, d, h):
        ps = self.true_plant().substep(config, state.plant, hold.base, mass_ratio, d, h)
        return RealState(ps, hold.sample, hold.thm_prev)

    def tip_angle(self, state: RealState):
        """The true plant's tip angle (rad) on its state."""
        return self.true_plant().tip_angle(state.plant)

    def motor_angle(self, state: RealState):
        """The true plant's gearbox angle (rad, link side) on its state."""
        return self.true_plant().motor_angle(state.plant)


def check_base(base) -> None:
    """Raise ValidationError unless ``base`` is a plant the realism options can wrap: a `Plant`
    (not itself a `RealisticPlant`) with the fields of `BASE_FIELDS` and a
    ``coupling_torque(state)`` method (e.g. `plant.PlantParams`, `modal.ModalLink`)."""
    if isinstance(base, RealisticPlant):
        raise ValidationError(
            "base must be a plant without realism options; got a RealisticPlant (set every "
            "option on one RealisticPlant instead)"
        )
    missing = [f for f in BASE_FIELDS if not hasattr(base, f)]
    if not callable(getattr(base, "coupling_torque", None)):
        missing.append("coupling_torque(state)")
    if not isinstance(base, Plant) or missing:
        lacks = "it is no Plant" if not isinstance(base, Plant) else "lacks " + ", ".join(missing)
        raise ValidationError(
            "the realism options wrap a Plant with the article's motor and link fields "
            f"({', '.join(BASE_FIELDS)}) and a coupling_torque(state) method; "
            f"{type(base).__name__} {lacks}"
        )


# ----------------------------------------------------------------------------- validation
def _values(value):
    return np.ravel(np.asarray(value, dtype=float))


def check_realism(**options):
    """Raise ValidationError naming the option and its allowed range for a bad concrete value
    (arrays: every element). Options: the `EFFECTS` and `LOOP_OPTIONS` fields, ``seed``,
    ``stream``."""
    for name, value in options.items():
        if name not in (*OPTIONS, "seed", "stream"):
            raise ValidationError(
                f"unknown realism option {name!r}; allowed: {', '.join((*OPTIONS, 'seed'))}"
            )
        if value is None or isinstance(value, jax.core.Tracer):
            continue
        label = f"{name} ({option_name(name)})"
        try:
            arr = _values(value)
        except (TypeError, ValueError):
            raise ValidationError(f"{label} must be a number; got {value!r}") from None
        if not np.all(np.isfinite(arr)):
            raise ValidationError(f"{label} must be finite; got {value!r}")
        integer = np.all(arr == np.round(arr))
        if name == "encoder_counts" and not (integer and np.all(arr >= 0)):
            raise ValidationError(
                f"{label} must be an integer >= 0 (counts per motor revolution, 0 = ideal); "
                f"got {value!r}"
            )
        elif name == "gauge_noise" and not np.all(arr >= 0):
            raise ValidationError(
                f"{label} must be >= 0 (a standard deviation in N m); got {value!r}"
            )
        elif name == "delay_samples" and not (
            integer and np.all(arr >= 0) and np.all(arr <= MAX_DELAY)
        ):
            raise ValidationError(
                f"{label} must be an integer in 0 .. {MAX_DELAY} (control samples); got {value!r}"
            )
        elif name == "loop_delay" and not (
            integer and np.all(arr >= 0) and np.all(arr <= MAX_DELAY)
        ):
            raise ValidationError(
                f"{label} must be an integer in 0 .. {MAX_DELAY} (control periods); got {value!r}"
            )
        elif name == "loop_gain" and not np.all(arr > 0):
            raise ValidationError(
                f"{label} must be finite and > 0 (the factor on u; 1 = nominal); got {value!r}"
            )
        elif name.endswith("_scale") and not np.all(arr > 0):
            raise ValidationError(f"{label} must be > 0 (true / nominal); got {value!r}")
        elif name in ("seed", "stream") and not (
            integer and np.all(arr >= 0) and np.all(arr < SEED_LIMIT)
        ):
            raise ValidationError(f"{label} must be an integer in 0 .. 2**32 - 1; got {value!r}")


def realistic_plant(
    base: Plant | None = None,
    *,
    encoder_counts=0,
    gauge_noise=0.0,
    delay_samples=0,
    stiffness_scale=1.0,
    inertia_scale=1.0,
    friction_scale=1.0,
    loop_gain=1.0,
    loop_delay=0,
    seed=0,
    stream=0,
    max_delay: int | None = None,
    max_loop_delay: int | None = None,
) -> RealisticPlant:
    """A validated `RealisticPlant` around ``base`` (default: the article's arm; any plant
    `check_base` accepts, e.g. a `modal.ModalLink`).

    ``max_delay`` and ``max_loop_delay`` (static buffer lengths - 1) default to the largest
    ``delay_samples`` and ``loop_delay``; give larger ones to share a compiled program between
    different delays.
    """
    options = {
        "encoder_counts": encoder_counts,
        "gauge_noise": gauge_noise,
        "delay_samples": delay_samples,
        "stiffness_scale": stiffness_scale,
        "inertia_scale": inertia_scale,
        "friction_scale": friction_scale,
        "loop_gain": loop_gain,
        "loop_delay": loop_delay,
        "seed": seed,
        "stream": stream,
    }
    check_realism(**options)
    sizes = {
        "max_delay": (max_delay, delay_samples),
        "max_loop_delay": (max_loop_delay, loop_delay),
    }
    for name, (size, delays) in sizes.items():
        if size is None:
            size = int(np.max(_values(delays)))
        if isinstance(size, bool) or not isinstance(size, int | np.integer):
            raise ValidationError(f"{name} must be an integer in 0 .. {MAX_DELAY}; got {size!r}")
        if not 0 <= size <= MAX_DELAY:
            raise ValidationError(f"{name} must be an integer in 0 .. {MAX_DELAY}; got {size!r}")
        sizes[name] = int(size)
    integer = ("delay_samples", "loop_delay")
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(np.float64))
    leaves = {
        k: np.asarray(v, np.int32 if k in integer else np.uint32)
        if k in (*integer, "seed", "stream")
        else np.asarray(v, dtype)
        for k, v in options.items()
    }
    base = PAPER_PLANT if base is None else base
    check_base(base)
    plant = RealisticPlant(base=base, **sizes, **leaves)
    plant.check()
    return plant


def is_neutral(**options) -> bool:
    """Whether every given effect and loop option is at its neutral value (seed and stream
    ignored)."""
    return all(
        np.all(_values(v) == NEUTRAL_OPTIONS[k]) for k, v in options.items() if k in NEUTRAL_OPTIONS
    )


def stack_plants(plants: Sequence[RealisticPlant]) -> RealisticPlant:
    """One `RealisticPlant` whose leaves have a leading axis (one entry per plant), for a
    vmapped batch; the delay buffers are sized for the largest delays of all of them. Their
    base plants must be of one class with equal static fields (e.g. a modal link's modes)."""
    plants = list(plants)
    if not plants:
        raise ValidationError("stack_plants needs at least one plant")
    sizes = {k: max(getattr(p, k) for p in plants) for k in ("max_delay", "max_loop_delay")}
    plants = [dataclasses.replace(p, **sizes) for p in plants]
    first = jax.tree.structure(plants[0])
    for p in plants[1:]:
        if jax.tree.structure(p) != first:
            raise ValidationError(
                "stack_plants needs base plants of one class with equal static fields; got "
                f"{type(plants[0].base).__name__} and {type(p.base).__name__} "
                "(a modal link's modes must match too)"
            )
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(np.float64))

    def stack(*xs):
        arr = np.stack([np.asarray(x) for x in xs])
        return arr.astype(dtype) if arr.dtype.kind == "f" else arr

    return jax.tree.map(stack, *plants)


def split_runs(plant: RealisticPlant, n: int) -> RealisticPlant:
    """``n`` copies of ``plant`` with independent noise streams stream + 0 .. n - 1."""
    streams = (np.asarray(plant.stream, np.uint64) + np.arange(n)).astype(np.uint32)
    copies = [dataclasses.replace(plant, stream=np.uint32(s)) for s in streams]
    return stack_plants(copies)


# ----------------------------------------------------------------------- scenario variants
class Variant(NamedTuple):
    """One realism setting: the effect ("nominal", an `EFFECTS` field, or "rig"), its level
    (the option value; for "rig" and "nominal" None), and its options."""

    effect: str
    level: float | None
    options: Mapping[str, float]

    @property
    def label(self) -> str:
        if self.effect == "nominal":
            return "nominal"
        if self.effect == "rig":
            return "realistic rig"
        return f"{EFFECTS[self.effect].label} = {self.level:g} {EFFECTS[self.effect].unit}"


def realism_variants(effects: Sequence[str] = (*EFFECTS, "rig"), *, nominal: bool = True):
    """The stress settings (docs/benchmark.md#realism-options): per effect each of its levels
    alone, "rig" the combined realistic rig (`RIG`), and first (``nominal``) the neutral setting.
    Returns `Variant`s."""
    out = [Variant("nominal", None, {})] if nominal else []
    for effect in effects:
        if effect == "rig":
            out.append(Variant("rig", None, dict(RIG)))
        elif effect in EFFECTS:
            out.extend(Variant(effect, lv, {effect: lv}) for lv in EFFECTS[effect].levels)
        else:
            raise ValidationError(
                f"effect must be one of {', '.join((*EFFECTS, 'rig'))}; got {effect!r}"
            )
    return out


def realism_plants(
    effects: Sequence[str] = (*EFFECTS, "rig"),
    seeds: Sequence[int] = (0,),
    *,
    runs: int = 1,
    base: Plant | None = None,
    nominal: bool = True,
):
    """For the tuner (`[benchmark] realism = [...]`): every realism variant x seed x run as
    one stacked `RealisticPlant` (leaves of length V x len(seeds) x runs, order variant-major,
    then seed, then run) and the matching list of (Variant, seed, run).

    Run r of seed s draws the noise stream r of that seed, so that R benchmark runs (scenarios /
    mass ratios) each get their own noise while every gain set meets the same noise (common
    random numbers). Pair entry (v, s, r) with benchmark run r.
    """
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValidationError(f"runs must be an integer >= 1; got {runs!r}")
    variants = realism_variants(effects, nominal=nominal)
    plants, index = [], []
    for v in variants:
        for s in seeds:
            for r in range(runs):
                plants.append(realistic_plant(base, seed=s, stream=r, **v.options))
                index.append((v, int(s), r))
    return stack_plants(plants), index

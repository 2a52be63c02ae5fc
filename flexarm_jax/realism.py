"""Beyond the article: sensor quantisation and noise, computation delay and plant mismatch
(SPEC 11), as a `Plant` wrapper around the article's arm.

`RealisticPlant` wraps a nominal `PlantParams` (what the controllers and the inner loop know):

- mismatch: the true plant that is integrated is the nominal one with its link stiffness c,
  motor inertia J and Coulomb friction Gamma_coul scaled (``stiffness_scale``,
  ``inertia_scale``, ``friction_scale``); the inner loop keeps the nominal values;
- sensors (`measure`): the motor encoder quantises the motor angle to multiples of
  2 pi / ``encoder_counts`` (0 = ideal) and the motor speed becomes the backward difference
  of the quantised angle; white Gaussian noise of standard deviation ``gauge_noise`` (N m) is
  added to the strain-gauge coupling torque, which the true stiffness produces and the nominal
  one converts back into the tip angle;
- delay (`actuate`): the voltage computed from the samples at t_k is applied over
  [t_{k+D}, t_{k+D+1}) with D = ``delay_samples`` (0 V before), through a ring buffer of
  ``max_delay + 1`` entries kept in the actuator state.

Every field but ``max_delay`` is traced: levels, scales, seeds and delays of one batch share one
compiled program and can be vmapped (a stack of variants is a `RealisticPlant` whose leaves have
a leading batch axis, see `stack_plants`). The noise of sample k of a run is
``normal(fold_in(fold_in(PRNGKey(seed), stream), k))``: equal (seed, stream) give equal noise
whatever the controller or gains (common random numbers), `split_runs` gives the runs of a batch
independent streams. With every option at its neutral value the results equal those of the
nominal plant bit for bit (tested).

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
from .plant import PAPER_PLANT, Measurement, Plant, PlantParams, float_zero

MAX_DELAY = 100  # samples: the largest delay_samples accepted (buffer length per run)
SEED_LIMIT = 2**32


class Effect(NamedTuple):
    """One SPEC 11 effect: option name, neutral value, value "when on", stress levels, unit."""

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
# The combined "realistic rig": every sensor/delay effect at its SPEC 11 "default when on"
# value; the mismatches (no default in SPEC 11) stay neutral.
RIG = {f: e.default_on for f, e in EFFECTS.items() if e.default_on is not None}
NEUTRAL = {f: e.neutral for f, e in EFFECTS.items()}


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
    """The nominal inner loop's state plus the delay ring buffer (hold, V, V before limit)."""

    base: Any
    buffer: tuple
    pos: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RealisticPlant(Plant):
    """The article's arm with realistic sensors, delay and plant mismatch (SPEC 11).

    Attributes:
      base: the nominal plant (what the controllers and the inner loop know).
      encoder_counts: counts per motor revolution N; 0 = ideal encoder.
      gauge_noise: standard deviation of the strain-gauge noise, N m (0 = none).
      delay_samples: computation delay D in samples (0 .. max_delay).
      stiffness_scale, inertia_scale, friction_scale: true c, J, Gamma_coul / nominal.
      seed, stream: the noise key: fold_in(PRNGKey(seed), stream).
      max_delay: static length - 1 of the delay buffer (0: no buffer at all).
    """

    base: PlantParams = PAPER_PLANT
    encoder_counts: Any = 0
    gauge_noise: Any = 0.0
    delay_samples: Any = 0
    stiffness_scale: Any = 1.0
    inertia_scale: Any = 1.0
    friction_scale: Any = 1.0
    seed: Any = 0
    stream: Any = 0
    max_delay: int = _static(0)

    name: ClassVar[str] = "realistic"
    cli_options: ClassVar[tuple[str, ...]] = ()

    # --------------------------------------------------------------------------- helpers
    def true_plant(self) -> PlantParams:
        """The plant that is integrated: the nominal one with c, J and Gamma_coul scaled."""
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
        """Raise ValidationError for concrete option values outside their allowed ranges."""
        check_realism(**{f: getattr(self, f) for f in (*EFFECTS, "seed", "stream")})
        if isinstance(self.delay_samples, jax.core.Tracer):
            return
        d = np.max(np.asarray(self.delay_samples))
        if d > self.max_delay:
            raise ValidationError(
                f"delay_samples must be <= max_delay = {self.max_delay} (the delay buffer); got {d}"
            )

    # --------------------------------------------------------------------------- protocol
    def init(self) -> RealState:
        return RealState(self.base.init(), jnp.zeros((), jnp.int32), float_zero())

    def init_inner(self) -> RealInner:
        base = self.base.init_inner()
        if self.max_delay == 0:
            return RealInner(base, (), jnp.zeros((), jnp.int32))
        z = jnp.zeros(self.max_delay + 1, float_zero().dtype)
        return RealInner(base, (z, z, z), jnp.zeros((), jnp.int32))

    def measure(self, state: RealState) -> RealMeasurement:
        ps = state.plant
        n = self.base.gear_ratio
        thm_q = self.quantise(ps.thm)
        coup_true = self.true_plant().link_stiffness * (ps.thm / n - ps.tht)
        coup = coup_true + self.gauge_noise * self.gauge_noise_sample(state.sample)
        tip = thm_q / n - coup / self.base.link_stiffness  # reconstructed with the nominal c
        return RealMeasurement(thm_q, ps.wm, coup, tip, thm_q - state.thm_prev, state.sample)

    def actuate(self, config, inner: RealInner, meas: RealMeasurement, u, ts):
        wm_encoder = jnp.where(meas.sample > 0, meas.thm_step / ts, 0.0)
        wm = jnp.where(jnp.asarray(self.encoder_counts) > 0, wm_encoder, meas.wm)
        nominal_meas = Measurement(meas.thm, wm, meas.coupling_torque, meas.tip_angle)
        hold, v, v_raw, base_inner = self.base.actuate(config, inner.base, nominal_meas, u, ts)
        buffer, pos = inner.buffer, inner.pos
        if self.max_delay > 0:
            size = self.max_delay + 1
            delay = jnp.clip(jnp.asarray(self.delay_samples, jnp.int32), 0, self.max_delay)
            # one-hot masks, not a dynamic index: exact (one nonzero term), and XLA:CPU's
            # multi-output fusion (`host`) aborts on the vmapped dynamic update-slice/gather
            slots = jnp.arange(size, dtype=jnp.int32)
            write = slots == pos
            buffer = tuple(
                jnp.where(write, x, b) for b, x in zip(buffer, (hold, v, v_raw), strict=True)
            )
            read = slots == jnp.mod(pos - delay, size)
            hold, v, v_raw = (jnp.sum(jnp.where(read, b, 0.0)) for b in buffer)
            pos = jnp.mod(pos + 1, size)
        out = RealHold(hold, meas.sample + 1, meas.thm)
        return out, v, v_raw, RealInner(base_inner, buffer, pos)

    def substep(self, config, state: RealState, hold: RealHold, mass_ratio, d, h):
        ps = self.true_plant().substep(config, state.plant, hold.base, mass_ratio, d, h)
        return RealState(ps, hold.sample, hold.thm_prev)

    def tip_angle(self, state: RealState):
        return state.plant.tht

    def motor_angle(self, state: RealState):
        return state.plant.thm / self.base.gear_ratio


# ----------------------------------------------------------------------------- validation
def _values(value):
    return np.ravel(np.asarray(value, dtype=float))


def check_realism(**options):
    """Raise ValidationError naming the option and its allowed range for a bad concrete value
    (arrays: every element). Options: the `EFFECTS` fields, ``seed``, ``stream``."""
    for name, value in options.items():
        if value is None or isinstance(value, jax.core.Tracer):
            continue
        option = EFFECTS[name].option if name in EFFECTS else f"--{name}"
        label = f"{name} ({option})"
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
        elif name.endswith("_scale") and not np.all(arr > 0):
            raise ValidationError(f"{label} must be > 0 (true / nominal); got {value!r}")
        elif name in ("seed", "stream") and not (
            integer and np.all(arr >= 0) and np.all(arr < SEED_LIMIT)
        ):
            raise ValidationError(f"{label} must be an integer in 0 .. 2**32 - 1; got {value!r}")
        elif name not in (*EFFECTS, "seed", "stream"):
            raise ValidationError(f"unknown realism option {name!r}; allowed: {', '.join(EFFECTS)}")


def realistic_plant(
    base: PlantParams | None = None,
    *,
    encoder_counts=0,
    gauge_noise=0.0,
    delay_samples=0,
    stiffness_scale=1.0,
    inertia_scale=1.0,
    friction_scale=1.0,
    seed=0,
    stream=0,
    max_delay: int | None = None,
) -> RealisticPlant:
    """A validated `RealisticPlant` around ``base`` (default: the article's arm).

    ``max_delay`` (static buffer length - 1) defaults to the largest ``delay_samples``; give a
    larger one to share a compiled program between different delays.
    """
    options = {
        "encoder_counts": encoder_counts,
        "gauge_noise": gauge_noise,
        "delay_samples": delay_samples,
        "stiffness_scale": stiffness_scale,
        "inertia_scale": inertia_scale,
        "friction_scale": friction_scale,
        "seed": seed,
        "stream": stream,
    }
    check_realism(**options)
    if max_delay is None:
        max_delay = int(np.max(_values(delay_samples)))
    if isinstance(max_delay, bool) or not isinstance(max_delay, int | np.integer):
        raise ValidationError(
            f"max_delay must be an integer in 0 .. {MAX_DELAY}; got {max_delay!r}"
        )
    if not 0 <= max_delay <= MAX_DELAY:
        raise ValidationError(
            f"max_delay must be an integer in 0 .. {MAX_DELAY}; got {max_delay!r}"
        )
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(np.float64))
    leaves = {
        k: np.asarray(v, np.int32 if k == "delay_samples" else np.uint32)
        if k in ("delay_samples", "seed", "stream")
        else np.asarray(v, dtype)
        for k, v in options.items()
    }
    plant = RealisticPlant(
        base=PlantParams() if base is None else base, max_delay=int(max_delay), **leaves
    )
    plant.check()
    return plant


def is_neutral(**options) -> bool:
    """Whether every given effect is at its neutral value (seed and stream ignored)."""
    return all(np.all(_values(v) == EFFECTS[k].neutral) for k, v in options.items() if k in EFFECTS)


def stack_plants(plants: Sequence[RealisticPlant]) -> RealisticPlant:
    """One `RealisticPlant` whose leaves have a leading axis (one entry per plant), for a
    vmapped batch; the delay buffer is sized for the largest delay of all of them."""
    plants = list(plants)
    if not plants:
        raise ValidationError("stack_plants needs at least one plant")
    max_delay = max(p.max_delay for p in plants)
    plants = [dataclasses.replace(p, max_delay=max_delay) for p in plants]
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
    """The SPEC 11 stress settings: per effect each of its levels alone, "rig" the combined
    realistic rig (`RIG`), and first (``nominal``) the neutral setting. Returns `Variant`s."""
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
    base: PlantParams | None = None,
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

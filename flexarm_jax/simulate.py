"""The closed loop as one `jax.lax.scan` over control periods, with metrics
(docs/model.md#time-stepping, docs/model.md#metrics).

`simulate` runs one configuration, jitted once per static configuration (controller modes,
`SimConfig`, scenario duration and kind, trace on/off); gains, masses, eps and signal
parameters are traced and never recompile. Batches of runs (`simulate_batch`, `batched_runs`)
are in `batch`.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .controllers import make_controller
from .errors import ValidationError
from .host import multi_output_fusion
from .params import PAPER_CONFIG, PAPER_PLANT, SimConfig
from .plant import Plant
from .scenarios import Scenario, make_scenario, substep_sampler

METRIC_NAMES = (
    "iae",
    "iae_6_7",
    "max_abs_error",
    "max_abs_voltage",
    "rms_voltage",
    "tv_u",
    "kappa_final",
    "diverged",
    "t_diverged",
)


class Metrics(NamedTuple):
    """Per-run metrics (docs/model.md#metrics). Units: rad s, rad, V, rad.

    After a divergence the metrics are those accumulated over the samples before it.
    ``t_diverged`` is the time (s) of the first bad sample, -1 when the run did not diverge.
    ``iae_bounded`` is Ts sum B tanh(|e_k| / B) over all N samples, counting B for every
    sample from the divergence on: finite, large for unstable runs, a smooth tuning loss.
    ``time_saturated`` is the time (s) the voltage limit is active (0 without a limit).
    """

    iae: jax.Array
    iae_6_7: jax.Array
    max_abs_error: jax.Array
    max_abs_voltage: jax.Array
    rms_voltage: jax.Array
    tv_u: jax.Array
    kappa_final: jax.Array
    diverged: jax.Array
    t_diverged: jax.Array
    iae_bounded: jax.Array
    time_saturated: jax.Array


class Trace(NamedTuple):
    """Sampled signals, one entry per sample t_1..t_N (rad, V, s).

    ``u``, ``voltage`` and ``kappa`` are the values applied over the period ending at t.
    ``theta_m`` is the gearbox output angle thm / n; ``valid`` is False from a divergence on
    (the state is then frozen at the last good sample).
    """

    t: jax.Array
    ref: jax.Array
    theta_t: jax.Array
    theta_m: jax.Array
    u: jax.Array
    voltage: jax.Array
    kappa: jax.Array
    error: jax.Array
    mass_ratio: jax.Array
    disturbance: jax.Array
    valid: jax.Array


class LoopState(NamedTuple):
    """Everything the loop carries between periods: plant, outer controller, inner loop."""

    plant: Any  # the plant's state (`Plant.init`)
    controller: Any
    inner: Any  # the actuator's state (`Plant.init_inner`)


class _Acc(NamedTuple):
    iae: jax.Array
    iae_6_7: jax.Array
    max_e: jax.Array
    max_v: jax.Array
    sum_v2: jax.Array
    n_good: jax.Array
    tv_u: jax.Array
    u_prev: jax.Array
    kappa: jax.Array
    diverged: jax.Array
    iae_bounded: jax.Array
    t_sat: jax.Array


class SimResult(NamedTuple):
    metrics: Metrics
    trace: Trace | None


def float_dtype():
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def initial_loop_state(controller, gains, plant: Plant = PAPER_PLANT) -> LoopState:
    """The closed loop at rest: plant, outer controller and inner loop states."""
    return LoopState(plant.init(), controller.init(gains), plant.init_inner())


def sample_time(k, ts, substeps=1, j=0):
    """t = (k S + j) h computed from integers (correctly rounded division, no accumulation)."""
    steps_per_second = substeps / ts
    return (k * substeps + j).astype(float_dtype()) / steps_per_second


def one_period(controller, gains, scenario: Scenario, mass_ratio, plant: Plant, config, loop, k):
    """One control period from t_k to t_{k+1}: sample, control, hold V, integrate S substeps.

    Returns (new LoopState, outputs dict with u, voltage, voltage_raw, kappa).
    """
    ts, n_sub = config.ts, config.substeps
    t_k = sample_time(k, ts)
    meas = plant.measure(loop.plant)
    ref = scenario.reference(t_k)
    u, ctrl_state, info = controller.step(gains, loop.controller, meas.tip_angle, ref, ts)
    hold, v, v_raw, inner = plant.actuate(config, loop.inner, meas, u, ts)
    h = ts / n_sub

    if config.signals == "recurrence" and n_sub > 1:
        t_next = sample_time(k + 1, ts)
        mass0, mass_step = substep_sampler(scenario.mass_profile, t_k, t_next, n_sub)
        dist0, dist_step = substep_sampler(scenario.disturbance, t_k, t_next, n_sub)
    else:  # "exact": every signal evaluated at every substep time
        mass0 = dist0 = ()

        def mass_step(c, tt):
            return scenario.mass_profile(tt), c

        def dist_step(c, tt):
            return scenario.disturbance(tt), c

    def substep(carry, j):
        state, mass_c, dist_c = carry
        tt = sample_time(k, ts, n_sub, j)
        m, mass_c = mass_step(mass_c, tt)
        d, dist_c = dist_step(dist_c, tt)
        state = plant.substep(config, state, hold, mass_ratio * m, d, h)
        return (state, mass_c, dist_c), None

    carry0 = (loop.plant, mass0, dist0)
    if n_sub == 1:
        (pstate, _, _), _ = substep(carry0, jnp.zeros((), jnp.int32))
    else:
        (pstate, _, _), _ = jax.lax.scan(
            substep,
            carry0,
            jnp.arange(n_sub, dtype=jnp.int32),
            unroll=min(n_sub, config.substep_unroll),
        )
    outputs = {"u": u, "voltage": v, "voltage_raw": v_raw, "kappa": info["kappa"]}
    return LoopState(pstate, ctrl_state, inner), outputs


def all_finite(tree) -> jax.Array:
    """True iff every element of every leaf of ``tree`` is finite (a scalar bool).

    O14: one NaN-propagating sum of x * 0 (0 for a finite x, NaN for inf or NaN) and one
    isfinite, instead of an isfinite and an AND per leaf; huge finite values cannot overflow it.
    """
    return jnp.isfinite(
        sum(jnp.sum(jnp.asarray(x, float_dtype()) * 0) for x in jax.tree.leaves(tree))
    )


def _region(fn, k, *args):
    """fn(*args) computed as its own XLA region, so that XLA cannot fuse it into (and duplicate
    it in) each of its ~20 consumers: an always-taken `lax.cond` on CPU (XLA:CPU drops
    optimization barriers), an optimization barrier elsewhere (a cond would sync on GPU).
    See docs/performance.md (O3). With XLA:CPU's multi-output fusion on (`host`, O9) XLA
    duplicates nothing itself, and fn(*args) is inlined (a region would only cost)."""
    if jax.default_backend() == "cpu":
        if multi_output_fusion():
            return fn(*args)
        shapes = jax.eval_shape(fn, *args)

        def never(*_):
            return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        return jax.lax.cond(k >= 0, fn, never, *args)
    return jax.lax.optimization_barrier(fn(*args))


def _window_bounds(ts, lo, hi):
    """Integer sample indices k with lo < k Ts <= hi."""
    tol = 1e-9
    return math.floor(lo / ts + tol) + 1, math.floor(hi / ts + tol)


CHECKPOINT_PERIODS = 100  # periods per recomputed chunk of `SimConfig(checkpoint=True)`


def _scan_periods(step, init, n_steps, checkpoint):
    """``lax.scan(step, init, length=n_steps)``; with ``checkpoint``, as chunks of
    `CHECKPOINT_PERIODS` periods under `jax.checkpoint`: reverse mode stores the carry once per
    chunk and, in the backward pass, recomputes one chunk at a time, whose intermediates then
    fit in cache (docs/performance.md, O10). Same values."""
    n_chunks, rest = divmod(n_steps, CHECKPOINT_PERIODS)
    if not checkpoint or n_chunks == 0:
        return jax.lax.scan(step, init, None, length=n_steps)

    # prevent_cse=False: the outer scan already keeps XLA from merging the recomputation with
    # the forward pass (JAX's advice for a checkpoint inside a scan); measured 5-15 % faster
    @functools.partial(jax.checkpoint, prevent_cse=False)
    def chunk(carry, _):
        return jax.lax.scan(step, carry, None, length=CHECKPOINT_PERIODS)

    carry, rec = jax.lax.scan(chunk, init, None, length=n_chunks)
    if rec is not None:
        rec = jax.tree.map(lambda a: a.reshape((-1, *a.shape[2:])), rec)
    if rest == 0:
        return carry, rec
    carry, rec_rest = jax.lax.scan(step, carry, None, length=rest)
    if rec is None:
        return carry, None
    return carry, jax.tree.map(lambda a, b: jnp.concatenate([a, b]), rec, rec_rest)


def _scan_window_phases(step, init, n_steps, k_lo, k_hi, checkpoint):
    """The final accumulators of `run_closed_loop`'s periods run as three scans, before, in and
    after the samples k_lo..k_hi of iae_6_7 (O14): ``step(window, carry, _)`` carries and sums
    iae_6_7 only with ``window`` True (the same sums as one scan, which adds 0 outside it)."""
    a = min(max(k_lo - 1, 0), n_steps)  # period k yields sample k + 1
    b = min(max(k_hi, a), n_steps)
    (loop, acc), k = init
    iae_6_7 = acc.iae_6_7
    for window, length in ((False, a), (True, b - a), (False, n_steps - b)):
        if length:
            carry = ((loop, acc._replace(iae_6_7=iae_6_7 if window else ())), k)
            ((loop, acc), k), _ = _scan_periods(
                functools.partial(step, window), carry, length, checkpoint
            )
            iae_6_7 = acc.iae_6_7 if window else iae_6_7
    return acc._replace(iae_6_7=iae_6_7)


def run_closed_loop(
    controller,
    gains,
    scenario,
    mass_ratio,
    plant,
    config: SimConfig,
    trace: bool,
    window_scans: bool = False,
):
    """One run's `SimResult`. ``window_scans`` (static, ignored with ``trace``): run the periods
    as three scans split at the 6-7 s window of ``iae_6_7`` (O14: faster when that metric is
    read; three copies of the loop to compile)."""
    ts = config.ts
    n_steps = scenario.n_steps(ts)
    dtype = float_dtype()
    mass_ratio = jnp.asarray(mass_ratio, dtype)
    k_lo, k_hi = _window_bounds(ts, 6.0, 7.0)
    bound = config.error_bound
    # O15: with "outputs" the loop state's finiteness is not tested (docs/performance.md)
    check_state = config.divergence_check == "state" or (
        config.divergence_check == "auto" and (trace or not config.forward_only)
    )
    zero = jnp.zeros((), dtype)
    no_sat = () if config.vmax is None else zero  # nothing to accumulate without a limit
    acc0 = _Acc(
        *(zero,) * 5, jnp.zeros((), jnp.int32), *(zero,) * 3, jnp.zeros((), bool), zero, no_sat
    )

    def body(carry, k, window):
        # window: True inside the 6-7 s window, False outside it, None when the phase is
        # not static (one scan over every period)
        loop, acc = carry

        def period(lp):
            return one_period(controller, gains, scenario, mass_ratio, plant, config, lp, k)

        new_loop, out = _region(period, k, loop)
        k1 = k + 1

        def check(new_loop, out, diverged, u_prev, tv_u):
            t1 = sample_time(k1, ts)
            r1 = scenario.reference(t1)[0]
            e = r1 - plant.tip_angle(new_loop.plant)
            # a finite but huge command (the plant held back by the voltage limit) would
            # overflow the total variation: such a sample counts as the divergence
            tv = tv_u + jnp.abs(out["u"] - u_prev)
            if check_state:
                finite = all_finite(new_loop) & jnp.isfinite(tv)
            else:  # V and kappa too, so that every metric stays finite (one NaN-propagating sum)
                finite = jnp.isfinite(tv + out["voltage"] * 0 + out["kappa"] * 0)
            bad = ~finite | ~(jnp.abs(e) <= config.divergence_threshold)
            good = ~diverged & ~bad
            e_safe = jnp.where(good, e, 0.0)
            u = jnp.where(good, out["u"], u_prev)
            v = jnp.where(good, out["voltage"], 0.0)
            saturated = (
                jnp.zeros((), bool)
                if config.vmax is None
                else jnp.abs(out["voltage_raw"]) >= config.vmax
            )
            return t1, r1, bad, good, e_safe, u, v, saturated

        flags = _region(check, k, new_loop, out, acc.diverged, acc.u_prev, acc.tv_u)
        t1, r1, bad, good, e_safe, u, v, saturated = flags
        ae = jnp.abs(e_safe)
        if window is None:
            in_window = (k1 >= k_lo) & (k1 <= k_hi)
            iae_6_7 = acc.iae_6_7 + jnp.where(in_window, ts * ae, 0.0)
        else:
            iae_6_7 = acc.iae_6_7 + ts * ae if window else ()
        acc = _Acc(
            iae=acc.iae + ts * ae,
            iae_6_7=iae_6_7,
            max_e=jnp.maximum(acc.max_e, ae),
            max_v=jnp.maximum(acc.max_v, jnp.abs(v)),
            sum_v2=acc.sum_v2 + v**2,
            n_good=acc.n_good + good.astype(jnp.int32),
            tv_u=acc.tv_u + jnp.where(good & (k > 0), jnp.abs(u - acc.u_prev), 0.0),
            u_prev=u,
            kappa=jnp.where(good, out["kappa"], acc.kappa),
            diverged=acc.diverged | bad,
            iae_bounded=acc.iae_bounded + ts * jnp.where(good, bound * jnp.tanh(ae / bound), bound),
            t_sat=() if config.vmax is None else acc.t_sat + jnp.where(good & saturated, ts, 0.0),
        )
        if config.forward_only and not trace:
            # every metric above is gated by `good`: the state after a divergence is unused
            return (new_loop, acc), None
        loop = jax.tree.map(lambda a, b: jnp.where(good, a, b), new_loop, loop)
        if not trace:
            return (loop, acc), None
        t_tr = sample_time(k, ts)
        rec = Trace(
            t=t1,
            ref=r1,
            theta_t=plant.tip_angle(loop.plant),
            theta_m=plant.motor_angle(loop.plant),
            u=u,
            voltage=v,
            kappa=acc.kappa,
            error=e_safe,
            mass_ratio=mass_ratio * scenario.mass_profile(t_tr),
            disturbance=scenario.disturbance(t_tr),
            valid=good,
        )
        return (loop, acc), rec

    loop0 = initial_loop_state(controller, gains, plant)

    def step(window, carry, _):
        # The step index is carried, not scanned over: an index array in the loop state
        # makes XLA:CPU run the while loop on its slow path (~4x slower for small batches).
        state, k = carry
        state, rec = body(state, k, window)
        return (state, k + 1), rec

    init = ((loop0, acc0), jnp.zeros((), jnp.int32))
    if window_scans and not trace:
        acc, rec = _scan_window_phases(step, init, n_steps, k_lo, k_hi, config.checkpoint), None
    else:
        ((_, acc), _), rec = _scan_periods(
            functools.partial(step, None), init, n_steps, config.checkpoint
        )
    # the good samples are t_1 .. t_{n_good}, so the first bad one is t_{n_good + 1}
    t_div = jnp.where(acc.diverged, sample_time(acc.n_good + 1, ts), -1.0)
    metrics = Metrics(
        iae=acc.iae,
        iae_6_7=acc.iae_6_7,
        max_abs_error=acc.max_e,
        max_abs_voltage=acc.max_v,
        rms_voltage=jnp.sqrt(acc.sum_v2 / jnp.maximum(acc.n_good, 1).astype(dtype)),
        tv_u=acc.tv_u,
        kappa_final=acc.kappa,
        diverged=acc.diverged,
        t_diverged=t_div.astype(dtype),
        iae_bounded=acc.iae_bounded,
        time_saturated=zero if config.vmax is None else acc.t_sat,
    )
    return SimResult(metrics, rec)


_STATIC = ("config", "trace", "window_scans")
_simulate_jit = jax.jit(run_closed_loop, static_argnames=_STATIC)


def check_gain_shapes(gains, n=None):
    """Scalar gains (n None), or for a batch of n runs scalars / shape (n,) broadcast to (n,)."""
    out = {}
    for name, value in gains._asdict().items():
        shape = np.shape(value)
        if n is None:
            if shape != ():
                raise ValidationError(
                    f"gain {name} has shape {shape}: give scalar gains, or per-run gains "
                    "(shape (B,), one per mass ratio) to simulate_batch with gains_batched=True"
                )
            out[name] = value
        elif shape in ((), (n,)):
            out[name] = jnp.broadcast_to(value, (n,))
        else:
            raise ValidationError(
                f"gain {name} has shape {shape}: with gains_batched=True every gain is a scalar "
                f"(shared) or has shape ({n},), one per run"
            )
    return type(gains)(**out)


def resolve_model(controller, gains, scenario):
    if isinstance(controller, str):
        controller = make_controller(controller)
    gains = controller.default_gains() if gains is None else controller.make_gains(gains)
    # One dtype and weak type for every gain, whatever the caller passed (Python float, NumPy
    # or JAX scalar): otherwise each kind of scalar compiles its own jit entry.
    gains = jax.tree.map(lambda g: jnp.asarray(g, float_dtype()), gains)
    if isinstance(scenario, str):
        scenario = make_scenario(scenario)
    return controller, gains, scenario


def check_mass_ratio(mass_ratio, name="mass_ratio"):
    if isinstance(mass_ratio, jax.core.Tracer):
        return
    arr = np.asarray(mass_ratio, dtype=float)
    if arr.size == 0:
        raise ValidationError(f"{name} must not be empty")
    if not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
        raise ValidationError(f"{name} must be finite and > 0 (tip mass / m0); got {mass_ratio!r}")


def simulate(
    controller="sm-adrc",
    gains=None,
    scenario="tracking",
    mass_ratio=1.0,
    *,
    plant: Plant = PAPER_PLANT,
    config: SimConfig = PAPER_CONFIG,
    trace: bool = False,
) -> SimResult:
    """Simulate one closed-loop run; jit-compiled, differentiable in ``gains`` and ``mass_ratio``.

    Args:
      controller: a controller object (`PID`, `PIDDOB`, `ADRC`, `SMADRC`) or its name.
      gains: the controller's gains NamedTuple or a mapping of names; None = paper gains.
      scenario: a `Scenario` or one of "tracking", "sine", "varying-mass".
      mass_ratio: tip mass / m0 (multiplies the scenario's mass profile).
      plant: a `Plant` (default: the article's arm, `PlantParams`); config: static settings
        (friction, substeps, vmax, ...).
      trace: also return the sampled signals.
    """
    controller, gains, scenario = resolve_model(controller, gains, scenario)
    check_gain_shapes(gains)
    controller.check_gains(gains, config.ts)
    check_mass_ratio(mass_ratio)
    if np.shape(mass_ratio) != ():
        raise ValidationError(
            f"mass_ratio must be a scalar; got shape {np.shape(mass_ratio)} (use simulate_batch)"
        )
    mass_ratio = jnp.asarray(mass_ratio, float_dtype())
    plant.check()
    return _simulate_jit(controller, gains, scenario, mass_ratio, plant, config=config, trace=trace)


def metrics_to_dict(metrics: Metrics, index=None) -> dict:
    """Plain-Python metrics (one run, or run ``index`` of a batch); t_diverged None if stable."""
    out = {}
    for name, value in metrics._asdict().items():
        arr = np.asarray(value if index is None else value[index])
        out[name] = bool(arr) if arr.dtype == bool else float(arr)
    if not out["diverged"]:
        out["t_diverged"] = None
    return out

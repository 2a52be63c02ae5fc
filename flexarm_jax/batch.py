"""Batches of closed-loop runs: `simulate_batch` vmaps `simulate` over tip-mass ratios, gains
and/or plants (optionally with the plant and scenario compiled in as constants, `Constant`);
`batched_runs` is the one batched evaluation that sweeps, the tuner (and its judge), `flexarm
stress` and `flexarm reproduce` share, split over the devices. Each is jitted once per static
configuration; gains, masses, eps and signal parameters are traced and never recompile.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ValidationError
from .params import PAPER_CONFIG, PAPER_PLANT, SimConfig
from .plant import Plant
from .simulate import (
    Metrics,
    SimResult,
    check_gain_shapes,
    check_mass_ratio,
    float_dtype,
    resolve_model,
    run_closed_loop,
)

_batch_mass = jax.jit(
    jax.vmap(run_closed_loop, in_axes=(None, None, None, 0, None, None, None)),
    static_argnums=(5, 6),
)
_batch_gains = jax.jit(
    jax.vmap(run_closed_loop, in_axes=(None, 0, None, 0, None, None, None)), static_argnums=(5, 6)
)
_batch_plants = jax.jit(
    jax.vmap(run_closed_loop, in_axes=(None, 0, None, 0, 0, None, None)), static_argnums=(5, 6)
)


class Constant:
    """A pytree value (a plant, a scenario) to be compiled in as constants (O4 in
    docs/performance.md): XLA then folds the loop-invariant arithmetic on its parameters (e.g.
    a division by the gear ratio becomes a multiplication) instead of redoing it every period.

    Hashed and compared by structure and leaf values, so an equal value (a new but equal
    `make_scenario` result) reuses the compiled program and a different value compiles anew.
    Only concrete values: a plant or scenario that is being traced (differentiated, vmapped)
    cannot be a constant (`Constant.of` returns None then).
    """

    def __init__(self, tree):
        leaves, self.treedef = jax.tree.flatten(tree)
        dtype = float_dtype()
        self.leaves = tuple(
            np.asarray(x, dtype) if np.issubdtype(np.asarray(x).dtype, np.floating) else x
            for x in (np.asarray(leaf) for leaf in leaves)
        )
        self._key = (
            self.treedef,
            tuple((a.dtype.str, a.shape, a.tobytes()) for a in self.leaves),
        )

    @classmethod
    def of(cls, tree):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree)):
            return None
        return cls(tree)

    def value(self):
        return jax.tree.unflatten(self.treedef, self.leaves)

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, Constant) and self._key == other._key


@functools.lru_cache(maxsize=64)
def _constant_batch(model: Constant, config: SimConfig, trace: bool, gains_batched: bool):
    """`_batch_mass` / `_batch_gains` with the scenario and plant compiled in as constants."""
    scenario, plant = model.value()

    def run(controller, gains, mass_ratio):
        return run_closed_loop(controller, gains, scenario, mass_ratio, plant, config, trace)

    return jax.jit(jax.vmap(run, in_axes=(None, 0 if gains_batched else None, 0)))


def simulate_batch(
    controller="sm-adrc",
    gains=None,
    scenario="tracking",
    mass_ratios=(1.0,),
    *,
    gains_batched: bool = False,
    plant: Plant = PAPER_PLANT,
    plants_batched: bool = False,
    config: SimConfig = PAPER_CONFIG,
    trace: bool = False,
    constant_model: bool = False,
) -> SimResult:
    """Vmapped `simulate` over ``mass_ratios`` (shape (B,)); with ``gains_batched`` each gain is
    a scalar (shared) or has shape (B,) (run i uses gains[i] at mass_ratios[i]; a single mass
    ratio is then shared by all runs). With ``plants_batched`` every leaf of ``plant`` has a
    leading axis B (run i simulates plant i, e.g. `realism.stack_plants`); gains and mass
    ratios are then broadcast to B as with ``gains_batched``.

    ``constant_model``: compile the plant and the scenario in as constants (faster; equal
    metrics to rounding; a plant or scenario of another value compiles a new program; ignored
    when they are being traced or batched). Gains and masses stay traced either way.
    """
    controller, gains, scenario = resolve_model(controller, gains, scenario)
    controller.check_gains(gains, config.ts)
    check_mass_ratio(mass_ratios, "mass_ratios")
    plant.check()
    dtype = float_dtype()
    mass_ratios = jnp.atleast_1d(jnp.asarray(mass_ratios, dtype))
    if mass_ratios.ndim != 1:
        raise ValidationError(f"mass_ratios must be 1-D; got shape {mass_ratios.shape}")
    if not (gains_batched or plants_batched):
        check_gain_shapes(gains)
        # Reverse mode (what `checkpoint` is for): the batched path below gives each run a copy
        # of the shared gains, so the backward pass accumulates their cotangents per run inside
        # the loop and sums over the batch once after it, not every period (O11, measured in
        # docs/performance.md; a checkpointed forward pass is slightly slower).
        gains_batched = config.checkpoint
    if gains_batched or plants_batched:
        sizes = {np.shape(g)[0] for g in gains if np.ndim(g) == 1}
        if plants_batched:
            plant_sizes = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree.leaves(plant)}
            if None in plant_sizes or len(plant_sizes) != 1:
                raise ValidationError(
                    "with plants_batched=True every leaf of the plant needs one leading axis "
                    f"of the same length B; got leading lengths {sorted(map(str, plant_sizes))}"
                )
            sizes |= plant_sizes
        n = max(sizes | {mass_ratios.shape[0]})
        if mass_ratios.shape[0] == 1:
            mass_ratios = jnp.broadcast_to(mass_ratios, (n,))
        if mass_ratios.shape[0] != n:
            raise ValidationError(
                f"mass_ratios has {mass_ratios.shape[0]} values but the batched gains {n}"
            )
        gains = check_gain_shapes(gains, n)
        if plants_batched:
            if any(np.shape(x)[0] != n for x in jax.tree.leaves(plant)):
                raise ValidationError(f"the batched plant's leaves must have length {n}")
            return _batch_plants(controller, gains, scenario, mass_ratios, plant, config, trace)
    model = Constant.of((scenario, plant)) if constant_model else None
    if model is not None:
        return _constant_batch(model, config, trace, gains_batched)(controller, gains, mass_ratios)
    if gains_batched:
        return _batch_gains(controller, gains, scenario, mass_ratios, plant, config, trace)
    return _batch_mass(controller, gains, scenario, mass_ratios, plant, config, trace)


def batched_runs(
    assemble,
    config: SimConfig,
    mesh=None,
    *,
    trace: bool = False,
    metrics=None,
    window_scans: bool = True,
):
    """The one batched evaluation that sweeps, the tuner (and its judge), `flexarm stress` and
    `flexarm reproduce` share: a jitted ``fn(shared, rows)`` that simulates run i from
    ``assemble(shared, row_i) = (controller, gains, scenario, mass_ratio, plant)``, vmapped
    over the leading axis of every leaf of ``rows`` and, with a ``mesh``, split over its
    devices (`sharding.batch_jit`; ``shared`` is replicated). Returns the runs' `Metrics`, or
    with ``trace`` their `SimResult`. What ``assemble`` closes over (a `Constant`'s value) is
    compiled in; what it reads from ``shared`` or ``row`` is traced. Cache the result per
    static configuration (it compiles on first call).

    ``metrics`` (static): the names of the `Metrics` fields to return; the others come back
    as None, and XLA removes their bookkeeping from the loop (the tuner reads two of the
    eleven: ``benchmarks/run.py`` measures the effect). None: all of them.
    ``window_scans`` (static): when ``iae_6_7`` is returned, run the periods as three scans
    split at its window (O14, `run_closed_loop`); False: one scan."""
    from .sharding import batch_jit

    drop = {}
    if metrics is not None:
        unknown = sorted(set(metrics) - set(Metrics._fields))
        if unknown or not metrics:
            raise ValidationError(
                f"metrics must be a non-empty subset of {', '.join(Metrics._fields)}; "
                f"got {tuple(metrics)!r}"
            )
        drop = {f: None for f in Metrics._fields if f not in metrics}

    # O14 only where iae_6_7 is read: the tuner's score batches compile one loop, not three
    window_scans = window_scans and (metrics is None or "iae_6_7" in metrics)

    def fn(shared, rows):
        def one(row):
            result = run_closed_loop(*assemble(shared, row), config, trace, window_scans)
            if trace:
                return result._replace(metrics=result.metrics._replace(**drop))
            return result.metrics._replace(**drop)

        return jax.vmap(one)(rows)

    return batch_jit(fn, mesh)

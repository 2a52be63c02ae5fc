"""The calls the benchmarks time: the shipped engine only (`flexarm_jax.simulate_batch` and the
sweep's sharded chunk evaluation), never a copy of its scan body.

Forward variants (`FORWARD_VARIANTS`), each one call a user makes:

* ``simulate_batch``: `flexarm_jax.simulate_batch` as a user calls it (one device; plant and
  scenario traced);
* ``constant model``: the same with ``constant_model=True`` (O4: plant and scenario compiled in
  as constants);
* ``constant model, forward only`` (ablation only): also ``SimConfig(forward_only=True)``
  (O8: the state is not frozen after a divergence; same metrics);
* ``sweep engine, gains traced`` (ablation only): `flexarm_jax.sweep.evaluate_points` with the
  gains as per-run traced values (``gains_batched=True``: constant model, forward only, the
  batch split over every visible device, chunks of `sweep.DEFAULT_CHUNK`);
* ``sweep engine``: `flexarm_jax.sweep.evaluate_points` (what ``flexarm sweep`` runs): the same
  with the unswept gains compiled in as constants too (O12), results fetched to the host;
* ``sweep engine, score metrics``: the same with ``metrics=SCORE_METRICS`` (IAE and the
  divergence flag, what every tuning stage and the judge read): XLA drops the other nine
  metrics' bookkeeping from the loop.

Gradient variants (`GRADIENT_VARIANTS`) of the mean IAE over the batch w.r.t. every gain:
plain reverse mode, reverse mode with ``SimConfig(checkpoint=True)`` (`jax.checkpoint` on
chunks of 100 periods, and per-run copies of the shared gains: O11), forward mode
(`jax.jacfwd`: one tangent per gain, pushed with the forward pass), and, as O11's ablation
only, the checkpointed reverse mode without the per-run copies (`simulate_batch`'s jitted
batch program called directly, as it is for shared gains without ``checkpoint``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from report import NO_O11, SCORED  # the page's variant labels (report.py: no JAX)

import flexarm_jax as fj
from flexarm_jax import sweep
from flexarm_jax.tuning.evaluate import SCORE_METRICS

FORWARD_VARIANTS = ("simulate_batch", "constant model", "sweep engine", SCORED)
TRACED_GAINS = "sweep engine, gains traced"
# One engine option added at a time (the optimisations' effects), at one batch size.
ABLATION_VARIANTS = (
    "simulate_batch",
    "constant model",
    "constant model, forward only",
    "sweep engine, gains traced",
    "sweep engine",
)
GRADIENT_VARIANTS = ("reverse", "reverse, checkpointed", "forward mode (jacfwd)", NO_O11)


def forward_call(variant, controller, scenario, config, masses, chunk_size=None):
    """A zero-argument callable running the batch ``masses`` with ``variant``; it returns
    the metrics (device arrays, or NumPy for the sweep engine, which runs chunks of
    ``chunk_size`` runs, default `sweep.DEFAULT_CHUNK`)."""
    if variant in ("sweep engine", SCORED, TRACED_GAINS):
        masses = np.asarray(masses)
        chunk = chunk_size or sweep.DEFAULT_CHUNK
        return functools.partial(
            sweep.evaluate_points,
            controller,
            controller.default_gains(),
            scenario,
            masses,
            gains_batched=variant == TRACED_GAINS,
            config=config,
            chunk_size=chunk,
            metrics=SCORE_METRICS if variant == SCORED else None,
        )
    masses = jnp.asarray(masses)
    constant = variant.startswith("constant model")
    if variant not in ABLATION_VARIANTS:
        raise ValueError(f"unknown forward variant {variant!r}")
    if variant.endswith("forward only"):
        config = dataclasses.replace(config, forward_only=True)

    def call():
        res = fj.simulate_batch(
            controller, None, scenario, masses, config=config, constant_model=constant
        )
        return res.metrics

    return call


def iae_of(result) -> np.ndarray:
    """The IAE column of a forward result (Metrics or the sweep's dict)."""
    return np.asarray(result["iae"] if isinstance(result, dict) else result.iae)


def compiled_forward(controller, scenario, config, masses, constant_model=False):
    """The lowered and compiled shipped batch program (for compile times and the profile)."""
    from flexarm_jax.batch import Constant, _batch_mass, _constant_batch

    gains = jax.tree.map(lambda x: jnp.asarray(x, masses.dtype), controller.default_gains())
    if constant_model:
        f = _constant_batch(Constant((scenario, fj.PAPER_PLANT)), config, False, False)
        return f.lower(controller, gains, masses)
    return _batch_mass.lower(controller, gains, scenario, masses, fj.PAPER_PLANT, config, False)


def gradient_function(variant, controller, scenario, config, masses):
    """jit-compiled ``gains -> (mean IAE, gradient)`` for ``variant`` (see module docstring)."""
    if variant in ("reverse, checkpointed", NO_O11):
        config = dataclasses.replace(config, checkpoint=True)

    def loss(gains):
        if variant == NO_O11:  # simulate_batch's own path for shared gains, minus O11's copies
            from flexarm_jax.batch import _batch_mass

            res = _batch_mass(controller, gains, scenario, masses, fj.PAPER_PLANT, config, False)
        else:
            res = fj.simulate_batch(controller, gains, scenario, masses, config=config)
        return jnp.mean(res.metrics.iae)

    if variant == "forward mode (jacfwd)":

        def with_value(gains):
            value = loss(gains)
            return value, value

        def f(gains):
            grad, value = jax.jacfwd(with_value, has_aux=True)(gains)
            return value, grad

        return jax.jit(f), loss
    if variant not in GRADIENT_VARIANTS:
        raise ValueError(f"unknown gradient variant {variant!r}")
    return jax.jit(jax.value_and_grad(loss)), loss

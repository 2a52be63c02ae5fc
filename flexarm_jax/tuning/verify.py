"""Exact re-verification of tuned gains (float64, exact sign and friction, S substeps).

The final gains are re-simulated in float64 on the benchmark and on a fine log-spaced grid of
tracking mass ratios, all gain sets and runs as one batch (the SPEC 7 scenarios in the common
batch structure of `problem.ScenarioSet`; tests check it reproduces `simulate_batch`). The
search model is re-run too (float64), to report the smooth-vs-exact gap per scenario. The
score is the worst exact IAE over the benchmark; a diverged exact run makes the gain set fail
(it is reported, never dropped).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..params import PAPER_PLANT
from ..scenarios import make_scenario
from ..simulate import _simulate, metrics_to_dict, simulate
from .problem import (
    ScenarioEntry,
    ScenarioSet,
    aggregate,
    exact_model,
    make_scenario_set,
    over_devices,
    sample_losses,
    search_model,
)


@dataclasses.dataclass(frozen=True)
class VerifySettings:
    """What the re-verification simulates (see `VerifyConfig`, `BenchmarkConfig`)."""

    entries: tuple
    duration: float
    vmax: float
    substeps: int
    grid: tuple  # tracking mass ratios of the fine grid
    search_eps: float  # tanh width of the smoothed model (the search's last eps)
    search_friction: str
    search_sign: str
    search_substeps: int
    error_bound: float


@functools.lru_cache(maxsize=32)
def _flat_fn(config, mesh):
    """Jitted (controller, gains (R, n), scenarios (R,), ratios (R,), plant) -> Metrics (R,)."""

    def flat(gains, scen, ratios, controller, plant):
        def one(g, sc, m):
            return _simulate(
                controller, controller.gains_type(*g), sc, m, plant, config, False
            ).metrics

        return jax.vmap(one)(gains, scen, ratios)

    return over_devices(flat, mesh, 3)


def _run_all(controller, gain_vectors, scenarios: ScenarioSet, plant, config, mesh):
    """Metrics (K, B) of K gain sets x B runs, as one flat batch padded to the device count."""
    k, b = gain_vectors.shape[0], scenarios.size
    gains = jnp.repeat(gain_vectors, b, axis=0)
    scen = jax.tree.map(lambda x: jnp.tile(x, (k,) + (1,) * (x.ndim - 1)), scenarios.scenario)
    ratios = jnp.tile(scenarios.mass_ratios, k)
    n = k * b
    pad = (-n) % (mesh.size if mesh is not None else 1)
    if pad:
        gains, scen, ratios = jax.tree.map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), (gains, scen, ratios)
        )
    m = _flat_fn(config, mesh)(gains, scen, ratios, controller, plant)
    return jax.tree.map(lambda x: np.asarray(x)[:n].reshape((k, b, *x.shape[1:])), m)


def _rows(metrics, i, count):
    return [metrics_to_dict(metrics, (i, j)) for j in range(count)]


def verify_gain_sets(
    controller_name: str,
    gain_sets: dict,
    settings: VerifySettings,
    objective,
    plant=PAPER_PLANT,
    mesh=None,
) -> dict:
    """Exact (and smoothed) float64 metrics of several gain sets ({key: gains}) at once.

    All gain sets x (benchmark + grid) runs are one batch of the exact model; the benchmark
    is also run with the search model (smooth, for the gap). Returns {key: dict} with
    ``exact`` and ``smooth`` (per-entry metrics, benchmark order), ``worst_iae`` /
    ``worst_entry`` (exact), ``failed`` (any exact benchmark run diverged), ``diverged``
    (labels), ``exact_objective`` / ``smooth_objective`` (the tuning objective, float64),
    ``gap_iae`` (smooth minus exact IAE), ``grid`` (mass ratios, exact IAE, diverged) and
    ``grid_worst_iae`` / ``grid_failures``.
    """
    keys = list(gain_sets)
    entries = tuple(settings.entries)
    grid = np.asarray(settings.grid, dtype=float)
    with jax.enable_x64(True):
        ctrl, cfg = exact_model(controller_name, settings.vmax, settings.substeps)
        cfg = dataclasses.replace(cfg, error_bound=settings.error_bound)
        gains = [ctrl.make_gains(gain_sets[k]) for k in keys]
        vectors = jnp.asarray(np.array([list(g) for g in gains], dtype=float))
        all_entries = entries + tuple(ScenarioEntry("tracking", float(r)) for r in grid)
        m_exact = _run_all(
            ctrl, vectors, make_scenario_set(all_entries, settings.duration), plant, cfg, mesh
        )
        sctrl, scfg = search_model(
            controller_name,
            settings.search_eps,
            settings.search_friction,
            settings.vmax,
            settings.search_substeps,
            sign=settings.search_sign,
        )
        scfg = dataclasses.replace(scfg, error_bound=settings.error_bound)
        m_smooth = _run_all(
            sctrl, vectors, make_scenario_set(entries, settings.duration), plant, scfg, mesh
        )
        objectives = {
            "exact": np.asarray(
                aggregate(
                    sample_losses(
                        jax.tree.map(lambda x: jnp.asarray(x[:, : len(entries)]), m_exact),
                        objective,
                    ),
                    objective,
                )
            ),
            "smooth": np.asarray(
                aggregate(sample_losses(jax.tree.map(jnp.asarray, m_smooth), objective), objective)
            ),
        }
    labels = [e.label for e in entries]
    out = {}
    for i, key in enumerate(keys):
        rows = _rows(m_exact, i, len(all_entries))
        exact, grid_rows = rows[: len(entries)], rows[len(entries) :]
        smooth = _rows(m_smooth, i, len(entries))
        iae = np.array([r["iae"] for r in exact])
        worst = int(np.argmax(iae))
        grid_iae = np.array([r["iae"] for r in grid_rows])
        grid_div = [bool(r["diverged"]) for r in grid_rows]
        out[key] = {
            "gains": {k: float(v) for k, v in gains[i]._asdict().items()},
            "labels": labels,
            "exact": exact,
            "smooth": smooth,
            "gap_iae": [s["iae"] - e["iae"] for s, e in zip(smooth, exact, strict=True)],
            "worst_iae": float(iae[worst]),
            "worst_entry": labels[worst],
            "failed": bool(any(r["diverged"] for r in exact)),
            "diverged": [lab for lab, r in zip(labels, exact, strict=True) if r["diverged"]],
            "exact_objective": float(objectives["exact"][i]),
            "smooth_objective": float(objectives["smooth"][i]),
            "grid": {"mass_ratios": grid.tolist(), "iae": grid_iae.tolist(), "diverged": grid_div},
            "grid_worst_iae": float(np.max(grid_iae)),
            "grid_failures": int(sum(grid_div)),
        }
    return out


def rescore(problem, thetas, settings: VerifySettings, mesh=None) -> np.ndarray:
    """The objective of each log-gain vector on the benchmark, in float64 with the verification
    model (exact sign and friction, ``settings.substeps``); diverged runs count as such."""
    thetas = np.asarray(thetas, dtype=float)
    with jax.enable_x64(True):
        ctrl, cfg = exact_model(problem.controller, settings.vmax, settings.substeps)
        cfg = dataclasses.replace(cfg, error_bound=settings.error_bound)
        vectors = problem.space.full_vector(jnp.asarray(thetas))
        m = _run_all(
            ctrl,
            vectors,
            make_scenario_set(tuple(settings.entries), settings.duration),
            problem.plant,
            cfg,
            mesh,
        )
        losses = sample_losses(jax.tree.map(jnp.asarray, m), problem.objective)
        return np.asarray(aggregate(losses, problem.objective), dtype=float)


def verify_gains(
    controller_name: str,
    gains: dict,
    settings: VerifySettings,
    objective,
    plant=PAPER_PLANT,
    mesh=None,
) -> dict:
    """`verify_gain_sets` for one gain set."""
    return verify_gain_sets(controller_name, {"gains": gains}, settings, objective, plant, mesh)[
        "gains"
    ]


def worst_case_traces(
    controller_name: str,
    gains_sets: dict,
    entry: ScenarioEntry,
    settings: VerifySettings,
    plant=PAPER_PLANT,
    every: int = 10,
) -> dict:
    """Exact float64 traces (t, ref, theta_t, voltage; every ``every``-th sample) at one entry."""
    out = {}
    with jax.enable_x64(True):
        ctrl, cfg = exact_model(controller_name, settings.vmax, settings.substeps)
        cfg = dataclasses.replace(cfg, error_bound=settings.error_bound)
        scen = make_scenario(entry.scenario, duration=settings.duration)
        for key, gains in gains_sets.items():
            tr = simulate(
                ctrl,
                ctrl.make_gains(gains),
                scen,
                entry.mass_ratio,
                plant=plant,
                config=cfg,
                trace=True,
            ).trace
            out[key] = {
                f: np.asarray(getattr(tr, f))[::every]
                for f in ("t", "ref", "theta_t", "voltage", "valid")
            }
    return out

"""Gradient-free baseline: CMA-ES (pycma) on the same log-gain box and the same objective.

CMA-ES needs no smoothing, so it minimises the exact-model objective directly (the one the
gradient search is scored and selected on). Each generation's population is evaluated as one
vmapped batch (popsize x runs-per-set simulations), reusing one compiled function. The run
stops when the next generation would exceed the simulation budget. The CMA object and the
NumPy random state are part of the checkpointable `CMAState`, so a resumed run is identical.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .config import BaselineConfig
from .problem import Problem, ScenarioSet, exact_fn, update_pool


@dataclasses.dataclass
class CMAState:
    """Checkpointable CMA-ES run: the pycma object is rebuilt by replaying the told values.

    (A pickled pycma object does not continue identically; replaying ``ask``/``tell`` with the
    stored objective values from the same seed does, and costs no simulation.)
    """

    x0: list
    sigma0: float
    lower: list
    upper: list
    popsize: int
    seed: int
    told: list  # objective values told, one list per generation
    rng_state: tuple  # np.random state for the next ask
    generation: int
    runs: int
    best_theta: np.ndarray
    best_value: float
    pool: list  # the best distinct (value, theta) pairs, for the final float64 pick
    history: dict  # runs, best (after each generation), mean (population mean objective)
    elapsed: float
    done: bool = False
    _es: object = dataclasses.field(default=None, repr=False, compare=False)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_es"] = None
        return state

    def es(self):
        """The pycma object at this generation (rebuilt and replayed after unpickling)."""
        if self._es is None:
            es, rng = _new_es(self)
            for values in self.told:
                xs, rng = _ask(es, rng)
                es.tell(list(xs), list(values))
            if self.told and not _same_state(rng, self.rng_state):
                raise RuntimeError("CMA-ES replay from the checkpoint did not reproduce the run")
            self._es = es
        return self._es


def _same_state(a, b):
    return a[0] == b[0] and np.array_equal(a[1], b[1]) and tuple(a[2:]) == tuple(b[2:])


def _cma():
    try:
        import cma
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ValueError(
            "the gradient-free baseline needs pycma: pip install 'flexarm-jax[dev]' (or cma), "
            "or set [baseline] enabled = false"
        ) from exc
    return cma


def _new_es(state: CMAState):
    """A fresh pycma object and the np.random state it left (pycma seeds np.random)."""
    cma = _cma()
    saved = np.random.get_state()  # noqa: NPY002 (pycma samples from np.random)
    es = cma.CMAEvolutionStrategy(
        list(state.x0),
        state.sigma0,
        {
            "bounds": [list(state.lower), list(state.upper)],
            "popsize": state.popsize,
            "seed": state.seed,
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
            "tolfun": 0.0,
            "tolx": 0.0,
            "tolfunhist": 0.0,
            "tolflatfitness": 10**9,
            "tolstagnation": 10**9,
        },
    )
    rng = np.random.get_state()  # noqa: NPY002 (pycma samples from np.random)
    np.random.set_state(saved)  # noqa: NPY002 (pycma samples from np.random)
    return es, rng


def _ask(es, rng):
    """es.ask() drawing from ``rng`` (the global np.random state is left untouched)."""
    saved = np.random.get_state()  # noqa: NPY002 (pycma samples from np.random)
    np.random.set_state(rng)  # noqa: NPY002 (pycma samples from np.random)
    xs = np.asarray(es.ask(), dtype=float)
    rng = np.random.get_state()  # noqa: NPY002 (pycma samples from np.random)
    np.random.set_state(saved)  # noqa: NPY002 (pycma samples from np.random)
    return xs, rng


def init_cma(problem: Problem, config: BaselineConfig, seed: int) -> CMAState:
    """CMA-ES from the initial (paper) gains, step ``sigma0`` in log-gain units, in the box."""
    space = problem.space
    state = CMAState(
        x0=space.encode().tolist(),
        sigma0=config.sigma0,
        lower=space.log_lower.tolist(),
        upper=space.log_upper.tolist(),
        popsize=config.popsize,
        seed=seed + 1,
        told=[],
        rng_state=None,
        generation=0,
        runs=0,
        best_theta=space.encode(),
        best_value=math.inf,
        pool=[],
        history={"runs": [], "best": [], "mean": []},
        elapsed=0.0,
    )
    state._es, state.rng_state = _new_es(state)
    return state


def run_cma(
    problem: Problem,
    config: BaselineConfig,
    state: CMAState,
    budget: int,
    *,
    scenarios: ScenarioSet | None = None,
    mesh=None,
    progress: Callable[[CMAState], None] | None = None,
    checkpoint: Callable[[CMAState], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    pool_size: int = 8,
) -> CMAState:
    """Run generations (in place) while the next one fits in ``budget`` simulated runs."""
    exact = exact_fn(problem, mesh)
    scenarios = problem.scenario_set() if scenarios is None else scenarios
    per_gen = config.popsize * scenarios.size
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    while not state.done and not (should_stop is not None and should_stop()):
        if state.runs + per_gen > budget:
            state.done = True
            break
        t0 = time.perf_counter()
        es = state.es()
        xs, state.rng_state = _ask(es, state.rng_state)
        values = np.asarray(exact(jnp.asarray(xs, dtype), scenarios), dtype=float)
        values = np.where(np.isfinite(values), values, 1e30)
        es.tell(list(xs), values.tolist())
        state.told.append(values.tolist())
        state.pool = update_pool(state.pool, xs, values, pool_size, tag=state.generation + 1)
        state.runs += per_gen
        state.generation += 1
        i = int(np.argmin(values))
        if values[i] < state.best_value:
            state.best_value, state.best_theta = float(values[i]), xs[i].copy()
        state.history["runs"].append(state.runs)
        state.history["best"].append(state.best_value)
        state.history["mean"].append(float(np.mean(values)))
        state.elapsed += time.perf_counter() - t0
        if checkpoint is not None:
            checkpoint(state)
        if progress is not None:
            progress(state)
    return state

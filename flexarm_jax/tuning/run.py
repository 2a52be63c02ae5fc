"""The whole tuning job: for each controller, gradient search, CMA-ES baseline, verification.

`run_tuning` is what ``optimize/tune_gains.py`` (``make tune``) calls. It checkpoints after
every gradient step and CMA generation (``OUT/checkpoint.pkl``, written atomically); a stop
request (Ctrl-C / SIGTERM in the script, or ``should_stop``) ends the current step, writes the
checkpoint and raises `TuningInterrupted`; ``resume=True`` continues from the checkpoint to the
same result as an uninterrupted run. Results are written atomically:
``tuned_<controller>.json`` when a controller is done, then ``report.md`` and the figures.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
import time
from collections.abc import Callable

import jax
import numpy as np

from ..controllers import CONTROLLERS
from .baseline import init_cma, run_cma
from .config import ConfigError, TuneConfig
from .gradient import eps_schedule, init_search, run_search
from .problem import GainSpace, Problem, benchmark_entries
from .verify import VerifySettings, rescore, verify_gain_sets

CHECKPOINT = "checkpoint.pkl"
CHECKPOINT_VERSION = 1


class TuningInterrupted(Exception):
    """The run stopped on request; the checkpoint holds everything to resume."""


def make_mesh():
    """A 1-D mesh over all devices (None with one device): gain sets are split over it."""
    n = jax.device_count()
    if n < 2:
        return None
    from jax.sharding import AxisType

    return jax.make_mesh((n,), ("sets",), axis_types=(AxisType.Auto,))


def controller_seed(config: TuneConfig, controller: str) -> int:
    """Per-controller seed (independent of which other controllers run)."""
    return config.seed * 1000 + list(CONTROLLERS).index(controller)


def build_problem(config: TuneConfig, controller: str) -> Problem:
    b = config.benchmark
    return Problem(
        controller=controller,
        space=GainSpace.from_config(controller, config.gains[controller]),
        entries=benchmark_entries(b.mass_ratios, b.varying_mass, b.sine),
        duration=b.duration,
        vmax=b.vmax,
        objective=config.objective,
        friction=config.search.friction,
        sign=config.search.sign,
        substeps=b.substeps,
    )


def verify_settings(config: TuneConfig, problem: Problem) -> VerifySettings:
    v = config.verify
    return VerifySettings(
        entries=problem.entries,
        duration=problem.duration,
        vmax=problem.vmax,
        substeps=v.substeps,
        grid=tuple(np.geomspace(v.grid_min, v.grid_max, v.grid_points).tolist()),
        search_eps=eps_schedule(config.search, max(config.search.steps - 1, 0)),
        search_friction=config.search.friction,
        search_sign=config.search.sign,
        search_substeps=problem.substeps,
        error_bound=config.objective.error_bound,
    )


# ----------------------------------------------------------------------------- checkpoint
def _atomic_write_bytes(path: str, data: bytes):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_safe(obj):
    """Non-finite floats become None (strict JSON); NumPy scalars become Python numbers."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json_atomic(path: str, obj):
    """Strict JSON via a temporary file and os.replace (never half-written)."""
    import json

    text = json.dumps(_json_safe(obj), indent=1, allow_nan=False) + "\n"
    _atomic_write_bytes(path, text.encode())


def _first_difference(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{prefix}{k}"
            d = _first_difference(a[k], b[k], f"{prefix}{k}.")
            if d:
                return d
        return None
    return None if a == b else prefix.rstrip(".")


def load_checkpoint(path: str, config: TuneConfig) -> dict:
    with open(path, "rb") as f:
        data = pickle.load(f)
    if data.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(f"{path}: checkpoint version {data.get('version')} is not supported")
    diff = _first_difference(config.to_dict(), data["config"])
    if diff:
        raise ConfigError(
            f"--resume: the checkpoint in {path} was made with different settings "
            f"(first difference: {diff}); rerun without --resume, or with the same settings"
        )
    return data


# --------------------------------------------------------------------------------- runner
def _fmt(v):
    return "inf" if not math.isfinite(v) else f"{v:.4g}"


def run_tuning(
    config: TuneConfig,
    out_dir: str,
    *,
    resume: bool = False,
    log: Callable[[str], None] = print,
    should_stop: Callable[[], bool] | None = None,
    progress_every: int = 10,
    write_report: bool = True,
    stop_after_steps: int | None = None,
) -> dict:
    """Tune every controller of ``config``; returns {controller: result dict}.

    ``stop_after_steps`` stops the gradient search of the current controller after that many
    steps, as an interruption would (used by tests of resume).
    """
    os.makedirs(out_dir, exist_ok=True)
    ckpt_path = os.path.join(out_dir, CHECKPOINT)
    mesh = make_mesh()
    if resume and os.path.exists(ckpt_path):
        ckpt = load_checkpoint(ckpt_path, config)
        log(f"resuming from {ckpt_path}")
    else:
        if resume:
            log(f"no checkpoint in {out_dir}; starting from scratch")
        ckpt = {
            "version": CHECKPOINT_VERSION,
            "config": config.to_dict(),
            "results": {},
            "current": None,
        }

    def save():
        _atomic_write_bytes(ckpt_path, pickle.dumps(ckpt))

    stop = should_stop or (lambda: False)
    t_start = time.perf_counter()

    def elapsed():
        return time.perf_counter() - t_start

    for name in config.controllers:
        if name in ckpt["results"]:
            log(f"[{name}] done (from checkpoint)")
            continue
        problem = build_problem(config, name)
        scenarios = problem.scenario_set()
        seed = controller_seed(config, name)
        cur = ckpt["current"]
        if cur is None or cur["controller"] != name:
            log(
                f"[{name}] screening {config.search.screen} candidates, "
                f"{config.search.starts} starts x {config.search.steps} steps, "
                f"{scenarios.size} runs per gain set"
            )
            search = init_search(problem, config.search, seed, mesh, scenarios)
            cur = {"controller": name, "phase": "search", "search": search, "cma": None}
            ckpt["current"] = cur
            save()
        search = cur["search"]

        def search_progress(st, info, name=name):
            last = st.step == config.search.steps
            if st.step % progress_every and st.step > 1 and not last:
                return
            anchors = np.where(np.isfinite(st.anchor.loss), st.anchor.loss, np.inf)
            log(
                f"[{name}] step {st.step:4d}/{config.search.steps}  objective "
                f"{_fmt(float(np.min(anchors)))} (best start)  eps {info['eps']:.2e}  "
                f"best exact {_fmt(st.best_value)}  runs {st.runs}  {elapsed():6.1f} s"
            )

        if cur["phase"] == "search":
            run_search(
                problem,
                config.search,
                search,
                scenarios=scenarios,
                mesh=mesh,
                progress=search_progress,
                checkpoint=lambda _: save(),
                should_stop=stop,
                stop_after=stop_after_steps,
            )
            if search.step < config.search.steps:
                save()
                raise TuningInterrupted(
                    f"stopped at {name} step {search.step}/{config.search.steps}; "
                    f"checkpoint {ckpt_path}"
                )
            cur["phase"] = "baseline"
            save()

        if cur["phase"] == "baseline":
            if config.baseline.enabled:
                if cur["cma"] is None:
                    cur["cma"] = init_cma(problem, config.baseline, seed)
                cma_state = cur["cma"]
                budget = search.runs

                def cma_progress(st, name=name, budget=budget):
                    if st.generation % (2 * progress_every) == 0 or st.generation == 1:
                        log(
                            f"[{name}] CMA-ES gen {st.generation:4d}  best exact "
                            f"{_fmt(st.best_value)}  runs {st.runs}/{budget}  {elapsed():6.1f} s"
                        )

                run_cma(
                    problem,
                    config.baseline,
                    cma_state,
                    budget,
                    scenarios=scenarios,
                    mesh=mesh,
                    progress=cma_progress,
                    checkpoint=lambda _: save(),
                    should_stop=stop,
                    pool_size=config.search.pool,
                )
                if not cma_state.done:
                    save()
                    raise TuningInterrupted(
                        f"stopped at {name} CMA-ES generation {cma_state.generation}; "
                        f"checkpoint {ckpt_path}"
                    )
                log(
                    f"[{name}] CMA-ES done: best exact {_fmt(cma_state.best_value)} "
                    f"after {cma_state.runs} runs"
                )
            cur["phase"] = "verify"
            save()

        log(
            f"[{name}] verifying (float64, {config.verify.substeps} substeps, exact sign and "
            f"friction) on the benchmark and {config.verify.grid_points} mass ratios"
        )
        result = _controller_result(config, problem, cur, mesh)
        write_json_atomic(os.path.join(out_dir, f"tuned_{name}.json"), result)
        ckpt["results"][name] = result
        ckpt["current"] = None
        save()
        log(f"[{name}] {summary_line(result)}")

    results = {n: ckpt["results"][n] for n in config.controllers}
    if write_report:
        from .report import write_report as _write

        files = _write(out_dir, results, config)
        log("wrote " + ", ".join(os.path.join(out_dir, f) for f in files))
    if os.path.exists(ckpt_path):
        os.remove(ckpt_path)
    return results


def final_pick(problem: Problem, pool: list, settings: VerifySettings, mesh=None):
    """(theta, info): of the pool's gain sets, the best on the benchmark re-scored in float64.

    Both methods end with this step (the same pool size), so that a gain set that only looked
    good through float32 rounding is not picked. ``info`` records the candidates' scores.
    """
    thetas = np.array([t for _, t, _ in pool], dtype=float)
    f64 = rescore(problem, thetas, settings, mesh)
    pick = int(np.argmin(np.where(np.isfinite(f64), f64, np.inf)))
    info = {
        "candidates": len(pool),
        "runs": len(pool) * len(problem.entries),
        "search_objective": [float(v) for v, _, _ in pool],
        "float64_objective": f64.tolist(),
        "found_at": [tag for _, _, tag in pool],
        "picked": pick,
    }
    return thetas[pick], info


def _controller_result(config: TuneConfig, problem: Problem, cur: dict, mesh=None) -> dict:
    search = cur["search"]
    space = problem.space
    vs = verify_settings(config, problem)
    paper = dict(zip(space.names, space.initial, strict=True))
    theta, pick = final_pick(problem, search.pool, vs, mesh)
    tuned = space.gains_dict(theta)
    sets = {"paper": paper, "tuned": tuned}
    cma_state = cur.get("cma")
    if cma_state is not None:
        cma_theta, cma_pick = final_pick(problem, cma_state.pool, vs, mesh)
        sets["baseline"] = space.gains_dict(cma_theta)
    verification = verify_gain_sets(problem.controller, sets, vs, config.objective, mesh=mesh)
    baseline = None
    if cma_state is not None:
        baseline = {
            "method": "CMA-ES (pycma), exact-model objective",
            "gains": sets["baseline"],
            "runs": int(cma_state.runs + cma_pick["runs"]),
            "search_runs": int(cma_state.runs),
            "final_pick": cma_pick,
            "generations": int(cma_state.generation),
            "popsize": config.baseline.popsize,
            "best_objective": float(cma_state.best_value),
            "history": cma_state.history,
            "wall_s": float(cma_state.elapsed),
        }
    h = search.history
    return {
        "controller": problem.controller,
        "gains": tuned,
        "paper_gains": paper,
        "free": list(space.free),
        "bounds": {
            n: [lo, hi] for n, lo, hi in zip(space.free, space.lower, space.upper, strict=True)
        },
        "objective": dataclasses.asdict(config.objective),
        "search": {
            "runs": int(search.runs + pick["runs"]),
            "search_runs": int(search.runs),
            "final_pick": pick,
            "steps": int(search.step),
            "starts": int(search.theta.shape[0]),
            "screen": int(config.search.screen),
            "best_objective": float(search.best_value),
            "skipped_steps": search.skipped.tolist(),
            "rejected_steps": search.rejected.tolist(),
            "wall_s": float(search.elapsed),
            "model": {
                "sign": problem.sign,
                "friction": problem.friction,
                "eps_start": config.search.eps_start,
                "eps_end": config.search.eps_end,
            },
        },
        "history": {k: v for k, v in h.items()},
        "baseline": baseline,
        "verification": verification,
        "settings": config.to_dict(),
    }


def status_text(v: dict) -> str:
    """'0.0123' or 'FAIL (0.0123; diverged: ...)' for a verification dict."""
    if v["failed"]:
        return f"FAIL ({v['worst_iae']:.4g}; diverged: {', '.join(v['diverged'])})"
    return f"{v['worst_iae']:.4g}"


def summary_line(result: dict) -> str:
    ver = result["verification"]
    text = (
        f"exact worst-case IAE: paper {status_text(ver['paper'])}, tuned "
        f"{status_text(ver['tuned'])} ({result['search']['runs']} runs)"
    )
    if "baseline" in ver:
        text += f", CMA-ES {status_text(ver['baseline'])} ({result['baseline']['runs']} runs)"
    return text

"""The gradient pipeline of one target: explicit stages driven by one loop that checkpoints.

A stage is ``stage(run, state, rng) -> state``: `Run` holds what it reads (settings, gain box,
runs, objective, devices, log), `TuneState` everything done so far (JSON-able), ``rng`` its
stream: call i of stage s draws ``SeedSequence(seed, spawn_key=(s, i))`` (`stream`). A stage
that is not finished leaves its name out of ``state.done`` and is called again; `run_stages`
checkpoints after every call, so a stopped run resumes to the same result.

`PIPELINE`: screen, margin, polish, search, refine. A target that continues another's pipeline
(`continuation`) runs it first (its runs and wall time count), then lifts that target's judged
pool by one gain. `finish` judges the ``[judge] pool`` best distinct gain sets and picks the
best one (deployable, with requirements).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..plant import make_plant
from ..realism import check_base
from .config import config_from_dict
from .evaluate import Budget, benchmark_cases, distinct_best, fmt, realism_cases
from .judge import judge
from .margin import MARGIN_TOP, MarginObjective
from .polish import PolishSettings, PolishState, init_polish, polish_step
from .requirements import RequirementObjective, deployability
from .screen import screen, sobol_candidates
from .search import global_search
from .targets import EPS, split_target, tuning_spec

STREAMS = (
    *("screen", "margin", "polish", "search", "refine", "sensitivity"),
    *("source", "lift", "random", "cma"),
)
START_SPACING = 0.2  # log units: the polish's and the search's starts differ at least this much
SOURCE_KEYS = ("target", "budget", "wall_s", "curve", "pool", "judge")


def stream(seed: int, name: str, call: int | None = None) -> np.random.Generator:
    """The random generator of stage ``name`` (one of `STREAMS`), call ``call``, of ``seed``."""
    key = (STREAMS.index(name),) if call is None else (STREAMS.index(name), call)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


@dataclasses.dataclass
class TuneState:
    """Everything a tuning run has done so far (JSON-able with `to_json`)."""

    budget: Budget = dataclasses.field(default_factory=Budget)
    visited: list = dataclasses.field(default_factory=list)  # [margin score, theta] scored
    curve: list = dataclasses.field(default_factory=list)  # the judged incumbent vs runs
    done: list = dataclasses.field(default_factory=list)  # finished stages
    calls: dict = dataclasses.field(default_factory=dict)  # stage -> calls so far
    kept: list | None = None  # the screened gain sets (screen -> margin)
    polish: PolishState | None = None
    refine: PolishState | None = None
    source: dict | None = None  # a continuing target: the result of the target it continues
    nested: TuneState | None = None  # ... and that target's pipeline while it runs
    wall_before: float = 0.0  # wall time of finished work this run continues, s

    def to_json(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["budget"] = self.budget.to_dict()
        for key in ("polish", "refine", "nested"):
            out[key] = None if out[key] is None else out[key].to_json()
        return out

    @classmethod
    def from_json(cls, d: dict) -> TuneState:
        out = cls(**{**d, "budget": Budget(d["budget"]["runs"], d["budget"]["wall_s"])})
        for key, kind in (("polish", PolishState), ("refine", PolishState), ("nested", cls)):
            setattr(out, key, None if d[key] is None else kind.from_json(d[key]))
        return out

    def best(self, k: int, spacing: float):
        """(thetas, scores) of the ``k`` best distinct gain sets scored so far."""
        thetas = np.array([t for _, t in self.visited])
        scores = np.array([v for v, _ in self.visited])
        pick = distinct_best(thetas, scores, k, spacing)
        return thetas[pick], scores[pick]


class Run:
    """What the stages of one (target, seed) run read; ``save(state)`` checkpoints."""

    def __init__(self, config, target, seed, *, mesh=None, log=print, save=None, source=None):
        self.config, self.target, self.seed, self.mesh, self.log = config, target, seed, mesh, log
        self.save = save or (lambda state: None)
        self.source = source  # a continuing target: its source target's finished result
        self.space = config.gains[target]
        b = config.benchmark
        cases = benchmark_cases(b.mass_ratios, b.varying_mass, b.plant)
        self.cases = cases + realism_cases(cases, b.realism, b.realism_seeds)
        self.kw = {"vmax": b.vmax, "duration": b.duration, "mesh": mesh}
        if config.requirements.active:
            self.objective = RequirementObjective(self.space, self.cases, config, **self.kw)
        else:
            sub, rng = config.judge.substeps, self.rng("margin")
            self.objective = MarginObjective(
                self.space, self.cases, config.margin, judge_substeps=sub, rng=rng, **self.kw
            )
        self.t0 = time.perf_counter()

    def rng(self, name: str, call: int | None = None) -> np.random.Generator:
        return stream(self.seed, name, call)

    def score(self, state: TuneState, thetas, stage: str, threshold=None, top=None, groups=None):
        """Objective scores of ``thetas``, recorded in ``state`` (runs and visited gain sets)."""
        s = self.objective(thetas, state.budget, stage, threshold, top, groups)
        state.visited += [[float(v), list(map(float, t))] for v, t in zip(s, thetas, strict=True)]
        return s

    def judge(self, thetas, budget: Budget, grid=True):
        cfg = self.config.judge if grid else dataclasses.replace(self.config.judge, grid_points=0)
        grid = self.config.grid_range
        return judge(self.space, thetas, self.cases, cfg, grid_range=grid, budget=budget, **self.kw)

    def monitor(self, state: TuneState, label: str):
        """Judge the incumbent on the benchmark (no grid; not counted in the budget)."""
        if not state.visited:
            return
        best = min(state.visited, key=lambda e: e[0])
        j = self.judge(np.array([best[1]]), Budget(), grid=False)[0]
        runs = state.budget.total
        state.curve.append({"runs": runs, "label": label, "margin": best[0], "judged": j["score"]})
        self.log(
            f"[{self.target}] {label}: runs {runs}, best margin {fmt(best[0])}, "
            f"judged {fmt(j['score'])}, {time.perf_counter() - self.t0:.0f} s"
        )


def polish_settings(config) -> PolishSettings:
    p = config.polish
    return PolishSettings(
        p.starts, p.starts, p.steps, p.copies, p.sigma, p.eps, p.radius, config.margin.substeps
    )


def refine_settings(config) -> PolishSettings:
    """The polish's steps, small: fixed temperature, no halving, no queue."""
    p, r = polish_settings(config), config.refine
    return p._replace(
        starts=config.search.starts,
        queue=0,
        steps=r.steps,
        sigma=r.radius / 4,
        radius=r.radius,
        halve_every=0,
        min_radius=min(p.min_radius, r.radius / 8),
        temperature_start=p.temperature_end,
    )


# ------------------------------------------------------------------------------- stages
def screen_stage(run: Run, state: TuneState, rng) -> TuneState:
    cfg = run.config.screen
    thetas = sobol_candidates(run.space, cfg.candidates, rng)
    kept, _ = screen(
        run.space,
        thetas,
        run.cases,
        cfg,
        budget=state.budget,
        log=run.log,
        objective=run.objective,
        **run.kw,
    )
    state.kept = kept.tolist()
    state.done.append("screen")
    return state


def margin_stage(run: Run, state: TuneState, rng) -> TuneState:
    run.score(state, np.array(state.kept), "margin", top=MARGIN_TOP)
    run.monitor(state, "screen + margin")
    state.kept = None
    state.done.append("margin")
    return state


def _polish(run: Run, state: TuneState, rng, key: str, cfg: PolishSettings, spacing: float):
    """One step of the polish kept in ``state.<key>`` (started from the best distinct gain
    sets so far); marks ``key`` done when no step is due."""
    polish = getattr(state, key)
    if polish is None:
        polish = init_polish(*state.best(cfg.starts + cfg.queue, spacing), cfg)
    if polish.active(cfg):

        def objective(thetas, stage, threshold, groups):
            return run.score(state, thetas, stage, threshold=threshold, groups=groups)

        polish = polish_step(
            polish,
            run.space,
            run.objective.coarse,
            cfg,
            objective,
            rng,
            budget=state.budget,
            weights=run.objective.weights,
            stage=key,
            **run.kw,
        )
    setattr(state, key, polish)
    if not polish.active(cfg):
        state.done.append(key)
    return polish


def polish_stage(run: Run, state: TuneState, rng) -> TuneState:
    polish = _polish(run, state, rng, "polish", polish_settings(run.config), START_SPACING)
    if polish.step % 5 == 0 or "polish" in state.done:
        run.monitor(state, f"polish step {polish.step}")
    return state


def search_stage(run: Run, state: TuneState, rng) -> TuneState:
    cfg = run.config.search
    if cfg.runs:
        x0s, _ = state.best(cfg.starts, START_SPACING)

        def score(thetas, threshold):
            return run.score(state, thetas, "global-search", threshold=threshold)

        def best_so_far():
            return min(v for v, _ in state.visited)

        gens = global_search(
            run.space, x0s, cfg, score, best_so_far, lambda: state.budget.total, rng
        )
        ran = " + ".join(str(n) for n in gens if n)
        run.monitor(state, f"global-search ({ran} generations)")
    state.done.append("search")
    return state


def refine_stage(run: Run, state: TuneState, rng) -> TuneState:
    cfg = refine_settings(run.config)
    if cfg.steps:
        polish = _polish(run, state, rng, "refine", cfg, run.config.refine.radius)
        if "refine" in state.done:
            run.monitor(state, f"refine ({polish.step} steps)")
    else:
        state.done.append("refine")
    return state


def continues_from(target: str) -> str | None:
    """The target whose pipeline ``target`` continues (`continuation`), or None."""
    name, boundary_layer = split_target(target)
    start = tuning_spec(target).starts_from  # by target: an option target (pid-dob-df) has none
    return name if boundary_layer else (start[0] if start else None)


def continuation(config, target: str):
    """(source target, lifted gain, its values, stages) of a target that continues another's
    pipeline, else None: a boundary-layer target lifts its exact-sign target's pool with every
    ``[continuation] eps`` and refines (`CONTINUATION`); a controller whose `TuningSpec`
    ``starts_from`` another (PID+DOB from PID) lifts with its values, searches and refines."""
    source = continues_from(target)
    if source is None:
        return None
    if split_target(target)[1]:
        return source, EPS, tuple(config.continuation.eps), CONTINUATION
    return (*tuning_spec(target).starts_from, STARTS_FROM)


def source_stage(run: Run, state: TuneState, rng) -> TuneState:
    """The source target's result (given, or its whole pipeline run here, nested in this
    state); its runs, curve and wall time become this run's."""
    source, result = continues_from(run.target), run.source
    if result is None:
        run.log(f"[{run.target}] first the {source} pipeline (its runs count here)")

        def save_nested(nested):
            state.nested = nested
            run.save(state)

        sub = Run(run.config, source, run.seed, mesh=run.mesh, log=run.log, save=save_nested)
        nested = run_stages(sub, PIPELINE, state.nested or TuneState())
        result = finish(sub, nested)
    state.source, state.nested = {k: result[k] for k in SOURCE_KEYS}, None
    b = result["budget"]
    state.budget = Budget(
        {f"{source} {k}": v for k, v in b["runs"].items()},
        {f"{source} {k}": v for k, v in b["wall_s"].items()},
    )
    state.curve = [dict(c, label=f"{source}: {c['label']}") for c in result["curve"]]
    state.wall_before = result["wall_s"]
    run.t0 = time.perf_counter()  # this run's own wall time from here
    state.done.append("source")
    return state


def lift_stage(run: Run, state: TuneState, rng) -> TuneState:
    (_, gain, values, _), source = continuation(run.config, run.target), state.source
    pool = sorted(source["pool"], key=lambda j: j["score"])[: run.config.judge.pool]
    thetas = np.array([run.space.encode({**j["gains"], gain: v}) for j in pool for v in values])
    run.log(
        f"[{run.target}] from {source['target']} (judged {fmt(source['judge']['score'])}, "
        f"{source['budget']['total_runs']} runs): {len(pool)} gain sets x {len(values)} {gain}"
    )
    run.score(state, thetas, "lift")
    run.monitor(state, "lift")
    state.done.append("lift")
    return state


PIPELINE = (
    ("screen", screen_stage),
    ("margin", margin_stage),
    ("polish", polish_stage),
    ("search", search_stage),
    ("refine", refine_stage),
)
CONTINUATION = (("source", source_stage), ("lift", lift_stage), ("refine", refine_stage))
STARTS_FROM = (*CONTINUATION[:2], ("search", search_stage), ("refine", refine_stage))


def run_stages(run: Run, stages, state: TuneState) -> TuneState:
    """Call each stage until it is done, checkpointing (``run.save``) after every call."""
    for name, stage in stages:
        while name not in state.done:
            call = state.calls.get(name, 0)
            state = stage(run, state, run.rng(name, call))
            state.calls[name] = call + 1
            run.save(state)
    return state


def pick_deployable(run: Run, judged: list, budget: Budget):
    """(pick, its deployability record) of judged gain sets: with requirements, the best that
    passes and is deployable (checked in order; (the best, None) if none is); without, the
    best, checked against the default requirements (``[requirements] report``; for the report
    only, off the budget)."""
    order = sorted(judged, key=lambda j: j["score"])
    req = run.config.requirements
    config = run.config
    if not req.any:
        if not req.report:
            return order[0], None
        try:  # the report's check needs a plant the realism options can wrap
            check_base(make_plant(config.benchmark.plant))
        except ValueError:
            return order[0], None
        config = dataclasses.replace(config, requirements=config_from_dict({}).requirements)
        budget = Budget()
    for j in order:
        if not j["passed"] and req.any:
            continue
        checked = deployability(
            run.space, j["theta"], run.cases, config, j, budget=budget, **run.kw
        )
        if checked["deployable"] or not req.any:
            return j, checked
    return order[0], None


def finish(run: Run, state: TuneState, method: str = "gradient") -> dict:
    """The result (JSON-able): the pick of the ``[judge] pool`` best distinct gain sets."""
    if not state.curve or state.curve[-1]["runs"] != state.budget.total:
        run.monitor(state, "done")
    judged, checked = [], None
    for k in range(1, 4 if run.config.requirements.any else 2):  # more, while none deploys
        thetas = state.best(run.config.judge.pool * k, 0.01)[0][len(judged) :]
        if not len(thetas):
            break
        judged += (new := run.judge(thetas, state.budget))
        pick, checked = pick_deployable(run, new, state.budget)
        if checked is not None:
            break
    pick = pick if checked is not None else min(judged, key=lambda j: j["score"])
    state.curve.append(
        {"runs": state.budget.total, "label": "final pick", "judged": pick["score"], "margin": None}
    )
    wall = time.perf_counter() - run.t0 + state.wall_before
    run.log(
        f"[{run.target}] {method}: judged worst IAE {fmt(pick['score'])} "
        f"({'passed' if pick['passed'] else 'FAILED'}), {state.budget.total} runs, {wall:.0f} s"
    )
    return {
        "target": run.target,
        "method": method,
        "seed": run.seed,
        "gains": pick["gains"],
        "free": list(run.space.free),
        "judge": pick,
        "pool": judged,
        "budget": state.budget.to_dict(),
        "runs": state.budget.total,
        "wall_s": wall,
        "curve": state.curve,
        "polish_history": state.polish.history if state.polish else [],
        "refine_history": state.refine.history if state.refine else [],
        "continued_from": (state.source or {}).get("target"),
        "requirements": checked,
    }


def tune(config, target, *, seed, mesh=None, log=print, state=None, save=None, source=None):
    """The gradient pipeline on one target; its result (`finish`). ``state``: a checkpointed
    `TuneState` to continue; ``source``: for a target that `continues_from` another, that
    target's finished result of the same settings and seed (None: that pipeline runs first)."""
    run = Run(config, target, seed, mesh=mesh, log=log, save=save, source=source)
    stages = (continuation(config, target) or (PIPELINE,))[-1]
    state = run_stages(run, stages, state or TuneState())
    return finish(run, state)

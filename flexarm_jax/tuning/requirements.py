"""Deployability requirements (docs/benchmark.md#deployability-requirements) as constraints.

A requirement case is the benchmark again with one realism option set (a loop gain or loop
delay at u, a computation delay, a stiffer or softer link). It **holds** when no run diverges,
its worst IAE is at most `IAE_RATIO` x the nominal worst IAE and its worst RMS voltage at most
`RMS_RATIO` x the nominal one. Gain errors: every free gain x (1 +- size), all sign patterns,
no benchmark run diverging. `RequirementObjective` ranks by the nominal worst IAE of the gain
sets that hold every case (their ratios ``safety`` inside the limits), and puts every other
after them (`INFEASIBLE` + its violation); `deployability` checks the pick in the judge's model.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from .evaluate import (
    DIVERGED_PENALTY,
    Budget,
    Model,
    evaluate,
    evaluate_models,
    worst_parts,
)

IAE_RATIO = 3.0  # a case's worst IAE at most this x the nominal worst IAE
RMS_RATIO = 2.0  # its worst RMS voltage at most this x the nominal worst RMS voltage
INFEASIBLE = DIVERGED_PENALTY  # added to the violation of a gain set that breaks a case
DIVERGED_CASE = 10.0  # violation of a case with a diverged run
METRICS = ("iae", "diverged", "rms_voltage")
# realism option of each item; the cases are raced in this order (the ones that fail most
# first: the screen's first round races the first two)
OPTIONS = {
    "loop_delay": "loop_delay",
    "stiffness": "stiffness_scale",
    "loop_gain": "loop_gain",
    "delay_samples": "delay_samples",
}
LABELS = {
    "modal": "modal link, beam {:g} kg",
    "stiffness": "true link stiffness x{:g}",
    "loop_delay": "loop delay {:g} samples at u",
    "loop_gain": "loop gain x{:g} at u",
    "delay_samples": "computation delay {:g} sample(s)",
}
DELAYS = ("loop_delay", "delay_samples")  # in whole samples


class Requirement(NamedTuple):
    """One requirement case: an item of ``[requirements]`` at one value; ``limit`` scales
    its IAE and RMS ratios (below 1: a margin)."""

    item: str
    value: float
    limit: float = 1.0
    modes: int = 0  # the modal link's modes (item "modal")
    buffers: tuple = ()  # (max_delay, n), (max_loop_delay, n): one program for every case

    @property
    def label(self) -> str:
        label = LABELS[self.item].format(self.value)
        return label + f", {self.modes} modes" if self.item == "modal" else label

    def apply(self, case):
        """``case`` under this requirement."""
        if self.item == "modal":
            options = (("beam_mass", self.value), ("modes", self.modes))
            return case._replace(plant="modal", plant_options=options, realism_label=self.label)
        value = int(self.value) if self.item in DELAYS else self.value
        realism = tuple(sorted(((OPTIONS[self.item], value), *self.buffers)))
        return case._replace(realism=realism, realism_label=self.label)


def requirement_cases(cfg, safety: float = 0.0) -> tuple[Requirement, ...]:
    """The cases of a `config.RequirementsConfig` in race order, their ratios held with a
    margin: at most ``1 / (1 + safety)`` of the stated ones. The delay buffers of every case
    are sized for the largest delays of all of them: the cases share one compiled program (a
    run's values do not depend on the buffers' lengths)."""
    limit = 1.0 / (1.0 + safety)
    sizes = {"max_delay": cfg.delay_samples, "max_loop_delay": cfg.loop_delay}
    buffers = tuple((k, int(max(v, default=0))) for k, v in sizes.items())
    out = [
        Requirement(item, float(v), limit, buffers=buffers)
        for item in OPTIONS
        for v in getattr(cfg, item)
    ]
    if cfg.modal:  # last: the slowest plant
        out.append(Requirement("modal", float(cfg.modal[0]), limit, int(cfg.modal[1])))
    return tuple(out)


def worst_rms(metrics) -> np.ndarray:
    return np.max(np.where(np.isfinite(metrics.rms_voltage), metrics.rms_voltage, np.inf), axis=-1)


def violation(metrics, nominal_iae, nominal_rms, limit: float = 1.0) -> np.ndarray:
    """(P,) how far each gain set is from holding a case (0: it holds) from the case's
    metrics (P, R) and the nominal worst IAE and RMS voltage (P,)."""
    worst, diverged = worst_parts(metrics)
    tiny = np.finfo(float).tiny
    iae = worst / np.maximum(limit * IAE_RATIO * nominal_iae, tiny) - 1.0
    rms = worst_rms(metrics) / np.maximum(limit * RMS_RATIO * nominal_rms, tiny) - 1.0
    excess = np.maximum(iae, 0.0) + np.maximum(rms, 0.0)
    return np.where(diverged, DIVERGED_CASE, 0.0) + np.minimum(excess, 1e3)


class RequirementObjective:
    """Callable thetas (P, dim) -> constrained scores (P,), counting runs in ``budget``.

    A gain set's score is its nominal worst IAE if it holds every requirement case (``safety``
    beyond the stated ones), else `INFEASIBLE` + its violation. Two tiers, each raced case
    after case over the gain sets still holding every case so far: at S = ``[margin]
    substeps`` (float32), then, for those below the score to beat, the nominal runs and the
    cases at the judge's first substep count (float64 and float32): near their limits the
    cases depend on the substeps (a delayed loop rings more at S = 50 than at S = 10). The
    final pick is judged at every substep count of the judge."""

    def __init__(self, space, cases, config, *, vmax, duration, mesh):
        self.space, self.mesh, self.duration = space, mesh, duration
        self.requirements = requirement_cases(config.requirements, config.requirements.safety)
        self.fine = tuple(cases)
        self.cases = [tuple(r.apply(c) for c in cases) for r in self.requirements]
        # the polish's gradient runs: the benchmark, and every case's runs on the article's
        # plant weighted so that a case at its IAE limit counts as much as the worst nominal run
        self.coarse = self.fine + tuple(
            c
            for r, cs in zip(self.requirements, self.cases, strict=True)
            for c in cs
            if r.item != "modal"
        )
        self.weights = np.array(
            [1.0] * len(cases) + [1.0 / IAE_RATIO] * (len(self.coarse) - len(cases))
        )
        self.coarse_model = Model(substeps=config.margin.substeps, vmax=vmax)
        first = config.judge.substeps[0]
        self.fine_models = [Model(substeps=first, x64=True, vmax=vmax)]
        self.fine_case_model = Model(substeps=first, vmax=vmax)

    @property
    def runs_per_set(self) -> int:
        return self.stage_runs(1, 1)

    def stage_runs(self, n_sets: int, top: int = 0) -> int:
        """Runs of scoring ``n_sets`` gain sets through both tiers, ``top`` of them fine."""
        cases = sum(len(cs) for cs in self.cases)
        fine = len(self.fine) * len(self.fine_models) + cases
        return n_sets * (len(self.fine) + cases) + min(top, n_sets) * fine

    def race(self, thetas, iae, rms, alive, model, budget: Budget, stage: str, cases=None):
        """(P,) the violations of the gain sets ``alive`` (P,), raced over the cases (or
        ``cases``, a list of case tuples) under ``model``, against their nominal worst IAE and
        RMS voltage; 0 for every case they hold."""
        broken = np.zeros(len(thetas))
        alive = alive.copy()
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        pairs = zip(self.requirements, cases or self.cases, strict=False)
        for r, cs in pairs:
            todo = np.nonzero(alive)[0]
            if not todo.size:
                break
            m = evaluate(self.space, thetas[todo], cs, model, metrics=METRICS, **kw)
            v = violation(m, iae[todo], rms[todo], r.limit)
            broken[todo] += v
            alive[todo] = v == 0.0
        return broken

    def diverging(self, thetas, cases, model, budget: Budget, stage: str) -> np.ndarray:
        """(P,) whether the first two requirement cases make one of ``cases`` (the screen's
        first-round runs) diverge: a proof that the gain set breaks a case."""
        out = np.zeros(len(thetas), bool)
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        for r in self.requirements[:2]:
            todo = np.nonzero(~out)[0]
            if not todo.size:
                break
            cs = tuple(r.apply(c) for c in cases)
            m = evaluate(self.space, thetas[todo], cs, model, metrics=("iae", "diverged"), **kw)
            out[todo] = m.diverged.any(axis=1)
        return out

    def constrain(self, thetas, nominal, model, budget: Budget, stage: str, threshold=None):
        """Constrained scores (P,) from the nominal metrics (P, R) under ``model`` (the cases
        raced under it; a gain set not below ``threshold`` runs none: its nominal score is a
        lower bound). Returns (scores, whether each gain set raced every case and holds it)."""
        worst, diverged = worst_parts(nominal)
        score = worst + DIVERGED_PENALTY * diverged
        alive = ~diverged
        if threshold is not None:
            alive &= score < np.broadcast_to(threshold, score.shape)
        broken = self.race(thetas, worst, worst_rms(nominal), alive, model, budget, stage)
        return np.where(broken > 0.0, INFEASIBLE + broken, score), alive & (broken == 0.0)

    def __call__(self, thetas, budget: Budget, stage: str, threshold=None, top=None, groups=None):
        """Constrained scores (P,), raced against ``threshold`` (the second tier only for gain
        sets below it; with ``top``, only for the ``top`` best; with ``groups`` (P,), only for
        the best of each group, the others scored as not below their threshold)."""
        thetas = np.atleast_2d(thetas)
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        m = evaluate(self.space, thetas, self.fine, self.coarse_model, metrics=METRICS, **kw)
        score, holds = self.constrain(thetas, m, self.coarse_model, budget, stage, threshold)
        todo = np.nonzero(holds)[0]
        if groups is not None and threshold is not None and todo.size:
            groups = np.asarray(groups)
            order = todo[np.lexsort((score[todo], groups[todo]))]  # by group, then score
            best = order[np.r_[True, groups[order][1:] != groups[order][:-1]]]
            rest = np.setdiff1d(todo, best)
            score[rest] = np.maximum(score[rest], np.broadcast_to(threshold, score.shape)[rest])
            todo = np.setdiff1d(todo, rest)
        if top is not None:
            todo = todo[np.argsort(score[todo], kind="stable")[:top]]
        if not todo.size:
            return score
        ms = evaluate_models(
            self.space, thetas[todo], self.fine, self.fine_models, metrics=METRICS, **kw
        )
        worst = np.max([worst_parts(m)[0] for m in ms], axis=0)
        diverged = np.any([worst_parts(m)[1] for m in ms], axis=0)
        score[todo] = np.maximum(score[todo], worst + DIVERGED_PENALTY * diverged)
        alive = np.zeros(len(score), bool)
        alive[todo] = ~diverged
        if threshold is not None:
            alive &= score < np.broadcast_to(threshold, score.shape)
        iae, rms = np.zeros(len(score)), np.zeros(len(score))
        iae[todo], rms[todo] = worst, worst_rms(ms[0])
        broken = self.race(thetas, iae, rms, alive, self.fine_case_model, budget, stage)
        return np.where(broken > 0.0, INFEASIBLE + broken, score)


def gain_error_offsets(space, size: float) -> np.ndarray:
    """(patterns, dim) log-gain offsets: every free gain x (1 +- size), all 2^dim patterns."""
    signs = np.array(list(itertools.product((1.0, -1.0), repeat=space.dim)))
    return np.log1p(signs * size)


def deployability(space, theta, cases, config, judged, *, vmax, duration, mesh, budget: Budget):
    """Whether the gain set ``theta`` (judged: its `judge.judge` entry) is deployable in the
    judge's model: every stated requirement case holds (the worse of the judge's substep
    counts), and no benchmark run diverges with any pattern of gain errors, at the stated size
    and ``safety`` beyond it. Returns the record stored with the result."""
    req = config.requirements
    models = [Model(substeps=s, x64=True, vmax=vmax) for s in config.judge.substeps]
    kw = {"duration": duration, "mesh": mesh, "budget": budget, "stage": "requirements"}
    theta = np.asarray(theta, float)[None]
    nominal = evaluate_models(space, theta, cases, models, metrics=METRICS, **kw)
    n_iae = max(float(np.max(m.iae)) for m in nominal)
    n_rms = max(float(worst_rms(m)[0]) for m in nominal)
    out = {
        "nominal_iae": n_iae,
        "nominal_rms_voltage": n_rms,
        "cases": [],
        "deployable": judged["passed"],
    }
    for r in requirement_cases(req):
        cs = tuple(r.apply(c) for c in cases)
        ms = evaluate_models(space, theta, cs, models, metrics=METRICS, **kw)
        v = max(float(violation(m, np.array([n_iae]), np.array([n_rms]))[0]) for m in ms)
        worst = max(float(np.max(np.where(m.diverged, np.inf, m.iae))) for m in ms)
        rms = max(float(worst_rms(m)[0]) for m in ms)
        diverged = [
            f"{c.label} (S={mod.substeps})"
            for mod, m in zip(models, ms, strict=True)
            for j, c in enumerate(cs)
            if m.diverged[0, j]
        ]
        out["cases"].append(
            {
                "requirement": r.label,
                "item": r.item,
                "value": r.value,
                "holds": v == 0.0,
                "worst_iae": worst if np.isfinite(worst) else None,
                "iae_ratio": worst / n_iae if np.isfinite(worst) else None,
                "worst_rms_voltage": rms if np.isfinite(rms) else None,
                "rms_ratio": rms / n_rms if np.isfinite(rms) else None,
                "diverged": diverged,
            }
        )
        out["deployable"] &= v == 0.0
    if req.gain_error > 0:
        errors = {}
        for size in dict.fromkeys((req.gain_error, req.gain_error * (1.0 + req.safety))):
            offsets = gain_error_offsets(space, size)
            cs = tuple(c._replace(gain_offset=tuple(o)) for o in offsets for c in cases)
            ms = evaluate_models(space, theta, cs, models, metrics=("iae", "diverged"), **kw)
            failed = np.zeros(len(offsets), bool)
            for m in ms:
                failed |= m.diverged[0].reshape(len(offsets), len(cases)).any(axis=1)
            errors[size] = {"size": size, "patterns": len(offsets), "diverged": int(failed.sum())}
            out["deployable"] &= not failed.any()
        out["gain_errors"] = list(errors.values())
    return out

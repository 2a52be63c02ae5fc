"""Deployability requirements (docs/benchmark.md#deployability-requirements) as constraints.

A requirement case is the benchmark run again with one realism option set: a loop gain K or
a loop delay of D periods at the controller's output u, a computation delay on the voltage, or
a stiffer or softer true link. A case **holds** for a gain set when none of its runs diverges,
its worst IAE is at most `IAE_RATIO` x the nominal worst IAE and its worst RMS voltage at most
`RMS_RATIO` x the nominal one. With gain errors, every free gain scaled by 1 +- gain_error (all
sign patterns) must not make a benchmark run diverge.

`RequirementObjective` is the score the search stages rank by when requirements are on: the
nominal worst IAE if every case holds, else `INFEASIBLE` plus the violation (so every gain set
that holds ranks before every one that does not: the requirements constrain, they are not
added to what is minimised). The search holds the cases stretched by ``safety`` (10 % beyond
the stated ones: loop gains in dB, stiffness errors); `deployability` checks the final pick in
the judge's model on the stated cases and on the gain errors.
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
    worst_score,
)

IAE_RATIO = 3.0  # a case's worst IAE at most this x the nominal worst IAE
RMS_RATIO = 2.0  # its worst RMS voltage at most this x the nominal worst RMS voltage
INFEASIBLE = DIVERGED_PENALTY  # added to the violation of a gain set that breaks a case
DIVERGED_CASE = 10.0  # violation of a case with a diverged run
METRICS = ("iae", "diverged", "rms_voltage")
# realism option of each item, in the order they are raced (the ones that fail most first)
OPTIONS = {
    "stiffness": "stiffness_scale",
    "loop_delay": "loop_delay",
    "loop_gain": "loop_gain",
    "delay_samples": "delay_samples",
}
LABELS = {
    "stiffness": "true link stiffness x{:g}",
    "loop_delay": "loop delay {:g} samples at u",
    "loop_gain": "loop gain x{:g} at u",
    "delay_samples": "computation delay {:g} sample(s)",
}


class Requirement(NamedTuple):
    """One requirement case: an item of ``[requirements]`` at one value."""

    item: str
    value: float

    @property
    def label(self) -> str:
        return LABELS[self.item].format(self.value)

    @property
    def realism(self) -> tuple:
        value = int(self.value) if self.item in ("loop_delay", "delay_samples") else self.value
        return ((OPTIONS[self.item], value),)


def stretch(item: str, value: float, safety: float) -> float:
    """A case ``safety`` beyond ``value``: loop gains in dB, stiffness errors in proportion;
    delays (whole samples) as they are."""
    if item == "loop_gain":
        return float(value ** (1.0 + safety))
    if item == "stiffness":
        return float(1.0 + (value - 1.0) * (1.0 + safety))
    return float(value)


def requirement_cases(cfg, safety: float = 0.0) -> tuple[Requirement, ...]:
    """The cases of a `config.RequirementsConfig`, stretched by ``safety``, in race order."""
    return tuple(
        Requirement(item, stretch(item, v, safety)) for item in OPTIONS for v in getattr(cfg, item)
    )


def violation(metrics, nominal_iae, nominal_rms) -> np.ndarray:
    """(P,) how far each gain set is from holding a case (0: it holds) from the case's
    metrics (P, R) and the nominal worst IAE and RMS voltage (P,)."""
    worst, diverged = worst_parts(metrics)
    rms = np.max(np.where(np.isfinite(metrics.rms_voltage), metrics.rms_voltage, np.inf), axis=-1)
    tiny = np.finfo(float).tiny
    iae_excess = np.maximum(worst / np.maximum(IAE_RATIO * nominal_iae, tiny) - 1.0, 0.0)
    rms_excess = np.maximum(rms / np.maximum(RMS_RATIO * nominal_rms, tiny) - 1.0, 0.0)
    return np.where(diverged, DIVERGED_CASE, 0.0) + np.minimum(iae_excess + rms_excess, 1e3)


def worst_rms(metrics) -> np.ndarray:
    return np.max(np.where(np.isfinite(metrics.rms_voltage), metrics.rms_voltage, np.inf), axis=-1)


class RequirementObjective:
    """Callable thetas (P, dim) -> constrained scores (P,), counting runs in ``budget``: the
    nominal worst IAE of a gain set that holds every (stretched) requirement case at S =
    ``[margin] substeps`` (float32), never below its judged nominal score (float64 at the
    judge's substep counts); `INFEASIBLE` + its violation otherwise."""

    def __init__(self, space, cases, config, *, vmax, duration, mesh):
        self.space, self.mesh, self.duration = space, mesh, duration
        self.requirements = requirement_cases(config.requirements, config.requirements.safety)
        self.fine = tuple(cases)
        self.cases = [
            tuple(c._replace(realism=r.realism, realism_label=r.label) for c in cases)
            for r in self.requirements
        ]
        # the polish's gradient runs: the benchmark, and every case's runs weighted so that
        # a case at its IAE limit counts as much as the nominal worst run
        self.coarse = self.fine + tuple(c for cs in self.cases for c in cs)
        self.weights = np.array(
            [1.0] * len(cases) + [1.0 / IAE_RATIO] * (len(self.coarse) - len(cases))
        )
        self.coarse_model = Model(substeps=config.margin.substeps, vmax=vmax)
        self.fine_models = [Model(substeps=s, x64=True, vmax=vmax) for s in config.judge.substeps]

    @property
    def runs_per_set(self) -> int:
        return len(self.coarse) + len(self.fine) * len(self.fine_models)

    def stage_runs(self, n_sets: int, top: int = 0) -> int:
        """Runs of fully scoring ``n_sets`` gain sets, the judge's runs for ``top`` of them."""
        return n_sets * len(self.coarse) + min(top, n_sets) * len(self.fine) * len(self.fine_models)

    def diverging(self, thetas, cases, model, budget: Budget, stage: str) -> np.ndarray:
        """(P,) whether some requirement case makes one of ``cases`` diverge (a proof that the
        gain set breaks it, whatever its other runs), raced case after case."""
        out = np.zeros(len(thetas), bool)
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        for r in self.requirements:
            todo = np.nonzero(~out)[0]
            if not todo.size:
                break
            cs = tuple(c._replace(realism=r.realism, realism_label=r.label) for c in cases)
            m = evaluate(self.space, thetas[todo], cs, model, metrics=("iae", "diverged"), **kw)
            out[todo] = m.diverged.any(axis=1)
        return out

    def constrain(self, thetas, nominal, model, budget: Budget, stage: str, threshold=None):
        """Constrained scores (P,) from the nominal metrics (P, R) under ``model``: the cases
        raced one after the other over the gain sets still holding every case so far (a gain
        set whose nominal score is not below ``threshold`` runs none: its nominal score is a
        lower bound). Returns (scores, holds every case)."""
        worst, diverged = worst_parts(nominal)
        rms = worst_rms(nominal)
        score = worst + DIVERGED_PENALTY * diverged
        alive = ~diverged
        if threshold is not None:
            alive &= score < np.broadcast_to(threshold, score.shape)
        broken = np.zeros(len(score))
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        for cases in self.cases:
            todo = np.nonzero(alive)[0]
            if not todo.size:
                break
            m = evaluate(self.space, thetas[todo], cases, model, metrics=METRICS, **kw)
            v = violation(m, worst[todo], rms[todo])
            broken[todo] += v
            alive[todo] = v == 0.0
        holds = (broken == 0.0) & ~diverged
        return np.where(broken > 0.0, INFEASIBLE + broken, score), holds

    def __call__(self, thetas, budget: Budget, stage: str, threshold=None, top=None):
        """Constrained scores (P,), raced against ``threshold`` (the judge's runs only for gain
        sets below it; with ``top``, only for the ``top`` best)."""
        thetas = np.atleast_2d(thetas)
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        m = evaluate(self.space, thetas, self.fine, self.coarse_model, metrics=METRICS, **kw)
        score, holds = self.constrain(thetas, m, self.coarse_model, budget, stage, threshold)
        todo = np.nonzero(holds)[0]
        if threshold is not None:
            todo = todo[score[todo] < np.broadcast_to(threshold, score.shape)[todo]]
        if top is not None:
            todo = todo[np.argsort(score[todo], kind="stable")[:top]]
        if todo.size and self.fine_models:
            kw["metrics"] = ("iae", "diverged")
            for m in evaluate_models(self.space, thetas[todo], self.fine, self.fine_models, **kw):
                score[todo] = np.maximum(score[todo], worst_score(m))
        return score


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
        cs = tuple(c._replace(realism=r.realism, realism_label=r.label) for c in cases)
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

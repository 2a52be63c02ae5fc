"""`make tune`: the gradient pipeline on every target, one seed, with checkpoints and atomic
outputs.

Outputs in ``out_dir``: ``tuned_<target>.json`` (``"gains"`` is the judged pick; for a
boundary-layer target ``"gains"`` includes ``"eps"``), ``report.md`` and figures. While a
target runs, ``checkpoint_<target>.json`` (plain JSON: a results folder cannot run code) holds
its stage state; ``resume=True`` continues from it to the same result and keeps the finished
targets (a ``tuned_<target>.json`` made with the same settings).

With ``jobs`` > 1 the targets run side by side, each in its own process (spawned; at most
``jobs`` at a time) on all the devices the parent has, so every target computes exactly what a
run of one target after the other computes: the XLA programs, their shapes and the random
numbers are the same. The cores are busier: one target alone leaves them idle while it
compiles, runs Python and runs the small float64 judge batches (latency, not arithmetic).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable

from .io import write_json_atomic
from .provenance import provenance, provenance_change
from .sharding import mesh_size
from .tuning.config import ConfigError, TuneConfig
from .tuning.pipeline import TuneState, continues_from, tune
from .tuning.targets import split_target

EXIT_INTERRUPTED = 130  # a worker stopped on request, its checkpoint written


class TuningInterrupted(Exception):
    """The run stopped on request; the checkpoints hold everything to resume."""


class TuningFailed(RuntimeError):
    """A target's worker process failed (its error is printed above); the others stopped."""


class StopFlag:
    """First Ctrl-C/SIGTERM: stop after the current step (``announce``: say so on stderr);
    second Ctrl-C: stop now. Call it to ask whether a stop was requested."""

    def __init__(self, announce: bool = True):
        self.requested, self.announce = False, announce

    def __call__(self) -> bool:
        return self.requested

    def handler(self, signum, frame):
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        if self.announce:
            print(
                f"\n{signal.Signals(signum).name}: stopping after the current step "
                "(Ctrl-C again to abort at once)",
                file=sys.stderr,
                flush=True,
            )

    def install(self) -> StopFlag:
        signal.signal(signal.SIGINT, self.handler)
        signal.signal(signal.SIGTERM, self.handler)
        return self


def result_name(target: str) -> str:
    return f"tuned_{target}.json"


def in_dependency_order(targets) -> list[str]:
    """``targets`` with those another of them `continues_from` first and each one that
    continues another of them last (it reuses their finished results, and the others run
    beside the longest chains); otherwise in the given order."""
    names = frozenset(targets)
    sources = {continues_from(t) for t in targets}

    def rank(t):
        return 0 if t in sources else 2 if continues_from(t) in names else 1

    return sorted(targets, key=rank)


def checkpoint_name(target: str) -> str:
    return f"checkpoint_{target}.json"


def same_settings(
    saved: dict | None, config: TuneConfig, ignore=("targets",), target: str | None = None
) -> bool:
    """Whether settings saved with a result or checkpoint are ``config``'s, apart from the
    keys in ``ignore``: the list of targets (one target's run does not depend on which others
    run) and, for a compare result, the seed (each result file is of one seed). With
    ``target``, only the settings that target's run reads count (`settings_of`)."""
    if not isinstance(saved, dict):
        return False

    def others(d):
        d = d if target is None else settings_of(d, target)
        return {k: v for k, v in d.items() if k not in ignore}

    return others(saved) == others(config.to_dict())


def settings_of(settings: dict, target: str) -> dict:
    """The part of ``settings`` (a `TuneConfig.to_dict`) that a run of ``target`` reads: all
    but ``[continuation]`` for a target without a boundary layer, and of ``gains`` only the
    target's own and those of the target it continues (`continues_from`). So a change of
    ``[continuation]`` leaves the other targets' results reusable."""
    boundary_layer = split_target(target)[1]
    out = {k: v for k, v in settings.items() if boundary_layer or k != "continuation"}
    if isinstance(settings.get("gains"), dict):
        own = (target, continues_from(target))
        out["gains"] = {t: g for t, g in settings["gains"].items() if t in own}
    return out


def reusable(saved: dict, config: TuneConfig, settings_key="settings", ignore=("targets",)):
    """None if a stored result (or checkpoint) was made with ``config``'s settings by this
    code, else why not (a short phrase for the log or an error)."""
    if not same_settings(saved.get(settings_key), config, ignore, saved.get("target")):
        return "made with different settings"
    change = provenance_change(saved.get("provenance"))
    return None if change is None else f"made by other code or libraries ({change})"


def _finished(config: TuneConfig, out_dir: str, target: str):
    """(the result in ``out_dir`` of ``target`` made with these settings by this code, or
    None; why a result file there is not that, or None)."""
    path = os.path.join(out_dir, result_name(target))
    if not os.path.exists(path) or os.path.exists(os.path.join(out_dir, checkpoint_name(target))):
        return None, None
    with open(path) as f:
        result = json.load(f)
    why = reusable(result, config)
    return (result, None) if why is None else (None, why)


def finished_result(config: TuneConfig, out_dir: str, target: str) -> dict | None:
    """The result in ``out_dir`` of ``target`` made with these settings by this code, or
    None."""
    return _finished(config, out_dir, target)[0]


def _load_checkpoint(config: TuneConfig, out_dir: str, target: str) -> dict | None:
    """The checkpoint of ``target`` in ``out_dir`` (None if there is none); ConfigError if
    it was made with other settings or by other code."""
    path = os.path.join(out_dir, checkpoint_name(target))
    if not os.path.exists(path):
        return None
    with open(path) as f:
        saved = json.load(f)
    why = reusable(saved, config, settings_key="config")
    if why is None and saved.get("target") != target:
        why = "made for another target"
    if why is not None:
        raise ConfigError(
            f"--resume: the checkpoint in {path} was {why}; "
            "rerun without --resume, or with the same settings and code"
        )
    return saved


def tune_target(
    config: TuneConfig,
    target: str,
    out_dir: str,
    *,
    resume=False,
    log: Callable = print,
    mesh=None,
    should_stop: Callable | None = None,
) -> dict:
    """The gradient pipeline on one target, checkpointed after every stage and step; writes
    and returns its result."""
    path = os.path.join(out_dir, checkpoint_name(target))
    ckpt = {"config": config.to_dict(), "provenance": provenance(), "target": target}
    saved = _load_checkpoint(config, out_dir, target) if resume else None
    state = None
    if saved is not None:
        state = TuneState.from_json(saved["state"])
        log(f"[{target}] resuming from {path}")
    stop = should_stop or (lambda: False)

    def save(state: TuneState):
        write_json_atomic(path, {**ckpt, "state": state.to_json()})
        if stop():
            raise TuningInterrupted(f"stopped; checkpoint {path}")

    log(f"[{target}] gradient pipeline: {', '.join(config.gains[target].free)} free")
    source = continues_from(target)
    given = finished_result(config, out_dir, source) if source else None
    if given is not None:
        log(f"[{target}] continues {source}'s finished pipeline ({result_name(source)})")
    result = tune(
        config, target, seed=config.seed, mesh=mesh, log=log, state=state, save=save, source=given
    )
    result["settings"], result["provenance"] = config.to_dict(), provenance()
    write_json_atomic(os.path.join(out_dir, result_name(target)), result)
    if os.path.exists(path):
        os.remove(path)
    return result


def run_tuning(
    config: TuneConfig,
    out_dir: str,
    *,
    resume=False,
    log: Callable = print,
    mesh=None,
    should_stop: Callable | None = None,
    jobs: int = 1,
) -> dict:
    """Tune every target of ``config`` with the gradient pipeline (``jobs`` at a time, each in
    its own process, when ``jobs`` > 1); {target: result}."""
    if not (isinstance(jobs, int) and jobs >= 1):
        raise ConfigError(f"jobs must be an integer >= 1; got {jobs!r}")
    os.makedirs(out_dir, exist_ok=True)
    provenance()  # of the code as it is now, before any work (a later edit is not this run's)
    results, todo = {}, []
    for target in dict.fromkeys(config.targets):
        done, why = _finished(config, out_dir, target) if resume else (None, None)
        path = os.path.join(out_dir, result_name(target))
        if done is not None:
            log(f"[{target}] done (from {path})")
            results[target] = done
        else:
            if why is not None:
                log(f"[{target}] {path} was {why}: tuning it again")
            if resume:
                _load_checkpoint(config, out_dir, target)  # a bad one fails here, before work
            todo.append(target)
    todo = in_dependency_order(todo)
    if jobs > 1 and len(todo) > 1:
        _run_processes(config, out_dir, todo, resume, should_stop, jobs, mesh_size(mesh), log)
        for target in todo:
            with open(os.path.join(out_dir, result_name(target))) as f:
                results[target] = json.load(f)
    else:
        for target in todo:
            results[target] = tune_target(
                config, target, out_dir, resume=resume, log=log, mesh=mesh, should_stop=should_stop
            )
    return {t: results[t] for t in dict.fromkeys(config.targets)}


# ------------------------------------------------------------------ targets side by side
_MIRRORED_JAX_OPTIONS = (
    "jax_enable_x64",
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
    "jax_compilation_cache_max_size",
)


def _jax_options() -> dict:
    import jax

    return {k: getattr(jax.config, k) for k in _MIRRORED_JAX_OPTIONS}


def run_worker(config, target, out_dir, resume, jax_options, devices, mesh_devices, ready):
    """One target in a spawned process: JAX set up as in the parent (its XLA_FLAGS come with
    the environment), the same device count and mesh size, its own Ctrl-C / SIGTERM handling
    (``ready`` is set once it is installed); it stops too if the parent is gone."""
    import jax

    from .sharding import resolve_mesh

    stop = StopFlag(announce=False).install()  # the parent announces the stop
    ready.set()
    for key, value in jax_options.items():
        jax.config.update(key, value)
    if jax.device_count() != devices:
        print(
            f"[{target}] error: {jax.device_count()} XLA devices in the worker, {devices} in the "
            "parent (XLA_FLAGS changed after JAX started?)",
            file=sys.stderr,
            flush=True,
        )
        sys.exit(2)
    parent = multiprocessing.parent_process()

    def should_stop():
        return stop() or (parent is not None and not parent.is_alive())

    def log(s):
        print(s if s.startswith("[") else f"[{target}] {s.strip()}", flush=True)

    try:
        tune_target(
            config,
            target,
            out_dir,
            resume=resume,
            log=log,
            mesh=resolve_mesh(mesh_devices) if mesh_devices > 1 else None,
            should_stop=should_stop,
        )
    except TuningInterrupted:
        sys.exit(EXIT_INTERRUPTED)
    except ConfigError as exc:
        print(f"[{target}] error: {exc}", file=sys.stderr, flush=True)
        sys.exit(2)
    finally:
        # the work is over (done, stopped or failed): a stop signal from the parent must not
        # kill the interpreter's shutdown (it restores the default handlers), or a finished or
        # failed worker would be reported as killed
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _exit_text(code: int) -> str:
    if code < 0:
        return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


def _run_processes(config, out_dir, targets, resume, should_stop, jobs, mesh_devices, log):
    """Run ``tune_target`` for each target in spawned processes, ``jobs`` at a time, each
    sharded over ``mesh_devices`` devices (1: none) as the caller's mesh; their progress lines
    go to stdout. A stop request lets the running ones finish their step and checkpoint
    (Ctrl-C reaches them with the terminal's process group; a SIGTERM to this process alone is
    passed on) and starts no more; a failed target stops the others the same way and raises.
    Controllers and plants must be registered on import (a worker imports the package anew)."""
    import jax

    ctx = multiprocessing.get_context("spawn")
    stop = should_stop or (lambda: False)
    opts, devices = _jax_options(), jax.device_count()
    pending, running, failed, stopped = list(targets), {}, [], []
    told = set()  # workers sent SIGTERM
    log(f"{len(targets)} targets, {min(jobs, len(targets))} at a time, {devices} device(s) each")
    try:

        def startable():  # the first pending target not waiting for another's pipeline
            waits = set(pending) | set(running)
            return next((t for t in pending if continues_from(t) not in waits), None)

        while running or (pending and not (stop() or failed)):
            while pending and len(running) < jobs and not (stop() or failed) and startable():
                target = startable()
                pending.remove(target)
                ready = ctx.Event()
                p = ctx.Process(
                    target=run_worker,
                    args=(config, target, out_dir, resume, opts, devices, mesh_devices, ready),
                    name=f"tune-{target}",
                )
                # a Ctrl-C while the worker starts (before its handler) is ignored there; the
                # SIGTERM below reaches it once its handler is in place
                previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
                try:
                    p.start()
                finally:
                    signal.signal(signal.SIGINT, previous)
                running[target] = (p, ready)
            if stop() or failed:
                for target, (p, ready) in running.items():
                    if target not in told and ready.is_set():
                        told.add(target)
                        os.kill(p.pid, signal.SIGTERM)
            for target, (p, _) in list(running.items()):
                if p.exitcode is None:
                    continue
                del running[target]
                if p.exitcode == EXIT_INTERRUPTED:
                    stopped.append(target)
                elif p.exitcode != 0:
                    failed.append(f"{target} ({_exit_text(p.exitcode)})")
            time.sleep(0.1)
    finally:
        for p, _ in running.values():  # only after an exception here (e.g. a second Ctrl-C)
            p.kill()
            p.join()
    resumable = ", ".join(checkpoint_name(t) for t in stopped)
    if failed:
        more = f"; stopped with checkpoints in {out_dir}: {resumable}" if stopped else ""
        raise TuningFailed(f"tuning failed: {', '.join(failed)} (see the messages above){more}")
    if stopped or pending:
        raise TuningInterrupted(f"stopped; checkpoints in {out_dir}: {resumable or 'none yet'}")

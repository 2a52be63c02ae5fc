"""`make tune`: the gradient pipeline on every target, one seed, with checkpoints and atomic
outputs; `make tune-compare` uses the same runner for each (method, seed).

Outputs in ``out_dir``: ``tuned_<target>.json`` (``"gains"`` is the judged pick; for a
boundary-layer target ``"gains"`` includes ``"eps"``), ``report.md`` and figures. The
checkpoint ``checkpoint.json`` (plain JSON: a results folder cannot run code) holds the
finished targets and the stage state of the current one; ``resume=True`` continues from it
to the same result.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable

from ..io import write_json_atomic
from .config import ConfigError, TuneConfig
from .pipeline import run_method

CHECKPOINT = "checkpoint.json"


class TuningInterrupted(Exception):
    """The run stopped on request; the checkpoint holds everything to resume."""


def result_name(target: str, method: str = "gradient", seed: int | None = None) -> str:
    if method == "gradient" and seed is None:
        return f"tuned_{target}.json"
    return f"{method}_{target}_seed{seed}.json"


def run_tuning(
    config: TuneConfig,
    out_dir: str,
    *,
    resume=False,
    log: Callable = print,
    mesh=None,
    should_stop: Callable | None = None,
    write_report=True,
) -> dict:
    """Tune every target of ``config`` with the gradient pipeline; {target: result}."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, CHECKPOINT)
    ckpt = {"config": config.to_dict(), "done": {}, "current": None}
    if resume and os.path.exists(path):
        with open(path) as f:
            saved = json.load(f)
        if saved.get("config") != ckpt["config"]:
            raise ConfigError(
                f"--resume: the checkpoint in {path} was made with different settings; "
                "rerun without --resume, or with the same settings"
            )
        ckpt = saved
        log(f"resuming from {path}")
    stop = should_stop or (lambda: False)

    def save():
        write_json_atomic(path, ckpt)
        if stop():
            raise TuningInterrupted(f"stopped; checkpoint {path}")

    results = {}
    for target in config.targets:
        if target in ckpt["done"]:
            log(f"[{target}] done (from checkpoint)")
            results[target] = ckpt["done"][target]
            continue
        cur = ckpt["current"]
        if cur is None or cur["target"] != target:
            cur = ckpt["current"] = {"target": target, "state": {}}
        log(f"[{target}] gradient pipeline: {', '.join(config.gains[target].free)} free")
        result = run_method(
            config,
            target,
            "gradient",
            seed=config.seed,
            mesh=mesh,
            log=log,
            state=cur["state"],
            save=save,
        )
        result["settings"] = config.to_dict()
        write_json_atomic(os.path.join(out_dir, result_name(target)), result)
        results[target] = ckpt["done"][target] = result
        ckpt["current"] = None
        write_json_atomic(path, ckpt)
    if write_report:
        from .report import write_tune_report

        files = write_tune_report(out_dir, results)
        log("wrote " + ", ".join(os.path.join(out_dir, f) for f in files))
    if os.path.exists(path):
        os.remove(path)
    return results

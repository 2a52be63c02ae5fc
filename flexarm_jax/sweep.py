"""Batched evaluation over tip-mass ratios, in fixed-size chunks (bounded memory)."""

from __future__ import annotations

import numpy as np

from .params import PAPER_CONFIG, PAPER_PLANT
from .simulate import metrics_to_dict, simulate_batch


def sweep_metrics(controller, gains, scenario, mass_ratios, *, plant=PAPER_PLANT, config=PAPER_CONFIG,
                  chunk_size=4096):
    """Metrics (NumPy arrays of shape (B,)) of a batch over mass ratios.

    The batch is split into chunks of ``chunk_size`` runs; the last chunk is padded to the same
    size so that every chunk reuses one compiled function.
    """
    ratios = np.asarray(mass_ratios, dtype=float).ravel()
    if ratios.size == 0:
        raise ValueError("mass_ratios must not be empty")
    size = min(chunk_size, ratios.size)
    parts = []
    for start in range(0, ratios.size, size):
        chunk = ratios[start : start + size]
        padded = np.concatenate([chunk, np.full(size - chunk.size, chunk[-1])])
        m = simulate_batch(controller, gains, scenario, padded, plant=plant, config=config).metrics
        parts.append({k: np.asarray(v)[: chunk.size] for k, v in m._asdict().items()})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def sweep_rows(controller, gains, scenario, mass_ratios, **kwargs) -> list[dict]:
    """One dict per run: ``mass_ratio`` plus every metric (t_diverged None for stable runs)."""
    metrics = sweep_metrics(controller, gains, scenario, mass_ratios, **kwargs)
    ratios = np.asarray(mass_ratios, dtype=float).ravel()
    rows = []
    for i, r in enumerate(ratios):
        row = {"mass_ratio": float(r)}
        row.update(metrics_to_dict(_Row(metrics, i)))
        rows.append(row)
    return rows


class _Row:
    def __init__(self, metrics, i):
        self._d = {k: v[i] for k, v in metrics.items()}

    def _asdict(self):
        return self._d

"""`SweepResult`: the metric arrays of a sweep and their file output (.npz, .csv, .json),
written atomically."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np

from .errors import ValidationError
from .io import write_atomic

MASS_AXIS = "mass_ratio"
CASE_FIELDS = ("controller", "sign", "scenario", "preset")


@dataclasses.dataclass
class SweepResult:
    """Metrics of a sweep: ``metrics[name]`` has shape ``(n_cases, *shape)``.

    ``axes`` maps ``"mass_ratio"`` and then each swept gain to its values, in axis order;
    ``cases[i]`` describes case i (controller, sign, scenario, preset, base gains, vmax, ...);
    ``info`` holds timing and device information. ``t_diverged`` is -1 for stable runs.
    """

    cases: list[dict]
    axes: dict[str, np.ndarray]
    metrics: dict[str, np.ndarray]
    info: dict = dataclasses.field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(v) for v in self.axes.values())

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(self.axes)

    def case_index(self, **match) -> int:
        """Index of the single case whose fields equal ``match`` (e.g. controller="adrc")."""
        hits = [i for i, c in enumerate(self.cases) if all(c.get(k) == v for k, v in match.items())]
        if len(hits) != 1:
            labels = ", ".join(c["label"] for c in self.cases)
            raise ValidationError(f"{len(hits)} cases match {match}; cases: {labels}")
        return hits[0]

    def case_metrics(self, index: int = 0) -> dict[str, np.ndarray]:
        """Metric arrays of one case, shape `shape`."""
        return {k: v[index] for k, v in self.metrics.items()}

    def gains_at(self, case: int, flat_index: int) -> dict:
        """The full gains of one grid point of one case."""
        sub = np.unravel_index(flat_index, self.shape)
        gains = dict(self.cases[case]["gains"])
        for axis, (name, values) in zip(sub, self.axes.items(), strict=True):
            if name != MASS_AXIS:
                gains[name] = float(values[axis])
        return gains

    def rows(self) -> list[dict]:
        """One dict per (case, point): case fields (if several cases), coordinates, metrics.

        ``t_diverged`` is None for stable runs (as in `metrics_to_dict`).
        """
        rows = []
        names = list(self.metrics)
        grids = np.meshgrid(*self.axes.values(), indexing="ij")
        coords = {k: g.ravel() for k, g in zip(self.axes, grids, strict=True)}
        for c, case in enumerate(self.cases):
            flat = {k: self.metrics[k][c].ravel() for k in names}
            head = {f: case[f] for f in CASE_FIELDS} if len(self.cases) > 1 else {}
            for i in range(int(np.prod(self.shape))):
                row = dict(head)
                row.update({k: float(v[i]) for k, v in coords.items()})
                for k in names:
                    x = flat[k][i]
                    row[k] = bool(x) if flat[k].dtype == bool else float(x)
                if not row["diverged"]:
                    row["t_diverged"] = None
                rows.append(row)
        return rows

    # ---- files
    def save(self, path: str):
        """Write .npz (all arrays), .csv (one row per case and point) or .json (rows)."""
        if path.endswith(".npz"):
            self.to_npz(path)
        elif path.endswith(".csv"):
            self.to_csv(path)
        elif path.endswith(".json"):
            write_atomic(path, lambda f: json.dump(self.rows(), f), mode="w")
        else:
            raise ValidationError(f"--out must end in .npz, .csv or .json; got {path!r}")

    def to_npz(self, path: str):
        arrays = {f"metric_{k}": v for k, v in self.metrics.items()}
        arrays.update({f"axis_{k}": v for k, v in self.axes.items()})
        arrays["axis_names"] = np.array(list(self.axes))
        for f in (*CASE_FIELDS, "label"):
            arrays[f"case_{f}"] = np.array([c[f] for c in self.cases])
        arrays["cases_json"] = np.array(json.dumps(self.cases))
        arrays["info_json"] = np.array(json.dumps(self.info, default=str))
        write_atomic(path, lambda f: np.savez_compressed(f, **arrays))

    @classmethod
    def from_npz(cls, path: str) -> SweepResult:
        with np.load(path, allow_pickle=False) as z:
            names = [str(n) for n in z["axis_names"]]
            axes = {n: z[f"axis_{n}"] for n in names}
            metrics = {k[len("metric_") :]: z[k] for k in z.files if k.startswith("metric_")}
            cases = json.loads(str(z["cases_json"]))
            info = json.loads(str(z["info_json"]))
        return cls(cases, axes, metrics, info)

    def to_csv(self, path: str):
        names = list(self.metrics)
        grids = np.meshgrid(*self.axes.values(), indexing="ij")
        coords = [g.ravel() for g in grids]
        several = len(self.cases) > 1
        header = [*(CASE_FIELDS if several else ()), *self.axes, *names]

        def write(f):
            w = csv.writer(f)
            w.writerow(header)
            for c, case in enumerate(self.cases):
                head = [case[k] for k in CASE_FIELDS] if several else []
                cols = [self.metrics[k][c].ravel() for k in names]
                div = self.metrics["diverged"][c].ravel()
                i_td = names.index("t_diverged")
                for i in range(div.size):
                    vals = [repr(float(x[i])) for x in coords]
                    for j, col in enumerate(cols):
                        if col.dtype == bool:
                            vals.append(str(bool(col[i])))
                        elif j == i_td and not div[i]:
                            vals.append("")
                        else:
                            vals.append(repr(float(col[i])))
                    w.writerow(head + vals)

        write_atomic(path, write, mode="w", newline="")

"""What made a tuning result besides its settings: the package sources the tuner runs and the
versions of the libraries that compute it (`provenance`). A stored result or checkpoint of
another provenance is not reused (`tune_runner.reusable`).

Only the sources a result can depend on count (`tuner_sources`): the ``tuning`` subpackage,
every package module it imports (transitively), the package's ``__init__`` and the
``flexarm tune`` entry point. An edit of ``sweep.py``, ``cli.py`` or the plots leaves the
stored results (the compare's hours of runs) reusable; an edit of ``simulate.py`` does not.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.metadata
import os
import pathlib

PACKAGE = "flexarm_jax"
# counted themselves, not what they import (the tuner's command line and runner)
ENTRY_POINTS = ("__init__.py", "tune_cli.py", "tune_runner.py")
_VERSIONED = ("jax", "jaxlib", "numpy", "cma")  # libraries whose version can change a result


def _module_file(root: str, parts) -> str | None:
    """The file (relative, with ``/``) of the package module ``parts`` (a module or a
    subpackage's ``__init__``) under ``root``, or None."""
    for rel in ("/".join(parts) + ".py", "/".join([*parts, "__init__.py"])):
        if parts and os.path.isfile(os.path.join(root, rel)):
            return rel
    return None


def imported_files(root: str, rel: str) -> set[str]:
    """The package files (relative to ``root``, the package directory) that the module file
    ``rel`` imports: relative and absolute (``flexarm_jax.x``) imports anywhere in it, inside
    functions too, with the ``__init__`` of every package on the way."""
    here = pathlib.PurePosixPath(rel)
    package = here.parent.parts  # the package this module belongs to (for __init__: itself)
    tree = ast.parse(pathlib.Path(root, rel).read_text(), filename=rel)
    wanted = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(package[: len(package) - (node.level - 1)])
            elif (node.module or "").split(".")[0] == PACKAGE:
                base = []
            else:
                continue
            mod = [p for p in (node.module or "").split(".") if p]
            mod = mod[1:] if not node.level else mod  # drop "flexarm_jax"
            wanted.append(base + mod)
            wanted += [base + mod + [a.name] for a in node.names]  # `from . import module`
        elif isinstance(node, ast.Import):
            wanted += [
                a.name.split(".")[1:] for a in node.names if a.name.startswith(PACKAGE + ".")
            ]
    out = set()
    for parts in wanted:
        for k in range(1, len(parts) + 1):  # the packages on the way run their __init__
            found = _module_file(root, parts[:k])
            if found:
                out.add(found)
    return out


def tuner_sources(root: str) -> list[str]:
    """The files under ``root`` (the package directory) a tuning result can depend on: the
    ``tuning`` subpackage, the `ENTRY_POINTS` and every package module they import,
    transitively (the entry points' own imports excepted: ``tune_cli`` imports the CLI)."""
    tuning = [f"tuning/{f}" for f in os.listdir(os.path.join(root, "tuning")) if f.endswith(".py")]
    todo, seen = [*tuning, *ENTRY_POINTS], set()
    while todo:
        rel = todo.pop()
        if rel in seen or not os.path.isfile(os.path.join(root, rel)):
            continue
        seen.add(rel)
        if rel not in ENTRY_POINTS:
            todo += sorted(imported_files(root, rel))
    return sorted(seen)


def sources_hash(root: str, files=None) -> str:
    """sha256 (16 hex digits) of the ``.py`` files under ``root`` (or of ``files``, paths
    relative to it): their paths (relative, with ``/``) and contents, in sorted order; nothing
    else (``__pycache__``, data) counts."""
    if files is None:
        files = []
        for dirpath, dirnames, names in os.walk(root):
            dirnames[:] = [d for d in dirnames if d != "__pycache__"]
            rel = os.path.relpath(dirpath, root)
            files += [os.path.normpath(os.path.join(rel, n)) for n in names if n.endswith(".py")]
    digest = hashlib.sha256()
    for rel in sorted(pathlib.Path(f).as_posix() for f in files):
        digest.update(rel.encode() + b"\0")
        digest.update(pathlib.Path(root, rel).read_bytes() + b"\0")
    return digest.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def provenance() -> dict:
    """What made a result besides its settings: a hash of the package sources the tuner runs
    (`tuner_sources`) and the versions of the libraries that compute it. A result or
    checkpoint saved with another provenance (other code, a local edit, another JAX) is not
    reused: the same settings need not give the same numbers then."""
    root = os.path.dirname(os.path.abspath(__file__))  # the package
    out = {"sources": sources_hash(root, tuner_sources(root))}
    for lib in _VERSIONED:
        try:
            out[lib] = importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            out[lib] = None
    return out


def provenance_change(saved) -> str | None:
    """None if ``saved`` (a stored provenance) is this process's, else what differs."""
    now = provenance()
    if not isinstance(saved, dict):
        return "no provenance stored (made before results recorded theirs)"
    diff = [f"{k} {saved.get(k)} -> {v}" for k, v in now.items() if saved.get(k) != v]
    return ", ".join(diff) if diff else None

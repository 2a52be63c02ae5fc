"""The package's import graph has no cycles (lazy imports included) and no private name
(``_name``) is imported from another module, by the package or by these tests."""

import ast
import os
import pathlib

import flexarm_jax
from flexarm_jax.provenance import imported_files

PACKAGE = pathlib.Path(flexarm_jax.__file__).parent
TESTS = pathlib.Path(__file__).parent


def package_files():
    return sorted(p.relative_to(PACKAGE).as_posix() for p in PACKAGE.rglob("*.py"))


def own_packages(rel: str) -> set[str]:
    """The __init__ files of the packages ``rel`` lies in (they run before it: no edge)."""
    parts = pathlib.PurePosixPath(rel).parent.parts
    return {"/".join([*parts[:k], "__init__.py"]).lstrip("/") for k in range(len(parts) + 1)}


def test_the_import_graph_is_acyclic():
    files = package_files()
    edges = {f: imported_files(str(PACKAGE), f) - own_packages(f) - {f} for f in files}
    assert edges["stress.py"] and "tuning/targets.py" in edges["stress.py"]  # the parser works
    state, cycle = {}, []

    def visit(f, path):
        state[f] = "open"
        for g in sorted(edges.get(f, ())):
            if state.get(g) == "open":
                cycle.append([*path, f, g])
            elif g not in state:
                visit(g, [*path, f])
        state[f] = "done"

    for f in files:
        if f not in state:
            visit(f, [])
    assert not cycle, f"import cycles: {cycle}"


def private_imports(path: pathlib.Path, module_dir: pathlib.Path):
    """(line, module, name) of every ``from <package module> import _name`` in ``path``."""
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        local = node.level > 0 or (node.module or "").split(".")[0] == "flexarm_jax"
        if not local and module_dir != TESTS:
            continue
        for alias in node.names:
            if alias.name.startswith("_") and not alias.name.startswith("__"):
                if local or os.path.exists(module_dir / f"{node.module}.py"):
                    out.append((node.lineno, node.module, alias.name))
    return out


def test_no_private_name_is_imported_across_modules():
    found = {}
    for rel in package_files():
        bad = private_imports(PACKAGE / rel, PACKAGE)
        if bad:
            found[rel] = bad
    for path in TESTS.rglob("*.py"):
        bad = private_imports(path, TESTS)
        if bad:
            found[str(path.relative_to(TESTS))] = bad
    assert not found

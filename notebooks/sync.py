"""Write notebooks/NN_name.ipynb from its jupytext source notebooks/NN_name.py (py:percent).

The ``.py`` files are the notebooks' source, the reviewable diff; the ``.ipynb`` files are
generated from them with empty outputs, deterministic cell ids (``nb01-00``, ``nb01-01``, ...)
and fixed metadata, so that regenerating one is byte-identical. ``tests/test_notebooks.py``
checks that each committed ``.ipynb`` equals what this script writes from its ``.py``.

Usage (``make notebooks`` runs the first)::

    .venv/bin/python notebooks/sync.py               # (re)write notebooks/*.ipynb from *.py
    .venv/bin/python notebooks/sync.py --check       # exit 1 if an .ipynb is out of date
    .venv/bin/python notebooks/sync.py --to-py NAME  # rewrite NAME.py from NAME.ipynb (after
                                                     # editing the notebook in Jupyter)

In a ``.py`` source, ``# %%`` starts a code cell and ``# %% [markdown]`` a Markdown cell
(every line of it commented with ``# ``). Each notebook reads ``FLEXARM_FAST``: set to 1 (any
value but empty or 0), it shrinks horizons, grids and optimisation steps so that all four run
in a few minutes on two CPU cores (what ``make test`` does); unset, they run full size.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jupytext
import nbformat

HERE = pathlib.Path(__file__).resolve().parent
FORMAT = "py:percent"
KERNELSPEC = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}
IPYNB_METADATA = {
    "kernelspec": KERNELSPEC,
    "language_info": {"name": "python", "pygments_lexer": "ipython3"},
}
# The header of each .py: the pairing and the kernel, nothing version-dependent.
PY_METADATA = {"jupytext": {"formats": "ipynb,py:percent"}, "kernelspec": KERNELSPEC}
PY_CONFIG = {"notebook_metadata_filter": "kernelspec,jupytext.formats,-all"}


def sources(folder: pathlib.Path = HERE) -> list[pathlib.Path]:
    """The notebook sources: notebooks/NN_*.py (this script is not one)."""
    return sorted(folder.glob("[0-9][0-9]_*.py"))


def to_notebook(py_path: pathlib.Path) -> nbformat.NotebookNode:
    """The notebook of a py:percent source, with outputs empty and deterministic ids."""
    nb = jupytext.read(py_path, fmt=FORMAT)
    nb.metadata = {k: dict(v) for k, v in IPYNB_METADATA.items()}
    short = py_path.stem.split("_")[0]
    cells = []
    for i, cell in enumerate(nb.cells):
        cell_id = f"nb{short}-{i:02d}"
        if cell.cell_type == "markdown":
            cells.append(nbformat.v4.new_markdown_cell(cell.source, id=cell_id))
        elif cell.cell_type == "code":
            cells.append(nbformat.v4.new_code_cell(cell.source, id=cell_id))
        else:
            raise ValueError(f"{py_path.name}: unexpected {cell.cell_type} cell {i}")
    nb.cells = cells
    nb.nbformat, nb.nbformat_minor = 4, 5
    nbformat.validate(nb)
    return nb


def render_ipynb(py_path: pathlib.Path) -> str:
    """The exact file contents of the .ipynb generated from ``py_path``."""
    return nbformat.writes(to_notebook(py_path)) + "\n"


def render_py(ipynb_path: pathlib.Path) -> str:
    """The py:percent source of a notebook (cell contents unchanged, outputs dropped)."""
    nb = nbformat.read(ipynb_path, as_version=4)
    nb.metadata = {k: dict(v) for k, v in PY_METADATA.items()}
    nb.metadata["jupytext"].update(PY_CONFIG)
    for cell in nb.cells:
        cell.metadata = {}
    return jupytext.writes(nb, fmt=FORMAT)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only check that the files are current")
    p.add_argument("--to-py", nargs="+", metavar="NAME", help="write NAME.py from NAME.ipynb")
    p.add_argument("--dir", default=str(HERE), help="notebook folder (default: notebooks/)")
    args = p.parse_args(argv)
    folder = pathlib.Path(args.dir)
    if args.to_py:
        for name in args.to_py:
            stem = pathlib.Path(name).stem
            path = folder / f"{stem}.py"
            path.write_text(render_py(folder / f"{stem}.ipynb"))
            print(f"wrote {path}")
        return 0
    stale = []
    for py_path in sources(folder):
        text = render_ipynb(py_path)
        path = py_path.with_suffix(".ipynb")
        if path.exists() and path.read_text() == text:
            continue
        stale.append(path.name)
        if not args.check:
            path.write_text(text)
            print(f"wrote {path}")
    if args.check and stale:
        print(f"out of date (run {pathlib.Path(__file__).name}): {', '.join(stale)}")
        return 1
    if not stale:
        print("notebooks are up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The notebooks run top to bottom in a fresh kernel (FLEXARM_FAST=1) and stay small."""

import importlib.util
import pathlib

import pytest

NB_DIR = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
EXPECTED = (
    "01_paper_reproduction.ipynb",
    "02_gradient_tuning.ipynb",
    "03_robustness_sweeps.ipynb",
    "04_realism.ipynb",
)


def _generator():
    spec = importlib.util.spec_from_file_location("build_notebooks", NB_DIR / "build_notebooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_all_notebooks_present():
    assert tuple(p.name for p in NOTEBOOKS) == EXPECTED


def test_committed_notebooks_match_their_generator():
    """notebooks/*.ipynb are written by notebooks/build_notebooks.py: edit it and rerun it."""
    gen = _generator()
    assert tuple(gen.NOTEBOOKS) == EXPECTED
    for name in EXPECTED:
        committed = (NB_DIR / name).read_text()
        assert committed == gen.render(name), (
            f"{name} differs from its source: run .venv/bin/python notebooks/build_notebooks.py"
        )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_notebook_is_small(path):
    import nbformat

    assert path.stat().st_size < 1_000_000
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs, f"{path.name}: commit notebooks with outputs stripped"
            assert cell.execution_count is None, f"{path.name}: execution counts not cleared"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_reads_fast_mode(path):
    import nbformat

    nb = nbformat.read(path, as_version=4)
    sources = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
    assert 'os.environ.get("FLEXARM_FAST"' in sources


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_executes(path, tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("FLEXARM_FAST", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.delenv("JAX_ENABLE_X64", raising=False)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError on any failing cell
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"
    ]
    assert not errors
    # every code cell ran, and the run stayed in the temporary working directory
    assert all(c.execution_count for c in nb.cells if c.cell_type == "code")
    assert not any(tmp_path.iterdir()), f"{path.name} wrote files into its working directory"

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
    "05_modal_link.ipynb",
)


def _sync():
    spec = importlib.util.spec_from_file_location("notebook_sync", NB_DIR / "sync.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_all_notebooks_present():
    assert tuple(p.name for p in NOTEBOOKS) == EXPECTED


def test_every_notebook_has_its_percent_source():
    """notebooks/NN_name.py (jupytext py:percent) is the source of NN_name.ipynb."""
    sources = _sync().sources(NB_DIR)
    assert tuple(p.with_suffix(".ipynb").name for p in sources) == EXPECTED
    for path in sources:
        text = path.read_text()
        assert "format_name" not in text and "jupytext_version" not in text  # stable header
        assert "\n# %% [markdown]\n" in text and "\n# %%\n" in text, path.name


def test_committed_notebooks_match_their_sources():
    """Each .ipynb is what notebooks/sync.py generates from its .py: edit the .py and rerun it."""
    sync = _sync()
    for path in sync.sources(NB_DIR):
        committed = path.with_suffix(".ipynb").read_text()
        assert committed == sync.render_ipynb(path), (
            f"{path.with_suffix('.ipynb').name} differs from {path.name}: "
            "run .venv/bin/python notebooks/sync.py (make notebooks)"
        )


def test_sources_round_trip_through_the_notebooks():
    """.py -> .ipynb -> .py is the identity (so sync.py --to-py after a Jupyter edit is safe)."""
    sync = _sync()
    for path in sync.sources(NB_DIR):
        assert sync.render_py(path.with_suffix(".ipynb")) == path.read_text(), path.name


def test_sync_detects_an_edited_source(tmp_path, capsys):
    """A cell edited in the .py and not regenerated is caught (--check) and then rewritten."""
    sync = _sync()
    for path in sync.sources(NB_DIR):
        (tmp_path / path.name).write_text(path.read_text())
        (tmp_path / path.with_suffix(".ipynb").name).write_text(
            path.with_suffix(".ipynb").read_text()
        )
    src = tmp_path / "02_gradient_tuning.py"
    src.write_text(src.read_text().replace("\n# %%\n", "\n# %%\nx_edited = 1\n", 1))
    assert sync.main(["--check", "--dir", str(tmp_path)]) == 1
    assert "02_gradient_tuning.ipynb" in capsys.readouterr().out
    assert sync.main(["--dir", str(tmp_path)]) == 0
    assert sync.main(["--check", "--dir", str(tmp_path)]) == 0
    import nbformat

    nb = nbformat.read(tmp_path / "02_gradient_tuning.ipynb", as_version=4)
    first_code = next(c for c in nb.cells if c.cell_type == "code")
    assert first_code.source.startswith("x_edited = 1\n")
    assert [c.id for c in nb.cells] == [f"nb02-{i:02d}" for i in range(len(nb.cells))]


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

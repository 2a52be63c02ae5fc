"""Which code made a stored result (`tuning.provenance`)."""

import os

import flexarm_jax as fj
from flexarm_jax.provenance import sources_hash, tuner_sources


def test_the_sources_hash_follows_the_python_files_only(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    first = sources_hash(str(tmp_path))
    assert len(first) == 16 and sources_hash(str(tmp_path)) == first
    (tmp_path / "__pycache__").mkdir()
    (tmp_path / "__pycache__" / "a.cpython-311.pyc").write_bytes(b"\0\1")
    (tmp_path / "notes.txt").write_text("not code")
    assert sources_hash(str(tmp_path)) == first
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")  # an edit
    edited = sources_hash(str(tmp_path))
    assert edited != first
    (tmp_path / "sub" / "b.py").rename(tmp_path / "sub" / "c.py")  # a rename
    assert sources_hash(str(tmp_path)) not in (first, edited)


def test_the_provenance_hashes_the_modules_the_tuner_imports_and_no_others(tmp_path):
    """The tuning subpackage, the entry points and what they import (relative, absolute,
    inside functions, packages' __init__ on the way); an edit elsewhere leaves the hash, and so
    the stored results, as they were."""
    root = tmp_path / "flexarm_jax"
    for d in ("tuning", "sub"):
        (root / d).mkdir(parents=True)
    files = {
        "__init__.py": "from .core import f\n",
        "tune_cli.py": "from .cli import main\n",  # an entry point: its imports do not count
        "cli.py": "from .sweep import s\n",
        "sweep.py": "s = 1\n",
        "core.py": "def f():\n    from .helper import g\n    return g\n",
        "helper.py": "g = 2\n",
        "unused.py": "u = 3\n",
        "sub/__init__.py": "",
        "sub/leaf.py": "z = 4\n",
        "tuning/__init__.py": "",
        "tuning/run.py": "import numpy\nfrom ..core import f\nimport flexarm_jax.sub.leaf\n",
    }
    for rel, text in files.items():
        (root / rel).write_text(text)
    got = tuner_sources(str(root))
    expected = ["__init__.py", "core.py", "helper.py", "sub/__init__.py", "sub/leaf.py"]
    assert got == sorted([*expected, "tune_cli.py", "tuning/__init__.py", "tuning/run.py"])
    first = sources_hash(str(root), got)
    for rel in ("cli.py", "sweep.py", "unused.py"):
        (root / rel).write_text("# edited\n")
        assert sources_hash(str(root), tuner_sources(str(root))) == first, rel
    (root / "helper.py").write_text("g = 5\n")
    assert sources_hash(str(root), tuner_sources(str(root))) != first
    # the real package: the simulator counts, the sweep, the CLI and the plots do not
    real = tuner_sources(os.path.dirname(fj.__file__))
    assert {"simulate.py", "batch.py", "tuning/pipeline.py", "tune_cli.py"} <= set(real)
    assert not {"sweep.py", "cli.py", "plotting.py", "stress.py"} & set(real)

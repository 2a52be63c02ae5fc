"""The README's Python example runs as written and prints what it says it prints."""

import math
import pathlib
import re

README = pathlib.Path(__file__).resolve().parent.parent / "README.md"


def test_readme_python_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    # 1. one run: its IAE (rad s) and the trace length (15 s at 1 kHz)
    first = out.splitlines()[0]
    iae, shape = first.split(" ", 1)
    assert 0.0 < float(iae) < 0.1 and shape == "(15000,)"
    # 2. the mass batch: 16 flags, the lightest payloads diverge, the nominal ones do not
    flags = re.search(r"\[([^\]]*)\]", out).group(1).split()
    assert len(flags) == 16 and set(flags) <= {"True", "False"}
    assert flags[0] == "True" and flags[-1] == "False"
    # 3. the gradient: every SM-ADRC gain, finite, not all zero
    grad = dict(re.findall(r"(\w+)=Array\(([-+.\deE]+)", out.split("SMADRCGains(", 1)[1]))
    assert set(grad) == {"wc", "wo", "bhat", "eta", "lam", "lam2", "kappa0"}
    assert all(math.isfinite(float(v)) for v in grad.values())
    assert any(float(v) != 0.0 for v in grad.values())

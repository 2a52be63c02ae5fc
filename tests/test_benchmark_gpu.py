"""benchmarks/gpu.py (the GPU tables, run unchanged on whatever backend JAX has) keeps working:
its tiny CPU run writes the page and the JSON, every throughput is finite and positive, and its
four gradient variants (reverse, checkpointed, forward mode, shared gains) agree on the loss
and the gradient. The GPU measurements themselves are a benchmark, not a test."""

import json
import math
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_gpu_script_writes_its_tables_and_its_gradients_agree(tmp_path):
    md, js = tmp_path / "gpu.md", tmp_path / "gpu.json"
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_ENABLE_X64", "XLA_FLAGS")}
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "gpu.py"), "--quick"]
    # 2 s runs: the tracking error (and so the loss and its gradient) is not zero yet at 0.2 s
    cmd += ["--duration", "2.0", "--out", str(md), "--json", str(js)]
    subprocess.run(cmd, check=True, capture_output=True, env=env, timeout=300)
    res = json.loads(js.read_text())
    assert res["backend"] == "cpu" and res["duration"] == 2.0
    assert [row["batch"] for row in res["forward"]] == [1, 16]
    for row in res["forward"] + res["substeps"]:
        for name in ("simulate_batch", "sweep engine"):
            rate = row[name]["runs_per_s"]
            assert math.isfinite(rate) and rate > 0, (name, row)
    grads = res["gradients"]
    assert len(grads) == 4 and {g["batch"] for g in grads} == {8}
    loss, gmax = grads[0]["loss"], grads[0]["grad_max_abs"]
    assert loss > 0 and gmax > 0
    for g in grads[1:]:
        assert math.isclose(g["loss"], loss, rel_tol=1e-5), g
        assert math.isclose(g["grad_max_abs"], gmax, rel_tol=1e-3), g
    text = md.read_text()
    for heading in ("Throughput vs batch size", "Throughput vs plant substeps", "Gradients"):
        assert f"## {heading}" in text

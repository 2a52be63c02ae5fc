"""Atomic file output: a temporary file in the same folder, then `os.replace` (never half
written, even if the process is killed)."""

from __future__ import annotations

import json
import math
import os

import numpy as np


def write_atomic(path: str, writer, mode: str = "wb", **open_kwargs):
    """Call ``writer(f)`` on a temporary file opened with ``mode`` next to ``path``, then
    rename it to ``path``."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, mode, **open_kwargs) as f:
            writer(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_bytes_atomic(path: str, data: bytes):
    write_atomic(path, lambda f: f.write(data))


def write_text_atomic(path: str, text: str):
    write_bytes_atomic(path, text.encode())


def json_safe(obj):
    """Non-finite floats become None (strict JSON); NumPy values become Python values."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json_atomic(path: str, obj, indent: int = 1):
    """Strict JSON (`json_safe`: non-finite floats become null) of ``obj``, written atomically."""
    text = json.dumps(json_safe(obj), indent=indent, allow_nan=False) + "\n"
    write_text_atomic(path, text)


def savefig_atomic(fig, path: str, **kwargs):
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{os.getpid()}{ext}"
    fig.savefig(tmp, **kwargs)
    os.replace(tmp, path)

"""Determinism across processes: same scene, sequence, config and seed -> identical snapshots.

Two separate `sg2loc localize --record` processes (different hash seeds) record the same
window; every snapshot field (particles, weights, scores, poses, labels, RNG state) must be
bit-for-bit equal. Only the wall-clock timings may differ. A third run with another seed must
differ, so the comparison can fail.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np

from sg2loc.io.recording import read_recording


SKIP = {"timings"}  #: wall-clock seconds: the only field allowed to differ


def _record(root, out, seed: int, hashseed: str) -> list:
    env = {**os.environ, "PYTHONHASHSEED": hashseed}
    p = subprocess.run([sys.executable, "-m", "sg2loc.cli", "--root", str(root), "localize", "--scene", "tiny",
                        "--preset", "ci", "--length", "4", "--seed", str(seed), "--record", str(out),
                        "--encoder", "simulated"],  # a tiny map with no shipped learned encoder
                       capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr
    return read_recording(out)[0]


def _diff(a, b, path="") -> list[str]:
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        if type(a) is not type(b):
            return [f"{path}: {type(a).__name__} vs {type(b).__name__}"]
        out = []
        for f in dataclasses.fields(a):
            if f.name not in SKIP:
                out += _diff(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
        return out
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        same = a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        return [] if same else [f"{path}: arrays differ"]
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys differ"]
        return [d for k in a for d in _diff(a[k], b[k], f"{path}[{k}]")]
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [f"{path}: lengths {len(a)} vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _diff(x, y, f"{path}[{i}]")]
    if isinstance(a, float) and isinstance(b, float):
        return [] if (a == b or (np.isnan(a) and np.isnan(b))) else [f"{path}: {a!r} vs {b!r}"]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]


def test_same_inputs_same_snapshots_across_processes(tiny_root, tmp_path):  # noqa: F811
    a = _record(tiny_root, tmp_path / "a.sg2rec", seed=11, hashseed="1")
    b = _record(tiny_root, tmp_path / "b.sg2rec", seed=11, hashseed="2")
    assert len(a) == len(b) > 10 and a[-1].phase == "done"
    diffs = _diff(a, b)
    assert not diffs, diffs[:10]
    c = _record(tiny_root, tmp_path / "c.sg2rec", seed=12, hashseed="1")
    assert _diff(a, c), "another seed gave the same run: the comparison cannot fail"

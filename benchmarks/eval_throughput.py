"""Evaluation throughput (windows per minute) of the engines on the same windows, in one run:
sequential (this process), the local process pool with 2 workers, and Ray with 2 CPUs. Checks
that every engine wrote the sequential run's numbers (timings aside). Speed lives here, not in
tests; on a shared machine the ratios are what to read.

    python benchmarks/eval_throughput.py [--preset ci] [--length 5] [--windows-per-sequence 2]
        [--engines seq local2 ray2] [--json F]
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from sg2loc.core.config import preset  # noqa: E402
from sg2loc.io.datasets.native import SampleRoot, default_root  # noqa: E402
from sg2loc.core.encoders import SimulatedEncoderConfig  # noqa: E402
from sg2loc.experiments.engine import LocalEngine, RayEngine, SequentialEngine  # noqa: E402
from sg2loc.experiments.evaluate import run_benchmark
from sg2loc.experiments.windows import SimulatedEncoderFactory  # noqa: E402


def _strip(res):
    res = json.loads(json.dumps(res))
    for s in res["lengths"].values():
        s.pop("sec_per_frame", None)
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=str(default_root()))
    ap.add_argument("--preset", default="ci")
    ap.add_argument("--length", type=int, default=5)
    ap.add_argument("--windows-per-sequence", type=int, default=2)
    ap.add_argument("--engines", nargs="+", default=["seq", "local2", "ray2"])
    ap.add_argument("--json")
    a = ap.parse_args()
    root = SampleRoot(a.root)
    cfg = preset(a.preset)
    out = {"preset": a.preset, "length": a.length, "engines": {}}
    ref = None
    for name in a.engines:
        t_start = time.perf_counter()
        if name == "seq":
            eng = SequentialEngine()
        elif name.startswith("local"):
            eng = LocalEngine(int(name[5:]))
        elif name.startswith("ray"):
            eng = RayEngine(num_cpus=int(name[3:]))
        else:
            raise SystemExit(f"unknown engine {name}")
        t_up = time.perf_counter() - t_start
        with eng, tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = run_benchmark(root, cfg, [a.length], Path(d), preset_name=a.preset,
                                encoder=SimulatedEncoderFactory(SimulatedEncoderConfig(seed=cfg.seed)),
                                windows_per_sequence=a.windows_per_sequence, engine=eng)
            dt = time.perf_counter() - t0
        n = res["lengths"][str(a.length)]["sequences"]
        same = ref is None or _strip(res) == ref
        ref = ref or _strip(res)
        out["engines"][name] = {"windows": n, "seconds": dt, "startup_seconds": t_up,
                                "windows_per_min": 60.0 * n / dt, "identical_to_first": same}
        print(f"{name:>8}: {n} windows in {dt:.1f} s = {60 * n / dt:.1f} windows/min "
              f"(startup {t_up:.1f} s), same metrics as {a.engines[0]}: {same}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()

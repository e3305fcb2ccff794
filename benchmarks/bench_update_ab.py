"""One line of JSON: raw_cast_s / update_s / ratio of 2500@20, 800@8 and teaching @ 1000 with
the sg2loc found on PYTHONPATH (an A/B of two versions of the bench, run alternately):

    PYTHONPATH=/path/to/old python benchmarks/bench_update_ab.py >> ab.jsonl
    PYTHONPATH=.            python benchmarks/bench_update_ab.py >> ab.jsonl

docs/performance.md ("Issue 14") has the runs made with it.
"""

import json
import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # before numpy: no nested BLAS pools

import sg2loc  # noqa: E402
from sg2loc.experiments.bench import Bench, measure_config  # noqa: E402
from sg2loc.core.config import preset  # noqa: E402
from sg2loc.io.datasets.native import SampleRoot, default_root  # noqa: E402

KEYS = ("raw_cast_s", "update_s", "ratio", "ratio_cpu")

if __name__ == "__main__":
    root = SampleRoot(default_root())
    bench = Bench(root, "studio", preset("paper"))
    out = {"src": sg2loc.__file__, "load": os.getloadavg()[0]}
    for key, n, s, where, box in (("2500@20", 2500, 20, "global", 1.6), ("800@8", 800, 8, "local", 1.6)):
        c = measure_config(bench, n, s, where, 5, box=box)
        out[key] = {k: c[k] for k in KEYS}
    tcfg = preset("teaching")
    c = measure_config(Bench(root, "studio", tcfg), 1000, None, "global", 5, cfg=tcfg)
    out["teaching"] = {k: c[k] for k in KEYS}
    print(json.dumps(out))

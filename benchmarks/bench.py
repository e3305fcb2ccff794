"""The performance harness (the same as `sg2loc bench`; docs/performance.md).

    python benchmarks/bench.py [--quick] [--json FILE] [--plot PNG] [--scene S] [--repeats N]
"""

import os
import sys

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # before numpy: no nested BLAS pools

from sg2loc.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))

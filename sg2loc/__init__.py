"""sg2loc: SG2Loc — sequential visual localization on 3D scene graphs, as a steppable library."""

import os as _os

# Nested BLAS thread pools fight the ray-casting worker threads (docs/performance.md).
# Only effective when sg2loc is imported before numpy; the CLI makes sure of that.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")

__version__ = "0.1.0"

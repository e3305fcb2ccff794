"""sg2loc: SG2Loc — sequential visual localization on 3D scene graphs, as a steppable library."""

import os as _os
import sys as _sys

# Nested BLAS thread pools fight the ray-casting worker threads (docs/performance.md).
# The variables take effect only when sg2loc is imported before numpy (the CLI, the server
# and the tests make sure of that). A variable the user set is left as it is.
_USER_OPENBLAS = "OPENBLAS_NUM_THREADS" in _os.environ
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")


def _limit_started_openblas() -> None:
    """numpy came first, so its OpenBLAS has started its threads: set them to one now. Their
    spin-wait after each small per-frame matmul slowed the next update's cast by ~25 %
    (docs/performance.md). Only OpenBLAS (what the variable controls), via threadpoolctl."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # a dependency, but the speed fix is not worth failing an import for
        return
    ThreadpoolController().select(internal_api="openblas").limit(limits=1)


if "numpy" in _sys.modules and not _USER_OPENBLAS:
    _limit_started_openblas()

__version__ = "0.1.0"

"""sg2loc keeps numpy's OpenBLAS to one thread whatever the import order (its spin-waiting
threads slow the ray casts: docs/performance.md), and leaves a thread count the user set."""

import json
import os
import subprocess
import sys

import pytest

PROBE = ("import json, sys\n"
         "for m in sys.argv[1:]: __import__(m)\n"
         "from threadpoolctl import threadpool_info\n"
         "print(json.dumps([i['num_threads'] for i in threadpool_info() if i['internal_api'] == 'openblas']))\n")


def _openblas_threads(modules, **env_vars):
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env.update(env_vars)
    out = subprocess.run([sys.executable, "-c", PROBE, *modules], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_sg2loc_after_numpy_limits_openblas_to_one_thread():
    threads = _openblas_threads(["numpy", "sg2loc"])
    if not threads:
        pytest.skip("numpy is not linked against OpenBLAS here")
    assert threads == [1] * len(threads)
    assert _openblas_threads(["sg2loc", "numpy"]) == [1] * len(threads)


def test_a_thread_count_the_user_set_is_kept():
    alone = _openblas_threads(["numpy"], OPENBLAS_NUM_THREADS="2")
    if not alone:
        pytest.skip("numpy is not linked against OpenBLAS here")
    assert _openblas_threads(["numpy", "sg2loc"], OPENBLAS_NUM_THREADS="2") == alone

"""Evaluation engines: a local process pool and Ray give the sequential run's numbers."""

import csv
import json
import pickle

import pytest

from sg2loc.core.config import preset, with_overrides
from sg2loc.io.datasets.native import SampleRoot, default_root
from sg2loc.core.encoders import SimulatedEncoderConfig
from sg2loc.experiments.engine import LocalEngine, clean_copy, make_engine, ray_available
from sg2loc.experiments.evaluate import run_benchmark
from sg2loc.experiments.windows import SimulatedEncoderFactory

TIMED = {"sec_per_frame"}


def _cfg():
    return with_overrides(preset("ci"), {"init.cell_size": "0.5", "refine.enabled": "false"})


def _run(out, engine=None):
    return run_benchmark(SampleRoot(default_root()), _cfg(), [2], out, scenes=["symmetric", "studio_rescan"],
                         preset_name="ci", encoder=SimulatedEncoderFactory(SimulatedEncoderConfig(seed=0)),
                         windows_per_sequence=1, max_sequences=4, engine=engine)


def _metrics(res):
    res = json.loads(json.dumps(res))
    for s in res["lengths"].values():
        for k in TIMED:
            s.pop(k)
    return res


def _rows(out):
    with open(out / "sequence_poses_and_errors_full_L2.csv") as f:
        return [{k: v for k, v in r.items() if k != "Seconds"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    return out, _run(out)


def test_local_pool_is_bit_identical_to_sequential(sequential, tmp_path):
    out0, res0 = sequential
    with LocalEngine(2) as eng:
        res = _run(tmp_path, eng)
    assert res0["lengths"]["2"]["sequences"] == 4
    assert _metrics(res) == _metrics(res0)
    assert _rows(tmp_path) == _rows(out0)  # every pose to the last digit, in the same order


@pytest.mark.ray
@pytest.mark.skipif(not ray_available(), reason="ray is not installed (pip install -e '.[ray]')")
def test_ray_is_bit_identical_to_sequential(sequential, tmp_path):
    import ray

    out0, res0 = sequential
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with make_engine("ray") as eng:  # joins the running Ray, leaves it running
            assert eng.workers == 2
            res = _run(tmp_path, eng)
        assert ray.is_initialized()
    finally:
        ray.shutdown()
    assert _metrics(res) == _metrics(res0)
    assert _rows(tmp_path) == _rows(out0)


def test_scene_graphs_travel_without_their_caster():
    sg = SampleRoot(default_root()).scene_graph("symmetric")
    sg.caster  # noqa: B018 - built and cached
    back = pickle.loads(pickle.dumps(clean_copy(sg)))
    assert back.name == sg.name and len(back.objects) == len(sg.objects)
    assert "caster" not in back.__dict__


def test_engine_arguments_are_checked():
    with pytest.raises(ValueError, match="at least 1"):
        make_engine("local", 0)
    with pytest.raises(ValueError, match="unknown engine"):
        make_engine("dask")
    with pytest.raises(ValueError, match="--address"):
        make_engine("local", 1, "auto")

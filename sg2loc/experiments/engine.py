"""Where the evaluation's windows run: in this process, in a local process pool, or on Ray.

``run_benchmark(..., engine=E)`` hands each (variant, length) batch of
:class:`~sg2loc.experiments.evaluate.WindowTask` to ``E.map_windows(root, cfg, tasks,
encoder)``, which yields the per-window rows in task order. Every window is
:func:`~sg2loc.experiments.evaluate.run_window`, a pure function of the task, the config (its seed) and
the data, so every engine writes the same results.json (timings aside: ``Seconds`` and
``sec_per_frame`` are measured).

``encoder`` is a fixed PatchEncoder, None (each map's learned encoder) or an
:class:`~sg2loc.learned.choice.EncoderFactory` (the learned encoder; the oracle,
``SimulatedEncoderFactory``): the factory pickles as
its config, ``run_benchmark`` trains any missing weights into the cache before the windows
run, and each worker process loads a map's weights from disk once.

- :class:`LocalEngine` (``--engine local --workers N``): N worker processes (spawned, so no
  thread state is forked), each loading the dataset once.
- :class:`RayEngine` (``--engine ray [--address auto]``): one Ray task per window. The maps the
  tasks need are put in the object store once per run (each worker deserialises them once and
  keeps its ray caster); query frames are read by the workers from the dataset folder, which
  must be at the same path on every node (a shared file system; the local machine trivially).
  Ray is an optional extra: ``pip install -e ".[ray]"``.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Iterator

from sg2loc.io.datasets.native import SampleRoot
from .evaluate import WindowTask, run_window
from sg2loc.core.scene import SceneGraph

ENGINES = ("local", "ray")


def clean_copy(sg: SceneGraph) -> SceneGraph:
    """The scene graph without its cached properties (the Embree caster cannot be pickled)."""
    return SceneGraph(**{f.name: getattr(sg, f.name) for f in dataclasses.fields(sg)})


class SequentialEngine:
    """Windows one after another in this process (what ``engine=None`` does)."""

    workers = 1

    def map_windows(self, root: SampleRoot, cfg, tasks: list[WindowTask], encoder=None) -> Iterator[dict]:
        for t in tasks:
            yield run_window(root, t, cfg, encoder)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ------------------------------------------------------------------------------------------
# Local process pool

_WORKER: dict = {}


def _init_worker(root_path: str, encoder) -> None:
    _WORKER["root"] = SampleRoot(root_path)
    _WORKER["encoder"] = encoder


def _pool_window(args) -> dict:
    task, cfg = args
    return run_window(_WORKER["root"], task, cfg, _WORKER["encoder"])


class LocalEngine(SequentialEngine):
    """A pool of ``workers`` processes on this machine (1 = in this process)."""

    def __init__(self, workers: int = 1):
        if workers < 1:
            raise ValueError(f"--workers must be at least 1, got {workers}")
        self.workers = int(workers)
        self._pool: ProcessPoolExecutor | None = None
        self._key = None

    def map_windows(self, root, cfg, tasks, encoder=None):
        if self.workers == 1:
            yield from super().map_windows(root, cfg, tasks, encoder)
            return
        key = (str(root.root), id(encoder))
        if self._pool is None or self._key != key:
            self.close()
            for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(v, "1")  # inherited by the workers: no nested BLAS pools
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                             initializer=_init_worker, initargs=(str(root.root), encoder))
            self._key = key
        yield from self._pool.map(_pool_window, [(t, cfg) for t in tasks])

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


# ------------------------------------------------------------------------------------------
# Ray

_RAY_CACHE: dict = {}


def _ray_window(root_path: str, task: WindowTask, cfg, encoder, scenes_box: list) -> dict:
    """The body of a Ray task. ``scenes_box``: [ObjectRef of {name: SceneGraph}], boxed so Ray
    does not resolve it per call: each worker fetches and keeps it once."""
    import ray

    ref = scenes_box[0]
    key = ref.hex()
    if key not in _RAY_CACHE:
        _RAY_CACHE.clear()  # one run's maps at a time
        _RAY_CACHE[key] = (SampleRoot(root_path), ray.get(ref))
    root, scenes = _RAY_CACHE[key]
    return run_window(root, task, cfg, encoder, scene=scenes[task.pairing.map_scene])


def ray_available() -> bool:
    """Whether the optional ``ray`` extra is installed."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


class RayEngine(SequentialEngine):
    """One Ray task per window (see the module docstring).

    ``address``: None starts a local Ray (``num_cpus`` CPUs, all by default); "auto" or
    "ray://host:port" joins a running cluster. A Ray this engine started is shut down by
    :meth:`close`.
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        try:
            import ray
        except ImportError:
            raise ValueError('Ray is not installed: pip install -e ".[ray]"') from None
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            kw = {"include_dashboard": False, "log_to_driver": False}
            if address:
                ray.init(address=address, **kw)
            else:
                ray.init(num_cpus=num_cpus, **kw)
            self._started = True
        self.workers = int(ray.cluster_resources().get("CPU", 1))
        self._remote = ray.remote(num_cpus=1)(_ray_window)
        self._scenes: dict = {}

    def _scenes_ref(self, root: SampleRoot, names: list[str]):
        key = (str(root.root), tuple(sorted(names)))
        if key not in self._scenes:
            self._scenes[key] = self._ray.put({n: clean_copy(root.scene_graph(n)) for n in sorted(names)})
        return self._scenes[key]

    def map_windows(self, root, cfg, tasks, encoder=None):
        if not tasks:
            return
        ref = self._scenes_ref(root, sorted({t.pairing.map_scene for t in tasks}))
        enc_ref = self._ray.put(encoder)
        futures = [self._remote.remote(str(root.root), t, cfg, enc_ref, [ref]) for t in tasks]
        for f in futures:
            yield self._ray.get(f)

    def close(self) -> None:
        self._scenes.clear()
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
            self._started = False


def make_engine(name: str = "local", workers: int = 1, address: str | None = None):
    """The engine for ``--engine NAME --workers N --address A``."""
    if name == "local":
        if address:
            raise ValueError("--address is for --engine ray")
        return LocalEngine(workers)
    if name == "ray":
        return RayEngine(address, num_cpus=None if address else (workers if workers > 1 else None))
    raise ValueError(f"unknown engine {name!r} (choose from {', '.join(ENGINES)})")

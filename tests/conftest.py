"""Shared fixtures: the tiny room (``tiny_scene``) and a native scene root holding it as a map
with one query sequence rendered from it (``tiny_root``, for the explorer, API and CLI tests).
Helpers that tests call with their own arguments are imported from here
(``from conftest import build_tiny_root, make_tiny_scene, wait_for, quiet_viser_server``)."""
import contextlib
import functools
import io
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402

from sg2loc.core.scene import SceneGraph, SceneObject, compute_edges  # noqa: E402


def _obj(iid, label, cls, mesh, color, emb):
    return SceneObject(instance_id=iid, label=label, semantic_class=cls, embedding=emb,
                       vertices=mesh.vertices.astype(np.float32), faces=mesh.faces.astype(np.int32),
                       colors=np.tile(np.asarray(color, np.uint8), (len(mesh.vertices), 1)))


def make_tiny_scene(seed: int = 0) -> SceneGraph:
    """A 4 x 3 x 2.6 m room (floor, ceiling, 4 walls) with a table, a chair, a cabinet."""
    rng = np.random.default_rng(seed)
    D = 16
    protos = rng.normal(size=(8, D))

    def emb(c):
        e = protos[c] + 0.3 * rng.normal(size=D)
        return (e / np.linalg.norm(e)).astype(np.float32)

    objs = []
    floor = trimesh.creation.box((4, 3, 0.02)); floor.apply_translation((2, 1.5, -0.01))
    ceil = trimesh.creation.box((4, 3, 0.02)); ceil.apply_translation((2, 1.5, 2.61))
    objs.append(_obj(1, "floor", 2, floor.subdivide(), (120, 100, 80), emb(0)))
    objs.append(_obj(2, "ceiling", 22, ceil, (230, 230, 230), emb(1)))
    walls = [((4, 0.02, 2.6), (2, -0.01, 1.3)), ((4, 0.02, 2.6), (2, 3.01, 1.3)),
             ((0.02, 3, 2.6), (-0.01, 1.5, 1.3)), ((0.02, 3, 2.6), (4.01, 1.5, 1.3))]
    for k, (ext, c) in enumerate(walls):
        w = trimesh.creation.box(ext); w.apply_translation(c)
        objs.append(_obj(3 + k, "wall", 1, w, (200, 190 - 20 * k, 170), emb(2)))
    table = trimesh.creation.box((1.2, 0.8, 0.75)); table.apply_translation((2.5, 1.5, 0.375))
    chair = trimesh.creation.box((0.45, 0.45, 0.9)); chair.apply_translation((1.6, 1.5, 0.45))
    cab = trimesh.creation.box((0.5, 1.0, 1.8)); cab.apply_translation((3.7, 0.6, 0.9))
    objs.append(_obj(10, "table", 7, table, (150, 90, 40), emb(3)))
    objs.append(_obj(11, "chair", 5, chair, (40, 60, 160), emb(4)))
    objs.append(_obj(12, "cabinet", 3, cab, (90, 160, 90), emb(5)))
    return SceneGraph(name="tiny", objects=objs, edges=compute_edges(objs), floor_z=0.0,
                      bounds_min=np.array([0.0, 0.0, 0.0]), bounds_max=np.array([4.0, 3.0, 2.6]),
                      meta={})


@pytest.fixture(scope="session")
def tiny_scene() -> SceneGraph:
    return make_tiny_scene()


def build_tiny_root(root: Path, n_frames: int = 6) -> Path:
    """Write scene ``tiny`` (map + sequence ``walk`` of ``n_frames``) under ``root``, in the
    native layout, so ``SampleRoot`` reads it as it reads ``sample_scenes/``."""
    from render_fixture import render_frames, write_sequence

    root = Path(root)
    scene = make_tiny_scene()
    scene.save(root / "tiny" / "map")
    xs = np.linspace(0.8, 1.5, n_frames)
    xyz = np.column_stack([xs, np.linspace(1.0, 1.7, n_frames), np.full(n_frames, 1.6)])
    yaw = np.linspace(-0.2, 0.4, n_frames)
    frames = render_frames(scene, xyz, yaw)
    write_sequence(root / "tiny" / "sequences" / "walk", frames)
    return root


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    return build_tiny_root(tmp_path_factory.mktemp("scenes"))


LEARNED_FAST = {"n_views": "16", "n_holdout": "8", "steps": "10", "batch_size": "4"}
"""A seconds-long learned-encoder config (plumbing, not accuracy)."""


@functools.lru_cache(maxsize=None)
def tiny_learned_options():
    """LearnedOptions (LEARNED_FAST, a cache folder of this test process) whose cache already
    holds the tiny room's learned encoder for the default patch grid, trained once here: the
    explorer's default encoder is the learned one, and sessions on the tiny room get it at once."""
    import atexit
    import shutil
    import tempfile

    from app.session import LearnedOptions
    from render_fixture import INTR
    from sg2loc.core.config import LocalizerConfig
    from sg2loc.learned.choice import learned_config, learned_encoder

    cache = tempfile.mkdtemp(prefix="sg2loc-test-learned-")
    atexit.register(shutil.rmtree, cache, True)
    cfg = learned_config("tiny", LEARNED_FAST)
    learned_encoder(make_tiny_scene(), None, tuple(LocalizerConfig().patch_grid), INTR, cfg, cache)
    return LearnedOptions(cfg, cache)


def wait_for(pred, timeout: float = 30.0, what: str = "condition", poll: float = 0.02) -> None:
    """Poll ``pred()`` until it is true; AssertionError naming ``what`` after ``timeout`` s."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return
        time.sleep(poll)
    raise AssertionError(f"timed out waiting for {what}")


def quiet_viser_server():
    """A viser server on 127.0.0.1 at a free port, its start-up banner swallowed; the caller
    stops it (``srv.stop()``)."""
    import viser

    with contextlib.redirect_stdout(io.StringIO()):
        return viser.ViserServer(host="127.0.0.1", port=0, verbose=False)


@pytest.fixture(scope="module")
def viser_server():
    """One quiet viser server per test module (explorer tests without a browser)."""
    srv = quiet_viser_server()
    yield srv
    srv.stop()


TINY_SPEC = dict(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False})
"""An explorer session on the tiny room: 4 frames, the ci preset, PnP off (seconds a run)."""


@pytest.fixture
def tiny_session(tiny_root):
    """A fresh explorer Session on ``tiny_root`` with TINY_SPEC; closed after the test."""
    from app.session import Session, SessionSpec
    from sg2loc.io.datasets.native import SampleRoot

    s = Session(SampleRoot(tiny_root), SessionSpec(**TINY_SPEC), learned=tiny_learned_options())
    yield s
    s.close()


def on_worker(session, fn, timeout: float = 60):
    """Run ``fn`` on the session's worker thread (between steps) and return its result."""
    return session.submit(fn).result(timeout=timeout)


PANEL_SPEC = dict(scene="tiny", preset="ci", overrides={"refine.enabled": False})
"""The explorer panel tests' session: the tiny room's whole sequence, the ci preset, PnP off."""


@pytest.fixture(scope="session")
def tiny_sample_root(tiny_root):
    """``tiny_root`` opened as a SampleRoot (the explorer's scene root)."""
    from sg2loc.io.datasets.native import SampleRoot

    return SampleRoot(tiny_root)


@contextlib.contextmanager
def viewed(server, root, spec, learned=None):
    """A session on ``root`` with a Viewer on ``server`` -> (session, viewer); both closed and
    the server's GUI and scene cleared afterwards. ``learned``: default tiny_learned_options()."""
    from app.session import Session
    from app.viewer import Viewer

    s = Session(root, spec, learned=learned or tiny_learned_options())
    v = Viewer(server, s, client=None)
    try:
        yield s, v
    finally:
        v.close()
        s.close()
        server.gui.reset()
        server.scene.reset()


@pytest.fixture
def panel_session(tiny_sample_root):
    """A fresh Session with PANEL_SPEC, closed after the test."""
    from app.session import Session, SessionSpec

    s = Session(tiny_sample_root, SessionSpec(**PANEL_SPEC), learned=tiny_learned_options())
    yield s
    s.close()


@pytest.fixture
def panel_viewer(viser_server, panel_session):
    """A Viewer on ``panel_session`` built on the module's viser server; the server's GUI and
    scene cleared afterwards."""
    from app.viewer import Viewer

    v = Viewer(viser_server, panel_session, client=None)
    yield v
    v.close()
    viser_server.gui.reset()
    viser_server.scene.reset()


def run_without_numba(code: str) -> None:
    """Run ``code`` in a fresh interpreter where ``import numba`` fails; it must print 'ok'."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "import sys; sys.modules['numba'] = None\n" + code],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr

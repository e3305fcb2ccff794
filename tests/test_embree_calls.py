"""The direct Embree calls (sg2loc/core/embree_calls.py) against embreex's run.

Tolerance: none. Both build the same Embree scene (one triangle geometry per mesh, robust
flag, default build quality) from the same library, so every hit field must be bit-identical.
"""
import numpy as np
import pytest

from sg2loc.core import embree_calls, raycast
from sg2loc.core.geometry import Intrinsics, pose_from_state, ray_bundle, tilt_matrix
from sg2loc.core.raycast import RayCaster
from sg2loc.io.datasets.native import SampleRoot, default_root

pytestmark = pytest.mark.skipif(not embree_calls.available(), reason="numba or libembree4 not available")

FIELDS = ("geomID", "tfar", "primID", "u", "v", "Ng")


def _random_rays(n: int, seed: int, lo=(0.3, 0.3, 0.2), hi=(4.0, 4.0, 2.4)):
    rng = np.random.default_rng(seed)
    o = (np.asarray(lo) + rng.random((n, 3)) * (np.asarray(hi) - np.asarray(lo))).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("scene", sorted(SampleRoot(default_root()).scenes))
def test_hits_identical_to_embreex_on_every_sample_map(scene):
    """geomID, primID, tfar, u, v and Ng of 40k rays from random points (inside and outside
    objects, so misses, back faces and grazing hits occur)."""
    sg = SampleRoot(default_root()).scene_graph(scene)
    meshes = [o.mesh() for o in sg.objects]
    ref = RayCaster(meshes, backend="embreex", threads=1)
    got = RayCaster(meshes, backend="direct", threads=1)
    assert (ref.backend, got.backend) == ("embreex", "direct")
    o, d = _random_rays(40_000, 0)
    a, b = ref.trace(o, d, uv=True, normals=True), got.trace(o, d, uv=True, normals=True)
    hit = a["geomID"] >= 0
    assert 0.9 < hit.mean() and set(a) == set(b) == set(FIELDS)
    for k in ("geomID", "tfar", "primID"):
        assert np.array_equal(a[k], b[k]), k
    for k in ("u", "v", "Ng"):  # only defined on a hit (embreex repeats the last hit on a miss)
        assert np.array_equal(a[k][hit], b[k][hit]), k
    assert np.all(b["u"][~hit] == 0) and np.all(b["Ng"][~hit] == 0) and np.all(np.isinf(b["tfar"][~hit]))


def test_per_origin_rays_and_the_caster_paths_agree(tiny_scene):
    """Rays grouped by camera centre (per_origin) equal the same rays with one origin each;
    the caster's cast (chunks, rgb, normals, the full-resolution split over threads) and
    any_hit give the same Hits on both backends."""
    meshes = [o.mesh() for o in tiny_scene.objects]
    ref, got = RayCaster(meshes, backend="embreex"), RayCaster(meshes, backend="direct")
    o, d = _random_rays(3 * 500, 1, hi=(3.7, 2.7, 2.0))
    centres = o[::500]
    grouped = got.trace(centres, d, 500)
    single = ref.trace(np.repeat(centres, 500, axis=0), d)
    assert np.array_equal(grouped["geomID"], single["geomID"]) and np.array_equal(grouped["tfar"], single["tfar"])
    with pytest.raises(ValueError, match="origins"):
        got.trace(centres, d[:-1], 500)

    K = Intrinsics(300, 300, 159.5, 89.5, 320, 180)
    rng = np.random.default_rng(2)
    xyz = np.column_stack([rng.uniform(0.3, 3.7, 7), rng.uniform(0.3, 2.7, 7), rng.uniform(0.8, 2.0, 7)])
    T = pose_from_state(xyz, rng.uniform(-np.pi, np.pi, 7), tilt_matrix(-0.2, 0.05))
    for bundle in (ray_bundle(K, 20, (16, 9)), ray_bundle(K, 1, (16, 9))):
        for Ts in (T, T[:1]):  # one full-resolution pose: its rays are split over the threads
            ha = ref.cast(Ts, bundle, rgb=True, normals=True)
            hb = got.cast(Ts, bundle, rgb=True, normals=True)
            for f in ("mesh_index", "range", "rgb", "normal"):
                assert np.array_equal(getattr(ha, f), getattr(hb, f)), f
    assert np.array_equal(ref.any_hit(o, d), got.any_hit(o, d))


def test_backend_choice(monkeypatch, tiny_scene):
    meshes = [o.mesh() for o in tiny_scene.objects]
    assert RayCaster(meshes).backend == "direct"  # auto, with numba and the library here
    monkeypatch.setenv("SG2LOC_RAYCAST", "embreex")
    assert RayCaster(meshes).backend == "embreex"
    assert RayCaster(meshes, backend="direct").backend == "direct"  # an explicit choice wins
    monkeypatch.setenv("SG2LOC_RAYCAST", "optix")
    with pytest.raises(ValueError, match="backend must be one of"):
        RayCaster(meshes)
    monkeypatch.delenv("SG2LOC_RAYCAST")

    def no_device(*a, **k):
        raise embree_calls.EmbreeUnavailable("rtcNewDevice failed (test)")

    o, d = _random_rays(2000, 3, hi=(3.7, 2.7, 2.0))
    want = RayCaster(meshes, backend="direct").trace(o, d)["tfar"]
    with monkeypatch.context() as m:  # auto falls back when the scene cannot be built ...
        m.setattr(embree_calls, "DirectScene", no_device)
        c = RayCaster(meshes)
        assert c.backend == "embreex" and np.array_equal(c.trace(o, d)["tfar"], want)
        with pytest.raises(embree_calls.EmbreeUnavailable):  # ... an explicit choice does not
            RayCaster(meshes, backend="direct")
    monkeypatch.setattr(embree_calls, "available", lambda: False)
    assert RayCaster(meshes).backend == "embreex"
    with pytest.raises(ValueError, match="'direct' needs numba"):
        RayCaster(meshes, backend="direct")


def test_without_numba_the_caster_falls_back_to_embreex():
    """The real import path: a process where ``import numba`` fails still casts."""
    from conftest import run_without_numba

    run_without_numba("import numpy as np\n"
                      "from sg2loc.core.raycast import Mesh, RayCaster\n"
                      "V = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], np.float32)\n"
                      "c = RayCaster([Mesh(V, np.array([[0, 1, 2]], np.int32), np.zeros((3, 3), np.uint8))])\n"
                      "h = c.trace(np.zeros((1, 3), np.float32), np.array([[0.1, 0.1, 1]], np.float32))\n"
                      "assert c.backend == 'embreex' and h['geomID'][0] == 0, (c.backend, h)\n"
                      "print('ok')\n")


def test_localizer_snapshots_same_with_both_backends(monkeypatch):
    """The tiny window under the ci preset, PnP refinement included (full-resolution renders):
    every snapshot's particle count, MLE pose, scores and weights identical on both backends."""
    from conftest import make_tiny_scene
    from render_fixture import assert_same_snapshots, tiny_window
    from sg2loc.core.config import preset
    from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
    from sg2loc.core.localizer import Localizer

    runs = {}
    for backend in ("embreex", "direct"):
        monkeypatch.setenv("SG2LOC_RAYCAST", backend)
        scene = make_tiny_scene()
        assert scene.caster.backend == backend
        win = tiny_window(scene)
        enc = SimulatedEncoder(scene, (16, 9), SimulatedEncoderConfig(accuracy=0.8))
        runs[backend] = list(Localizer(scene, win, enc, preset("ci")).run(seed=1))
    a, b = runs["embreex"], runs["direct"]
    assert_same_snapshots(a, b)
    assert raycast.BACKENDS == ("auto", "direct", "embreex")


def test_warm_up_compiles_the_trace_kernel():
    embree_calls.warm_up()
    assert embree_calls._kernel().signatures

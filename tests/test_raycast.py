import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

from sg2loc.core.geometry import Intrinsics, pose_from_state, ray_bundle, tilt_matrix
from sg2loc.core.raycast import MISS, RayCaster, patch_labels

K = Intrinsics(300, 300, 159.5, 89.5, 320, 180)


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(0.4, 1.4, n), rng.uniform(0.4, 2.6, n), rng.uniform(1.3, 1.9, n)])
    return pose_from_state(xyz, rng.uniform(-np.pi, np.pi, n), tilt_matrix(-0.15, 0.03))


def test_golden_first_hits_match_trimesh(tiny_scene):
    """Embree's closest hit agrees with trimesh's pure-Python ray/triangle intersector."""
    caster = tiny_scene.caster
    bundle = ray_bundle(K, 10)
    T = _poses(6)
    hits = caster.cast(T, bundle)
    meshes = [trimesh.Trimesh(o.vertices, o.faces, process=False) for o in tiny_scene.objects]
    merged = trimesh.util.concatenate(meshes)
    owner = np.repeat(np.arange(len(meshes)), [len(m.faces) for m in meshes])
    ref = RayMeshIntersector(merged)
    origins = np.repeat(T[:, :3, 3], bundle.n_rays, axis=0).astype(np.float64)
    dirs = np.einsum("nij,rj->nri", T[:, :3, :3].astype(np.float64), bundle.dirs_cam).reshape(-1, 3)
    tri, ray, loc = ref.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
    ref_obj = np.full(len(origins), MISS)
    ref_rng = np.full(len(origins), np.inf)
    ref_obj[ray] = owner[tri]
    ref_rng[ray] = np.linalg.norm(loc - origins[ray], axis=1)
    ours_obj = hits.mesh_index.ravel()
    ours_rng = hits.range.ravel()
    agree = ours_obj == ref_obj
    assert agree.mean() > 0.998, f"object agreement {agree.mean():.4f}"
    both = np.isfinite(ref_rng) & np.isfinite(ours_rng) & agree
    assert np.abs(ours_rng[both] - ref_rng[both]).max() < 1e-3
    # The room is closed: every ray hits something.
    assert (ours_obj >= 0).all()


def test_rgb_is_barycentric_blend():
    tri = trimesh.Trimesh(np.array([[2, -1, -1], [2, 1, -1], [2, 0, 1]], np.float32), np.array([[0, 1, 2]]),
                          process=False)
    from sg2loc.core.raycast import Mesh
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    c = RayCaster([Mesh(tri.vertices.astype(np.float32), tri.faces.astype(np.int32), colors)])
    b = ray_bundle(Intrinsics(10, 10, 4.5, 4.5, 10, 10), 1)
    T = pose_from_state(np.zeros((1, 3)), np.zeros(1), tilt_matrix(0, 0))
    h = c.cast(T, b, normals=True)
    centre = h.rgb[0].reshape(10, 10, 3)[4:6, 4:6].mean((0, 1))
    assert h.mesh_index[0].reshape(10, 10)[5, 5] == 0
    # Near the optical axis the hit is at world (2, 0, ~0): weights ~ (0.25, 0.25, 0.5).
    assert np.allclose(centre, [0.25, 0.25, 0.5], atol=0.08)
    n = h.normal[0].reshape(10, 10, 3)[5, 5]
    assert np.allclose(n, [-1, 0, 0], atol=1e-5)
    assert h.range[0].reshape(10, 10)[5, 5] == pytest.approx(2.0, abs=0.05)
    assert np.isinf(h.range[0][h.mesh_index[0] < 0]).all()


def test_chunked_equals_single_batch(tiny_scene):
    T = _poses(300, seed=3)
    b = ray_bundle(K, 20)
    a = tiny_scene.caster.cast(T, b)
    one = RayCaster([o.mesh() for o in tiny_scene.objects], threads=1, chunk=1000).cast(T, b)
    assert np.array_equal(a.mesh_index, one.mesh_index)
    assert np.allclose(a.range, one.range)


def test_full_resolution_render_splits_rays_over_threads(tiny_scene):
    """One pose with many rays (a PnP or viewer render) is cast in ray spans on the threads:
    the same hits, colours and normals as one call on one thread."""
    c = RayCaster([o.mesh() for o in tiny_scene.objects], threads=2)
    b = ray_bundle(Intrinsics(400, 400, 319.5, 179.5, 640, 360), 1, (1, 1))
    assert b.n_rays >= 2 * c.chunk_rays_target
    T = _poses(2, seed=4)
    for poses in (T[:1], T[1]):
        h = c.cast(poses, b, rgb=True, normals=True)
        ref = c.cast_chunk(poses, b, rgb=True, normals=True)
        for got, want in ((h.mesh_index, ref.mesh_index), (h.range, ref.range), (h.rgb, ref.rgb),
                          (h.normal, ref.normal)):
            assert got.shape == want.shape and np.array_equal(got, want)
    calls = []
    orig = c.map_chunks
    c.map_chunks = lambda fn, n, chunk: (calls.append((n, chunk)), orig(fn, n, chunk))[1]
    try:
        c.cast(T[:1], b, rgb=False)
    finally:
        del c.map_chunks
    assert calls and calls[0][0] == b.n_rays and calls[0][1] < b.n_rays  # several ray spans


def test_patch_majority_and_mixed_rule():
    b = ray_bundle(Intrinsics(10, 10, 5.5, 3.5, 12, 8), 2, (2, 1))  # 6x4 rays, 2 patches of 3x4=12
    lab = np.full((1, 24), MISS, np.int32)
    grid = lab.reshape(4, 6)
    grid[:, :3] = 0           # left patch: all object 0
    grid[:, 3:] = 1           # right patch: object 1 on 6 of 12 rays, object 2 on 5, a miss
    grid[2:, 3:] = 2
    grid[3, 5] = MISS
    out = patch_labels(lab, b, n_labels=3)
    assert out.tolist() == [[0, 1]]  # 6/12 = 50% is enough
    grid[0, 3] = 2                   # now 1: 5, 2: 6 -> 2 wins with 50%
    assert patch_labels(lab, b, n_labels=3).tolist() == [[0, 2]]
    grid[1, 3] = MISS                # 1: 4, 2: 6, miss 2 -> still 2 (6 >= 6)
    grid[2, 3] = MISS                # 2: 5 of 12 < 50% -> mixed
    assert patch_labels(lab, b, n_labels=3).tolist() == [[0, MISS]]


def test_build_time_reported(tiny_scene):
    assert tiny_scene.caster.build_seconds > 0
    assert tiny_scene.caster.n_meshes == len(tiny_scene.objects)


def _pipeline_caster(tiny_scene):
    return RayCaster([o.mesh() for o in tiny_scene.objects], threads=2)


@pytest.mark.parametrize("threads", [2, 3])
@pytest.mark.parametrize("n,chunk", [(1, 4), (37, 4), (64, 1), (10, 10)])
def test_cast_and_score_scores_every_chunk_once_one_scorer_at_a_time(tiny_scene, n, chunk, threads):
    import threading
    import time

    c = RayCaster([o.mesh() for o in tiny_scene.objects], threads=threads)
    seen, active, peak = [], [0], [0]
    lock = threading.Lock()
    jitter = np.random.default_rng(n * chunk + threads).uniform(0, 0.002, 2 * n + 2)

    def cast(a, b):
        time.sleep(jitter[a])  # Embree-like: no GIL held, uneven durations
        return ("hits", a, b)

    def score(a, b, h):
        assert h == ("hits", a, b)
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(jitter[n + a])
        with lock:
            active[0] -= 1
            seen.append((a, b))

    c.cast_and_score(cast, score, n, chunk)
    want = [(i, min(i + chunk, n)) for i in range(0, n, chunk)]
    assert sorted(seen) == want  # each chunk once, none lost
    assert peak[0] == 1  # never two scorers at once
    c.close()


def test_cast_and_score_reraises_and_the_caster_keeps_working(tiny_scene):
    c = _pipeline_caster(tiny_scene)

    def score(a, b, h):
        if a == 8:
            raise RuntimeError("bad chunk")

    with pytest.raises(RuntimeError, match="bad chunk"):
        c.cast_and_score(lambda a, b: None, score, 40, 4)
    done = []
    c.cast_and_score(lambda a, b: None, lambda a, b, h: done.append(a), 40, 4)
    assert sorted(done) == list(range(0, 40, 4))
    c.close()


def test_threaded_scoring_equals_one_thread(tiny_scene):
    """The cast/score pipeline on two threads gives bit-identical scores and labels."""
    from sg2loc.core.config import preset
    from sg2loc.core.encoders import PatchEmbeddings
    from sg2loc.core.observation import prepare_frame, score_poses

    cfg = preset("paper").observation
    b = ray_bundle(K, 4, (16, 9))
    rng = np.random.default_rng(2)
    E = tiny_scene.embeddings
    emb = PatchEmbeddings(embeddings=E[rng.integers(0, len(E), b.n_patches)], valid=np.ones(b.n_patches, bool),
                          grid=(16, 9))
    rgb = rng.integers(0, 255, (K.height, K.width, 3)).astype(np.uint8)
    depth = rng.uniform(0.5, 3.0, (K.height, K.width)).astype(np.float32)
    obs = prepare_frame(emb, E, b, rgb, depth, K, cfg)
    T = _poses(23, seed=9)
    meshes = [o.mesh() for o in tiny_scene.objects]
    one = RayCaster(meshes, threads=1)
    two = RayCaster(meshes, threads=2)
    s1, l1 = score_poses(one, T, obs, cfg, len(meshes), chunk=2, keep_labels=True)
    s2, l2 = score_poses(two, T, obs, cfg, len(meshes), chunk=2, keep_labels=True)
    assert np.array_equal(l1, l2)
    for f in ("semantic", "depth", "rgb", "log_likelihood"):
        assert np.array_equal(getattr(s1, f), getattr(s2, f)), f
    two.close()

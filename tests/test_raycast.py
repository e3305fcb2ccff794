import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

from sg2loc.geometry import Intrinsics, pose_from_state, ray_bundle, tilt_matrix
from sg2loc.raycast import MISS, RayCaster, patch_labels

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
    from sg2loc.raycast import Mesh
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

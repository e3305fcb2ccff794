"""Tests of the synthetic sample-scene generator (sg2loc.synth). Fast: the smallest room, few frames."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from sg2loc.core.geometry import Intrinsics, gravity_in_camera, pose_from_state, state_from_pose, tilt_matrix
from sg2loc.sim.object_embeddings import EMBED_DIM
from sg2loc.sim.odometry import simulate_odometry
from sg2loc.synth import coarse as C
from sg2loc.synth import embeddings as E
from sg2loc.synth import layouts as LY
from sg2loc.synth import sensors, trajectories as TR
from sg2loc.synth.build import RGB_INTRINSICS, build_scene
from sg2loc.synth.model import build_detailed_model, transform_model
from sg2loc.synth.render import Renderer, render_map_view


@pytest.fixture(scope="module")
def sym_model():
    return build_detailed_model(LY.make_layout("symmetric", 0))


@pytest.fixture(scope="module")
def sym_build(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    a, b = root / "a", root / "b"
    for r in (a, b):
        build_scene("symmetric", r, seed=0, n_sequences=1, n_frames=3)
    return a, b


def _tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------ determinism and format

def test_build_is_deterministic(sym_build):
    a, b = sym_build
    ha, hb = _tree_hashes(a), _tree_hashes(b)
    assert ha == hb
    assert any(k.endswith(".jpg") for k in ha) and any(k.startswith("symmetric/map/") for k in ha)


def test_built_scene_reads_back(sym_build):
    from sg2loc.io.datasets.native import SampleRoot
    root = SampleRoot(sym_build[0])
    g = root.scene_graph("symmetric")
    assert len(g.objects) >= 25
    assert {"wall", "floor", "ceiling"} <= set(g.labels())
    assert g.embeddings.shape[1] == EMBED_DIM
    assert np.allclose(np.linalg.norm(g.embeddings, axis=1), 1, atol=1e-5)
    s = root.sequence("symmetric", "seq0")
    assert len(s) == 3 and s.intrinsics == RGB_INTRINSICS
    f = s.frame(0)
    assert f.rgb.shape == (360, 640, 3) and f.labels.shape == (360, 640)
    assert f.depth.shape == (s.depth_intrinsics.height, s.depth_intrinsics.width)
    assert set(np.unique(f.labels)) - {0} <= set(g.instance_ids.tolist())
    valid = f.depth > 0
    assert 0.5 < valid.mean() < 0.99  # sensor-like: mostly valid, never perfect


def test_coarse_map_lines_up_with_query(sym_build, sym_model):
    """At the GT pose the coarse map shows the same geometry as the query (just coarser)."""
    from sg2loc.io.datasets.native import SampleRoot
    root = SampleRoot(sym_build[0])
    g = root.scene_graph("symmetric")
    s = root.sequence("symmetric", "seq0")
    di = s.depth_intrinsics
    rend = Renderer(sym_model, RGB_INTRINSICS, di)
    for k in range(len(s)):
        f = s.frame(k)
        _, mz, _ = render_map_view(g.caster, g.instance_ids, f.world_from_cam_gt, di)
        z = rend.ideal_depth(f.world_from_cam_gt)
        ok = np.isfinite(z) & np.isfinite(mz)
        assert np.median(np.abs(z[ok] - mz[ok])) < 0.03
        _, _, mids = render_map_view(g.caster, g.instance_ids, f.world_from_cam_gt, s.intrinsics)
        lab = f.labels
        m = lab > 0
        assert (mids[m] == lab[m]).mean() > 0.85
        # ... but never exactly: RGB is shaded and textured, the map is flat
        mrgb, _, _ = render_map_view(g.caster, g.instance_ids, f.world_from_cam_gt, s.intrinsics)
        assert np.abs(mrgb.astype(int) - f.rgb.astype(int)).mean() > 5


# ------------------------------------------------------------------ geometry of the map

def test_coarse_meshes_are_coarse_and_close(sym_model):
    cm = C.coarse_map(sym_model, 0)
    tree_pts = TR.surface_tree(sym_model, spacing=0.02)
    for oi, obj in enumerate(sym_model.objects):
        iid = obj.placement.instance_id
        if iid <= 0:
            continue
        c = cm[iid]
        detailed_v = sum(len(sym_model.meshes[k].vertices) for k in np.nonzero(sym_model.part_object == oi)[0])
        assert C.MIN_VERTS <= len(c.vertices) <= C.MAX_VERTS, (obj.placement.label, len(c.vertices))
        assert len(c.vertices) < detailed_v or obj.placement.label in ("wall", "floor", "ceiling")
        assert (c.colors == c.colors[0]).all()  # flat per-object colour
        d, _ = tree_pts.query(c.vertices)
        assert np.quantile(d, 0.95) < 0.05, obj.placement.label  # close to the real surface
    assert len(cm) == sum(p.instance_id > 0 for p in sym_model.spec.placements)


def test_coarse_room_is_closed_in_a_rotated_frame(sym_model):
    """Walls, floor and ceiling of the coarse map leave no gaps, also for a scene stored rotated."""
    from sg2loc.core.geometry import ray_bundle
    from sg2loc.core.raycast import Mesh, RayCaster
    T = np.linalg.inv(LY.reference_from_scan_transform())
    cm = C.coarse_map(transform_model(sym_model, T), 0)
    caster = RayCaster([Mesh(c.vertices, c.faces, c.colors) for c in cm.values()])
    rng = np.random.default_rng(0)
    spec = sym_model.spec
    xyz = np.column_stack([rng.uniform(0.5, spec.sx - 0.5, 60), rng.uniform(0.5, spec.sy - 0.5, 60),
                           np.full(60, 1.6)])
    poses = np.stack([T @ pose_from_state(xyz[i], rng.uniform(-3, 3), tilt_matrix(0.35, 0.0))[0]
                      for i in range(60)])
    hits = caster.cast(poses, ray_bundle(RGB_INTRINSICS, 8), rgb=False)
    assert (hits.mesh_index < 0).mean() < 1e-4


def test_clutter_is_rendered_but_not_in_map(sym_model):
    clutter = [p for p in sym_model.spec.placements if p.instance_id == 0]
    assert clutter
    assert (sym_model.part_instance == 0).any()
    assert 0 not in C.coarse_map(sym_model, 0)


def test_transform_model_is_rigid(sym_model):
    """A scene stored in its own frame renders the same from the same physical pose."""
    T = LY.reference_from_scan_transform()
    scan_from_ref = np.linalg.inv(T)
    moved = transform_model(sym_model, scan_from_ref)
    di = RGB_INTRINSICS.scaled(64, 36)
    pose = pose_from_state(np.array([3.0, 2.2, 1.6]), 0.4, tilt_matrix(-0.1, 0.02))[0].astype(np.float64)
    z0 = Renderer(sym_model, di, di).ideal_depth(pose)
    z1 = Renderer(moved, di, di).ideal_depth(scan_from_ref @ pose)
    assert np.allclose(z0, z1, atol=2e-3)


# ------------------------------------------------------------------ trajectories

def test_trajectories_stay_in_free_space(sym_model):
    fs = TR.free_space(sym_model)
    tree = TR.surface_tree(sym_model, spacing=0.015)
    starts = []
    for s in range(2):
        tr = TR.plan_trajectory(sym_model, fs, tree, np.random.default_rng([0, s]), 32, starts)
        starts.append(tr.xyz[0, :2])
        d, _ = tree.query(tr.xyz)
        assert d.min() >= TR.MIN_CLEARANCE - 0.01
        assert TR.HEIGHT_RANGE[0] <= tr.xyz[:, 2].min() and tr.xyz[:, 2].max() <= TR.HEIGHT_RANGE[1]
        step = np.linalg.norm(np.diff(tr.xyz[:, :2], axis=0), axis=1)
        assert 0.07 <= step.min() and step.max() <= 0.33 and step.std() > 0.01   # varying speed
        assert np.abs(np.degrees(tr.pitch)).max() < 17 and np.abs(np.degrees(tr.roll)).max() <= 5.01
        dyaw = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(tr.yaw)))))
        assert dyaw.max() <= 18.5 and np.ptp(np.unwrap(tr.yaw)) > np.radians(20)   # smooth, but pans
        for k in range(len(tr.yaw)):  # poses carry the state
            xyz, yaw, _ = state_from_pose(tr.world_from_cam[k])
            assert np.allclose(xyz, tr.xyz[k], atol=1e-4)
            assert abs(np.angle(np.exp(1j * (yaw - tr.yaw[k])))) < 1e-3


# ------------------------------------------------------------------ sensors

def test_depth_noise_statistics():
    rng = np.random.default_rng(0)
    for z0 in (1.0, 2.0, 3.5):
        z = np.full((144, 256), z0, np.float32)
        mm = sensors.sensor_depth(z, np.ones_like(z), np.zeros_like(z), rng)
        assert mm.dtype == np.uint16
        v = mm[mm > 0].astype(np.float64) / 1000
        q = z0 ** 2 / sensors.DISPARITY_UNITS   # disparity step at z0
        expect = np.sqrt(sensors.depth_sigma(z0) ** 2 + q ** 2 / 12)
        assert abs(v.mean() - z0) < 0.2 * expect + 0.0005
        assert 0.75 * expect < v.std() < 1.3 * expect
        assert 0.9 < (mm > 0).mean() < 0.995          # some holes, not too many
    far = sensors.sensor_depth(np.full((16, 16), 7.0, np.float32), np.ones((16, 16)), np.zeros((16, 16)), rng)
    near = sensors.sensor_depth(np.full((16, 16), 0.3, np.float32), np.ones((16, 16)), np.zeros((16, 16)), rng)
    assert (far == 0).all() and (near == 0).all()
    glass = sensors.sensor_depth(np.full((64, 64), 2.0, np.float32), np.ones((64, 64)), np.full((64, 64), 0.97), rng)
    assert (glass > 0).mean() < 0.06


def test_odometry_drifts_but_stays_gravity_aligned():
    n = 60
    t = np.linspace(0, 1, n)
    xyz = np.column_stack([6 * t, 1.5 * np.sin(3 * t), 1.6 + 0.02 * np.sin(9 * t)])
    yaw = 0.8 * np.sin(2 * t)
    gt = np.stack([pose_from_state(xyz[k], yaw[k], tilt_matrix(-0.08, 0.03))[0] for k in range(n)]).astype(float)
    od = simulate_odometry(gt, np.random.default_rng(3))
    assert np.allclose(od[0][:3, 3], 0)
    dist_gt = np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum()
    dist_od = np.linalg.norm(np.diff(od[:, :3, 3], axis=0), axis=1).sum()
    assert 0.005 < abs(dist_od / dist_gt - 1) < 0.08        # scale error of a few per cent
    # gravity in the camera frame: true tilt + ~0.3 degrees
    g_gt, g_od = gravity_in_camera(gt), gravity_in_camera(od)
    ang = np.degrees(np.arccos(np.clip(np.sum(g_gt * g_od, 1), -1, 1)))
    assert ang.max() < 1.5 and ang.mean() > 0.05
    # yaw drifts (relative yaw of odometry vs GT grows with distance, ~0.5-1.25 deg/m)
    yo = np.unwrap([state_from_pose(T)[1] for T in od])
    yg = np.unwrap([state_from_pose(T)[1] for T in gt])
    drift = (yo[-1] - yo[0]) - (yg[-1] - yg[0])
    assert 0.2 < abs(np.degrees(drift)) / dist_gt < 2.0


# ------------------------------------------------------------------ embeddings and rescans

def test_embeddings_same_class_close_different_class_far():
    spec = LY.make_layout("office", 0)
    emb = E.scene_embeddings(spec, 0)
    label = {p.instance_id: p.label for p in spec.placements}
    ids = sorted(emb)
    M = np.stack([emb[i] for i in ids])
    assert M.shape[1] == 400 and M.dtype == np.float32
    assert np.allclose(np.linalg.norm(M, axis=1), 1, atol=1e-6)
    Cm = M @ M.T
    same, diff = [], []
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            (same if label[ids[a]] == label[ids[b]] else diff).append(Cm[a, b])
    assert 0.75 < np.min(same) and np.max(same) < 0.93 and 0.8 < np.mean(same) < 0.9
    assert abs(np.mean(diff)) < 0.03 and np.max(diff) < 0.4
    again = E.scene_embeddings(LY.make_layout("office", 0), 0)
    assert all(np.array_equal(emb[i], again[i]) for i in ids)
    other_seed = E.scene_embeddings(LY.make_layout("office", 1), 1)
    assert not np.allclose(emb[ids[0]], other_seed[ids[0]])


def test_symmetric_twins_share_embeddings():
    spec = LY.make_layout("symmetric", 0)
    emb = E.scene_embeddings(spec, 0)
    twins = [p for p in spec.placements if p.twin_of]
    assert len(twins) >= 10
    for p in twins:
        assert emb[p.instance_id] @ emb[p.twin_of] > 0.97


def test_rescan_moves_removes_adds_and_keeps_ids():
    ref = {p.instance_id: p for p in LY.make_layout("studio", 0).placements if p.instance_id > 0}
    res_spec = LY.make_layout("studio_rescan", 0)
    res = {p.instance_id: p for p in res_spec.placements if p.instance_id > 0}
    assert len(ref) >= 25
    common = set(ref) & set(res)
    removed, added = set(ref) - set(res), set(res) - set(ref)
    assert len(removed) >= 2 and len(added) >= 2
    assert min(added) > max(ref)                      # new objects get new ids
    assert all(ref[i].label == res[i].label for i in common)
    moved = [i for i in common if np.hypot(ref[i].x - res[i].x, ref[i].y - res[i].y) > 0.1
             or abs(np.angle(np.exp(1j * (ref[i].yaw - res[i].yaw)))) > 0.1]
    assert len(moved) >= 3
    T = res_spec.reference_from_scan
    assert T.shape == (4, 4) and not np.allclose(T, np.eye(4))
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.allclose(T[2, :3], [0, 0, 1])
    e_ref, e_res = E.scene_embeddings(LY.make_layout("studio", 0), 0), E.scene_embeddings(res_spec, 0)
    assert all(e_ref[i] @ e_res[i] > 0.95 for i in common)

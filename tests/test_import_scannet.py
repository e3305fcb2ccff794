"""ScanNet importer on tiny synthetic fixtures with the exact file layouts of the public
ScanNet release (docs/datasets.md: SensReader export, binary vh_clean_2 PLY, aggregation + segs, v2
per-vertex arrays, -inf poses, 640x480 depth with its own K, a points-only rescan with
permuted instance ids and a non-trivial alignment)."""

import json
import warnings

import cv2
import numpy as np
import pytest
import trimesh

from sg2loc.io.datasets import importers as I
from sg2loc.io.datasets import scannet as S
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.io.datasets.pairing import pairings
from sg2loc.core.geometry import Intrinsics, invert, pose_from_state, ray_bundle, rot_z, tilt_matrix
from sg2loc.core.observation import sample_depth
from sg2loc.core.raycast import Mesh, RayCaster

Q, M = "scene0131_00", "scene0131_01"
COLOR_K = Intrinsics(1170.187988, 1170.187988, 647.75, 483.75, 1296, 968)
DEPTH_K = Intrinsics(571.623718, 571.623718, 319.5, 239.5, 640, 480)  # its own K (not colour scaled)
# rescan frame -> query frame: 30 deg yaw + translation (the rescan is stored in its own frame)
T_QM = np.eye(4)
T_QM[:3, :3] = rot_z(np.radians(30.0))
T_QM[:3, 3] = (1.0, -2.0, 0.05)

# (instance id, nyu40, raw label, colour, box extents, centre); floor gets z-jitter (ConvexHull)
OBJECTS = [
    (1, 2, "floor", (120, 100, 80), (4.0, 3.0, 0.02), (2.0, 1.5, -0.01)),
    (2, 1, "wall", (200, 190, 170), (4.0, 0.02, 2.6), (2.0, -0.01, 1.3)),
    (3, 1, "wall", (190, 180, 170), (4.0, 0.02, 2.6), (2.0, 3.01, 1.3)),
    (4, 1, "wall", (180, 190, 170), (0.02, 3.0, 2.6), (-0.01, 1.5, 1.3)),
    (5, 1, "wall", (170, 180, 190), (0.02, 3.0, 2.6), (4.01, 1.5, 1.3)),
    (6, 7, "table", (150, 90, 40), (1.2, 0.8, 0.75), (2.5, 1.5, 0.375)),
    (7, 3, "kitchen cabinet", (90, 160, 90), (0.5, 1.0, 1.8), (3.7, 0.6, 0.9)),
    (8, 39, "bicycle", (40, 60, 160), (0.6, 0.2, 0.9), (1.0, 2.7, 0.45)),
    (0, 0, "", (10, 10, 10), (0.3, 0.3, 0.3), (3.2, 2.4, 0.15)),  # unannotated clutter
]


def room(shift_table=0.0, max_edge=0.15):
    """Vertices (V, 3), faces, colours, instance (V,), nyu40 (V,), segment (V,)."""
    V, F, C, ins, sem, seg = [], [], [], [], [], []
    off = 0
    for k, (iid, nyu, raw, col, ext, cen) in enumerate(OBJECTS):
        m = trimesh.creation.box(ext)
        m.apply_translation(np.add(cen, (shift_table, 0, 0)) if raw == "table" else cen)
        v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=max_edge)
        if raw == "floor":
            v = v + np.random.default_rng(1).normal(0, 0.005, v.shape) * [0, 0, 1]
        V.append(v)
        F.append(f + off)
        C.append(np.tile(col, (len(v), 1)))
        ins.append(np.full(len(v), iid))
        sem.append(np.full(len(v), nyu))
        # two segments per object (over-segmentation), ids far from instance ids
        seg.append(np.where(v[:, 2] > np.median(v[:, 2]), 100 + 2 * k, 101 + 2 * k))
        off += len(v)
    return (np.concatenate(V), np.concatenate(F), np.concatenate(C).astype(np.uint8),
            np.concatenate(ins), np.concatenate(sem), np.concatenate(seg))


def write_vh_clean_2(path, V, F, C):
    """Binary little-endian PLY with the header of ScanNet's vh_clean_2 meshes."""
    head = (f"ply\nformat binary_little_endian 1.0\ncomment VCGLIB generated\nelement vertex {len(V)}\n"
            "property float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
            f"property uchar blue\nproperty uchar alpha\nelement face {len(F)}\n"
            "property list uchar int vertex_indices\nend_header\n").encode()
    vd = np.zeros(len(V), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                                 ("b", "u1"), ("a", "u1")])
    vd["x"], vd["y"], vd["z"] = V.T
    vd["r"], vd["g"], vd["b"] = C.T
    vd["a"] = 255
    fd = np.zeros(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fd["n"], fd["i"] = 3, F
    path.write_bytes(head + vd.tobytes() + fd.tobytes())


def poses(n=8, z=1.45):
    xs = np.linspace(1.0, 1.7, n)
    xyz = np.column_stack([xs, np.linspace(1.0, 1.4, n), np.full(n, z)])
    yaw = np.linspace(-0.3, 0.4, n)
    return np.stack([pose_from_state(xyz[k], yaw[k], tilt_matrix(-0.25, 0.03))[0] for k in range(n)]).astype(np.float64)


def render(V, F, C, T, intr):
    """(rgb uint8 (H, W, 3), Z-depth float (H, W), mesh caster) of the fixture mesh."""
    caster = RayCaster([Mesh(V.astype(np.float32), F.astype(np.int32), C)], threads=1)
    b = ray_bundle(intr, 1, (1, 1))
    h = caster.cast(T.astype(np.float32), b, rgb=True)
    z = (h.range[0] * b.z_factor).reshape(intr.height, intr.width)
    rgb = (np.clip(h.rgb[0], 0, 1) * 255).astype(np.uint8).reshape(intr.height, intr.width, 3)
    caster.close()
    return rgb, np.where(np.isfinite(z), z, 0.0)


def make_scannet(root, n_frames=8, bad_frame=3, rescan=True):
    """root/scans/<Q>/ (SensReader export + mesh + labels), root/scans/<M>/ (vertices only),
    root/files/ (tsv, alignment), ScanNet-SG topology map."""
    V, F, C, ins, sem, seg = room()
    q = root / "scans" / Q
    for d in ("color", "depth", "pose", "intrinsic"):
        (q / d).mkdir(parents=True, exist_ok=True)
    write_vh_clean_2(q / f"{Q}_vh_clean_2.ply", V, F, C)
    np.save(q / f"{Q}_ins_label_all.npy", ins.astype(np.uint32))
    np.save(q / f"{Q}_sem_label_all.npy", sem.astype(np.uint32))
    (q / f"{Q}_vh_clean_2.0.010000.segs.json").write_text(json.dumps(
        {"params": {"kThresh": "0.0001"}, "sceneId": Q, "segIndices": seg.tolist()}))
    groups = []
    for iid, nyu, raw, *_ in OBJECTS:
        if iid == 0:
            continue
        segs = sorted(set(seg[ins == iid].tolist()))
        groups.append({"id": iid - 1, "objectId": iid - 1, "segments": segs, "label": raw})
    (q / f"{Q}.aggregation.json").write_text(json.dumps(
        {"sceneId": Q, "appId": "Aggregator.v2", "segGroups": groups, "segmentsFile": f"{Q}_vh_clean_2.0.010000.segs.json"}))
    files = root / "files"
    files.mkdir(parents=True, exist_ok=True)
    tsv = ["id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\teigen13class"]
    for i, (iid, nyu, raw, *_ ) in enumerate(OBJECTS):
        if iid:
            tsv.append(f"{i + 1}\t{raw}\t{raw}\t10\t{nyu}\t1\t{raw}\t{I.nyu40_name(nyu)}\tx")
    (files / "scannetv2-labels.combined.tsv").write_text("\n".join(tsv) + "\n")
    for name, K in (("intrinsic_color.txt", COLOR_K), ("intrinsic_depth.txt", DEPTH_K)):
        M4 = np.eye(4)
        M4[:3, :3] = K.K
        np.savetxt(q / "intrinsic" / name, M4, fmt="%f")
    np.savetxt(q / "intrinsic" / "extrinsic_color.txt", np.eye(4), fmt="%f")
    np.savetxt(q / "intrinsic" / "extrinsic_depth.txt", np.eye(4), fmt="%f")
    P = poses(n_frames)
    small = COLOR_K.scaled(324, 242)
    for i, T in enumerate(P):
        rgb, _ = render(V, F, C, T, small)
        cv2.imwrite(str(q / "color" / f"{i}.jpg"), cv2.resize(rgb, (1296, 968))[:, :, ::-1])
        _, z = render(V, F, C, T, DEPTH_K)
        cv2.imwrite(str(q / "depth" / f"{i}.png"), np.round(z * 1000).astype(np.uint16))
        np.savetxt(q / "pose" / f"{i}.txt", np.full((4, 4), -np.inf) if i == bad_frame else T, fmt="%f")
    # ScanNet-SG topology map (node ids = v2 instance ids; values as strings, as the real file)
    sg = root / "ScanNet-SG" / "sample_data" / "scans" / Q
    sg.mkdir(parents=True)
    nodes = {str(iid): {"id": str(iid), "name": raw, "position": json.dumps(list(OBJECTS[k][5]))}
             for k, (iid, _, raw, *_r) in enumerate(OBJECTS) if iid}
    nodes["8"]["name"] = "bicycle"
    edges = {"6-7": {"source_id": "6", "target_id": "7", "distance": 1.2, "description": "next to"},
             "6-8": {"source_id": "6", "target_id": "8", "distance": 1.2, "description": "next to"}}
    (sg / "topology_map.json").write_text(json.dumps(
        {"object_nodes": {"nodes": nodes}, "free_space_nodes": {"nodes": {}},
         "edge_hypotheses": {"default_hypothesis": {"edges": edges, "id": 0, "confidence": 1.0}}}))
    if rescan:
        # the rescan: table moved by 0.3 m, vertices only, its own frame, its own instance ids
        V2, _, C2, ins2, sem2, _ = room(shift_table=0.3, max_edge=0.1)
        perm = {0: 0, 1: 11, 2: 4, 3: 3, 4: 2, 5: 9, 6: 1, 7: 20, 8: 13}
        ins2 = np.array([perm[int(i)] for i in ins2])
        V2 = I.transform_points(invert(T_QM), V2)
        m = root / "mmdet" / "scannet_train_instance_data"
        m.mkdir(parents=True)
        np.save(m / f"{M}_vert_all.npy", np.column_stack([V2, C2]).astype(np.float32))
        np.save(m / f"{M}_ins_label_all.npy", ins2.astype(np.uint32))
        np.save(m / f"{M}_sem_label_all.npy", sem2.astype(np.uint32))
        (files / "rescan_alignment_icp.json").write_text(json.dumps(
            {M: {f"T_rescanAligned_to_{Q}_original": T_QM.tolist()}}))
    return q, P


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("scannet")
    make_scannet(root)
    return root


@pytest.fixture(scope="module")
def imported(fixture_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("native")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        summary = S.import_scannet(fixture_root, out, step=1, map_scan=M, min_frames=3, seed=3)
    return out, summary, [str(x.message) for x in w]


def test_find_files_official_layout(fixture_root):
    f = S.find_files(fixture_root)
    assert f.scan_id == Q and f.frames_layout == "export"
    assert f.mesh.name == f"{Q}_vh_clean_2.ply" and f.ins and f.sem and f.aggregation and f.segs and f.tsv
    assert f.topology is not None and f.alignment_json is not None
    assert S.find_scans(fixture_root) == [Q, M]


def test_binary_ply_reader(fixture_root):
    ply = I.read_ply(fixture_root / "scans" / Q / f"{Q}_vh_clean_2.ply")
    V, F, C, *_ = room()
    assert ply.format == "binary_little_endian"
    assert np.allclose(ply.xyz, V, atol=1e-6) and np.array_equal(ply.faces, F)
    assert np.array_equal(ply.colors(), C) and np.all(ply.vertex["alpha"] == 255)


def test_ascii_ply_polygons(tmp_path):
    p = tmp_path / "q.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                 "property ushort label\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                 "0 0 0 7\n1 0 0 7\n1 1 0 9\n0 1 0 9\n4 0 1 2 3\n")
    ply = I.read_ply(p)
    assert ply.vertex["label"].tolist() == [7, 7, 9, 9]
    assert ply.faces.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_invalid_pose_skipped_with_warning(imported):
    out, summary, warns = imported
    assert summary["skipped_invalid_pose"] == ["3"]
    assert any("invalid" in w and "3" in w for w in warns)
    ids = [i for s in SampleRoot(out).scenes[Q].sequences for i in SampleRoot(out).sequence(Q, s).frame_ids]
    assert "000003" not in ids and len(ids) == 7


def test_scene_graph_and_labels(imported):
    out, summary, _ = imported
    sg = SampleRoot(out).scene_graph(Q)
    labels = {o.instance_id: o.label for o in sg.objects}
    # nyu40 names; catch-all "otherfurniture" (bicycle, nyu40 39) takes the raw / ScanNet-SG name
    assert labels == {1: "floor", 2: "wall", 3: "wall", 4: "wall", 5: "wall", 6: "table", 7: "cabinet", 8: "bicycle"}
    assert 0 not in labels  # unannotated clutter is not a map object
    assert abs(sg.floor_z) < 0.01 and sg.bounds_max[2] > 2.5
    rel = {(e.source, e.target, e.relation) for e in sg.edges}
    assert (6, 1, "standing on") in rel and (6, 8, "next to") in rel  # geometry + ScanNet-SG
    assert sg.meta["odometry"].startswith("simulated") and "simulated" in sg.meta["embeddings"]
    assert sg.embeddings.shape == (8, 400)
    # the coarse meshes are the faces of each instance
    V, F, C, ins, *_ = room()
    table = sg.objects[sg.index_of_id[6]]
    assert len(table.faces) == int(np.sum(np.all(ins[F] == 6, axis=1)))


def test_aggregation_labels_match_v2(fixture_root):
    f = S.find_files(fixture_root)
    a, b = S.load_labels(f, "aggregation"), S.load_labels(f, "v2")
    assert np.array_equal(a.instance, b.instance)
    assert {k: v[1] for k, v in a.classes.items()} == {k: v[1] for k, v in b.classes.items()}


def test_sequence_files_and_intrinsics(imported):
    out, _, _ = imported
    root = SampleRoot(out)
    seq = root.sequence(Q, root.scenes[Q].sequences[0])
    assert seq.intrinsics == COLOR_K.scaled(648, 484)
    assert seq.depth_intrinsics == DEPTH_K  # its own K, not the colour K scaled
    f = seq.frame(0)
    assert f.rgb.shape == (484, 648, 3) and f.depth.shape == (480, 640) and f.labels.shape == (484, 648)
    src = json.loads((seq.folder / "source.json").read_text())
    assert src["odometry_simulated"] is True and src["frames"]["000000"] == "0"
    # GT labels agree with a ray cast of the labelled mesh at the colour camera
    V, F, C, ins, *_ = room()
    fl = I.face_majority(F, ins)
    caster = RayCaster([Mesh(V.astype(np.float32), F.astype(np.int32), C)], threads=1)
    b = ray_bundle(seq.intrinsics, 16, (1, 1))
    h = caster.cast(f.world_from_cam_gt.astype(np.float32), b, rgb=False)
    assert np.all(h.mesh_index[0] >= 0)
    # primID is not exposed by Hits: compare the majority label of each ray's pixel instead
    px = np.round(b.pixels).astype(int)
    lab = f.labels[px[:, 1], px[:, 0]]
    assert (lab > 0).mean() > 0.9 and set(np.unique(lab)) <= set(np.unique(fl))


def test_depth_with_own_intrinsics_is_registered(imported):
    """Bug 9.4: the 640x480 depth has its own K; sampled with it, the query depth equals the
    colour camera's Z-depth of the mesh, while resizing it to the colour size does not."""
    out, _, _ = imported
    root = SampleRoot(out)
    seq = root.sequence(Q, root.scenes[Q].sequences[0])
    f = seq.frame(2)
    b = ray_bundle(seq.intrinsics, 8, (32, 24))
    V, F, C, *_ = room()
    caster = RayCaster([Mesh(V.astype(np.float32), F.astype(np.int32), C)], threads=1)
    h = caster.cast(f.world_from_cam_gt.astype(np.float32), b, rgb=False)
    z_true = h.range[0] * b.z_factor
    z_q = sample_depth(f.depth, seq.depth_intrinsics, b)
    ok = np.isfinite(z_q) & np.isfinite(z_true)
    err = np.abs(z_q[ok] - z_true[ok])
    assert ok.mean() > 0.8 and np.median(err) < 0.003
    # the naive reading (depth resized to the colour image, colour K) is visibly wrong
    naive = sample_depth(f.depth, seq.intrinsics.scaled(640, 480), b)
    ok2 = np.isfinite(naive) & np.isfinite(z_true)
    naive_err = np.abs(naive[ok2] - z_true[ok2])
    assert np.percentile(naive_err, 90) > 0.01 and np.percentile(naive_err, 90) > 4 * np.percentile(err, 90)


def test_register_depth_identity_and_offset():
    d = np.zeros((48, 64), np.uint16)
    d[10:30, 20:40] = 1500
    K = Intrinsics(50, 50, 31.5, 23.5, 64, 48)
    assert np.array_equal(I.register_depth(d, K, K), d)
    T = np.eye(4)
    T[0, 3] = 0.03  # target camera 3 cm to the left of the depth camera: content moves right
    r = I.register_depth(d, K, K, T)
    shift = 50 * 0.03 / 1.5  # = 1 px
    cols = np.flatnonzero(r[20] > 0)
    assert cols.min() == 20 + round(shift) and np.all(r[r > 0] == 1500)


def test_gravity_along_camera_y(imported):
    out, _, _ = imported
    root = SampleRoot(out)
    seq = root.sequence(Q, root.scenes[Q].sequences[0])
    from sg2loc.core.geometry import gravity_in_camera

    g_odo = gravity_in_camera(seq.odometry)
    g_gt = gravity_in_camera(seq.gt_poses)
    assert np.all(g_gt[:, 1] > 0.9)  # landscape ScanNet: gravity along camera +y
    ang = np.degrees(np.arccos(np.clip(np.sum(g_odo * g_gt, 1), -1, 1)))
    assert np.all(ang < 2.0)  # odometry tilt = GT tilt + small simulated noise


def test_rescan_points_map(imported):
    out, summary, _ = imported
    root = SampleRoot(out)
    assert root.scenes[M].rescan_of == Q and root.scenes[M].sequences == ()
    sg_m, sg_q = root.scene_graph(M), root.scene_graph(Q)
    assert np.allclose(sg_m.meta["reference_from_scan"], T_QM, atol=1e-6)
    # instance ids matched back to the query's (the rescan numbered them differently)
    assert set(sg_m.instance_ids.tolist()) == set(sg_q.instance_ids.tolist())
    assert summary["matched_instances"] == 8
    for o in sg_m.objects:
        qo = sg_q.objects[sg_q.index_of_id[o.instance_id]]
        assert o.label == qo.label
        w = I.transform_points(T_QM, o.vertices)
        c, cq = (w.min(0) + w.max(0)) / 2, (qo.vertices.min(0) + qo.vertices.max(0)) / 2
        lim = 0.4 if o.label == "table" else 0.1  # the table moved by 0.3 m
        assert np.linalg.norm(c - cq) < lim, o.label
        assert float(sg_m.embeddings[sg_m.index_of_id[o.instance_id]] @ qo.embedding) > 0.9
    # the pairing: query frames against the rescan's map, GT moved by inv(T)
    pr = [p for p in pairings(root) if p.query_scene == Q][0]
    assert pr.map_scene == M and np.allclose(pr.map_from_query, invert(T_QM), atol=1e-6)


def test_hull_pieces_keep_an_l_shaped_wall():
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(0, 3, 3000), np.zeros(3000), rng.uniform(0, 2.5, 3000)])
    b = np.column_stack([np.zeros(3000), rng.uniform(0, 3, 3000), rng.uniform(0, 2.5, 3000)])
    pts = np.concatenate([a, b]) + rng.normal(0, 0.003, (6000, 3))
    V, F, C = I.hull_pieces(pts, cell=0.5)
    assert len(F) > 0
    # a point 1.5 m from both walls is inside the single convex hull but far from every piece
    p = np.array([1.5, 1.5, 1.2])
    assert np.min(np.linalg.norm(V - p, axis=1)) > 1.05
    # and the pieces cover the wall: every input point is within a few cm of the mesh surface
    mesh = trimesh.Trimesh(V, F, process=False)
    _, d, _ = trimesh.proximity.closest_point(mesh, pts[::50])
    assert np.percentile(d, 95) < 0.03


def test_split_sequences_at_large_gaps():
    xs = np.array([0, 0.1, 0.2, 0.3, 1.5, 1.6, 1.7, 1.8, 1.9, 5.0, 5.1])
    P = np.stack([pose_from_state([x, 0, 1.5], 0.0, tilt_matrix(0, 0))[0] for x in xs]).astype(float)
    P[8, :3, :3] = P[8, :3, :3] @ rot_z(np.radians(80))  # a big rotation also splits
    runs = I.split_sequences(P, max_gap_m=0.6, max_gap_deg=45, min_frames=2)
    assert [r.tolist() for r in runs] == [[0, 1, 2, 3], [4, 5, 6, 7], [9, 10]]


def test_posed_images_layout(tmp_path):
    """mmdetection3d posed_images/<scan>/NNNNN.{jpg,png,txt} + intrinsic.txt (no depth K)."""
    V, F, C, ins, sem, _ = room()
    d = tmp_path / "posed_images" / Q
    d.mkdir(parents=True)
    m = tmp_path / "mesh"
    m.mkdir()
    write_vh_clean_2(m / f"{Q}_vh_clean_2.ply", V, F, C)
    np.save(m / f"{Q}_ins_label_all.npy", ins.astype(np.uint32))
    np.save(m / f"{Q}_sem_label_all.npy", sem.astype(np.uint32))
    K = np.eye(4)
    K[:3, :3] = COLOR_K.K
    np.savetxt(d / "intrinsic.txt", K, fmt="%f")
    for i, T in enumerate(poses(6)):
        rgb, _ = render(V, F, C, T, COLOR_K.scaled(324, 242))
        cv2.imwrite(str(d / f"{i:05d}.jpg"), cv2.resize(rgb, (1296, 968))[:, :, ::-1])
        _, z = render(V, F, C, T, COLOR_K.scaled(640, 480))
        cv2.imwrite(str(d / f"{i:05d}.png"), np.round(z * 1000).astype(np.uint16))
        np.savetxt(d / f"{i:05d}.txt", T, fmt="%f")
    f = S.find_files(tmp_path)
    assert f.frames_layout == "posed_images" and f.frames_dir == d
    fl = S.load_frames(f)
    assert len(fl.records) == 6 and fl.depth == COLOR_K.scaled(640, 480) and fl.depth_from_color is None
    # --frames DIR: the frames lie elsewhere than the mesh
    f2 = S.find_files(m, frames=d)
    assert f2.scan_id == Q and f2.frames_dir == d and f2.frames_layout == "posed_images"
    with pytest.raises(I.DatasetError, match="neither"):
        S.find_files(m, frames=m)
    out = tmp_path / "native"
    S.import_scannet(tmp_path, out, min_frames=3)
    seq = SampleRoot(out).sequence(Q, "seq00")
    assert seq.frame_ids == [f"{i:06d}" for i in range(6)]


def test_frame_step_default_25(tmp_path):
    d = tmp_path / Q
    for s in ("color", "pose", "intrinsic"):
        (d / s).mkdir(parents=True)
    K = np.eye(4)
    K[:3, :3] = COLOR_K.K
    np.savetxt(d / "intrinsic" / "intrinsic_color.txt", K, fmt="%f")
    img = np.zeros((968, 1296, 3), np.uint8)
    for i in range(26):
        cv2.imwrite(str(d / "color" / f"{i}.jpg"), img)
        np.savetxt(d / "pose" / f"{i}.txt", np.eye(4), fmt="%f")
    f = S.ScanNetFiles(scan_id=Q, frames_dir=d, frames_layout="export")
    assert [r.source_id for r in S.load_frames(f).records] == ["0", "25"]
    # the fx < 1000 quirk: depth intrinsics shipped as colour intrinsics -> nominal colour K
    K2 = np.eye(4)
    K2[:3, :3] = DEPTH_K.K
    np.savetxt(d / "intrinsic" / "intrinsic_color.txt", K2, fmt="%f")
    with pytest.warns(UserWarning, match="fx"):
        fl = S.load_frames(f)
    assert fl.color.fx == pytest.approx(1170.187988)


def test_rescan_transform_sources(fixture_root, tmp_path):
    fq, fm = S.find_files(fixture_root), S.find_files(fixture_root, M)
    T, src = S.rescan_transform(fq, fm, "points")
    assert np.allclose(T, T_QM) and "ICP" in src
    # SG2Loc's db_to_query_transforms.txt: "<map id> 16 row-major floats" (map -> query)
    p = tmp_path / "db_to_query_transforms.txt"
    p.write_text("bad line\n" + M + " " + " ".join(f"{x:.6f}" for x in T_QM.ravel()) + "\n")
    fq.alignment_json, fq.db_to_query = None, p
    T2, _ = S.rescan_transform(fq, fm, "mesh")
    assert np.allclose(T2, T_QM, atol=1e-6)


def test_cli_import_and_eval(fixture_root, tmp_path, capsys):
    from sg2loc.cli import main

    out = tmp_path / "ds"
    rc = main(["import", "scannet", str(fixture_root), "--out", str(out), "--frame-step", "1",
               "--min-frames", "3", "--quiet", "--json", str(tmp_path / "s.json")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "SIMULATED" in text and Q in text
    assert json.loads((out / "index.json").read_text())["scenes"][0]["name"] == Q
    res_dir = tmp_path / "res"
    rc = main(["eval", "--dataset", str(out), "--lengths", "3", "--preset", "ci", "--max-sequences", "1",
               "--set", "refine.enabled=false", "--out", str(res_dir), "--quiet", "--encoder", "simulated"])
    assert rc == 0
    res = json.loads((res_dir / "results.json").read_text())
    assert set(res) >= {"preset", "lengths", "ablation"} and "3" in res["lengths"]
    assert res["lengths"]["3"]["sequences"] == 1 and "0.25m,2deg" in res["lengths"]["3"]["recall"]


def test_cli_errors_are_one_line(tmp_path, capsys):
    from sg2loc.cli import main

    assert main(["import", "scannet", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["import", "scannet", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no ScanNet mesh" in capsys.readouterr().err
    assert main(["import", "scannet", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--rgb-size", "x"]) == 2
    capsys.readouterr()
    for flag, value, msg in [("--hull-colour-k", "0", "hull colour k must be >= 1"),
                             ("--hull-max-edge", "-0.1", "hull max edge must be > 0 m")]:
        assert main(["import", "scannet", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), flag, value]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.strip().count("\n") == 0, err


def test_cli_eval_with_the_learned_encoder(imported, tmp_path, monkeypatch, capsys):
    """`sg2loc eval --dataset DIR --encoder learned` on the import (rescan map): results.json
    says "encoder": "learned", with the encoder config and the map's cache key and file
    (issue 15; a fast config: plumbing, not accuracy)."""
    from sg2loc.cli import main

    monkeypatch.setenv("SG2LOC_CACHE_DIR", str(tmp_path / "cache"))
    fast = ["--encoder-preset", "tiny", "--set", "learned.n_views=16", "--set", "learned.n_holdout=8",
            "--set", "learned.steps=10", "--set", "learned.batch_size=4"]
    out = tmp_path / "res"
    rc = main(["eval", "--dataset", str(imported[0]), "--encoder", "learned", "--lengths", "3", "--out", str(out),
               "--preset", "ci", "--max-sequences", "1", "--set", "refine.enabled=false", "--quiet", *fast])
    assert rc == 0, capsys.readouterr().err
    res = json.loads((out / "results.json").read_text())
    assert res["encoder"] == "learned" and res["patch_grid"] == [32, 24]  # the import's grid hint
    assert res["encoder_config"]["steps"] == 10 and res["lengths"]["3"]["sequences"] == 1
    (rec,) = res["encoders"]
    assert rec["map"] == M and rec["grid"] == [32, 24] and rec["source"] == "trained"
    assert rec["key"] in rec["path"] and (tmp_path / "cache" / "learned_encoders").is_dir()
    assert json.loads((out / "run.json").read_text())["encoder"] == "learned"


def _grey_wall_with_red_corners(seed=0):
    """A 0.5 m x 0.5 m grey wall (one hull cell) of 2,500 points whose four corner points are
    red: the samples a hull corner takes its colour from under importer 1.0's rule."""
    g = np.linspace(0.0, 0.5, 50)
    X, Z = np.meshgrid(g, g)
    pts = np.column_stack([X.ravel(), np.zeros(X.size), Z.ravel()]) * 0.999 + 1e-4
    col = np.full((len(pts), 3), 128, np.uint8)
    corners = [0, 49, 50 * 49, 50 * 50 - 1]
    col[corners] = (255, 0, 0)
    return pts, col


def test_hull_vertices_take_the_mean_colour_of_their_nearest_points():
    pts, col = _grey_wall_with_red_corners()
    _, _, c1 = I.hull_pieces(pts, col, cell=0.6, colour_k=1)
    _, _, c32 = I.hull_pieces(pts, col, cell=0.6, colour_k=32)
    # one sample: the hull's corners are red; the mean of 32 neighbours is within a few grey
    # levels of the wall's grey (one red point of 32 moves red by 127 / 32 < 4)
    assert (c1[:, 0] == 255).any()
    assert np.abs(c32.astype(int) - 128).max() <= 4


def test_subdivided_hull_pieces_keep_the_surface_and_bound_the_edges():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 0.45, (4000, 3))  # one box-like piece
    V0, F0, _ = I.hull_pieces(pts, cell=0.5)
    V, F, C = I.hull_pieces(pts, cell=0.5, max_edge=0.1)
    m0, m = trimesh.Trimesh(V0, F0, process=False), trimesh.Trimesh(V, F, process=False)
    edges = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
    assert edges.max() <= 0.1 + 1e-6 and len(F) > 4 * len(F0)
    # the same closed surface, outward winding: same volume (positive), area and bounds
    assert m.volume > 0 and abs(m.volume - m0.volume) < 1e-6 * max(1.0, m0.volume) + 1e-9
    assert abs(m.area - m0.area) < 1e-5 and np.allclose(m.bounds, m0.bounds, atol=1e-6)
    assert C.shape == (len(V), 3) and C.dtype == np.uint8


@pytest.mark.parametrize("kw, msg", [({"colour_k": 0}, "hull colour k must be >= 1"),
                                     ({"max_edge": -0.1}, "hull max edge must be > 0 m")])
def test_hull_piece_options_are_checked(kw, msg):
    pts, col = _grey_wall_with_red_corners()
    with pytest.raises(I.DatasetError, match=msg):
        I.hull_pieces(pts, col, **kw)

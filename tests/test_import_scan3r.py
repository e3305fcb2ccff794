"""3RScan importer on a tiny synthetic reference + rescan with the exact layouts of
spec/data-formats.md §2 and §7.1: ASCII annotated ply (11 properties), textured refined OBJ,
``_info.txt`` with single spaces, 960x540 landscape frames of portrait content (gravity along
camera x), 224x172 PGM depth with its own K, a nan pose, a column-major 3RScan.json transform
(90° yaw + translation), 3DSSG objects.json (all strings) and relationships.json."""

import json
import warnings

import cv2
import numpy as np
import pytest
import trimesh

from sg2loc.datasets import importers as I
from sg2loc.datasets import scan3r as R3
from sg2loc.datasets.native import SampleRoot
from sg2loc.evaluate import make_window, pairings
from sg2loc.geometry import (Intrinsics, gravity_in_camera, invert, ray_bundle, state_from_pose,
                             rotation_from_yaw_tilt)
from sg2loc.observation import sample_depth
from sg2loc.raycast import Mesh, RayCaster

REF = "0988ea72-eb32-2e61-8344-99e2283c2728"
RES = "9766cbe5-6321-2e2f-8040-4e5b7a5d8ba1"
INFO = """m_versionNumber = 4
m_sensorName = tangoDevice (calibrated)
m_colorWidth = 960
m_colorHeight = 540
m_depthWidth = 224
m_depthHeight = 172
m_depthShift = 1000
m_calibrationColorIntrinsic = 877.5 0 479.75 0 0 877.5 269.75 0 0 0 1 0 0 0 0 1
m_calibrationColorExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1
m_calibrationDepthIntrinsic = 204.75 0 111.558 0 0 279.5 85.5793 0 0 0 1 0 0 0 0 1
m_calibrationDepthExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1
m_frames.size = {n}
"""
COLOR_K = Intrinsics(877.5, 877.5, 479.75, 269.75, 960, 540)
DEPTH_K = Intrinsics(204.75, 279.5, 111.558, 85.5793, 224, 172)
# rescan -> reference (p_ref = T p_res): 90 deg yaw + translation, stored column-major
T_RR = np.array([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

# (objectId, globalId, label, nyu40, label colour (ply), appearance colour, extents, centre)
OBJ = [
    (1, 188, "floor", 2, (174, 199, 232), (140, 110, 80), (4.0, 3.5, 0.02), (2.0, 1.75, -0.01)),
    (2, 1, "wall", 1, (152, 223, 138), (210, 205, 190), (4.0, 0.02, 2.6), (2.0, -0.01, 1.3)),
    (3, 1, "wall", 1, (31, 119, 180), (200, 210, 190), (4.0, 0.02, 2.6), (2.0, 3.51, 1.3)),
    (4, 1, "wall", 1, (255, 187, 120), (190, 200, 210), (0.02, 3.5, 2.6), (-0.01, 1.75, 1.3)),
    (5, 1, "wall", 1, (188, 189, 34), (215, 200, 200), (0.02, 3.5, 2.6), (4.01, 1.75, 1.3)),
    (6, 5, "chair", 5, (140, 86, 75), (40, 60, 160), (0.45, 0.45, 0.9), (1.5, 2.5, 0.45)),
    (7, 7, "table", 7, (255, 152, 150), (150, 90, 40), (1.2, 0.8, 0.75), (2.6, 2.2, 0.375)),
    (8, 200, "plant", 40, (214, 39, 40), (30, 140, 40), (0.3, 0.3, 1.0), (3.6, 0.4, 0.5)),
]


def geometry(move_chair=0.0):
    V, F, ids, vt = [], [], [], []
    off = 0
    for oid, gid, lab, nyu, lc, ac, ext, cen in OBJ:
        m = trimesh.creation.box(ext)
        m.apply_translation(np.add(cen, (move_chair, 0, 0)) if lab == "chair" else cen)
        v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.2)
        if lab == "floor":  # 1-2 cm of z-jitter (spec §7)
            v = v + np.random.default_rng(2).normal(0, 0.005, v.shape) * [0, 0, 1]
        V.append(v)
        F.append(f + off)
        ids.append(np.full(len(v), oid))
        off += len(v)
    return np.concatenate(V), np.concatenate(F), np.concatenate(ids)


def texture():
    """64x64 atlas: object k's appearance colour in an 8x8 block."""
    tex = np.zeros((64, 64, 3), np.uint8)
    for k, o in enumerate(OBJ):
        r, c = divmod(k, 8)
        tex[r * 8:(r + 1) * 8, c * 8:(c + 1) * 8] = o[5]
    return tex


def uv_of(ids):
    """UV per vertex: the centre of its object's block (v flipped: pixel row = (1 - v)(H - 1))."""
    k = np.array([[o[0] for o in OBJ].index(i) for i in ids])
    r, c = np.divmod(k, 8)
    u = (c * 8 + 4) / 63.0
    v = 1.0 - (r * 8 + 4) / 63.0
    return np.column_stack([u, v])


def write_annotated_ply(path, V, F, ids):
    info = {o[0]: o for o in OBJ}
    lines = ["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x", "property float y",
             "property float z", "property uchar red", "property uchar green", "property uchar blue",
             "property ushort objectId", "property ushort globalId", "property uchar NYU40",
             "property uchar Eigen13", "property uchar RIO27", f"element face {len(F)}",
             "property list uchar int vertex_indices", "end_header"]
    for p, i in zip(V, ids):
        o = info[int(i)]
        lines.append(f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {o[4][0]} {o[4][1]} {o[4][2]} {i} {o[1]} {o[3]} 5 2")
    lines += [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


def write_refined_obj(d, V, F, ids, name="mesh.refined.v2.obj", mtl="mesh.refined.mtl", tex="mesh.refined_0.png"):
    uv = uv_of(ids)
    out = [f"mtllib {mtl}"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    out += [f"vt {u:.6f} {v:.6f}" for u, v in uv] + ["usemtl mesh"]
    out += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in F]
    (d / name).write_text("\n".join(out) + "\n")
    (d / mtl).write_text(f"newmtl mesh\nKa 1 1 1\nKd 1 1 1\nmap_Kd {tex}\n")
    cv2.imwrite(str(d / tex), texture()[:, :, ::-1])


def portrait_pose(x, y, z, yaw, pitch=0.0):
    """Camera held in portrait: camera x = world down (gravity along camera +x), optical axis
    horizontal at heading ``yaw`` (pitched by ``pitch``), y = z cross x."""
    fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    down = np.array([0.0, 0.0, -1.0])
    xa = down - down.dot(fwd) * fwd
    xa /= np.linalg.norm(xa)
    ya = np.cross(fwd, xa)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([xa, ya, fwd])
    T[:3, 3] = (x, y, z)
    return T


def appearance(ids):
    info = {o[0]: o for o in OBJ}
    return np.array([info[int(i)][5] for i in ids], np.uint8)


def cast(V, F, C, T, intr):
    c = RayCaster([Mesh(V.astype(np.float32), F.astype(np.int32), C)], threads=1)
    b = ray_bundle(intr, 1, (1, 1))
    h = c.cast(T.astype(np.float32), b, rgb=True)
    c.close()
    z = np.where(np.isfinite(h.range[0]), h.range[0] * b.z_factor, 0).reshape(intr.height, intr.width)
    rgb = (np.clip(h.rgb[0], 0, 1) * 255).astype(np.uint8).reshape(intr.height, intr.width, 3)
    return rgb, z


def write_sequence(d, V, F, ids, P, nan_frame=None):
    seq = d / "sequence"
    seq.mkdir(parents=True)
    (seq / "_info.txt").write_text(INFO.format(n=len(P)))
    C = appearance(ids)
    for k, T in enumerate(P):
        rgb, _ = cast(V, F, C, T, COLOR_K.scaled(240, 135))
        cv2.imwrite(str(seq / f"frame-{k:06d}.color.jpg"), cv2.resize(rgb, (960, 540))[:, :, ::-1])
        _, z = cast(V, F, C, T, DEPTH_K)
        cv2.imwrite(str(seq / f"frame-{k:06d}.depth.pgm"), np.round(z * 1000).astype(np.uint16))
        M = np.full((4, 4), np.nan) if k == nan_frame else T
        np.savetxt(seq / f"frame-{k:06d}.pose.txt", M, fmt="%.6f")


def ref_poses(n=7):
    return [portrait_pose(0.8 + 0.12 * k, 1.0 + 0.05 * k, 1.45, 0.5 + 0.05 * k, -0.15) for k in range(n)]


def make_3rscan(root, n=7):
    """root/scenes/{REF,RES}/ + root/files/{3RScan.json, objects.json, relationships.json}."""
    V, F, ids = geometry()
    ref = root / "scenes" / REF
    ref.mkdir(parents=True)
    write_annotated_ply(ref / R3.ANNOTATED, V, F, ids)
    write_refined_obj(ref, V, F, ids)
    write_sequence(ref, V, F, ids, ref_poses(n), nan_frame=4)
    # rescan: the chair moved by 0.25 m, everything in the rescan's own frame
    V2, F2, ids2 = geometry(move_chair=0.25)
    V2r = I.transform_points(invert(T_RR), V2)
    res = root / "scenes" / RES
    res.mkdir(parents=True)
    write_annotated_ply(res / R3.ANNOTATED, V2r, F2, ids2)
    write_refined_obj(res, V2r, F2, ids2)
    P2 = [invert(T_RR) @ portrait_pose(2.8 - 0.1 * k, 1.2 + 0.08 * k, 1.5, 2.6, -0.1) for k in range(n)]
    write_sequence(res, V2r, F2, ids2, P2)
    files = root / "files"
    files.mkdir()
    (files / "3RScan.json").write_text(json.dumps([{
        "reference": REF, "type": "validation", "ambiguity": [],
        "scans": [{"reference": RES, "transform": T_RR.T.ravel().tolist(),  # column-major
                   "rigid": [], "nonrigid": [], "removed": []}]}]))
    objs = [{"id": str(o[0]), "global_id": str(o[1]), "label": o[2], "nyu40": str(o[3]), "eigen13": "5",
             "rio27": "2", "ply_color": "#%02x%02x%02x" % o[4], "affordances": [], "attributes": {}} for o in OBJ]
    (files / "objects.json").write_text(json.dumps({"scans": [{"scan": REF, "objects": objs},
                                                              {"scan": RES, "objects": objs}]}))
    (files / "relationships.json").write_text(json.dumps({"scans": [
        {"scan": REF, "relationships": [[6, 1, 15, "standing on"], [8, 5, 14, "attached to"]]}]}))
    return root


@pytest.fixture(scope="module")
def root3(tmp_path_factory):
    return make_3rscan(tmp_path_factory.mktemp("3rscan"))


@pytest.fixture(scope="module")
def imported3(root3, tmp_path_factory):
    out = tmp_path_factory.mktemp("native3")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        summary = R3.import_3rscan(root3, out, scans=[REF], min_frames=3)
    return out, summary, [str(x.message) for x in w]


def test_info_txt_intrinsics(root3):
    info = R3.read_info(root3 / "scenes" / REF / "sequence" / "_info.txt")
    assert R3.info_intrinsics(info, "color") == COLOR_K
    assert R3.info_intrinsics(info, "depth") == DEPTH_K


def test_3rscan_json_is_column_major(root3):
    tr = R3.read_rescan_transforms(root3 / "files" / "3RScan.json")
    assert np.allclose(tr[RES]["reference_from_scan"], T_RR)
    assert not np.allclose(tr[RES]["reference_from_scan"], T_RR.T)  # the trap is real
    assert tr[RES]["reference"] == REF and tr[REF]["rescans"] == [RES]
    # vertex (0,0,0) of the rescan lands at the translation (1, 2, 0) in the reference
    assert np.allclose(I.transform_points(tr[RES]["reference_from_scan"], [[0, 0, 0]]), [[1, 2, 0]])


def test_missing_transform_tolerated(tmp_path):
    p = tmp_path / "3RScan.json"
    p.write_text(json.dumps([{"reference": "a", "type": "test", "scans": [{"reference": "b"}]}]))
    assert R3.read_rescan_transforms(p)["b"]["reference_from_scan"] is None


def test_ascii_annotated_ply(root3):
    ply = I.read_ply(root3 / "scenes" / REF / R3.ANNOTATED)
    assert ply.format == "ascii"
    assert ply.vertex.dtype.names == ("x", "y", "z", "red", "green", "blue", "objectId", "globalId",
                                      "NYU40", "Eigen13", "RIO27")
    V, F, ids = geometry()
    assert np.array_equal(ply.vertex["objectId"], ids) and np.array_equal(ply.faces, F)


def test_import_scenes_and_rescan(imported3):
    out, summary, warns = imported3
    root = SampleRoot(out)
    assert set(root.scenes) == {REF, RES}
    assert root.scenes[RES].rescan_of == REF
    sg_res = root.scene_graph(RES)
    assert np.allclose(sg_res.meta["reference_from_scan"], T_RR)
    assert summary["skipped_invalid_pose"] == [f"{REF}/000004"]
    assert any("invalid" in w for w in warns)
    ids = root.sequence(REF, root.scenes[REF].sequences[0]).frame_ids
    assert "000004" not in ids
    sg = root.scene_graph(REF)
    labels = {o.instance_id: o.label for o in sg.objects}
    assert labels == {1: "floor", 2: "wall", 3: "wall", 4: "wall", 5: "wall", 6: "chair", 7: "table", 8: "plant"}
    assert sg.objects[sg.index_of_id[6]].semantic_class == 5
    assert sg.objects[sg.index_of_id[6]].attributes["global_id"] == "5"
    rel = {(e.source, e.target, e.relation) for e in sg.edges}
    assert (6, 1, "standing on") in rel and (8, 5, "attached to") in rel  # 3DSSG relationships
    # instance ids are stable across rescans
    assert set(sg_res.instance_ids.tolist()) == set(sg.instance_ids.tolist())
    assert float(sg_res.embeddings[sg_res.index_of_id[7]] @ sg.embeddings[sg.index_of_id[7]]) > 0.9


def test_colours_from_texture_not_label_colours(imported3):
    out, _, _ = imported3
    sg = SampleRoot(out).scene_graph(REF)
    for o in OBJ:
        c = sg.objects[sg.index_of_id[o[0]]].colors.astype(int).mean(0)
        assert np.abs(c - np.array(o[5])).max() < 6, o[2]
    assert "texture" in sg.meta["colors"]


def test_floor_from_label_not_object_id(root3):
    geom = R3.load_geometry(root3 / "scenes" / REF)
    # objects.json says object 3 is the floor: the label decides, not objectId 1 (bug 9.10)
    objs = R3.read_objects(root3 / "files" / "objects.json")[REF]
    objs = {k: dict(v) for k, v in objs.items()}
    objs[1]["label"], objs[1]["nyu40"] = "rug", "20"
    objs[3]["label"], objs[3]["nyu40"] = "floor", "2"
    cls = R3.object_classes(geom, objs)
    assert cls[3][1] == "floor" and cls[1][1] == "floor mat"


def test_portrait_frames_gravity_along_camera_x(imported3):
    out, _, _ = imported3
    root = SampleRoot(out)
    seq = root.sequence(REF, root.scenes[REF].sequences[0])
    f = seq.frame(0)
    assert f.rgb.shape == (540, 960, 3)  # stored landscape, not rotated
    g = gravity_in_camera(seq.gt_poses)
    assert np.all(g[:, 0] > 0.95)  # gravity along camera +x
    go = gravity_in_camera(seq.odometry)
    assert np.all(np.sum(g * go, 1) > np.cos(np.radians(2)))
    # the 4-DoF state reproduces the portrait pose exactly (tilt from gravity, yaw about z)
    for T in seq.gt_poses:
        xyz, yaw, tilt = state_from_pose(T)
        assert np.allclose(rotation_from_yaw_tilt(np.array([yaw]), tilt)[0], T[:3, :3], atol=1e-6)


def test_depth_224x172_own_intrinsics(imported3):
    out, _, _ = imported3
    root = SampleRoot(out)
    seq = root.sequence(REF, root.scenes[REF].sequences[0])
    assert seq.depth_intrinsics == DEPTH_K and seq.intrinsics == COLOR_K
    f = seq.frame(1)
    assert f.depth.shape == (172, 224)
    V, F, ids = geometry()
    b = ray_bundle(seq.intrinsics, 20, (16, 9))
    c = RayCaster([Mesh(V.astype(np.float32), F.astype(np.int32), appearance(ids))], threads=1)
    z_true = c.cast(f.world_from_cam_gt.astype(np.float32), b, rgb=False).range[0] * b.z_factor
    z_q = sample_depth(f.depth, seq.depth_intrinsics, b)
    ok = np.isfinite(z_q)
    assert ok.mean() > 0.8 and np.median(np.abs(z_q[ok] - z_true[ok])) < 0.01
    # 224x172 has another aspect than 960x540 (fx != fy there, as the FAQ's "resizing would do
    # the job" implies): treating the depth as a uniformly scaled colour image misplaces it
    uniform = Intrinsics(DEPTH_K.fx, DEPTH_K.fx, DEPTH_K.cx, DEPTH_K.cy, 224, 172)
    naive = sample_depth(f.depth, uniform, b)
    okn = np.isfinite(naive)
    assert np.median(np.abs(naive[okn] - z_true[okn])) > 5 * np.median(np.abs(z_q[ok] - z_true[ok]))


def test_cross_scan_labels_agree(imported3):
    """The reference's frames seen through the rescan's map (GT moved by inv(T)) show the same
    objects: the column-major transform and the stable ids are used consistently."""
    out, _, _ = imported3
    root = SampleRoot(out)
    pr = [p for p in pairings(root) if p.query_scene == REF][0]
    assert pr.map_scene == RES and np.allclose(pr.map_from_query, invert(T_RR))
    win = make_window(root, pr, root.scenes[REF].sequences[0], 0, 3)
    sg = root.scene_graph(RES)
    b = ray_bundle(win.intrinsics, 10, (16, 9))
    for k in range(3):
        h = sg.caster.cast(win.gt(k).astype(np.float32), b, rgb=False)
        mapped = np.where(h.mesh_index[0] >= 0, sg.instance_ids[np.maximum(h.mesh_index[0], 0)], 0)
        px = np.round(b.pixels).astype(int)
        q = win.frames[k].labels[px[:, 1], px[:, 0]]
        assert np.mean(mapped == q) > 0.9


def test_low_obj_ids_transferred(root3, tmp_path):
    d = root3 / "scenes" / REF
    V, F, ids = geometry()
    order = np.arange(len(V))[::-1]  # another vertex order
    inv = np.empty_like(order)
    inv[order] = np.arange(len(V))
    write_refined_obj(d, V[order], inv[F], ids[order], name="low.obj", mtl="low.mtl")
    g = R3.load_geometry(d, "low")
    # boxes touch at their edges (coincident vertices of two objects): nearly all ids transfer
    assert np.mean(g.instance == ids[order]) > 0.98
    assert "3-NN" in g.mesh_source


def test_cli_import_3rscan_and_eval(root3, tmp_path, capsys):
    from sg2loc.cli import main

    out = tmp_path / "ds"
    assert main(["import", "3rscan", str(root3 / "scenes" / REF), "--out", str(out), "--min-frames", "3",
                 "--quiet"]) == 0
    assert REF in capsys.readouterr().out
    idx = json.loads((out / "index.json").read_text())
    assert {e["name"] for e in idx["scenes"]} == {REF, RES}
    rc = main(["eval", "--dataset", str(out), "--lengths", "3", "--preset", "ci", "--max-sequences", "1",
               "--set", "refine.enabled=false", "--scenes", REF, "--out", str(tmp_path / "r"), "--quiet"])
    assert rc == 0
    res = json.loads((tmp_path / "r" / "results.json").read_text())
    assert res["lengths"]["3"]["sequences"] == 1


def test_semseg_labels_without_objects_json(root3, tmp_path):
    d = root3 / "scenes" / REF
    groups = [{"id": o[0], "objectId": o[0], "partId": o[0], "index": 0, "label": o[2], "segments": [1],
               "obb": {"centroid": list(o[7]), "axesLengths": list(o[6]), "normalizedAxes": [1, 0, 0, 0, 1, 0, 0, 0, 1]}}
              for o in OBJ]
    (d / "semseg.v2.json").write_text(json.dumps({"scan_id": REF, "segGroups": groups}))
    rec = R3.read_semseg(d / "semseg.v2.json")
    assert rec[6]["label"] == "chair" and rec[1]["obb"]["axesLengths"] == [4.0, 3.5, 0.02]
    cls = R3.object_classes(R3.load_geometry(d, "ply"), rec)
    assert cls[6] == (5, "chair", "chair") and cls[8][1] == "plant"  # nyu40 from the ply's NYU40
    (d / "semseg.v2.json").unlink()

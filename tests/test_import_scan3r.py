"""3RScan importer on the tiny synthetic reference + rescan of scan3r_fixture.py."""

import json
import warnings

import numpy as np
import pytest

from scan3r_fixture import COLOR_K, DEPTH_K, OBJ, REF, RES, T_RR, appearance, geometry, make_3rscan, write_refined_obj
from sg2loc.io.datasets import importers as I
from sg2loc.io.datasets import scan3r as R3
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.experiments.evaluate import make_window
from sg2loc.io.datasets.pairing import pairings
from sg2loc.core.geometry import (Intrinsics, gravity_in_camera, invert, ray_bundle, state_from_pose,
                             rotation_from_yaw_tilt)
from sg2loc.core.observation import sample_depth
from sg2loc.core.raycast import Mesh, RayCaster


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
    # objects.json says object 3 is the floor: the label decides, not objectId 1 (docs/reference.md, B10)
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
               "--set", "refine.enabled=false", "--scenes", REF, "--out", str(tmp_path / "r"), "--quiet",
               "--encoder", "simulated"])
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

"""The ScanNet importer on the real data in ../shared/realdata/scannet_scene0000 exactly as it
lies (research licence: read in place, never copied into the repository; imports go to a
temporary folder). Skipped when the folder is absent."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from sg2loc.io.datasets import scannet as S
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.io.datasets.pairing import pairings
from sg2loc.core.geometry import invert, ray_bundle

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "scannet_scene0000"
pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason=f"{REAL} not present (research-licensed real data)")


@pytest.fixture(scope="module")
def real_import(tmp_path_factory):
    out = tmp_path_factory.mktemp("real")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        summary = S.import_scannet(REAL, out, map_scan="scene0000_01", max_frames=40, seed=0)
    return out, summary


def test_detects_the_shared_layout():
    f = S.find_files(REAL)
    assert f.scan_id == "scene0000_00"
    assert f.mesh.parent.name == "LouYJ_Matching" and f.ins.name == "scene0000_00_ins_label_all.npy"
    assert f.frames_layout == "posed_images" and f.frames_dir.name == "scene0000_00"
    assert f.topology is not None and f.alignment_json is not None and f.tsv is not None
    fl = S.load_frames(f)
    assert len(fl.records) == 300 and not fl.skipped
    # posed images ship no depth K: the colour K scaled to 640x480 (= ScanNet's depth K here)
    assert fl.depth.width == 640 and fl.depth.fx == pytest.approx(577.59, abs=0.05)
    assert fl.depth_from_color is None


def test_v1_and_v2_labels_differ_but_both_load():
    f = S.find_files(REAL)
    v2, v1 = S.load_labels(f, "v2"), S.load_labels(f, "aggregation")
    assert len(v2.classes) == 67 and len(v1.classes) == 55
    assert {"floor", "wall", "bed", "sofa"} <= {c[1] for c in v2.classes.values()}


def test_same_scan_map_and_frames(real_import):
    out, summary = real_import
    root = SampleRoot(out)
    sg = root.scene_graph("scene0000_00")
    assert len(sg.objects) == 67 and abs(sg.floor_z - 0.05) < 0.1
    assert sg.meta["odometry"].startswith("simulated") and "v2" in sg.meta["labels"]
    assert summary["storage_bytes"]["scene0000_00"] < 28.2e6  # the paper's ScanNet map size
    assert summary["label_coverage_mean"] > 0.7
    seq = root.sequence("scene0000_00", root.scenes["scene0000_00"].sequences[0])
    f = seq.frame(0)
    assert f.rgb.shape == (484, 648, 3) and f.depth.shape == (480, 640)
    # depth back-projected with its intrinsics lands on the map (2-3 cm, the mesh spacing)
    K = seq.depth_intrinsics
    v, u = np.nonzero(f.depth > 0)
    z = f.depth[v, u]
    p = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)[::13]
    T = f.world_from_cam_gt
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.concatenate([o.vertices for o in sg.objects])).query(p @ T[:3, :3].T + T[:3, 3])
    assert np.median(d) < 0.04
    # the GT labels match the map ray-cast at the GT pose (same scan)
    b = ray_bundle(seq.intrinsics, 8, (32, 24))
    h = sg.caster.cast(T.astype(np.float32), b, rgb=False)
    mapped = np.where(h.mesh_index[0] >= 0, sg.instance_ids[np.maximum(h.mesh_index[0], 0)], 0)
    px = np.round(b.pixels).astype(int)
    assert np.mean(mapped == f.labels[px[:, 1], px[:, 0]]) > 0.9


def test_rescan_map_points_only(real_import):
    out, summary = real_import
    root = SampleRoot(out)
    sg_m = root.scene_graph("scene0000_01")
    assert root.scenes["scene0000_01"].rescan_of == "scene0000_00"
    icp = json.loads((REAL / "derived" / "rescan_alignment_icp.json").read_text())
    T = np.asarray(icp["scene0000_01"]["T_rescanAligned_to_scene0000_00_original"])
    assert np.allclose(sg_m.meta["reference_from_scan"], T, atol=1e-6)
    assert summary["matched_instances"] >= 55 and "hull" in sg_m.meta["coarse_mesh"]
    pr = [p for p in pairings(root) if p.query_scene == "scene0000_00"][0]
    assert pr.map_scene == "scene0000_01" and np.allclose(pr.map_from_query, invert(T), atol=1e-6)
    # the query frames' GT labels mostly match the changed map seen from the moved GT pose
    seq = root.sequence("scene0000_00", root.scenes["scene0000_00"].sequences[0])
    b = ray_bundle(seq.intrinsics, 8, (32, 24))
    agree = []
    for k in range(0, len(seq), 4):
        f = seq.frame(k)
        h = sg_m.caster.cast((pr.map_from_query @ f.world_from_cam_gt).astype(np.float32), b, rgb=False)
        mapped = np.where(h.mesh_index[0] >= 0, sg_m.instance_ids[np.maximum(h.mesh_index[0], 0)], 0)
        px = np.round(b.pixels).astype(int)
        agree.append(np.mean(mapped == f.labels[px[:, 1], px[:, 0]]))
    assert np.median(agree) > 0.7


def test_rescan_hull_colours_look_like_the_photos(real_import):
    """Importer 1.1 colours hull pieces from 32-point means on 0.15 m faces: rendered at the
    GT pose (64 x 48, grey-world, as the learned encoder sees it) the map differs from the
    photos by ~30 grey levels on seq00 (29 on the frames here); importer 1.0 gave 38
    (docs/datasets.md, "Hull-piece colours")."""
    from sg2loc.experiments.map_photo import photo_difference

    out, _ = real_import
    root = SampleRoot(out)
    sg_m = root.scene_graph("scene0000_01")
    assert "32 nearest scan points" in sg_m.meta["coarse_mesh"] and "0.15 m" in sg_m.meta["coarse_mesh"]
    for o in sg_m.objects[:10]:
        e = np.linalg.norm(o.vertices[o.faces[:, [1, 2, 0]]] - o.vertices[o.faces], axis=2)
        assert e.max() <= 0.15 + 1e-5, o.label
    pr = [p for p in pairings(root) if p.query_scene == "scene0000_00"][0]
    seq = root.sequence("scene0000_00", root.scenes["scene0000_00"].sequences[0])
    errs = [photo_difference(sg_m, f.rgb, pr.map_from_query @ f.world_from_cam_gt, seq.intrinsics)
            for f in (seq.frame(k) for k in range(0, len(seq), 2))]
    assert np.isfinite(errs).all() and np.mean(errs) < 33.0, errs


def test_cli_on_the_shared_folder(real_import, tmp_path, capsys):
    """`sg2loc eval --dataset DIR` on the imported real scene (ci preset, one window here;
    the paper-preset tables are in docs/datasets.md)."""
    from sg2loc.cli import main

    out, _ = real_import
    rc = main(["eval", "--dataset", str(out), "--lengths", "5", "--preset", "ci", "--max-sequences", "1",
               "--set", "refine.enabled=false", "--out", str(tmp_path / "r"), "--quiet", "--encoder", "simulated"])
    assert rc == 0
    res = json.loads((tmp_path / "r" / "results.json").read_text())
    assert res["lengths"]["5"]["sequences"] == 1

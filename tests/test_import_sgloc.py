"""SceneGraphLoc feature files (docs/datasets.md) -> PrecomputedEncoder, with the
3RScan rotated 16x9 token order, landscape patch annotations, ScanNet's natural 24x32 order,
numpy-integer Features3D keys, and the native features.npz."""

import json
import pickle
import warnings

import numpy as np
import pytest

from sg2loc.io.datasets import importers as I
from sg2loc.io.datasets import scan3r as R3
from sg2loc.io.datasets import sgloc as G
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.core.encoders import patch_majority

from scan3r_fixture import REF, RES, make_3rscan

D = 1536


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def rotated(landscape):
    """(9, 16, D) landscape grid -> the stored (144, D) order: the image turned 90° clockwise."""
    r = np.rot90(landscape, k=-1)  # == PIL ROTATE_270 == flip(transpose, 1)
    assert r.shape[:2] == (16, 9)
    return np.ascontiguousarray(r).reshape(144, -1)


def asym_anno():
    a = np.zeros((9, 16), np.int32)
    a[:, :5] = 6  # left: chair
    a[:4, 5:] = 7  # top right: table
    a[4:, 10:] = 1  # bottom right: floor
    return a


def write_files(files, scan, feats, annos, f3d=None, key_type=np.int32):
    (files / "Features2D" / "DinoV2_16_9_scan").mkdir(parents=True, exist_ok=True)
    (files / "patch_anno" / "patch_anno_16_9").mkdir(parents=True, exist_ok=True)
    with open(files / "Features2D" / "DinoV2_16_9_scan" / f"{scan}.pkl", "wb") as f:
        pickle.dump(feats, f)
    with open(files / "patch_anno" / "patch_anno_16_9" / f"{scan}.pkl", "wb") as f:
        pickle.dump(annos, f)
    if f3d is not None:
        (files / "Features3D" / "obj_dinov2_top10_l3").mkdir(parents=True, exist_ok=True)
        with open(files / "Features3D" / "obj_dinov2_top10_l3" / f"{scan}.pkl", "wb") as f:
            pickle.dump(f3d, f)


def test_rotated_3rscan_features_to_image_layout(tmp_path):
    rng = np.random.default_rng(0)
    land = unit(rng.normal(size=(9, 16, D)))
    write_files(tmp_path, "s", {"000000": rotated(land), "000001": np.rot90(land, k=-1).copy()},
                {"000000": asym_anno()})
    feats = G.load_patch_features(tmp_path, "s", "3rscan")
    assert feats["000000"].shape == (144, D) and feats["000001"].shape == (144, D)  # (16, 9, D) form too
    for k in feats:
        img = G.to_image(feats[k], "3rscan")
        assert np.allclose(img, land.reshape(144, D))  # row-major over the landscape 16 x 9 grid
    # through the encoder the localizer uses
    enc = G.encoder_from_files(tmp_path, "s", "3rscan", scene="s", seq="seq00")
    out = enc.encode(None, "s/seq00/000000")
    assert out.grid == (16, 9) and np.allclose(out.embeddings, land.reshape(144, D), atol=1e-6)


def test_patch_anno_landscape_and_object_prototypes(tmp_path):
    rng = np.random.default_rng(1)
    protos = {i: unit(rng.normal(size=D)) for i in (0, 1, 6, 7)}
    anno = asym_anno()
    land = np.stack([[protos[anno[r, c]] + 0.2 * unit(rng.normal(size=D)) for c in range(16)] for r in range(9)])
    write_files(tmp_path, "s", {"000000": rotated(land)}, {"000000": anno})
    annos = G.load_patch_anno(tmp_path, "s", "3rscan")
    assert annos["000000"].shape == (9, 16) and np.array_equal(annos["000000"], anno)
    feats = G.load_patch_features(tmp_path, "s", "3rscan")
    emb = G.object_embeddings_from_patches(feats, annos, "3rscan", [1, 6, 7, 9])
    for i in (1, 6, 7):
        assert float(emb[i] @ protos[i]) > 0.97
    assert not emb[9].any()  # never annotated: zero vector
    # the trap: using the stored (rotated) order as if it were the image order mixes objects
    wrong = {i: unit(feats["000000"][anno.ravel() == i].mean(0)) for i in (1, 6, 7)}
    assert min(float(wrong[i] @ protos[i]) for i in (1, 6, 7)) < 0.9


def test_rotated_annotation_rejected(tmp_path):
    write_files(tmp_path, "s", {}, {"000000": np.zeros((16, 9), np.int32)})
    with pytest.raises(I.DatasetError, match="landscape"):
        G.load_patch_anno(tmp_path, "s", "3rscan")


def test_scannet_features_natural_order(tmp_path):
    rng = np.random.default_rng(2)
    d = tmp_path / "features_2D" / "dinov2_24_32_s24" / "scene0131_00"
    d.mkdir(parents=True)
    grid = unit(rng.normal(size=(24, 32, 64)))
    np.save(d / "0.npy", grid.reshape(768, 64))
    np.save(d / "24.npy", grid.reshape(768, 64)[::-1].copy())
    feats = G.load_patch_features(tmp_path, "scene0131_00", "scannet")
    assert list(feats) == ["0", "24"]
    assert np.allclose(G.to_image(feats["0"], "scannet"), grid.reshape(768, 64))
    (tmp_path / "gt_patch_anno" / "patch_anno_24_32_s24").mkdir(parents=True)
    a0 = np.full((24, 32), 7, np.uint64)
    a24 = np.zeros((24, 32), np.uint64)
    a24[:12] = 9  # 50 % annotated: below the reference's 0.7 frame filter
    with open(tmp_path / "gt_patch_anno" / "patch_anno_24_32_s24" / "scene0131_00.pkl", "wb") as f:
        pickle.dump({"0": a0, "24": a24}, f)
    an = G.load_patch_anno(tmp_path, "scene0131_00", "scannet")
    assert [k for k, a in an.items() if G.annotated_fraction(a) > 0.7] == ["0"]
    enc = G.encoder_from_files(tmp_path, "scene0131_00", "scannet", scene="q", seq="seq00")
    assert set(enc.features) == {"q/seq00/000000", "q/seq00/000024"} and enc.grid == (32, 24)


@pytest.mark.parametrize("key_type", [np.int32, np.uint64])
def test_features3d_numpy_int_keys(tmp_path, key_type):
    rng = np.random.default_rng(3)
    v = {f: rng.normal(size=D).astype(np.float32) for f in ("000000", "000001")}
    f3d = {"obj_image_votes_topK": {key_type(1): ["000001", "000000"], key_type(2): ["000001"]},
           "obj_visual_emb": {key_type(1): v, key_type(2): {"000001": v["000001"]}}}
    write_files(tmp_path, "s", {}, {}, f3d)
    emb, votes = G.load_features3d(tmp_path, "s")
    assert set(emb) == {1, 2} and all(type(k) is int for k in emb) and votes[1] == ["000001", "000000"]
    out = G.object_embeddings_from_features3d(emb, votes, [1, 2, 3])
    assert np.allclose(out[1], unit((v["000000"] + v["000001"]) / 2), atol=1e-6)
    assert np.allclose(out[2], unit(v["000001"])) and not out[3].any() and out[3].shape == (D,)


def test_native_features_roundtrip(tmp_path):
    rng = np.random.default_rng(4)
    land = unit(rng.normal(size=(9, 16, 32)))
    seq = tmp_path / "sc" / "sequences" / "seq00"
    seq.mkdir(parents=True)
    G.write_native_features(seq, {"000003": rotated(land)}, "3rscan")
    feats, grid = G.read_native_features(seq)
    assert grid == (16, 9) and np.allclose(feats["000003"], land.reshape(144, 32))
    enc = G.native_encoder(tmp_path)
    out = enc.encode(None, "sc/seq00/000003")
    assert np.allclose(out.embeddings, land.reshape(144, 32), atol=1e-6)


def test_unreadable_pickle_is_one_line(tmp_path):
    (tmp_path / "Features2D" / "DinoV2_16_9_scan").mkdir(parents=True)
    (tmp_path / "Features2D" / "DinoV2_16_9_scan" / "s.pkl").write_bytes(b"not a pickle")
    with pytest.raises(I.DatasetError, match="unreadable pickle"):
        G.load_patch_features(tmp_path, "s", "3rscan")


def _scan_features(sd, protos, rng, Dm):
    """SceneGraphLoc-like features of one fixture scan's frames: each patch = its GT object's
    prototype + noise (the same prototypes in every scan), stored in the rotated order."""
    geom = R3.load_geometry(sd)
    proj = I.LabelProjector(geom.xyz, geom.faces, geom.instance, threads=1)
    K = R3.info_intrinsics(R3.read_info(sd / "sequence" / "_info.txt"))
    feats, annos = {}, {}
    for k in range(5):
        fid = f"{k:06d}"
        P = I.read_matrix(sd / "sequence" / f"frame-{fid}.pose.txt")
        if not np.all(np.isfinite(P)):
            continue
        ids, _ = patch_majority(proj.render(P, K), (16, 9))
        land = np.stack([protos[int(i)] + 0.3 * unit(rng.normal(size=Dm)) for i in ids]).reshape(9, 16, Dm)
        feats[fid] = rotated(land)
        annos[fid] = ids.reshape(9, 16)
    proj.close()
    return feats, annos


def _import_with_features(tmp_path, rescans=True):
    """A 3RScan fixture (reference + rescan) with SceneGraphLoc features made from the frames'
    GT objects, imported with patch-mean embeddings: each scan's map embeddings come from its
    own frames, and its queries are evaluated against the *other* scan's map."""
    root = make_3rscan(tmp_path / "src", n=5)
    rng = np.random.default_rng(5)
    Dm = 96
    ids = np.unique(R3.load_geometry(root / "scenes" / REF).instance).tolist()
    protos = {int(i): unit(rng.normal(size=Dm)) for i in [0] + ids}
    for scan in (REF, RES):
        feats, annos = _scan_features(root / "scenes" / scan, protos, rng, Dm)
        write_files(root / "files", scan, feats, annos)
    out = tmp_path / "native"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        R3.import_3rscan(root, out, scans=[REF], rescans=rescans, features=root / "files",
                         object_embeddings="patch-mean", min_frames=3)
    return out, Dm


def test_patch_mean_refuses_a_scan_evaluated_against_its_own_map(tmp_path):
    """Without its rescan, the reference's queries would be localised against the map whose
    embeddings were averaged from those very query patches: the import refuses, in one line."""
    with pytest.raises(I.DatasetError, match="own frames, which are also its queries") as e:
        _import_with_features(tmp_path, rescans=False)
    assert "\n" not in str(e.value) and REF in str(e.value)
    assert R3.own_map_scans([REF, RES], {RES: {"reference": REF, "reference_from_scan": np.eye(4)}}) == []
    assert R3.own_map_scans([REF], {RES: {"reference": REF, "reference_from_scan": np.eye(4)}}) == [REF]
    assert R3.own_map_scans([RES], {RES: {"reference": REF, "reference_from_scan": np.eye(4)}}) == [RES]


def test_import_3rscan_with_features_end_to_end(tmp_path):
    """After import, the precomputed encoder's top-1 object per patch (rescan queries against
    the reference's map, as evaluated) is the patch's GT object, i.e. features, annotations,
    map embeddings and keys line up."""
    out, Dm = _import_with_features(tmp_path)
    r = SampleRoot(out)
    sg = r.scene_graph(REF)
    assert sg.embeddings.shape[1] == Dm and "patch features" in sg.meta["embeddings"]
    assert r.scenes[RES].rescan_of == REF
    seq = r.scenes[RES].sequences[0]
    enc = G.native_encoder(out)
    s = r.sequence(RES, seq)
    # only objects the reference's own frames saw have a patch-mean embedding (the others are 0)
    seen = {int(i) for i, e in zip(sg.instance_ids, sg.embeddings) if np.linalg.norm(e) > 0}
    hits = total = 0
    for k in range(len(s)):
        f = s.frame(k)
        e = enc.encode(f, f"{RES}/{seq}/{f.frame_id}")
        ids, share = patch_majority(f.labels, (16, 9))
        top = sg.instance_ids[np.argmax(e.embeddings @ sg.embeddings.T, axis=1)]
        m = (ids > 0) & (share > 0.8) & np.isin(ids, list(seen))
        hits += int(np.sum(top[m] == ids[m]))
        total += int(m.sum())
    assert total > 100 and hits / total > 0.9


def test_eval_with_precomputed_features_and_grid_hint(tmp_path, capsys):
    """`eval --encoder precomputed` localizes with the stored features on their own grid;
    the simulated run takes the importer's patch_grid_hint (16x9 on 3RScan) by default; a
    --set grid that contradicts the stored features is a one-line error."""
    from sg2loc.cli import main

    from sg2loc.io.datasets.pairing import pairings

    out, _ = _import_with_features(tmp_path)
    # every scan's queries meet the other scan's map, never the one built from their own patches
    assert sorted((p.query_scene, p.map_scene) for p in pairings(SampleRoot(out))) == sorted([(REF, RES), (RES, REF)])
    common = ["eval", "--dataset", str(out), "--lengths", "3", "--preset", "ci", "--quiet",
              "--set", "refine.enabled=false"]
    assert main(common + ["--encoder", "precomputed", "--out", str(tmp_path / "pre")]) == 0
    res = json.loads((tmp_path / "pre" / "results.json").read_text())
    assert res["encoder"] == "precomputed" and res["patch_grid"] == [16, 9]
    assert (tmp_path / "pre" / "table.md").read_text().startswith("Encoder: precomputed (stored patch features).")
    assert res["lengths"]["3"]["sequences"] >= 1
    assert main(common + ["--encoder", "simulated", "--out", str(tmp_path / "sim")]) == 0
    assert "import hint" in capsys.readouterr().err
    res = json.loads((tmp_path / "sim" / "results.json").read_text())
    assert res["encoder"] == "simulated" and res["patch_grid"] == [16, 9]
    assert main(common + ["--encoder", "precomputed", "--set", "patch_grid=32,24", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "does not match the stored features' grid 16x9" in err and err.count("\n") == 1

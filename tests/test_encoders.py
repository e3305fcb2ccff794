import numpy as np
import pytest

from sg2loc.core.config import ObservationConfig
from sg2loc.core.encoders import (PrecomputedEncoder, SimulatedEncoder, SimulatedEncoderConfig,
                             patch_majority, to_image_layout)
from sg2loc.core.geometry import ray_bundle
from sg2loc.core.observation import prepare_frame, score_poses

from render_fixture import INTR, tiny_window


def test_rot90_layout_round_trip_3rscan_convention():
    """Regression for docs/reference.md, B1 (the 3RScan fixture convention): features are
    stored row-major over the image rotated 90° clockwise (16 rows x 9 cols); converting them
    must give the raw landscape layout (9 rows x 16 cols) for *every* array, labels and
    similarities alike."""
    img = np.arange(144).reshape(9, 16)          # patch ids in image layout
    rotated = np.rot90(img, k=-1)                # 90° clockwise: 16 rows x 9 cols
    assert rotated.shape == (16, 9) and rotated[0, 0] == img[8, 0]
    feats = np.eye(144, dtype=np.float32)[rotated.ravel()]  # feature row i identifies its patch
    back = to_image_layout(feats, (16, 9), "rot90cw")
    assert np.array_equal(back.argmax(1), img.ravel())
    assert np.array_equal(to_image_layout(feats, (16, 9), "image"), feats)
    with pytest.raises(ValueError):
        to_image_layout(feats, (16, 9), "sideways")


def test_rotated_features_score_like_image_layout(tiny_scene):
    """The semantic score at GT is identical whether features arrive rotated or not."""
    win = tiny_window(tiny_scene, 2)
    f = win.frames[1]
    sim = SimulatedEncoder(tiny_scene, (16, 9), SimulatedEncoderConfig(accuracy=1.0, noise=0.0)).encode(f, "k")
    rot = np.rot90(sim.embeddings.reshape(9, 16, -1), k=-1).reshape(144, -1)
    pre = PrecomputedEncoder({"k": rot}, (16, 9), layout="rot90cw").encode(f, "k")
    b = ray_bundle(INTR, 10, (16, 9))
    cfg = ObservationConfig(lambda_depth=0, lambda_rgb=0)
    gt = win.gt(1)[None]
    scores = []
    for e in (sim, pre):
        obs = prepare_frame(e, tiny_scene.embeddings, b, f.rgb, None, None, cfg)
        scores.append(score_poses(tiny_scene.caster, gt, obs, cfg, len(tiny_scene.objects))[0].semantic[0])
    assert scores[0] == pytest.approx(scores[1], abs=1e-6)
    assert scores[0] > 1.5  # a perfect encoder at the GT pose nearly reaches the maximum 2
    # A feature grid taken in the wrong layout scores much worse (what B1 did on ScanNet).
    wrong = PrecomputedEncoder({"k": rot}, (16, 9), layout="image").encode(f, "k")
    obs = prepare_frame(wrong, tiny_scene.embeddings, b, f.rgb, None, None, cfg)
    bad = score_poses(tiny_scene.caster, gt, obs, cfg, len(tiny_scene.objects))[0].semantic[0]
    assert bad < scores[0] - 0.3


def test_patch_majority():
    lab = np.zeros((4, 8), np.int32)
    lab[:, :4] = 7
    lab[:3, 4:] = 9
    ids, share = patch_majority(lab, (2, 1))
    assert ids.tolist() == [7, 9] and share.tolist() == [1.0, 0.75]


def test_simulated_encoder_accuracy_confusion_and_determinism(tiny_scene):
    win = tiny_window(tiny_scene, 2)
    f = win.frames[0]
    enc = SimulatedEncoder(tiny_scene, (16, 9), SimulatedEncoderConfig(accuracy=0.6, seed=3))
    a, b = enc.encode(f, "x"), enc.encode(f, "x")
    assert np.array_equal(a.embeddings, b.embeddings)  # reproducible per frame key
    c = enc.encode(f, "y")
    assert not np.array_equal(a.embeddings, c.embeddings)
    # Over many frames the top-1 object is the true one ~accuracy of the time.
    idx = tiny_scene.index_of_id
    hits = total = 0
    for key in range(60):
        e = enc.encode(f, f"k{key}")
        pred = (e.embeddings @ tiny_scene.embeddings.T).argmax(1)
        for p in np.flatnonzero(e.valid):
            total += 1
            hits += pred[p] == idx[int(e.true_ids[p])]
    assert 0.5 < hits / total < 0.72
    # Patches without a map object get no embedding.
    lab = np.zeros_like(f.labels)
    from dataclasses import replace
    empty = enc.encode(replace(f, labels=lab), "z")
    assert not empty.valid.any()


def test_same_class_confusion(tiny_scene):
    """Wrong patches prefer objects of the same class (the 4 walls here)."""
    win = tiny_window(tiny_scene, 1)
    f = win.frames[0]
    enc = SimulatedEncoder(tiny_scene, (16, 9), SimulatedEncoderConfig(accuracy=0.0, same_class_share=1.0, noise=0.0))
    e = enc.encode(f, "w")
    labels = np.array(tiny_scene.labels())
    pred = (e.embeddings @ tiny_scene.embeddings.T).argmax(1)
    walls = [p for p in np.flatnonzero(e.valid) if labels[tiny_scene.index_of_id[int(e.true_ids[p])]] == "wall"]
    assert walls
    for p in walls:
        assert labels[pred[p]] == "wall" and tiny_scene.instance_ids[pred[p]] != e.true_ids[p]


# ------------------------------------------------------------------------------------------
# Cross-temporal queries: the encoder aims at the objects as the query's scan shows them


def _sample_rescan():
    from sg2loc.io.datasets.native import SampleRoot, default_root
    from sg2loc.io.datasets.pairing import pairings

    root = SampleRoot(default_root())
    pr = pairings(root, ["studio_rescan"])[0]
    return root, pr, root.scene_graph("studio"), root.scene_graph("studio_rescan")


def test_rescan_patches_aim_at_the_rescans_embeddings():
    """A perfect encoder's patch of an object both scans hold is the rescan's (perturbed)
    vector, not the map's; an object the map lacks still goes to some map object."""
    root, pr, studio, rescan = _sample_rescan()
    f = root.sequence("studio_rescan", "seq0").frame(0)
    perfect = SimulatedEncoderConfig(accuracy=1.0, noise=0.0)
    e = SimulatedEncoder(studio, (16, 9), perfect, seen=rescan).encode(f, "k")
    v = np.flatnonzero(e.valid)
    in_map = np.array([int(i) in studio.index_of_id for i in e.true_ids[v]])
    assert in_map.any() and (~in_map).any()  # the rescan's new objects (38, 39, 40) are in view
    shared = v[in_map]
    want = rescan.embeddings[[rescan.index_of_id[int(i)] for i in e.true_ids[shared]]]
    np.testing.assert_allclose(e.embeddings[shared], want, atol=1e-6)
    cos_map = np.sum(e.embeddings[shared] * studio.embeddings[[studio.index_of_id[int(i)] for i in e.true_ids[shared]]], 1)
    assert np.all(cos_map < 0.98)  # 0.97: the map holds another scan's vector
    absent = v[~in_map]
    sims = e.embeddings[absent] @ studio.embeddings.T
    np.testing.assert_allclose(sims.max(1), 1.0, atol=1e-5)  # exactly some map object (a confusion)
    # same scan: passing the map as its own view changes nothing, bit for bit
    cfg = SimulatedEncoderConfig(seed=4)
    a = SimulatedEncoder(studio, (16, 9), cfg).encode(f, "k2")
    b = SimulatedEncoder(studio, (16, 9), cfg, seen=studio).encode(f, "k2")
    assert np.array_equal(a.embeddings, b.embeddings) and np.array_equal(a.valid, b.valid)
    with pytest.raises(ValueError, match="needs the query's scene graph"):
        SimulatedEncoder(studio, (16, 9), cfg, match_ids=False)


def _captured_encoder(monkeypatch, module):
    """Replace ``module.Localizer`` by one that records the encoder it is given and stops."""
    got = {}

    class Stop(Exception):
        pass

    class Capture:
        def __init__(self, scene, window, encoder, cfg):
            got.update(scene=scene, window=window, encoder=encoder)
            raise Stop

    monkeypatch.setattr(module, "Localizer", Capture)
    return got, Stop


def test_evaluation_and_cli_give_a_rescan_query_its_own_objects(monkeypatch):
    """run_window (every engine) and `sg2loc localize` build the rescan query's encoder with
    the rescan's own scene graph; a same-scan window keeps the plain map encoder."""
    import sg2loc.experiments.evaluate as ev
    import sg2loc.core.localizer as lz
    from sg2loc.cli import main
    from sg2loc.core.config import preset
    from sg2loc.experiments.windows import SimulatedEncoderFactory

    root, pr, studio, rescan = _sample_rescan()
    cfg = preset("ci")
    enc_cfg = SimulatedEncoderConfig(seed=cfg.seed)
    got, Stop = _captured_encoder(monkeypatch, ev)
    with pytest.raises(Stop):
        ev.run_window(root, ev.WindowTask(pr, "seq0", 0, 2), cfg, SimulatedEncoderFactory(enc_cfg))
    w = got["window"]
    want = SimulatedEncoder(studio, tuple(cfg.patch_grid), enc_cfg, seen=rescan).encode(w.frames[0], w.keys[0])
    old = SimulatedEncoder(studio, tuple(cfg.patch_grid), enc_cfg).encode(w.frames[0], w.keys[0])
    out = got["encoder"].encode(w.frames[0], w.keys[0])
    assert np.array_equal(out.embeddings, want.embeddings) and not np.array_equal(out.embeddings, old.embeddings)
    own = ev.pairings(root, ["office"])[0]
    with pytest.raises(Stop):
        ev.run_window(root, ev.WindowTask(own, "seq0", 0, 2), cfg, SimulatedEncoderFactory(enc_cfg))
    assert got["encoder"].seen is None

    got, Stop = _captured_encoder(monkeypatch, lz)
    with pytest.raises(Stop):
        main(["localize", "--scene", "studio_rescan", "--length", "2", "--preset", "ci", "--encoder", "simulated"])
    w = got["window"]
    want = SimulatedEncoder(studio, tuple(cfg.patch_grid), enc_cfg, seen=rescan).encode(w.frames[1], w.keys[1])
    assert np.array_equal(got["encoder"].encode(w.frames[1], w.keys[1]).embeddings, want.embeddings)
    with pytest.raises(Stop):
        main(["localize", "--scene", "studio_rescan", "--own-map", "--length", "2", "--preset", "ci", "--encoder", "simulated"])
    assert got["encoder"].seen is None


# ------------------------------------------------------------------------------------------
# errors="structured": regions of one look-alike object, as the learned encoder's errors


def _old_independent_encode(enc, frame, key):
    """A frozen copy of the independent mode's algorithm before errors="structured" existed."""
    import zlib
    from sg2loc.core.encoders import patch_majority
    c = enc.config
    rng = np.random.default_rng([c.seed, zlib.crc32(key.encode())])
    ids, share = patch_majority(frame.labels, enc.grid)
    P, D = len(ids), enc._emb.shape[1]
    O = len(enc._emb)
    valid = (ids > 0) & (share >= c.min_share)
    target, own = np.full(P, -1, np.int64), np.full(P, -1, np.int64)
    u_correct, u_same, u_pick, noise = rng.random(P), rng.random(P), rng.random(P), rng.normal(size=(P, D))
    for p in np.flatnonzero(valid):
        true = enc._index.get(int(ids[p]), -1) if enc.match_ids else -1
        s = -1 if enc.seen is None else enc._seen_index.get(int(ids[p]), -1)
        present = true >= 0 if enc.match_ids else s >= 0
        if present and u_correct[p] < c.accuracy:
            if s >= 0:
                own[p] = s
            else:
                target[p] = true
            continue
        if true >= 0:
            same = np.flatnonzero((enc._labels == enc._labels[true]) & (np.arange(O) != true))
            others = np.flatnonzero(np.arange(O) != true)
        elif present:
            same = np.flatnonzero(enc._labels == enc._seen_labels[s])
            others = np.arange(O)
        else:
            same, others = np.array([], np.int64), np.arange(O)
        pool = same if (len(same) and u_same[p] < c.same_class_share) else others
        if len(pool) == 0:
            continue
        target[p] = pool[min(int(u_pick[p] * len(pool)), len(pool) - 1)]
    emb = np.zeros((P, D), np.float32)
    v = (target >= 0) | (own >= 0)
    aim = enc._emb[np.maximum(target, 0)]
    if enc.seen is not None:
        aim = np.where((own >= 0)[:, None], enc._seen_emb[np.maximum(own, 0)], aim)
    e = aim[v] + c.noise * noise[v] / np.sqrt(D)
    emb[v] = e / np.linalg.norm(e, axis=1, keepdims=True)
    return emb, v, np.where(valid, ids, 0).astype(np.int32)


def test_default_error_mode_is_bit_identical_to_the_old_algorithm():
    root, pr, studio, rescan = _sample_rescan()
    seq = root.sequence("studio_rescan", "seq0")
    assert SimulatedEncoderConfig().errors == "independent"
    for cfg in (SimulatedEncoderConfig(), SimulatedEncoderConfig(accuracy=0.3, same_class_share=0.9, noise=0.5, seed=2)):
        for enc in (SimulatedEncoder(studio, (16, 9), cfg), SimulatedEncoder(studio, (16, 9), cfg, seen=rescan),
                    SimulatedEncoder(studio, (16, 9), cfg, seen=rescan, match_ids=False)):
            for k in (0, 9):
                got = enc.encode(seq.frame(k), f"q/{k}")
                emb, v, ids = _old_independent_encode(enc, seq.frame(k), f"q/{k}")
                assert np.array_equal(got.embeddings, emb) and np.array_equal(got.valid, v)
                assert np.array_equal(got.true_ids, ids) and got.confidence is None


def _error_structure(scene, cfg, frames, n_keys):
    """-> (accuracy, marginal error, P(4-neighbour wrong | wrong), P(same wrong object | both wrong))."""
    idx = scene.index_of_id
    wrong_n = lab_n = pw = pww = same = 0
    for f in frames:
        enc = SimulatedEncoder(scene, (16, 9), cfg)
        for key in range(n_keys):
            e = enc.encode(f, f"k{key}")
            if key == 0:
                gt = np.array([idx.get(int(i), -1) if i else -1 for i in e.true_ids])
            gt = np.where(e.valid, gt, -1)
            pred = np.where(e.valid, (e.embeddings @ scene.embeddings.T).argmax(1), -1)
            lab, wrong = gt >= 0, (gt >= 0) & (pred != gt)
            lab_n, wrong_n = lab_n + lab.sum(), wrong_n + wrong.sum()
            L, W, Pr = lab.reshape(9, 16), wrong.reshape(9, 16), pred.reshape(9, 16)
            for a, b in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
                for x, y in ((a, b), (b, a)):
                    both = L[x] & L[y] & W[x]
                    pw, pww = pw + both.sum(), pww + (both & W[y]).sum()
                    same += (both & W[y] & (Pr[x] == Pr[y])).sum()
    return 1 - wrong_n / lab_n, wrong_n / lab_n, pww / pw, same / max(pww, 1)


def test_structured_errors_keep_the_accuracy_and_come_in_regions(tiny_scene):
    frames = tiny_window(tiny_scene, 2).frames
    for acc in (0.3, 0.75):
        s_acc, s_err, s_nb, s_same = _error_structure(
            tiny_scene, SimulatedEncoderConfig(accuracy=acc, noise=0.0, errors="structured", seed=1), frames, 60)
        i_acc, i_err, i_nb, i_same = _error_structure(
            tiny_scene, SimulatedEncoderConfig(accuracy=acc, noise=0.0, seed=1), frames, 60)
        assert abs(s_acc - acc) < 0.04 and abs(i_acc - acc) < 0.04
        # a wrong patch's neighbour is wrong far more often than any patch, and on the same
        # wrong object; the independent mode's neighbours are wrong at the marginal rate
        assert s_nb > s_err + 0.25 * (1 - s_err) and s_same > 0.7
        assert abs(i_nb - i_err) < 0.04 and i_same < 0.5


def test_structured_look_alike_mistakes_are_confident(tiny_scene):
    """Wrong regions aimed at a same-class object carry ``noise``; random ones ``unsure_noise``."""
    f = tiny_window(tiny_scene, 1).frames[0]
    labels = np.array(tiny_scene.labels())
    cfg = SimulatedEncoderConfig(accuracy=0.0, same_class_share=1.0, noise=0.0, unsure_noise=1.0, errors="structured")
    e = SimulatedEncoder(tiny_scene, (16, 9), cfg).encode(f, "w")
    cos = e.embeddings @ tiny_scene.embeddings.T
    pred = cos.argmax(1)
    walls = [p for p in np.flatnonzero(e.valid) if labels[tiny_scene.index_of_id[int(e.true_ids[p])]] == "wall"]
    assert walls
    for p in walls:  # another wall, exactly its embedding (confident)
        assert labels[pred[p]] == "wall" and tiny_scene.instance_ids[pred[p]] != e.true_ids[p]
        assert cos[p, pred[p]] > 1 - 1e-5
    lone = [p for p in np.flatnonzero(e.valid) if (labels == labels[tiny_scene.index_of_id[int(e.true_ids[p])]]).sum() == 1]
    if lone:  # a class with one object: a random wrong object, a noisy embedding
        assert np.median(cos[lone].max(1)) < 0.9


@pytest.mark.parametrize("bad", [dict(errors="blobs"), dict(region_share=1.5), dict(region_coverage=0.0),
                                 dict(lookalike_share=-0.1), dict(unsure_noise=-1.0)])
def test_structured_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="encoder "):
        SimulatedEncoderConfig(**bad)

"""The learned per-map patch encoder (sg2loc/learned): training from the map alone beats
chance on held-out renders, never reads labels or poses, caches by map content, and rejects
bad inputs with one-line errors."""

import ast
import dataclasses
import inspect
import time
from dataclasses import replace

import numpy as np
import pytest

from sg2loc.io.datasets.native import Frame, SampleRoot, default_root
from sg2loc.learned import LearnedEncoder, LearnedEncoderConfig, load_or_train, preset, train_encoder
from sg2loc.learned import config as config_module
from sg2loc.learned.encoder import cache_key, map_content_hash
from sg2loc.learned.views import training_camera

GRID = (16, 9)
SCENE = "symmetric"


@pytest.fixture(scope="module")
def root():
    return SampleRoot(default_root())


@pytest.fixture(scope="module")
def scene(root):
    return root.scene_graph(SCENE)


@pytest.fixture(scope="module")
def camera(root):
    return root.sequence(SCENE, "seq0").intrinsics


@pytest.fixture(scope="module")
def trained(tmp_path_factory, scene, camera):
    """One tiny training run (a few seconds), cached in a temporary folder."""
    cache = tmp_path_factory.mktemp("learned_cache")
    calls = []
    enc = load_or_train(scene, GRID, preset("tiny"), cache, progress=lambda *a: calls.append(a), camera=camera)
    return enc, cache, calls


def test_tiny_training_beats_chance_on_held_out_renders(trained, scene, camera):
    enc, _, calls = trained
    assert not enc.report.loaded and enc.report.path.is_file()
    assert {c[0] for c in calls} == {"render", "train"}  # progress reported for both stages
    assert calls[-1] == ("train", preset("tiny").steps, preset("tiny").steps)
    # Chance: always answering the most frequent object of fresh renders of this map.
    from sg2loc.learned.views import make_views

    cfg = preset("tiny")
    views = make_views(scene, 40, training_camera(GRID, cfg, camera), GRID, cfg, np.random.default_rng(99))
    lab = views.labels[views.labels < len(scene.objects)]
    chance = np.bincount(lab).max() / len(lab)
    assert enc.report.held_out_accuracy > chance + 0.15, (enc.report.held_out_accuracy, chance)


def _frame(root, k=3):
    return root.sequence(SCENE, "seq0").frame(k)


def test_encoder_never_reads_labels_or_pose(trained, root):
    """Honesty: the same RGB and depth give the same output whatever labels / poses say."""
    enc, _, _ = trained
    f = _frame(root)
    a = enc.encode(f, "k")
    blind = Frame(frame_id=f.frame_id, rgb=f.rgb, depth=f.depth, labels=None, world_from_cam_gt=None,
                  odom_from_cam=np.eye(4))
    lies = Frame(frame_id="other", rgb=f.rgb, depth=f.depth, labels=np.zeros_like(f.labels) + 7,
                 world_from_cam_gt=np.diag([1.0, -1, -1, 1]), odom_from_cam=np.eye(4) * 2)
    for g in (blind, lies):
        b = enc.encode(g, "another key")
        assert np.array_equal(a.embeddings, b.embeddings) and np.array_equal(a.valid, b.valid)
    assert a.embeddings.shape == (GRID[0] * GRID[1], scene_dim(enc)) and a.embeddings.dtype == np.float32
    n = np.linalg.norm(a.embeddings[a.valid], axis=1)
    assert np.allclose(n, 1.0, atol=1e-5) and not a.embeddings[~a.valid].any()
    # The paper's top-1 rule picks the object the network ranks first.
    sims = a.embeddings @ enc.scene.embeddings.T
    assert np.array_equal(sims.argmax(1)[a.valid], a.pred_index[a.valid])


def scene_dim(enc):
    return enc.scene.embeddings.shape[1]


def test_cache_round_trip_is_fast_and_identical(trained, scene, camera, root):
    enc, cache, _ = trained
    t = time.perf_counter()
    again = load_or_train(scene, GRID, preset("tiny"), cache, camera=camera)
    assert again.report.loaded and time.perf_counter() - t < 5.0  # generous: shared CI machine
    f = _frame(root, 10)
    a, b = enc.encode(f, "k"), again.encode(f, "k")
    assert np.array_equal(a.embeddings, b.embeddings) and np.array_equal(a.valid, b.valid)
    assert enc.report.path.stat().st_size < 1_000_000


def test_map_change_invalidates_the_cache(trained, scene, camera):
    enc, cache, _ = trained
    cfg = preset("tiny")
    o = scene.objects[0]
    changed = replace(scene, objects=[dataclasses.replace(o, colors=(o.colors // 2).astype(np.uint8))]
                      + scene.objects[1:])
    assert map_content_hash(changed) != map_content_hash(scene)
    intr = training_camera(GRID, cfg, camera)
    assert cache_key(changed, GRID, cfg, intr) != cache_key(scene, GRID, cfg, intr)
    assert cache_key(scene, GRID, replace(cfg, seed=1), intr) != cache_key(scene, GRID, cfg, intr)
    with pytest.raises(ValueError, match="another map") as e:
        LearnedEncoder.load(enc.report.path, changed)
    assert "\n" not in str(e.value)


def test_bad_inputs_give_one_line_errors(trained, root, tmp_path, scene):
    enc, _, _ = trained
    f = _frame(root)
    small = Frame(f.frame_id, np.ascontiguousarray(f.rgb[::2, ::2]), f.depth, None, None, f.odom_from_cam)
    assert enc.encode(small, "k").embeddings.shape[0] == GRID[0] * GRID[1]  # other sizes are resized
    bad = [
        Frame(f.frame_id, f.rgb[:, :, 0], f.depth, None, None, f.odom_from_cam),  # gray
        Frame(f.frame_id, f.rgb.astype(np.float32), f.depth, None, None, f.odom_from_cam),  # float
        Frame(f.frame_id, f.rgb[:, :200], f.depth, None, None, f.odom_from_cam),  # another aspect
    ]
    # An RGB-D encoder (untrained: only its input checks run) also checks the depth.
    from sg2loc.learned.train import build_net

    cfg_d = replace(enc.config, use_depth=True)
    rgbd = LearnedEncoder(scene, GRID, build_net(len(scene.objects), GRID, enc.input_size, cfg_d), cfg_d, enc.camera)
    assert rgbd.encode(f, "k").valid.shape == (GRID[0] * GRID[1],)
    mm = Frame(f.frame_id, f.rgb, (f.depth * 1000).astype(np.uint16), None, None, f.odom_from_cam)  # mm ints
    for e_, b in [(enc, b) for b in bad] + [(rgbd, mm)]:
        with pytest.raises(ValueError) as e:
            e_.encode(b, "scene/seq/7")
        assert "\n" not in str(e.value) and "scene/seq/7" in str(e.value)
    for kw in ({"grid": (0, 9)}, {"grid": "x"}):
        with pytest.raises(ValueError, match="patch grid"):
            load_or_train(scene, kw["grid"], preset("tiny"), tmp_path)
    with pytest.raises(ValueError, match="learned encoder config"):
        load_or_train(scene, GRID, replace(preset("tiny"), steps=0), tmp_path)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a learned encoder file") as e:
        LearnedEncoder.load(junk, scene)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="unknown field"):
        LearnedEncoderConfig.from_dict({"nope": 1})


def test_training_is_deterministic_given_a_seed(scene, camera):
    cfg = replace(preset("tiny"), n_views=16, n_holdout=0, steps=4, batch_size=4)
    a = train_encoder(scene, GRID, cfg, camera).net.state_dict()
    b = train_encoder(scene, GRID, cfg, camera).net.state_dict()
    assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)


def test_every_config_field_is_documented():
    tree = ast.parse(inspect.getsource(config_module))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "LearnedEncoderConfig")
    documented = set()
    body = cls.body
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            documented.add(a.target.id)
    names = {f.name for f in dataclasses.fields(LearnedEncoderConfig)}
    assert names - documented == set()


def test_encoder_by_scene_dispatches_on_the_key(trained, root):
    from sg2loc.learned import EncoderByScene

    enc, _, _ = trained
    both = EncoderByScene({SCENE: enc})
    f = _frame(root)
    assert np.array_equal(both.encode(f, f"{SCENE}/seq0/3").embeddings, enc.encode(f, "k").embeddings)
    assert both.grid == GRID
    with pytest.raises(KeyError, match="no learned encoder for query scene 'office'"):
        both.encode(f, "office/seq0/3")


def test_pasted_occluders_label_what_they_cover_none_and_leave_the_rest():
    """train.paste_occluders: on the views it picks, covered pixels become unknown (-1) and the
    patch labels follow the ray casts' rule on the new ids; other views are untouched; the
    inputs are not modified; and ``occluders=0`` (the default) keeps the old cache key."""
    from sg2loc.core.encoders import patch_majority
    from sg2loc.learned.train import paste_occluders

    grid, O = (8, 6), 5
    rng0 = np.random.default_rng(3)
    ids = np.repeat(np.repeat(rng0.integers(0, O, (12, 6, 8)), 8, axis=1), 8, axis=2).astype(np.int16)  # 48x64
    labels = np.stack([patch_majority(i.astype(np.int32), grid)[0] for i in ids]).astype(np.int64)
    ids0, labels0 = ids.copy(), labels.copy()
    new_ids, new_lab = paste_occluders(ids, labels, np.random.default_rng(1), 0.5, grid, O)
    assert np.array_equal(ids, ids0) and np.array_equal(labels, labels0)
    hit = (new_ids < 0).any((1, 2))
    assert 2 <= hit.sum() <= 10
    assert np.array_equal(new_ids[~hit], ids[~hit]) and np.array_equal(new_lab[~hit], labels[~hit])
    for i in np.flatnonzero(hit):
        cover = (new_ids[i] < 0).reshape(6, 8, 8, 8).mean((1, 3)).reshape(-1)  # share of each patch
        assert np.all(new_lab[i][cover > 0.5] == O)
        assert np.array_equal(new_lab[i][cover == 0], labels[i][cover == 0])
    again = paste_occluders(ids, labels, np.random.default_rng(1), 0.5, grid, O)
    assert np.array_equal(again[0], new_ids) and np.array_equal(again[1], new_lab)
    assert LearnedEncoderConfig().weights_dict() == {k: v for k, v in LearnedEncoderConfig().to_dict().items()
                                                    if k not in config_module.LATER_FIELDS}
    assert "occluders" in replace(LearnedEncoderConfig(), occluders=0.3).weights_dict()


def test_relative_depth_is_scale_free_local_and_zero_where_invalid():
    """train.relative_depth (``depth_input="relative"``): a box in front of a wall reads
    negative and the wall about zero; multiplying every depth by a constant changes nothing;
    invalid pixels are 0; the field is keyed only away from its earlier value ("metric")."""
    from sg2loc.learned.train import prepare_input, relative_depth

    d = np.full((48, 64), 3.0, np.float32)
    d[16:32, 24:40] = 2.0  # a box 1 m in front of the wall
    d[44:, :] = 0.0        # a hole
    r = relative_depth(d, d > 0)
    assert r[24, 32] < -0.4 and abs(r[4, 4]) < 0.25 and np.all(r[44:] == 0) and np.abs(r).max() <= 1.0
    np.testing.assert_allclose(relative_depth(2.5 * d, d > 0), r, atol=1e-5)
    rgb = np.full((48, 64, 3), 128, np.uint8)
    x = prepare_input(rgb, d, replace(LearnedEncoderConfig(), use_depth=True, depth_input="relative"))
    assert x.shape == (5, 48, 64) and np.array_equal(x[3], r) and np.array_equal(x[4], (d > 0).astype(np.float32))
    assert "depth_input" not in LearnedEncoderConfig().weights_dict()
    assert replace(LearnedEncoderConfig(), use_depth=True, depth_input="relative").weights_dict()["depth_input"] == "relative"
    with pytest.raises(ValueError, match="depth_input must be"):
        replace(LearnedEncoderConfig(), depth_input="log").validate()


def test_supersampled_renders_are_downsampled_like_photos(scene, camera):
    """views.render_views(supersample=2) equals the 2x render resampled by the photos' own
    functions (area-mean RGB, hole-aware depth), labels from the fine object ids; the
    default (1) keeps the old cache key, another value is a new one."""
    from sg2loc.learned.views import render_views, resize_depth, resize_rgb, sample_poses

    cfg = preset("tiny")
    intr = training_camera(GRID, cfg, camera)
    W, H = intr.width, intr.height
    poses = sample_poses(scene, 6, np.random.default_rng(5), cfg)
    got, hf = render_views(scene, poses, intr, GRID, supersample=2)
    fine, hf_fine = render_views(scene, poses, intr.scaled(2 * W, 2 * H), GRID)
    assert got.rgb.shape == (6, H, W, 3) and got.ids.shape == (6, H, W)
    assert np.array_equal(hf, hf_fine) and np.array_equal(got.labels, fine.labels)
    assert np.array_equal(got.ids, fine.ids[:, 1::2, 1::2])
    for k in range(6):
        assert np.array_equal(got.rgb[k], resize_rgb(fine.rgb[k], (W, H)))
        assert np.allclose(got.depth[k], resize_depth(fine.depth[k], (W, H)), atol=1e-5)
    mean_n = fine.normals.astype(np.float32).reshape(6, H, 2, W, 2, 3).mean((2, 4))
    mean_n *= 127 / np.maximum(np.linalg.norm(mean_n, axis=-1, keepdims=True), 1e-6)
    assert np.abs(got.normals.astype(np.float32) - mean_n).max() <= 3  # int8 rounding of the fine ones
    plain, _ = render_views(scene, poses, intr, GRID)
    assert not np.array_equal(plain.labels, got.labels) or not np.array_equal(plain.rgb, got.rgb)
    assert "render_supersample" not in LearnedEncoderConfig().weights_dict()
    two = replace(LearnedEncoderConfig(), render_supersample=2)
    assert two.weights_dict()["render_supersample"] == 2 and cache_key(scene, GRID, two, intr) != cache_key(scene, GRID, LearnedEncoderConfig(), intr)


def test_shipped_encoders_are_what_save_writes_now(root, tmp_path):
    """A shipped sample encoder, loaded and saved again, is byte-identical to the shipped file:
    the stored config record leaves fields added later out at their defaults, so `samples
    build` (the same training, bit-identical weights) reproduces the shipped files."""
    import json
    from pathlib import Path

    files = sorted(Path(default_root()).glob("*/map/encoders/*.npz"))
    assert len(files) == 8  # two networks (seeds 0 and 1) for each of the four maps
    for f in files:
        with np.load(f) as z:
            meta = json.loads(bytes(z["meta"]))
        assert not {"render_supersample", "ensemble", "depth_members"} & set(meta["config"])
        enc = LearnedEncoder.load(f, root.scene_graph(meta["map"]))
        assert enc.config.ensemble == 1 and len(enc.nets) == 1
        enc.save(tmp_path / f.name, meta["key"])
        assert (tmp_path / f.name).read_bytes() == f.read_bytes(), f.name


def test_an_ensemble_averages_its_members_which_are_the_single_network_files(trained, scene, camera, root):
    """ensemble=2: members with seeds 0 and 1, each cached as an ordinary single-network file
    (member 0 is the fixture's file, key unchanged), softmax outputs averaged."""
    enc, cache, _ = trained
    cfg = replace(preset("tiny"), ensemble=2)
    intr = training_camera(GRID, cfg, camera)
    assert cache_key(scene, GRID, replace(cfg, ensemble=1), intr) == cache_key(scene, GRID, preset("tiny"), intr)
    calls = []
    ens = load_or_train(scene, GRID, cfg, cache, camera=camera, progress=lambda *a: calls.append(a))
    assert len(ens.nets) == 2 and not ens.report.loaded  # member 1 was trained now
    assert {c[0] for c in calls} == {"render 2/2", "train 2/2"}  # member 0 was loaded
    assert ens.member_reports[0].loaded and ens.member_reports[0].path == enc.report.path
    one = load_or_train(scene, GRID, replace(preset("tiny"), seed=1), cache, camera=camera)
    assert one.report.loaded and one.report.path == ens.member_reports[1].path
    f = _frame(root, 10)
    p = ens.probabilities(f, "k")
    want = (enc.probabilities(f, "k") + one.probabilities(f, "k")) / 2
    assert np.allclose(p, want, atol=1e-6) and not np.allclose(p, enc.probabilities(f, "k"), atol=1e-3)
    assert np.allclose(p.sum(1), 1.0, atol=1e-5)
    again = load_or_train(scene, GRID, cfg, cache, camera=camera)
    assert again.report.loaded and np.array_equal(again.encode(f, "k").embeddings, ens.encode(f, "k").embeddings)
    # The encoder still reads RGB only: frames without labels and pose give the same output.
    bare = replace(f, labels=None, world_from_cam_gt=None, odom_from_cam=np.eye(4))
    assert np.array_equal(ens.encode(bare, "k").embeddings, ens.encode(f, "k").embeddings)
    with pytest.raises(ValueError, match="members' files"):
        ens.save(cache / "x.npz", "k")
    with pytest.raises(ValueError, match="ensemble must be in 1..8") as e:
        replace(preset("tiny"), ensemble=0).validate()
    assert "\n" not in str(e.value)


def test_a_depth_member_sees_relative_depth_and_the_rgb_member_ignores_depth(trained, scene, camera, root):
    """``depth_members=1``: member 0 is the plain RGB network (the fixture's file), member 1 a
    relative-depth network cached under its own single-network key; the ensemble feeds each
    its own input, so it averages what each gives alone; without depth it still runs."""
    enc, cache, _ = trained
    cfg = replace(preset("tiny"), ensemble=2, depth_members=1)
    m0, m1 = cfg.members()
    assert m0 == preset("tiny") and (m1.use_depth, m1.depth_input, m1.seed, m1.depth_members) == (True, "relative", 1, 0)
    assert cfg.weights_dict() == preset("tiny").weights_dict()
    ens = load_or_train(scene, GRID, cfg, cache, camera=camera)
    assert ens.member_reports[0].path == enc.report.path and [c.use_depth for c in ens.net_configs] == [False, True]
    alone = load_or_train(scene, GRID, m1, cache, camera=camera)
    assert alone.report.loaded and alone.report.path == ens.member_reports[1].path
    f = _frame(root, 10)
    want = (enc.probabilities(f, "k") + alone.probabilities(f, "k")) / 2
    assert np.allclose(ens.probabilities(f, "k"), want, atol=1e-6)
    flat = replace(f, depth=np.full_like(f.depth, 2.0))  # depth changes only the depth member
    assert np.array_equal(enc.probabilities(flat, "k"), enc.probabilities(f, "k"))
    assert not np.allclose(alone.probabilities(flat, "k"), alone.probabilities(f, "k"), atol=1e-4)
    assert np.allclose(ens.probabilities(replace(f, depth=None), "k").sum(1), 1.0, atol=1e-5)
    # member 0 always reads RGB only, and relative depth needs the depth input: one-line errors
    for bad, msg in (({"depth_members": 1}, "depth_members must be 0 or below ensemble"),
                     ({"ensemble": 2, "depth_members": 2}, "depth_members must be 0 or below ensemble"),
                     ({"depth_input": "relative"}, "depth_input='relative' needs use_depth")):
        with pytest.raises(ValueError, match=msg) as e:
            replace(preset("tiny"), **bad).validate()
        assert "\n" not in str(e.value)


def test_an_ensemble_through_the_lookup_names_every_member(trained, scene, camera):
    from sg2loc.learned.choice import learned_encoder, locate_learned

    _, cache, _ = trained
    cfg = replace(preset("tiny"), ensemble=2)
    key, path, source = locate_learned(scene, None, GRID, camera, cfg, cache)
    enc, src = learned_encoder(scene, None, GRID, camera, cfg, cache)
    assert len(enc.nets) == 2 and src.key == key and len(key.split("+")) == 2
    assert src.source in ("cache", "trained") and src.path.count(" + ") == 1
    assert locate_learned(scene, None, GRID, camera, cfg, cache)[2] == "cache"


def test_the_default_is_two_networks_keyed_as_single_ones():
    """The default averages two RGB networks (seeds 0 and 1); each member's key and stored
    record are those of the single-network format (``ensemble`` and ``depth_members`` left
    out), so the preset ``single`` is member 0 and files written before the default changed
    are still found."""
    cfg = preset("default")
    assert cfg.ensemble == 2 and cfg.depth_members == 0 and preset("single") == replace(cfg, ensemble=1)
    assert [m.seed for m in cfg.members()] == [0, 1] and all(m.ensemble == 1 for m in cfg.members())
    assert not any(m.use_depth for m in cfg.members())
    assert cfg.members()[0] == preset("single") and preset("tiny").ensemble == 1
    for m in cfg.members():
        assert not {"ensemble", "depth_members"} & (set(m.weights_dict()) | set(m.stable_dict()))
    assert cfg.weights_dict() == cfg.members()[0].weights_dict()  # ensemble never changes a network
    # a stored record without the field is one network, whatever the default is now
    assert LearnedEncoderConfig.from_record(preset("single").stable_dict()) == preset("single")
    assert LearnedEncoderConfig.from_dict(preset("single").stable_dict()).ensemble == 2


def test_every_sample_map_ships_both_networks_of_the_default(root):
    """The default lookup finds every member of every sample map shipped next to the map, so
    the explorer and `--encoder learned` on the sample scenes never train."""
    from sg2loc.core.config import LocalizerConfig
    from sg2loc.io.datasets.pairing import pairings
    from sg2loc.learned.choice import learned_encoder, locate_learned

    grid, seen = tuple(LocalizerConfig().patch_grid), set()
    for pr in pairings(root, None):
        if pr.map_scene in seen:
            continue
        seen.add(pr.map_scene)
        sg = root.scene_graph(pr.map_scene)
        cam = root.sequence(pr.query_scene, root.scenes[pr.query_scene].sequences[0]).intrinsics
        folder = root.root / pr.map_scene / "map"
        for m in preset("default").members():
            assert locate_learned(sg, folder, grid, cam, m, "/nonexistent")[2] == "shipped", (pr.map_scene, m.seed)
        enc, src = learned_encoder(sg, folder, grid, cam, preset("default"), "/nonexistent")
        assert src.source == "shipped" and len(enc.nets) == 2 and enc.config.ensemble == 2
        assert src.networks == 2 and src.as_dict()["networks"] == 2 and enc.net is enc.nets[0]
        assert src.depth_networks == 0 and [c.use_depth for c in enc.net_configs] == [False, False]
    assert len(seen) == 4


def test_photo_difference_is_zero_for_the_map_itself_blind_to_colour_casts_and_nan_off_the_map(root, scene, camera):
    from sg2loc.experiments.map_photo import photo_difference
    from sg2loc.learned.views import render_views

    f = _frame(root)
    pose = f.world_from_cam_gt  # symmetric's queries are localised against its own map
    own, _ = render_views(scene, np.asarray(pose, np.float32)[None], camera, (16, 9))
    d_own = photo_difference(scene, own.rgb[0], pose, camera)
    d_photo = photo_difference(scene, f.rgb, pose, camera)
    cast = np.clip(f.rgb.astype(np.float32) * np.array([0.7, 1.0, 1.2]), 0, 255).astype(np.uint8)
    d_cast = photo_difference(scene, cast, pose, camera)
    # the map's own render (resampled like a photo) is nearly itself; the detailed query
    # photo differs by far more; a white-balance cast is (nearly) removed by grey-world
    assert d_own < 3.0 and d_photo > 3 * d_own + 5.0
    assert abs(d_cast - d_photo) < 0.1 * d_photo
    away = np.array(pose, np.float64)
    away[:3, 3] += 1000.0
    assert np.isnan(photo_difference(scene, f.rgb, away, camera))

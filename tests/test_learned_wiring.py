"""The learned encoder wired into the CLI (`train-encoder`, `localize/eval --encoder learned`),
the evaluation's per-map encoder factory, and `samples build`'s shipped encoders
(docs/learned-encoder.md, docs/scene-format.md). A fast training config keeps every test at
seconds; the weights go to a per-module cache folder."""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import pytest

from sg2loc.cli import main
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.learned.choice import (LearnedEncoderFactory, learned_config, learned_encoder, locate_learned,
                                   shipped_dir)

from conftest import build_tiny_root

FAST = {"n_views": "16", "n_holdout": "8", "steps": "10", "batch_size": "4"}  # plumbing, not accuracy
FAST_ARGS = ["--encoder-preset", "tiny"] + [a for k, v in FAST.items() for a in ("--set", f"learned.{k}={v}")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("learned_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("SG2LOC_CACHE_DIR", str(d))
    yield d
    mp.undo()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return build_tiny_root(tmp_path_factory.mktemp("tiny_root"))


def fast():
    return learned_config("tiny", FAST)


def test_learned_config_parses_typed_overrides_and_rejects_bad_ones():
    c = learned_config("tiny", {"steps": "12", "zoom_levels": "1,1.1", "use_depth": "false", "lr": "0.02",
                                "learned.batch_size": "4"})
    assert (c.steps, c.zoom_levels, c.use_depth, c.lr, c.batch_size) == (12, (1.0, 1.1), False, 0.02, 4)
    with pytest.raises(ValueError, match="unknown learned encoder setting 'stepz'"):
        learned_config("tiny", {"stepz": "1"})
    with pytest.raises(ValueError, match="steps must be an integer"):
        learned_config("tiny", {"steps": "many"})
    with pytest.raises(ValueError, match="unknown learned encoder preset"):
        learned_config("huge")
    with pytest.raises(ValueError, match="steps and batch_size must be >= 1"):  # the config's own validation
        learned_config("tiny", {"steps": "0"})


def test_train_encoder_trains_once_then_loads(root, cache, capsys):
    args = ["--root", str(root), "train-encoder", "--scene", "tiny", "--encoder-preset", "tiny", "--quiet"] + \
        [a for k, v in FAST.items() for a in ("--set", f"{k}={v}")]
    assert main(args + ["--json", str(cache / "t.json")]) == 0
    out = capsys.readouterr().out
    assert "map tiny (queries of tiny, grid 16x9, camera 320x180): trained" in out
    rec = json.loads((cache / "t.json").read_text())["encoders"][0]
    path = Path(rec["path"])
    assert path.is_file() and path.parent == cache / "learned_encoders" and rec["key"] in path.name
    assert 0 <= rec["held_out_accuracy"] <= 1
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "loaded from the cache" in out and str(path) in out
    # --force trains again, into the same file (same key)
    before = path.stat().st_mtime_ns
    assert main(args + ["--force"]) == 0
    assert "trained" in capsys.readouterr().out and path.stat().st_mtime_ns != before


def test_train_encoder_dataset_skips_a_map_only_scene(tmp_path, cache, capsys):
    # A rescan import holds the query scan and a map-only scan; --dataset trains the map the
    # queries use and skips the scan nothing queries (it used to stop with exit 2 after training).
    import shutil
    r = build_tiny_root(tmp_path / "ds")
    shutil.copytree(r / "tiny" / "map", r / "tinyb" / "map")
    g = json.loads((r / "tinyb" / "map" / "graph.json").read_text())
    g.setdefault("meta", {})["rescan_of"] = "tiny"  # tinyb: a later scan of tiny, with no queries
    g["name"] = "tinyb"
    (r / "tinyb" / "map" / "graph.json").write_text(json.dumps(g))
    args = ["train-encoder", "--encoder-preset", "tiny", "--quiet"] + \
        [a for k, v in FAST.items() for a in ("--set", f"{k}={v}")]
    assert main(["--root", str(r)] + args + ["--dataset", str(r)]) == 0
    out = capsys.readouterr().out
    assert out.count("map tinyb (queries of tiny") == 1 and "map tiny " not in out
    assert main(["--root", str(r)] + args + ["--scene", "tinyb"]) == 2  # named explicitly: still an error
    assert "has no query sequences" in capsys.readouterr().err


@pytest.mark.parametrize("argv, msg", [
    (["train-encoder"], "needs --scene S"),
    (["train-encoder", "--scene", "nope"], "unknown scene 'nope'"),
    (["train-encoder", "--scene", "tiny", "--grid", "16"], "--grid must be COLS,ROWS"),
    (["train-encoder", "--scene", "tiny", "--set", "stepz=3"], "unknown learned encoder setting 'stepz'"),
    (["train-encoder", "--scene", "tiny", "--encoder-preset", "huge"], "unknown learned encoder preset"),
    (["localize", "--scene", "tiny", "--encoder", "simulated", "--set", "learned.steps=3"], "need --encoder learned"),
    (["eval", "--out", "x", "--encoder", "simulated", "--set", "learned.steps=3"], "need --encoder learned"),
])
def test_bad_inputs_are_one_line_errors(root, cache, capsys, argv, msg):
    assert main(["--root", str(root)] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1, err


def test_localize_with_the_learned_encoder(root, cache, tmp_path, capsys):
    out = tmp_path / "l.json"
    rc = main(["--root", str(root), "localize", "--scene", "tiny", "--length", "2", "--preset", "ci",
               "--encoder", "learned", "--json", str(out), *FAST_ARGS])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["encoder"] == "learned" and res["encoder_source"]["map"] == "tiny"
    assert res["encoder_source"]["config"]["steps"] == 10 and Path(res["encoder_source"]["path"]).is_file()
    assert "learned encoder for map tiny" in capsys.readouterr().err


def test_factory_pickles_and_gives_each_window_its_maps_encoder(root, cache):
    """What the process and Ray engines rely on: the factory travels as its config and the
    window's encoder is the map's learned one (the same rows as a fixed encoder)."""
    from sg2loc.core.config import preset
    from sg2loc.experiments.evaluate import WindowTask, make_window, run_window
    from sg2loc.io.datasets.pairing import pairings

    r = SampleRoot(root)
    pr = pairings(r)[0]
    cfg = preset("ci")
    fac = pickle.loads(pickle.dumps(LearnedEncoderFactory(fast())))
    win = make_window(r, pr, "walk", 0, 2)
    enc = fac.for_window(r, pr, cfg, r.scene_graph("tiny"), win)
    assert type(enc).__name__ == "LearnedEncoder" and enc.grid == tuple(cfg.patch_grid)
    task = WindowTask(pr, "walk", 0, 2)
    a, b = run_window(r, task, cfg, fac), run_window(r, task, cfg, enc)

    def same(row):  # NaN-tolerant, timings aside
        return json.dumps({k: v for k, v in sorted(row.items()) if "Seconds" not in k})

    assert same(a) == same(b)


def test_output_fields_reuse_the_weights_and_apply_on_loading(root, cache):
    """min_confidence / embedding_mode (how probabilities become embeddings) and
    encode_threads (torch threads while encoding): the same cache file serves them (no
    retraining), and the loaded encoder applies the asked ones."""
    import numpy as np

    r = SampleRoot(root)
    sg, seq = r.scene_graph("tiny"), r.sequence("tiny", "walk")
    base, _ = learned_encoder(sg, None, (16, 9), seq.intrinsics, fast())
    strict_cfg = learned_config("tiny", {**FAST, "min_confidence": "0.9", "embedding_mode": "top",
                                         "encode_threads": "2"})
    key0 = locate_learned(sg, None, (16, 9), seq.intrinsics, fast())[0]
    key1, path1, source = locate_learned(sg, None, (16, 9), seq.intrinsics, strict_cfg)
    assert key1 == key0 and source == "cache"
    assert locate_learned(sg, None, (16, 9), seq.intrinsics,
                          learned_config("tiny", {**FAST, "steps": "11"}))[0] != key0  # a training field does
    strict, src = learned_encoder(sg, None, (16, 9), seq.intrinsics, strict_cfg)
    assert src.source == "cache" and src.path == str(path1)
    assert (strict.config.min_confidence, strict.config.embedding_mode, strict.config.encode_threads) == (0.9, "top", 2)
    frame = seq.frame(0)
    import torch

    seen = []
    hooks = [enc.net.register_forward_pre_hook(lambda *_: seen.append(torch.get_num_threads()))
             for enc in (base, strict)]
    before = torch.get_num_threads()
    try:
        a, b = base.encode(frame, "tiny/walk"), strict.encode(frame, "tiny/walk")
    finally:
        for h in hooks:  # the encoders may be shared with other tests
            h.remove()
    assert seen == [1, 2] and torch.get_num_threads() == before  # encode_threads, then restored
    conf_ok = (b.confidence >= 0.9) & a.valid
    assert np.array_equal(b.valid, conf_ok) and b.valid.sum() < a.valid.sum()
    top = sg.embeddings[b.pred_index[b.valid]]
    np.testing.assert_allclose(b.embeddings[b.valid], top / np.linalg.norm(top, axis=1, keepdims=True), atol=1e-6)


def _tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_samples_build_ships_encoders_deterministically(tmp_path, monkeypatch):
    """build_samples' last step trains each map's encoder into <scene>/map/encoders/
    (two builds: byte-identical), the lookup then prefers it to the cache, and a config
    change replaces the file."""
    import sg2loc.synth.build as B

    def fake_scene(name, out, seed, **kw):  # the real rooms take minutes; the step is the same
        build_tiny_root(out)
        return {"rescan_of": None, "sequences": ["walk"]}

    monkeypatch.setattr(B, "build_scene", fake_scene)
    monkeypatch.setenv("SG2LOC_CACHE_DIR", str(tmp_path / "empty_cache"))
    for d in ("a", "b"):
        B.build_samples(tmp_path / d, scenes=("tiny",), encoder_config=fast())
    ta, tb = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    shipped = [k for k in ta if k.startswith("tiny/map/encoders/")]
    assert ta == tb and len(shipped) == 1 and shipped[0].endswith(".npz")
    r = SampleRoot(tmp_path / "a")
    sg, cam = r.scene_graph("tiny"), r.sequence("tiny", "walk").intrinsics
    key, path, source = locate_learned(sg, tmp_path / "a" / "tiny" / "map", (16, 9), cam, fast())
    assert source == "shipped" and path == tmp_path / "a" / shipped[0]
    enc, src = learned_encoder(sg, tmp_path / "a" / "tiny" / "map", (16, 9), cam, fast())
    assert src.source == "shipped" and enc.report.loaded and not (tmp_path / "empty_cache").exists()
    # rebuilding the encoder step with another config replaces the shipped file
    B.ship_learned_encoders(tmp_path / "a", ("tiny",), learned_config("tiny", {**FAST, "seed": "1"}))
    now = sorted(p.name for p in shipped_dir(tmp_path / "a" / "tiny" / "map").iterdir())
    assert len(now) == 1 and now[0] != Path(shipped[0]).name
    B.build_samples(tmp_path / "c", scenes=("tiny",), encoders=False)
    assert not shipped_dir(tmp_path / "c" / "tiny" / "map").exists()


def test_samples_build_cli_flag(monkeypatch, tmp_path, capsys):
    import sg2loc.synth.build as B

    got = {}
    monkeypatch.setattr(B, "build_samples", lambda out, **kw: got.update(kw))
    assert main(["samples", "build", "--out", str(tmp_path), "--no-encoders"]) == 0
    assert got["encoders"] is False
    assert main(["samples", "build", "--out", str(tmp_path)]) == 0
    assert got["encoders"] is True and "learned encoders" in capsys.readouterr().out

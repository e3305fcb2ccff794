"""Sequential scene retrieval (paper Sec. 4) and the generated rooms it is evaluated on."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from sg2loc.cli import main
from sg2loc.io.datasets.native import SampleRoot, default_root
from sg2loc.core.encoders import PatchEmbeddings
from sg2loc.experiments.retrieval import (QueryEncoder, RetrievalDatabase, candidate_indices, database_from_roots,
                              evaluate_retrieval, open_roots, rank_frames, ranking, retrieval_table)
from sg2loc.sim.vocabulary import CLASS_TABLE
from sg2loc.synth.variants import build_variants

N_ROOMS = 6


def _unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


class _G:  # the two attributes RetrievalDatabase.from_graphs reads
    def __init__(self, emb):
        self.embeddings = _unit(emb)
        self.objects = list(range(len(emb)))


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    out = tmp_path_factory.mktemp("rooms")
    build_variants(out, N_ROOMS, n_sequences=1, n_frames=10)
    return out


def test_frame_score_is_mean_over_patches_of_max_cosine():
    rng = np.random.default_rng(0)
    ga, gb = rng.normal(size=(3, 8)), rng.normal(size=(5, 8))
    db = RetrievalDatabase.from_graphs({"a": _G(ga), "b": _G(gb)})
    q = _unit(rng.normal(size=(6, 8)))
    valid = np.array([1, 1, 0, 1, 1, 1], bool)
    p = PatchEmbeddings(np.where(valid[:, None], q, 0).astype(np.float32), valid, (3, 2))
    want = [np.mean([max(float(_unit(e) @ qq) for e in g) for qq in q[valid]]) for g in (ga, gb)]
    np.testing.assert_allclose(db.frame_scores(p), want, rtol=1e-5)
    # the sequence score sums the frames; an all-invalid frame adds nothing
    empty = PatchEmbeddings(np.zeros((6, 8), np.float32), np.zeros(6, bool), (3, 2))
    np.testing.assert_allclose(db.sequence_scores([p, p, empty]), 2 * np.asarray(want), rtol=1e-5)
    np.testing.assert_array_equal(db.frame_scores(empty), [0, 0])
    # a subset scores its scenes exactly as the full database does
    np.testing.assert_allclose(db.subset([1, 0]).frame_scores(p), db.frame_scores(p)[[1, 0]], rtol=1e-6)
    assert [n for n, _ in rank_frames(db, [p])] == [("a", "b")[i] for i in np.argsort(-np.asarray(want))]


def test_ranking_is_descending_and_stable():
    np.testing.assert_array_equal(ranking(np.array([0.2, 0.9, 0.2, 0.5])), [1, 3, 0, 2])


def test_ranking_breaks_ties_at_random_with_a_generator():
    s = np.array([0.2, 0.9, 0.2, 0.5, 0.9])
    firsts = [int(ranking(s, np.random.default_rng(k))[0]) for k in range(200)]
    assert set(firsts) == {1, 4} and 70 < firsts.count(1) < 130  # either of the two best, ~half each
    for k in range(5):
        order = ranking(s, np.random.default_rng(k))
        assert sorted(order[:2]) == [1, 4] and order[2] == 3 and sorted(order[3:]) == [0, 2]
    np.testing.assert_array_equal(ranking(s, np.random.default_rng(3)), ranking(s, np.random.default_rng(3)))


def test_a_tie_with_the_correct_scene_is_not_a_hit(rooms):
    """Every room has an identical twin in the database (the same object embeddings): the
    correct scene ties with its twin on every window, and listing it first as candidate 0 must
    not win the tie (the old "lower index first" scored R@1 = 1 here)."""
    root = SampleRoot(rooms)
    graphs = {}
    for k in range(N_ROOMS):
        g = root.scene_graph(f"room_{k:03d}")
        graphs[g.name], graphs[g.name + "_twin"] = g, g
    db = RetrievalDatabase.from_graphs(graphs)
    _, queries = database_from_roots([root])
    res = evaluate_retrieval(db, queries, [1], [len(db)], view_noise=0.0)["candidates"][str(len(db))]["1"]
    assert res["queries"] == 10 * N_ROOMS
    assert res["r3"] == 1.0  # the plain encoder puts the room and its twin on top ...
    assert 0.3 < res["r1"] < 0.7  # ... in a random order


def test_candidates_hold_the_target_first_and_are_seeded():
    c = candidate_indices(53, 17, 10, "q/seq0/0/5", seed=0)
    assert len(c) == 10 and c[0] == 17 and len(set(c.tolist())) == 10
    np.testing.assert_array_equal(c, candidate_indices(53, 17, 10, "q/seq0/0/5", seed=0))
    assert not np.array_equal(c, candidate_indices(53, 17, 10, "q/seq0/5/5", seed=0))
    with pytest.raises(ValueError, match="cannot draw 60"):
        candidate_indices(53, 0, 60, "k")


def test_generated_rooms_share_the_vocabulary_and_are_deterministic(rooms, tmp_path):
    root = SampleRoot(rooms)
    assert len(root.scenes) == 2 * N_ROOMS
    labels = {}
    for k in range(N_ROOMS):
        ref, scan = root.scene_graph(f"room_{k:03d}"), root.scene_graph(f"room_{k:03d}_rescan")
        assert root.scenes[f"room_{k:03d}_rescan"].rescan_of == f"room_{k:03d}"
        assert set(scan.instance_ids) <= set(ref.instance_ids) and len(scan.objects) < len(ref.objects)
        labels[k] = {o.label for o in ref.objects}
        assert labels[k] <= set(CLASS_TABLE)
        assert len(root.sequence(f"room_{k:03d}_rescan", "seq0")) == 10
    # rooms overlap in their object classes beyond the structure (walls, floor, ...)
    shared = set.intersection(*labels.values()) - {"wall", "floor", "ceiling", "door", "lamp"}
    assert len(set.union(*labels.values())) > 10 and any(len(labels[a] & labels[b] - {"wall", "floor", "ceiling"}) >= 3
                                                         for a in labels for b in labels if a < b), shared
    # a rebuild of one room is byte-identical
    build_variants(tmp_path, 1, n_sequences=1, n_frames=10)

    def digest(folder):
        h = hashlib.sha256()
        for f in sorted(Path(folder).rglob("*")):
            if f.is_file():
                h.update(f.relative_to(folder).as_posix().encode() + f.read_bytes())
        return h.hexdigest()

    for name in ("room_000", "room_000_rescan"):
        assert digest(tmp_path / name) == digest(rooms / name)


def test_plain_simulated_encoder_makes_retrieval_trivial_and_view_noise_does_not(rooms):
    db, queries = database_from_roots(open_roots([default_root(), rooms]))
    assert len(db) == 3 + N_ROOMS  # studio, office, symmetric + the generated reference rooms
    assert {q.target for q in queries if q.scene == "studio_rescan"} == {"studio"}
    # the generated rooms' queries and one sample rescan sequence (reading every sample frame is slow)
    queries = [q for q in queries if q.scene.startswith("room_") or (q.scene, q.sequence) == ("studio_rescan", "seq0")]
    plain = evaluate_retrieval(db, queries, [1], [5], view_noise=0.0)
    assert plain["candidates"]["5"]["1"]["r1"] == 1.0
    noisy = evaluate_retrieval(db, queries, [1, 5], [5, len(db)], view_noise=40.0)
    for K, per in noisy["candidates"].items():
        for L, s in per.items():
            assert 0.0 <= s["r1"] <= s["r3"] <= s["r5"] <= 1.0 and s["ms"] > 0 and s["queries"] > 0
    one = noisy["candidates"][str(len(db))]["1"]
    assert one["r1"] < 0.9  # near-random embeddings: the right room is often not first
    assert one["queries"] == sum(len(q.root.sequence(q.scene, q.sequence)) for q in queries)
    assert noisy["storage_mb"] > 0
    table = retrieval_table(noisy, [1, 5])
    assert table.count("\n") == 6 and table.startswith("Encoder: oracle (reads the frame's ground-truth labels); an upper bound")


def test_query_encoder_view_noise_is_shared_by_an_objects_patches(rooms):
    root = SampleRoot(rooms)
    enc = QueryEncoder(view_noise=3.0, view_correlation=1.0)
    f = root.sequence("room_000_rescan", "seq0").frame(0)
    sim = enc.encoder_for(root, "room_000_rescan")
    plain = sim.encode(f, "room_000_rescan/seq0/000000")
    noisy = enc.encode_frame(sim, f, "room_000_rescan/seq0/000000")
    np.testing.assert_array_equal(noisy.valid, plain.valid)
    np.testing.assert_allclose(np.linalg.norm(noisy.embeddings[noisy.valid], axis=1), 1.0, rtol=1e-5)
    # one noise vector per visible object: patches of one object move together, others apart
    ids = plain.true_ids
    objs = [i for i in np.unique(ids[plain.valid]) if np.sum(plain.valid & (ids == i)) >= 2]
    assert len(objs) >= 2
    a, b = np.flatnonzero(plain.valid & (ids == objs[0]))[:2]
    c = np.flatnonzero(plain.valid & (ids == objs[1]))[0]
    e = noisy.embeddings
    assert float(e[a] @ e[b]) > 0.9 and float(e[a] @ e[c]) < 0.5
    assert float(e[a] @ plain.embeddings[a]) < 0.9  # the noise moved it
    with pytest.raises(ValueError):
        QueryEncoder(view_noise=-1)


def test_cli_retrieve_json_layout_and_errors(rooms, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["retrieve", "--db", str(rooms), "--lengths", "1", "5", "--encoder", "simulated",
                 "--candidates", "3", "6", "--json", str(out), "--quiet"]) == 0
    res = json.loads(out.read_text())
    assert res["encoder"] == "simulated" and res["upper_bound"]
    assert set(res["candidates"]) == {"3", "6"} and set(res["candidates"]["6"]) == {"1", "5"}
    assert set(res["candidates"]["3"]["5"]) >= {"r1", "r3", "r5", "ms"} and res["storage_mb"] > 0
    assert "| 5 |" in capsys.readouterr().out
    assert main(["retrieve", "--db", str(rooms), str(rooms), "--quiet"]) == 2  # a scene twice
    assert "is in both" in capsys.readouterr().err
    assert main(["retrieve", "--db", str(rooms), "--candidates", "50", "--quiet"]) == 2
    assert "cannot draw 50 candidates" in capsys.readouterr().err
    assert main(["retrieve", "--db", str(tmp_path / "missing")]) == 2
    assert main(["retrieve", "--db", str(rooms), "--set", "observation.sigma=1", "--quiet"]) == 2
    assert "learned encoder settings only" in capsys.readouterr().err
    assert main(["samples", "build", "--rooms", "3"]) == 2  # never into sample_scenes/
    assert "own folder" in capsys.readouterr().err
    assert main(["samples", "build", "--rooms", "0", "--out", str(tmp_path / "x")]) == 2


def test_explorer_panel_ranks_the_query_scene(tmp_path):
    import contextlib
    import io

    import viser

    from app.session import Session, SessionSpec
    from app.viewer import Viewer

    with contextlib.redirect_stdout(io.StringIO()):
        srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    s = Session(SampleRoot(default_root()), SessionSpec(scene="studio_rescan", length=3, preset="ci",
                                                        overrides={"refine.enabled": False}))
    v = Viewer(srv, s, client=None)
    try:
        snap = s.step("frame").result(timeout=60)  # frame 0's update, then frame 1's
        snap = s.step("frame").result(timeout=60)
        ranked, n, target = v.retrieval.ranking(snap)
        assert target == "studio" and n == snap.frame + 1 >= 2
        assert sorted(name for name, _ in ranked) == ["office", "studio", "symmetric"]
        assert [sc for _, sc in ranked] == sorted((sc for _, sc in ranked), reverse=True)
        text = v.retrieval.prepare(snap)
        assert "**studio** ✔" in text and f"over **{n}** frames" in text
        v.render(snap)
        assert v.retrieval.md.content == text
    finally:
        v.close()
        s.close()
        srv.stop()


def test_retrieval_from_pixels_ranks_with_one_encoder_over_the_database(rooms, tmp_path, monkeypatch, capsys):
    """The default: one learned encoder trained from the database's maps (set side by side)
    embeds the query frames in the maps' shared embedding space; a fast recipe (plumbing)."""
    monkeypatch.setenv("SG2LOC_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "r.json"
    fast = ["--encoder-preset", "tiny", "--set", "learned.n_views=16", "--set", "learned.n_holdout=8",
            "--set", "learned.steps=10", "--set", "learned.batch_size=4"]
    assert main(["retrieve", "--db", str(rooms), "--lengths", "1", "--candidates", "3", "--json", str(out),
                 "--quiet", *fast]) == 0
    res = json.loads(out.read_text())
    assert res["encoder"] == "learned" and not res["upper_bound"] and res["view_noise"] is None
    src = res["encoder_source"]
    db, _ = database_from_roots([SampleRoot(rooms)])
    assert src["shared_over"] == list(db.names) and src["encoders"][0]["source"] == "trained"
    assert src["config"]["n_views"] == 32  # 16 views x 6 maps x 1/3
    one = res["candidates"]["3"]["1"]
    assert one["queries"] > 0 and 0.0 <= one["r1"] <= one["r3"] <= 1.0
    assert capsys.readouterr().out.startswith("Encoder: learned (from pixels).")


def test_shared_config_scales_the_views_with_the_maps():
    from sg2loc.experiments.shared_encoder import shared_config
    from sg2loc.learned import LearnedEncoderConfig

    assert shared_config(None, 1).n_views == LearnedEncoderConfig().n_views == 1500
    assert shared_config(None, 3).n_views == 1500 and shared_config(None, 10).n_views == 5000

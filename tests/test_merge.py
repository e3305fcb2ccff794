"""Merged multi-room environments (paper appendix: large-scale environments)."""

import json
from pathlib import Path

import numpy as np
import pytest

import dataclasses

from sg2loc.experiments import merge
from sg2loc.cli import main
from sg2loc.core.config import preset, with_overrides
from sg2loc.io.datasets.native import SampleRoot, default_root
from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.io.datasets.pairing import pairings
from sg2loc.experiments.merge import evaluate_merged, merge_scenes, merged_table
from sg2loc.core.scene import SceneGraph

ROOMS = ["studio", "office", "symmetric"]


@pytest.fixture(scope="module")
def root():
    return SampleRoot(default_root())


@pytest.fixture(scope="module")
def env(root):
    return merge_scenes([root.scene_graph(n) for n in ROOMS], gap=1.0)


def test_rooms_sit_side_by_side_with_their_objects(root, env):
    graphs = [root.scene_graph(n) for n in ROOMS]
    assert env.rooms == tuple(ROOMS)
    assert len(env.graph.objects) == sum(len(g.objects) for g in graphs)
    assert len(set(env.graph.instance_ids.tolist())) == len(env.graph.objects)
    for r in range(len(ROOMS) - 1):  # no overlap, gap metres apart along +x
        assert env.room_max[r, 0] + 1.0 == pytest.approx(env.room_min[r + 1, 0])
    np.testing.assert_allclose(env.graph.bounds_min, env.room_min.min(0))
    np.testing.assert_allclose(env.graph.bounds_max, env.room_max.max(0))
    for r, g in enumerate(graphs):
        objs = [o for o, k in zip(env.graph.objects, env.room_of_object) if k == r]
        assert [o.attributes["room_instance_id"] for o in objs] == [o.instance_id for o in g.objects]
        assert all(o.attributes["room"] == g.name for o in objs)
        assert all(o.instance_id == oo.instance_id + r * env.id_stride for o, oo in zip(objs, g.objects))
        t = env.merged_from_room[r][:3, 3]
        for o, oo in zip(objs, g.objects):
            np.testing.assert_allclose(o.vertices, oo.vertices + t, atol=1e-4)
            np.testing.assert_array_equal(o.embedding, oo.embedding)
        # the room's own edges, renumbered
        assert sum(1 for e in env.graph.edges if e.source // env.id_stride == r) == len(g.edges)
        sub = env.room_graph(r)
        assert len(sub.objects) == len(g.objects) and env.room_at(sub.objects[0].centroid[:2]) == r


def test_merged_map_round_trips_the_native_format(env, tmp_path):
    env.graph.save(tmp_path / "map")
    back = SceneGraph.load(tmp_path / "map")
    assert back.meta["merged_from"] == ROOMS and len(back.objects) == len(env.graph.objects)
    np.testing.assert_array_equal(back.instance_ids, env.graph.instance_ids)


def test_query_gt_and_labels_follow_their_room(root, env):
    pr = pairings(root, ["studio_rescan"])[0]
    assert pr.map_scene == "studio"
    win = env.window(root, pr, "seq0", 0, 3)
    seq = root.sequence("studio_rescan", "seq0")
    for k in range(3):
        want = env.merged_from_room[0] @ pr.map_from_query @ seq.gt_poses[k]
        np.testing.assert_allclose(win.gt(k), want, atol=1e-9)
        assert env.room_at(win.gt(k)[:2, 3]) == 0
    pr_o = pairings(root, ["office"])[0]
    w_o = env.window(root, pr_o, "seq0", 0, 2)
    assert env.room_at(w_o.gt(0)[:2, 3]) == 1
    # the merged encoder is not told the room: a perfect one aims every patch at the object
    # as the query's scan shows it, whichever room the window came from
    perfect = SimulatedEncoderConfig(accuracy=1.0, noise=0.0)
    office = root.scene_graph("office")
    enc = merge.room_blind_encoder(env.graph, office, (16, 9), perfect)
    p = enc.encode(w_o.frames[0], w_o.keys[0])
    own = SimulatedEncoder(office, (16, 9), perfect).encode(w_o.frames[0], w_o.keys[0])
    np.testing.assert_array_equal(p.valid, own.valid)
    np.testing.assert_array_equal(p.true_ids, own.true_ids)  # the query's own ids, not merged ones
    np.testing.assert_allclose(p.embeddings[p.valid], own.embeddings[own.valid], atol=1e-6)
    # a rescan query aims at its own (perturbed) vectors, which are not the map's
    rs = root.scene_graph("studio_rescan")
    pr_s = pairings(root, ["studio_rescan"])[0]
    w_s = env.window(root, pr_s, "seq0", 0, 1)
    ps = merge.room_blind_encoder(env.graph, rs, (16, 9), perfect).encode(w_s.frames[0], w_s.keys[0])
    v = np.flatnonzero(ps.valid)
    want = rs.embeddings[[rs.index_of_id[int(i)] for i in ps.true_ids[v]]]
    np.testing.assert_allclose(ps.embeddings[v], want, atol=1e-6)


def test_merge_rejects_bad_input(root):
    with pytest.raises(ValueError, match="at least two"):
        merge_scenes([root.scene_graph("studio")])
    with pytest.raises(ValueError, match="twice"):
        merge_scenes([root.scene_graph("studio"), root.scene_graph("studio")])


def test_merged_experiment_reports_room_recall_and_poses(root):
    cfg = with_overrides(preset("ci"), {"init.cell_size": "0.6", "resample.max_particles": "300",
                                        "resample.min_particles": "100", "refine.enabled": "false"})
    res = evaluate_merged(root, cfg, ["office", "symmetric"], 2, windows_per_sequence=1, max_windows=2,
                          encoder="simulated")
    assert res["rooms"] == ["office", "symmetric"] and res["windows"] == 2
    assert res["encoder"] == "simulated" and res["upper_bound"]
    m = res["methods"]
    assert set(m) == {"SGL (1 frame)", "Seq. SGL (2 frames)", "SG2Loc (merged map)", "Seq. SGL + SG2Loc (two-stage)"}
    for row in res["rows"]:
        assert row["room"] == "office" and row["sg2loc_room"] in res["rooms"]
    merged = m["SG2Loc (merged map)"]
    # rooms that do not look alike: the right room is found
    assert merged["rt1"] == 1.0
    assert merged["sequences"] == 2 and np.isfinite(merged["mean_pos_m"])
    assert m["Seq. SGL + SG2Loc (two-stage)"]["rt1"] == m["Seq. SGL (2 frames)"]["rt1"]
    assert merged_table(res).count("\n") == 8 and "an upper bound" in merged_table(res).splitlines()[0]
    json.dumps(res)


def test_merged_experiment_from_pixels(root, tmp_path):
    """The default: one learned encoder trained from the merged map alone embeds every frame,
    for retrieval, the merged map and the retrieved room (a fast recipe: plumbing, not accuracy)."""
    from sg2loc.learned.choice import learned_config

    cfg = with_overrides(preset("ci"), CHEAP)
    fast = learned_config("tiny", {"n_views": "16", "n_holdout": "8", "steps": "10", "batch_size": "4"})
    res = evaluate_merged(root, cfg, ["office", "symmetric"], 2, windows_per_sequence=1, max_windows=2,
                          learned_config=fast, cache_dir=tmp_path)
    assert res["encoder"] == "learned" and not res["upper_bound"] and res["windows"] == 2
    src = res["encoder_source"]
    assert src["shared_over"] == ["office", "symmetric"] and len(src["encoders"]) == 1
    assert src["encoders"][0]["source"] == "trained" and Path(src["encoders"][0]["path"]).is_file()
    for m in res["methods"].values():
        assert 0.0 <= m["rt1"] <= 1.0
    assert merged_table(res).startswith("Encoder: learned (from pixels).")
    again = evaluate_merged(root, cfg, ["office", "symmetric"], 2, windows_per_sequence=1, max_windows=2,
                            learned_config=fast, cache_dir=tmp_path)  # trained once, then cached
    assert again["encoder_source"]["encoders"][0]["source"] == "cache"
    assert [r["sg2loc_pos_m"] for r in again["rows"]] == [r["sg2loc_pos_m"] for r in res["rows"]]


def test_cli_merged_errors(capsys, tmp_path):
    assert main(["merged", "--scenes", "office", "--out", str(tmp_path)]) == 2
    assert "at least two" in capsys.readouterr().err
    assert main(["merged", "--scenes", "office", "nowhere", "--out", str(tmp_path)]) == 2


# ------------------------------------------------------------------------------------------
# Rooms that look alike: the encoder must not know which one the query is in

CHEAP = {"init.cell_size": "0.6", "resample.max_particles": "300", "resample.min_particles": "100",
         "refine.enabled": "false"}


def _copy_of(g: SceneGraph, name: str, key: int, cos: float = 0.97, **meta) -> SceneGraph:
    """``g`` under another name, every object embedding perturbed to cosine ``cos`` (another
    scan of the same room: same layout, same classes, embeddings slightly different)."""
    rng = np.random.default_rng(key)
    objs = []
    for o in g.objects:
        e = o.embedding.astype(np.float64)
        n = rng.normal(size=e.shape)
        n -= (n @ e) * e
        n /= np.linalg.norm(n)
        objs.append(dataclasses.replace(o, embedding=(cos * e + np.sqrt(1 - cos * cos) * n).astype(np.float32)))
    return SceneGraph(name=name, objects=objs, edges=list(g.edges), floor_z=g.floor_z,
                      bounds_min=g.bounds_min.copy(), bounds_max=g.bounds_max.copy(), meta={**g.meta, **meta})


@pytest.fixture(scope="module")
def twins(root, tmp_path_factory):
    """Two copies of the studio (twin_a, twin_b: the same room scanned twice) and a rescan of
    each (q_a, q_b: the studio rescan's objects and frames, rescan_of its twin)."""
    out = tmp_path_factory.mktemp("twins")
    studio, rescan = root.scene_graph("studio"), root.scene_graph("studio_rescan")
    for k, key in (("a", 1), ("b", 2)):
        _copy_of(studio, f"twin_{k}", key, rescan_of=None).save(out / f"twin_{k}" / "map")
        q = dataclasses.replace(rescan, name=f"q_{k}", meta={**rescan.meta, "rescan_of": f"twin_{k}"})
        q.save(out / f"q_{k}" / "map")
        for seq in ("seq0", "seq1"):
            (out / f"q_{k}" / "sequences" / seq).parent.mkdir(exist_ok=True)
            (out / f"q_{k}" / "sequences" / seq).symlink_to(root.root / "studio_rescan" / "sequences" / seq)
    return SampleRoot(out)


def _merged_rt1(twins, length: int, windows_per_sequence: int) -> float:
    cfg = with_overrides(preset("ci"), CHEAP)
    res = evaluate_merged(twins, cfg, ["q_a", "q_b"], length, windows_per_sequence=windows_per_sequence,
                          encoder="simulated")
    assert res["rooms"] == ["twin_a", "twin_b"]
    assert [r["room"] for r in res["rows"]].count("twin_a") == res["windows"] // 2
    return res["methods"]["SG2Loc (merged map)"]["rt1"]


def test_look_alike_rooms_are_found_at_chance_not_always(twins):
    """The queries' own objects are equally far from both twins and the twins' geometry is the
    same: an encoder that is not told the room cannot favour the right one, so R^t@1 is near
    1/2 over these 8 windows (the old encoder, which shifted the labels into the true room,
    scored 1; at chance, 7 or 8 of 8 happens 3.5 % of the time)."""
    assert _merged_rt1(twins, 2, 2) <= 0.75


def test_room_recall_follows_the_room_the_encoder_points_at(twins, monkeypatch):
    """Control for the metric: an encoder deliberately pointed at the wrong twin's objects
    sends every window into the wrong room."""
    def wrong_twin(graph, seen, grid, config):
        other = twins.scene_graph("twin_b" if twins.scenes[seen.name].rescan_of == "twin_a" else "twin_a")
        return SimulatedEncoder(graph, grid, config, seen=other, match_ids=False)

    monkeypatch.setattr(merge, "room_blind_encoder", wrong_twin)
    assert _merged_rt1(twins, 1, 1) == 0.0

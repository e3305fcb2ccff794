"""Merged multi-room environments (paper appendix: large-scale environments)."""

import json

import numpy as np
import pytest

from sg2loc.cli import main
from sg2loc.config import preset, with_overrides
from sg2loc.datasets.native import SampleRoot, default_root
from sg2loc.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.evaluate import pairings
from sg2loc.merge import RoomLabelEncoder, evaluate_merged, merge_scenes, merged_table
from sg2loc.scene import SceneGraph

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
    # the merged encoder sees the office frame's objects under their merged ids
    perfect = SimulatedEncoderConfig(accuracy=1.0, noise=0.0)
    enc = RoomLabelEncoder(SimulatedEncoder(env.graph, (16, 9), perfect), env.id_stride)
    p = enc.encode(w_o.frames[0], w_o.keys[0])
    own = SimulatedEncoder(root.scene_graph("office"), (16, 9), perfect).encode(w_o.frames[0], w_o.keys[0])
    np.testing.assert_array_equal(p.valid, own.valid)
    np.testing.assert_array_equal(p.true_ids[p.valid], own.true_ids[own.valid] + env.id_stride)
    np.testing.assert_allclose(p.embeddings[p.valid], own.embeddings[own.valid], atol=1e-6)


def test_merge_rejects_bad_input(root):
    with pytest.raises(ValueError, match="at least two"):
        merge_scenes([root.scene_graph("studio")])
    with pytest.raises(ValueError, match="twice"):
        merge_scenes([root.scene_graph("studio"), root.scene_graph("studio")])


def test_merged_experiment_reports_room_recall_and_poses(root):
    cfg = with_overrides(preset("ci"), {"init.cell_size": "0.6", "resample.max_particles": "300",
                                        "resample.min_particles": "100", "refine.enabled": "false"})
    res = evaluate_merged(root, cfg, ["office", "symmetric"], 2, windows_per_sequence=1, max_windows=2)
    assert res["rooms"] == ["office", "symmetric"] and res["windows"] == 2
    m = res["methods"]
    assert set(m) == {"SGL (1 frame)", "Seq. SGL (2 frames)", "SG2Loc (merged map)", "Seq. SGL + SG2Loc (two-stage)"}
    for row in res["rows"]:
        assert row["room"] == "office" and row["sg2loc_room"] in res["rooms"]
    merged = m["SG2Loc (merged map)"]
    assert merged["rt1"] == np.mean([r["sg2loc_room"] == r["room"] for r in res["rows"]])
    assert merged["sequences"] == 2 and np.isfinite(merged["mean_pos_m"])
    assert m["Seq. SGL + SG2Loc (two-stage)"]["rt1"] == m["Seq. SGL (2 frames)"]["rt1"]
    assert merged_table(res).count("\n") == 6
    json.dumps(res)


def test_cli_merged_errors(capsys, tmp_path):
    assert main(["merged", "--scenes", "office", "--out", str(tmp_path)]) == 2
    assert "at least two" in capsys.readouterr().err
    assert main(["merged", "--scenes", "office", "nowhere", "--out", str(tmp_path)]) == 2

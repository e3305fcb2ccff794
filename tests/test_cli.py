import json

import cv2
import numpy as np
import pytest

from sg2loc.cli import main
from sg2loc.io.recording import read_recording

from render_fixture import write_native_root

# Plumbing on a tiny map that ships no learned encoder: the oracle, asked for by name (the
# default, the learned encoder, is tested on the sample scenes in test_learned_default.py).
ORACLE = ["--encoder", "simulated"]


@pytest.fixture(scope="module")
def root(tiny_scene, tmp_path_factory):
    return write_native_root(tiny_scene, tmp_path_factory.mktemp("scenes"))


def test_scenes_json(root, capsys):
    assert main(["--root", str(root), "scenes", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["name"] == "tiny" and rows[0]["objects"] == 9 and rows[0]["frames"] == 6
    assert rows[0]["storage_bytes"] > 0 and rows[0]["rescan_of"] is None


def test_render_side_by_side(root, tmp_path):
    out = tmp_path / "r.png"
    assert main(["--root", str(root), "render", "--scene", "tiny", "--sequence", "seq0", "--frame", "2", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (360, 960, 3)
    # The query and the map rendered at its GT pose are the same picture here.
    q, m = img[:180, :320].astype(int), img[180:, :320].astype(int)
    assert np.abs(q[30:] - m[30:]).mean() < 12


def test_localize_record_and_json(root, tmp_path, capsys):
    rec, js = tmp_path / "run.sg2rec", tmp_path / "r.json"
    rc = main(["--root", str(root), "localize", "--scene", "tiny", "--sequence", "seq0", "--length", "4", *ORACLE,
               "--preset", "ci", "--set", "refine.enabled=false", "--record", str(rec), "--json", str(js)])
    assert rc == 0
    res = json.loads(js.read_text())
    assert res["position_error_m"] < 0.15  # measured 0.083 m (ci preset, JPEG renders of the map)
    snaps, meta = read_recording(rec)
    assert snaps[-1].phase == "done" and meta["result"]["length"] == 4
    assert np.allclose(snaps[-1].mle_pose, res["final_pose"])
    assert snaps[-1].state.particles is not None
    assert [len(r["modes"]) for r in res["seeded_modes"]] == [1]  # ci: two rounds, the MLE alone


def test_localize_lists_the_seeded_modes(root, tmp_path, capsys):
    js = tmp_path / "r.json"
    rc = main(["--root", str(root), "localize", "--scene", "tiny", "--sequence", "seq0", "--length", "4", *ORACLE,
               "--preset", "ci", "--set", "refine.enabled=false", "--set", "rounds.reinit_modes=8",
               "--set", "rounds.mode_pool=round", "--json", str(js)])
    assert rc == 0
    (r,) = json.loads(js.read_text())["seeded_modes"]
    assert r["round"] == 2 and 2 <= len(r["modes"]) <= 8
    assert sum(m["particles"] for m in r["modes"]) == json.loads(js.read_text())["particles_per_update"][4]
    assert f"round 2 started around {len(r['modes'])} modes" in capsys.readouterr().out


@pytest.mark.parametrize("argv,msg", [
    (["scenes"], None),
    (["localize", "--scene", "nope"], "unknown scene 'nope'"),
    (["localize", "--scene", "tiny", "--sequence", "seq9"], "has no sequence 'seq9'"),
    (["localize", "--scene", "tiny", "--preset", "fast"], "unknown preset 'fast'"),
    (["localize", "--scene", "tiny", "--set", "observation.sigmaa=1"], "unknown setting"),
    (["localize", "--scene", "tiny", "--set", "observation.sigma=abc"], "bad value"),
    (["localize", "--scene", "tiny", "--start", "5", "--length", "4"], "cannot take 4 from frame 5"),
    (["render", "--scene", "tiny", "--sequence", "seq0", "--frame", "99", "--out", "/tmp/x.png"], "frame 99 does not exist"),
])
def test_bad_input_is_one_line(root, argv, msg, capsys):
    rc = main(["--root", str(root)] + argv)
    err = capsys.readouterr().err
    if msg is None:
        assert rc == 0
        return
    assert rc == 2
    assert msg in err and err.count("\n") == 1 and "Traceback" not in err


def test_eval_writes_schema(root, tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["--root", str(root), "eval", "--lengths", "3", "--preset", "ci", "--ablation", "--quiet", *ORACLE,
               "--set", "refine.n_views=2", "--out", str(out)])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert res["preset"] == "ci"
    per = res["lengths"]["3"]
    assert per["sequences"] == 2  # 6 frames -> two non-overlapping windows of 3
    assert set(per["recall"]) == {"0.25m,2deg", "0.25m", "2deg", "0.1m,5deg", "0.25m,5deg", "0.25m,10deg"}
    for k in ("median_pos_m", "median_rot_deg", "sec_per_frame"):
        assert isinstance(per[k], float)
    assert set(res["ablation"]) == {"semantic", "semantic+depth", "semantic+depth+rgb", "+PnP",
                                    "+depth refine", "+both", "full"}
    assert [json.loads(line)["variant"] for line in (out / "progress.jsonl").read_text().splitlines()] == \
        ["full"] * 2 + ["semantic"] * 2 + ["semantic+depth"] * 2
    assert res["ablation"]["full"]["3"] == per
    table = (out / "table.md").read_text()
    assert "semantic+depth" in table and "R@0.25m" in table and "R@0.25m,5°" in table
    assert (out / "error_cdf.png").stat().st_size > 1000
    rows = (out / "sequence_poses_and_errors_full_L3.csv").read_text().splitlines()
    assert rows[0].startswith("ScanID,MapID,FrameID") and "MLEPose_15" in rows[0] and len(rows) == 3


def test_scene_may_be_a_folder(root, capsys):
    args = ["localize", "--scene", str(root / "tiny"), "--length", "3", "--preset", "ci", *ORACLE,
            "--set", "refine.enabled=false"]
    assert main(args) == 0
    assert "against map tiny" in capsys.readouterr().out
    assert main(["localize", "--scene", str(root), "--length", "3", "--preset", "ci", *ORACLE,
                 "--set", "refine.enabled=false"]) == 0
    assert main(["localize", "--scene", str(root / "tiny" / "map")]) == 2


def test_serve_is_a_plugin_of_the_library_cli(capsys):
    """`sg2loc serve` comes from the app through the entry point; the library never imports app."""
    import pathlib
    import re

    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    assert "--port" in capsys.readouterr().out
    lib = pathlib.Path(__file__).resolve().parents[1] / "sg2loc"
    bad = [p for p in lib.rglob("*.py") if re.search(r"^\s*(import|from)\s+(viser|fastapi|app)\b", p.read_text(), re.M)]
    assert not bad, bad


def test_unreadable_frame_is_one_line(root, tmp_path, capsys):
    """A corrupt label PNG in a sequence gives one line naming the file, not a traceback."""
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    (bad / "tiny" / "sequences" / "seq0" / "labels" / "000001.png").write_bytes(b"not a png")
    rc = main(["--root", str(bad), "localize", "--scene", "tiny", "--length", "3", "--preset", "ci", *ORACLE])
    err = capsys.readouterr().err
    assert rc == 2 and "000001.png: missing or unreadable labels image" in err and err.count("\n") == 1


def test_eval_resume_reuses_finished_windows(root, tmp_path, capsys):
    """An interrupted eval resumed with --resume keeps the windows it already finished (their
    rows, timings included) and computes only the rest; a changed setting refuses to resume."""
    out = tmp_path / "ev"
    args = ["--root", str(root), "eval", "--lengths", "3", "--preset", "ci", "--quiet", *ORACLE,
            "--set", "refine.enabled=false", "--out", str(out)]
    assert main(args) == 0
    first = json.loads((out / "results.json").read_text())
    lines = (out / "progress.jsonl").read_text().splitlines()
    assert len(lines) == 2
    kept = json.loads(lines[0])
    kept["Seconds"] = 1234.5  # a marker: a recomputed window could not have this time
    (out / "progress.jsonl").write_text(json.dumps(kept) + "\n" + lines[1][:40])  # 2nd row cut short
    assert main(args + ["--resume"]) == 0
    rows = [json.loads(x) for x in (out / "progress.jsonl").read_text().splitlines() if x.endswith("}")]
    assert [r["Seconds"] for r in rows][0] == 1234.5 and len(rows) == 2
    again = json.loads((out / "results.json").read_text())
    assert again["lengths"]["3"]["recall"] == first["lengths"]["3"]["recall"]
    assert again["lengths"]["3"]["median_pos_m"] == first["lengths"]["3"]["median_pos_m"]
    capsys.readouterr()
    assert main(args[:-2] + ["--set", "observation.sigma=0.3", "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "cannot resume" in err and err.count("\n") == 1


def test_eval_ablation_on_the_first_windows(root, tmp_path):
    """--ablation-windows K runs the ablation rows on the first K windows; the full row keeps
    every window, and the ablation table's full / +rgb rows use the same K windows."""
    out = tmp_path / "ev"
    args = ["--root", str(root), "eval", "--lengths", "3", "--preset", "ci", "--quiet", *ORACLE,
            "--set", "refine.enabled=false", "--out", str(out)]
    assert main(args) == 0
    assert main(args + ["--ablation", "--ablation-windows", "1", "--resume"]) == 0
    variants = [json.loads(x)["variant"] for x in (out / "progress.jsonl").read_text().splitlines()]
    # The first full row was reused; it lacked the refinement rows' columns, so it is recomputed.
    assert variants[:2] == ["full", "full"] and "semantic" in variants and "semantic+depth" in variants
    res = json.loads((out / "results.json").read_text())
    assert res["lengths"]["3"]["sequences"] == 2 and res["ablation_windows"] == 1
    assert {k: v["3"]["sequences"] for k, v in res["ablation"].items()} == \
        {"semantic": 1, "semantic+depth": 1, "semantic+depth+rgb": 1, "+PnP": 1, "+depth refine": 1,
         "+both": 1, "full": 1}
    # K = 0: no extra filter run; the full run's own rows compare over all its windows.
    assert main(args + ["--ablation", "--ablation-windows", "0", "--resume"]) == 0
    res = json.loads((out / "results.json").read_text())
    got = {k: v["3"].get("sequences", 0) for k, v in res["ablation"].items()}
    assert got == {"semantic": 0, "semantic+depth": 0, "semantic+depth+rgb": 2, "+PnP": 2,
                   "+depth refine": 2, "+both": 2, "full": 2}, got
    assert res["ablation"]["full"]["3"] == res["lengths"]["3"]

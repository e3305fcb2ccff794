"""Localization from pixels is the default on every path (the learned encoder); the oracle
(the simulated encoder, which reads each frame's GT labels) runs only when asked for, and every
output that used it says it is one."""

from __future__ import annotations

import json
import shutil

import pytest

from sg2loc.cli import main
from sg2loc.learned.choice import DEFAULT_ENCODER, ENCODER_KINDS, ORACLE, encoder_title, oracle_warning

from conftest import build_tiny_root


def test_the_default_kind_and_the_oracle_name():
    assert DEFAULT_ENCODER == "learned" == ENCODER_KINDS[0]
    assert encoder_title("simulated") == ORACLE == "oracle (reads the frame's ground-truth labels)"
    assert oracle_warning("simulated", {"real_data": True}).startswith("warning: the simulated encoder is an oracle")
    assert oracle_warning("simulated", {"synthetic": True}) is None
    assert oracle_warning("learned", {"real_data": True}) is None


def test_localize_without_encoder_runs_the_learned_one(tmp_path, capsys):
    """The issue's command on the sample scenes (shipped weights), shortened."""
    js = tmp_path / "r.json"
    assert main(["localize", "--scene", "studio_rescan", "--sequence", "seq0", "--length", "3", "--preset", "ci",
                 "--set", "refine.enabled=false", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["encoder"] == "learned" and res["encoder_title"] == "learned (from pixels)" and not res["upper_bound"]
    assert res["encoder_source"]["source"] == "shipped" and res["encoder_source"]["networks"] == 2
    assert res["patch_grid"] == [16, 9] and res["config"]["patch_grid"] == [16, 9]
    assert res["config"]["refine"]["enabled"] is False  # the config it ran, overrides included
    cap = capsys.readouterr()
    assert "loaded the shipped learned encoder for map studio" in cap.err
    assert "encoder learned (from pixels)" in cap.out and "oracle" not in cap.err


def test_the_oracle_says_it_is_one_and_warns_on_real_data(tmp_path, capsys):
    root = build_tiny_root(tmp_path / "r")
    graph = root / "tiny" / "map" / "graph.json"
    args = ["--root", str(root), "localize", "--scene", "tiny", "--length", "2", "--preset", "ci",
            "--set", "refine.enabled=false", "--encoder", "simulated", "--json", str(tmp_path / "o.json")]
    assert main(args) == 0
    res = json.loads((tmp_path / "o.json").read_text())
    assert res["encoder"] == "simulated" and res["upper_bound"] and res["encoder_title"] == ORACLE
    cap = capsys.readouterr()
    assert f"encoder {ORACLE}" in cap.out and "warning" not in cap.err
    g = json.loads(graph.read_text())
    g.setdefault("meta", {})["real_data"] = True
    graph.write_text(json.dumps(g))
    assert main(args) == 0
    warn = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    assert len(warn) == 1 and "upper bound" in warn[0]


def test_localize_honours_the_datasets_patch_grid_hint(tmp_path, capsys):
    root = build_tiny_root(tmp_path / "r")
    (root / "index.json").write_text(json.dumps({"scenes": [{"name": "tiny", "sequences": ["walk"]}],
                                                 "importers": {"tiny": {"patch_grid_hint": [8, 6]}}}))
    base = ["--root", str(root), "localize", "--scene", "tiny", "--length", "2", "--preset", "ci",
            "--set", "refine.enabled=false", "--encoder", "simulated", "--json", str(tmp_path / "g.json")]
    assert main(base) == 0
    assert json.loads((tmp_path / "g.json").read_text())["patch_grid"] == [8, 6]
    assert "patch grid 8x6 (the dataset's import hint" in capsys.readouterr().err
    assert main(base + ["--set", "patch_grid=4,3"]) == 0  # an explicit grid wins
    assert json.loads((tmp_path / "g.json").read_text())["patch_grid"] == [4, 3]


def test_eval_defaults_to_learned_and_labels_the_oracle(tmp_path, capsys):
    common = ["eval", "--scenes", "studio_rescan", "--lengths", "2", "--preset", "ci", "--max-sequences", "1",
              "--windows-per-sequence", "1", "--set", "refine.enabled=false", "--quiet"]
    assert main(common + ["--out", str(tmp_path / "l")]) == 0
    res = json.loads((tmp_path / "l" / "results.json").read_text())
    assert res["encoder"] == "learned" and not res["upper_bound"]
    assert {e["source"] for e in res["encoders"]} == {"shipped"}
    assert (tmp_path / "l" / "table.md").read_text().startswith("Encoder: learned (from pixels).")
    assert main(common + ["--encoder", "simulated", "--out", str(tmp_path / "s")]) == 0
    res = json.loads((tmp_path / "s" / "results.json").read_text())
    assert res["encoder"] == "simulated" and res["upper_bound"] and res["encoder_config"]["seed"] == 0
    table = (tmp_path / "s" / "table.md").read_text()
    assert table.startswith(f"Encoder: {ORACLE}; every number below is an upper bound")


def test_run_window_without_an_encoder_uses_the_maps_learned_one(monkeypatch):
    """The library's default too: no encoder given is the learned one, never the oracle."""
    import sg2loc.experiments.evaluate as ev
    from sg2loc.core.config import preset
    from sg2loc.io.datasets.native import SampleRoot, default_root

    got = {}

    class Stop(Exception):
        pass

    class Capture:
        def __init__(self, scene, window, encoder, cfg):
            got["encoder"] = encoder
            raise Stop

    monkeypatch.setattr(ev, "Localizer", Capture)
    root = SampleRoot(default_root())
    pr = ev.pairings(root, ["studio_rescan"])[0]
    with pytest.raises(Stop):
        ev.run_window(root, ev.WindowTask(pr, "seq0", 0, 2), preset("ci"))
    assert type(got["encoder"]).__name__ == "LearnedEncoder"


def test_help_names_the_oracle(capsys):
    with pytest.raises(SystemExit):
        main(["localize", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "oracle (reads the frame's ground-truth labels)" in out and "the default)" in out


@pytest.fixture(autouse=True)
def _no_user_cache(tmp_path, monkeypatch):
    """Shipped weights only: nothing may come from (or go to) the user's cache."""
    monkeypatch.setenv("SG2LOC_CACHE_DIR", str(tmp_path / "cache"))
    yield
    if (tmp_path / "cache").exists():
        shutil.rmtree(tmp_path / "cache")

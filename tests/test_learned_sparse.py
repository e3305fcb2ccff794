"""Training the learned encoder on an open, box-level map (a floor, partial walls, a few boxes,
no ceiling): views are aimed at the map and the hit-fraction threshold follows the map, so
training and the default (learned) localization work where uniform views mostly miss it."""
import json

import numpy as np
import pytest

from conftest import LEARNED_FAST, make_tiny_scene
from sparse_fixture import build_sparse_root, make_sparse_scene
from sg2loc.cli import main
from sg2loc.learned.choice import learned_config
from sg2loc.learned.config import LearnedEncoderConfig
from sg2loc.learned.encoder import train_encoder
from sg2loc.learned.views import (OPEN_MIN_HIT_FRACTION, make_views, render_views, sample_poses,
                                  training_camera)

GRID = (16, 9)


@pytest.fixture(scope="module")
def sparse():
    return make_sparse_scene()


def _hit(scene, poses, cfg):
    return render_views(scene, poses, training_camera(GRID, cfg), GRID)[1]


def test_uniform_views_mostly_miss_the_open_map(sparse):
    """The failure this fixes: fewer than a fifth of uniform views reach the closed-room
    threshold, so six rounds of them cannot fill a training set."""
    cfg = LearnedEncoderConfig()
    hf = _hit(sparse, sample_poses(sparse, 300, np.random.default_rng(0), cfg), cfg)
    assert (hf >= cfg.min_hit_fraction).mean() < 0.2


def test_aimed_views_look_at_the_map(sparse):
    cfg = LearnedEncoderConfig()
    uniform = _hit(sparse, sample_poses(sparse, 300, np.random.default_rng(1), cfg), cfg)
    aimed = _hit(sparse, sample_poses(sparse, 300, np.random.default_rng(1), cfg, aim=True), cfg)
    assert np.median(aimed) > np.median(uniform) + 0.15
    # An open map has no ceiling to stay under: heights span the configured range.
    z = sample_poses(sparse, 300, np.random.default_rng(2), cfg, aim=True)[:, 2, 3]
    assert z.max() > sparse.bounds_max[2] + 0.2 and z.min() >= cfg.height_range[0] - 1e-6


def test_open_map_views_meet_an_adapted_threshold_and_closed_rooms_keep_theirs(sparse):
    cfg = LearnedEncoderConfig()
    intr = training_camera(GRID, cfg)
    v = make_views(sparse, 120, intr, GRID, cfg, np.random.default_rng(0))
    assert len(v) == 120 and OPEN_MIN_HIT_FRACTION <= v.min_hit_fraction < cfg.min_hit_fraction
    hf = _hit(sparse, v.poses, cfg)  # the zoom level changes the hit fraction a little
    assert np.median(hf) >= v.min_hit_fraction
    objects = (v.labels < len(sparse.objects)).mean(1)
    assert objects.mean() > 0.3  # the views teach the map's objects, not only "none"
    closed = make_views(make_tiny_scene(), 60, intr, GRID, cfg, np.random.default_rng(0))
    assert closed.min_hit_fraction == cfg.min_hit_fraction
    assert (_hit(make_tiny_scene(), closed.poses, cfg) >= 0.7).all()


def test_a_map_with_nothing_to_see_gives_a_one_line_error(sparse):
    cfg = LearnedEncoderConfig(pitch_range_deg=(60.0, 80.0))  # every view looks at the sky
    with pytest.raises(ValueError) as e:
        make_views(sparse, 40, training_camera(GRID, cfg), GRID, cfg, np.random.default_rng(0))
    assert "rendered views see enough of the map" in str(e.value) and "\n" not in str(e.value)


def test_training_and_default_localization_on_the_open_map(sparse, tmp_path, monkeypatch, capsys):
    enc = train_encoder(sparse, GRID, learned_config("default", dict(LEARNED_FAST, ensemble="1")))
    assert enc.report.held_out_accuracy is not None
    root = build_sparse_root(tmp_path / "root", n_frames=4)
    monkeypatch.setenv("SG2LOC_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "r.json"
    assert main(["--root", str(root), "localize", "--scene", "sparse", "--sequence", "walk", "--length", "3",
                 "--preset", "ci", "--encoder-preset", "tiny", "--set", "refine.enabled=false", "--set", "init.cell_size=0.6",
                 "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["encoder"] == "learned" and not res["upper_bound"]
    assert "rendered views see enough" not in capsys.readouterr().err

"""The learned encoder's cache key covers the training recipe's code (sg2loc/learned/recipe.py),
and the shipped sample encoders keep their quality (a floor of patch top-1 on one query
sequence, loaded, never trained)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sg2loc.learned import LearnedEncoderConfig, recipe
from sg2loc.learned.choice import learned_encoder, learned_key, locate_learned

ROOT = Path(__file__).resolve().parents[1]


def test_the_recipe_code_is_the_versioned_one():
    """Fails when model.py / train.py / views.py change in code (not in comments): then bump
    RECIPE_VERSION and rebuild the shipped encoders (`sg2loc samples build`), or, if the change
    cannot alter the trained weights, record the new digest as RECIPE_DIGEST."""
    assert recipe.recipe_digest() == recipe.RECIPE_DIGEST, (
        f"the learned encoder's training code changed (digest {recipe.recipe_digest()}, versioned "
        f"{recipe.RECIPE_DIGEST}): bump RECIPE_VERSION or record the digest (sg2loc/learned/recipe.py)")
    assert recipe.recipe_id() == str(recipe.RECIPE_VERSION)


def test_the_digest_sees_code_not_comments_or_docstrings():
    src = 'def f(x):\n    """Doc."""\n    return x * 2  # double\n'
    same = 'def f(x):\n    """Another doc, longer."""\n    # a comment\n    return x*2\n'
    other = 'def f(x):\n    """Doc."""\n    return x * 3\n'
    d = recipe.source_digest({"m.py": src})
    assert recipe.source_digest({"m.py": same}) == d
    assert recipe.source_digest({"m.py": other}) != d
    assert recipe.source_digest({"n.py": src}) != d  # the module's name counts too


def test_an_unversioned_recipe_change_changes_every_cache_key(monkeypatch):
    """A recipe change nobody versioned must not reuse old weights: cached or shipped."""
    from sg2loc.io.datasets.native import SampleRoot

    r = SampleRoot(ROOT / "sample_scenes")
    sg = r.scene_graph("studio")
    cam = r.sequence("studio_rescan", "seq0").intrinsics
    cfg = LearnedEncoderConfig(ensemble=1)
    before = learned_key(sg, (16, 9), cam, cfg)
    assert locate_learned(sg, r.root / "studio" / "map", (16, 9), cam, cfg)[2] == "shipped"
    monkeypatch.setattr(recipe, "recipe_digest", lambda: "0" * 20)
    after = learned_key(sg, (16, 9), cam, cfg)
    assert after != before
    assert locate_learned(sg, r.root / "studio" / "map", (16, 9), cam, cfg, ROOT / "no_cache")[2] == "trained"
    monkeypatch.setattr(recipe, "RECIPE_VERSION", 2)
    monkeypatch.setattr(recipe, "RECIPE_DIGEST", "0" * 20)
    assert learned_key(sg, (16, 9), cam, cfg) not in (before, after)


# Measured with the shipped files: 0.775 (studio map, studio_rescan/seq0, every 3rd frame, 2026-12-25).
SHIPPED_TOP1_FLOOR = 0.72


def test_the_shipped_sample_encoder_keeps_its_patch_accuracy(tmp_path):
    """The default encoder shipped with the studio map, on its cross-temporal queries (the
    studio rescan's seq0): patch top-1 over the map's objects against the frames' GT labels
    (read here only to score), by the ray casts' patch rule. No training: a missing or stale
    shipped file is a failure, not a retrain."""
    from sg2loc.core.encoders import patch_majority
    from sg2loc.io.datasets.native import SampleRoot

    r = SampleRoot(ROOT / "sample_scenes")
    sg = r.scene_graph("studio")
    seq = r.sequence("studio_rescan", "seq0")
    cfg = LearnedEncoderConfig()
    grid = (16, 9)
    _, _, source = locate_learned(sg, r.root / "studio" / "map", grid, seq.intrinsics, cfg, tmp_path)
    assert source == "shipped", "the studio map's default learned encoder is not shipped (sg2loc samples build)"
    enc, src = learned_encoder(sg, r.root / "studio" / "map", grid, seq.intrinsics, cfg, tmp_path)
    assert src.source == "shipped" and src.networks == 2
    correct = labelled = 0
    for k in range(0, len(seq), 3):
        f = seq.frame(k)
        ids, share = patch_majority(f.labels, grid)
        truth = np.array([sg.index_of_id.get(int(i), -1) for i in ids])
        truth = np.where((ids > 0) & (share >= 0.5), truth, -1)
        top = enc.probabilities(f, f"studio_rescan/seq0/{k}")[:, :enc.n_objects].argmax(1)
        labelled += int((truth >= 0).sum())
        correct += int(((truth >= 0) & (top == truth)).sum())
    assert labelled > 500
    top1 = correct / labelled
    assert top1 >= SHIPPED_TOP1_FLOOR, f"shipped encoder patch top-1 {top1:.3f} < {SHIPPED_TOP1_FLOOR}"

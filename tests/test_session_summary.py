"""app.session.summary: the JSON view of a snapshot and the encoder's per-patch confidence."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from app.session import Session, SessionSpec, predicted_confidence, snapshot_summary
from sg2loc.io.datasets.native import SampleRoot
from conftest import tiny_learned_options

SPEC = dict(scene="tiny", length=3, preset="ci", overrides={"refine.enabled": False})


@pytest.fixture(scope="module")
def snaps(tiny_root):
    s = Session(SampleRoot(tiny_root), SessionSpec(**SPEC), learned=tiny_learned_options())
    try:
        s.step("frame").result()
        yield s, s.snapshots()
    finally:
        s.close()


def test_the_summary_is_plain_json_with_the_snapshot_scalars(snaps):
    _, (init, upd) = snaps
    out = snapshot_summary(upd)
    assert json.loads(json.dumps(out)) == out
    assert out["phase"] == "update" and out["step"] == upd.step and out["n_particles"] == upd.n_particles
    assert out["pos_error"] == pytest.approx(float(upd.pos_error))
    assert np.allclose(out["mle_pose"], upd.mle_pose, atol=1e-6) and len(out["gt_pose"]) == 4
    assert set(out["timings"]) == set(upd.timings)
    assert snapshot_summary(init)["phase"] == "init"


def test_the_default_learned_encoder_reports_confidence_and_is_named(snaps):
    s, (init, upd) = snaps
    assert s.encoder_kind == "learned"  # every session's default
    conf = predicted_confidence(s, upd)
    assert conf is not None and conf.shape == upd.predicted_labels.shape
    info = s.snapshot_encoder(upd)
    assert info["kind"] == "learned" and info["title"] == "learned (from pixels)"
    assert info["key"] == s.encoder_source["key"] and info["map"] == "tiny" and info["networks"] == 1
    assert s.snapshot_encoder(init) == info  # the init snapshot too: it has predicted labels
    out = snapshot_summary(upd, info)
    assert out["encoder"] == info and json.loads(json.dumps(out)) == out


def test_the_oracle_reports_no_confidence_and_is_named_as_one(tiny_root):
    s = Session(SampleRoot(tiny_root), SessionSpec(**SPEC, encoder={"kind": "simulated"}),
                learned=tiny_learned_options())
    try:
        upd = s.step("frame").result()
        assert predicted_confidence(s, upd) is None  # the simulated encoder has no confidence
        assert s.snapshot_encoder(upd) == {"kind": "simulated",
                                           "title": "oracle (reads the frame's ground-truth labels)"}
    finally:
        s.close()


def fake(labels, ids, conf):
    """A session whose encoder predicts ``labels`` (instance ids) with confidence ``conf``."""
    index = np.array([list(ids).index(v) if v else -1 for v in labels.ravel()])
    emb = SimpleNamespace(confidence=conf.ravel(), pred_index=index)
    loc = SimpleNamespace(embeddings=lambda frame: emb, scene=SimpleNamespace(instance_ids=np.asarray(ids)))
    return SimpleNamespace(loc=loc)


def test_confidence_of_the_current_encoder_and_none_for_another_ones_labels():
    labels = np.array([[3, 0], [5, 3]])
    conf = np.array([[0.9, 0.8], [0.5, 0.7]])
    snap = SimpleNamespace(predicted_labels=labels, frame=2)
    out = predicted_confidence(fake(labels, [0, 3, 5], conf), snap)
    assert out.dtype == np.float32 and out.shape == (2, 2)
    assert np.allclose(out, [[0.9, 0.0], [0.5, 0.7]])  # no object predicted: 0
    other = SimpleNamespace(predicted_labels=np.array([[5, 0], [5, 3]]), frame=2)  # swapped since
    assert predicted_confidence(fake(labels, [0, 3, 5], conf), other) is None

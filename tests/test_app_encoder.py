"""The explorer's encoder panels without a browser (issue 34): the learned encoder named from
the first screen, the training progress shown in place of the predicted labels while the
steps wait (never the oracle meanwhile), the oracle named as one, and a replay's missing
learned encoder with its Train button."""

from __future__ import annotations

import threading

import pytest

import sg2loc.learned.choice as choice
from app.session import LearnedOptions, Session, SessionSpec
from app.viewer import Viewer
from app.viewer.controls import KIND_BY_TITLE
from app.viewer.images import training_card
from sg2loc.io.recording import read_recording
from sg2loc.learned.choice import ORACLE, learned_config

from conftest import LEARNED_FAST, PANEL_SPEC, tiny_learned_options, viewed, wait_for

LEARNED = "predicted patch labels · learned (from pixels)"


@pytest.fixture(scope="module")
def server(viser_server):
    return viser_server


def fresh(tmp_path) -> LearnedOptions:
    """The fast config with an empty cache: the tiny room's learned encoder must train."""
    return LearnedOptions(learned_config("tiny", LEARNED_FAST), str(tmp_path / "cache"))


def test_the_first_screen_names_the_learned_encoder(server, tiny_sample_root):
    with viewed(server, tiny_sample_root, SessionSpec(**PANEL_SPEC)) as (s, v):
        assert s.encoder_kind == "learned" and s.n_snapshots == 1  # only the init phase so far
        assert v.images.predicted.label.startswith(LEARNED)  # not "simulated" until a first step
        assert f"key {s.encoder_source['key'][:8]}" in v.images.predicted.label
        assert v.images.predicted.visible and v.images.confidence.visible  # learned: its confidence too
        assert "encoder: learned (from pixels)" in v.status.content
        c = v.controls
        assert c.encoder_kind.value == "learned (from pixels)" and ORACLE in c.encoder_kind.options
        assert all(KIND_BY_TITLE[t] in s.encoder_kinds() for t in c.encoder_kind.options)
        assert c.widgets["encoder.accuracy"].disabled  # the oracle's knobs: off unless it is chosen
        assert v.encoder_line.content == "" and not v.btn_train.visible


def test_the_oracle_is_named_as_one_in_the_picker_panel_and_status(server, tiny_sample_root):
    with viewed(server, tiny_sample_root, SessionSpec(**PANEL_SPEC)) as (s, v):
        c = v.controls
        c.encoder_kind.value = ORACLE  # the user picks it: then, and only then, it runs
        wait_for(lambda: s.encoder_kind == "simulated", what="the oracle")
        assert not c.widgets["encoder.accuracy"].disabled and ORACLE in c.encoder_info.content
        c.btn_frame.value = True
        wait_for(lambda: s.latest().phase == "update" and v._shown[1] is s.latest(), what="a frame")
        assert v.images.predicted.label == "predicted patch labels · " + ORACLE
        assert f"encoder: **{ORACLE}**" in v.status.content
        assert "encoder.kind learned → simulated" in v.history.content
        # rewound to the init snapshot: the panel names the encoder that produced *that* snapshot
        v.show_index(0)
        assert v.images.predicted.label.startswith(LEARNED)


def test_training_shows_in_place_of_the_labels_while_steps_wait(server, tiny_sample_root, tmp_path,
                                                                monkeypatch):
    gate = threading.Event()
    real = choice.learned_encoder

    def gated(*a, **k):
        assert gate.wait(60)
        return real(*a, **k)

    monkeypatch.setattr(choice, "learned_encoder", gated)
    s = Session(tiny_sample_root, SessionSpec(**PANEL_SPEC), learned=fresh(tmp_path))
    v = Viewer(server, s, client=None)
    try:
        assert s.n_snapshots == 0 and s.waiting_for_encoder
        assert v.images.predicted.visible and "learned encoder training" in v.images.predicted.label
        assert "waiting for the learned encoder" in v.status.content
        assert v.encoder_line.content.startswith("**Training:** learned encoder for map **tiny**")
        assert v.images.query.visible and v.images.depth.visible  # the query, before any snapshot
        assert "nothing runs with the oracle meanwhile" in v.encoder_line.content and not v.btn_train.visible
        v.controls.btn_frame.value = True  # queued behind the training
        wait_for(lambda: any(t == "Step queued" for t, _ in v.notices), what="the queued notice")
        assert s.n_snapshots == 0
        gate.set()
        wait_for(lambda: "%" in v.images.predicted.label and "train" in v.images.predicted.label, 120,
                 what="progress in the title")
        wait_for(lambda: s.n_snapshots >= 2 and v._shown is not None and v._shown[1] is s.latest(), 240,
                 what="the queued init and frame, drawn")
        assert v.images.predicted.label.startswith(LEARNED) and v.encoder_line.content == ""
        assert all(s.snapshot_encoder(x)["kind"] == "learned" for x in s.snapshots())
        assert any(t == "Learned encoder ready" for t, _ in v.notices)
    finally:
        gate.set()
        v.close()
        s.close()
        server.gui.reset()
        server.scene.reset()


def test_training_card_draws_progress_and_time_left():
    tr = {"map": "m", "stage": "train 2/2", "done": 30, "total": 60, "percent": 50.0, "eta_s": 12.0}
    img = training_card(tr, None, 320)
    assert img.shape == (180, 320, 3)
    bar = img[int(70 * 1) + 5, 10:310]  # the progress bar's row: half blue, half grey
    blue = (bar == (40, 100, 235)).all(axis=1)
    assert 0.45 < blue.mean() < 0.55
    assert training_card(None, "this recording's learned encoder is not on disk", 320).shape == (180, 320, 3)


def test_a_replay_missing_its_learned_encoder_offers_to_train_it(server, tiny_sample_root, tmp_path):
    with viewed(server, tiny_sample_root, SessionSpec(**PANEL_SPEC)) as (s, v):
        s.step("frame").result(60)
        s.save_recording(tmp_path / "r.sg2rec").result(60)
    r = Session(tiny_sample_root, SessionSpec(**PANEL_SPEC), recording=read_recording(tmp_path / "r.sg2rec"),
                learned=fresh(tmp_path))
    v = Viewer(server, r, client=None)
    try:
        assert r.encoder_status() == "missing" and v.btn_train.visible
        assert "is not on disk here" in v.encoder_line.content
        # the stored labels stay, titled by the recorded encoder that made them
        assert v.images.predicted.label.startswith(LEARNED)
        v.controls.btn_step.value = True  # a step says why it cannot run, in one line
        wait_for(lambda: any("not on disk here" in b for _, b in v.notices), what="the refusal")
        v.btn_train.value = True
        wait_for(lambda: r.encoder_kind == "learned", 240, what="the trained encoder")
        wait_for(lambda: not v.btn_train.visible, what="the button hidden")
        wait_for(lambda: v.images.predicted.label.startswith(LEARNED), 30, "the stored labels again")
    finally:
        v.close()
        r.close()
        server.gui.reset()
        server.scene.reset()

"""app.session.encoders: the EncoderChoice collaborator (kinds, the simulated stand-in for a
learned encoder not on disk, background training and what a failed one leaves)."""

from __future__ import annotations

import time

import pytest

import sg2loc.learned.choice as choice
from app.session import LearnedOptions, Session, SessionError, SessionSpec
from sg2loc.core.encoders import SimulatedEncoder
from sg2loc.io.datasets.native import SampleRoot

SPEC = dict(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False})


class Recorder:
    def __init__(self):
        self.events = []

    def on_snapshot(self, session, snap):
        pass

    def on_event(self, session, kind, info):
        self.events.append((kind, info))


@pytest.fixture
def session(tiny_root, tmp_path):
    s = Session(SampleRoot(tiny_root), SessionSpec(**SPEC), learned=LearnedOptions(cache_dir=str(tmp_path)))
    yield s
    s.close()


def wait_for(pred, timeout=30.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError("timed out")


def test_kinds_and_their_checks(session):
    enc = session.encoders
    assert enc.kinds() == ["simulated", "learned"]  # no features.npz in the tiny walk
    assert enc.check_kind(None, "tiny", "walk") == "simulated"
    assert enc.check_kind("learned", "tiny", "walk") == "learned"
    with pytest.raises(SessionError, match="unknown encoder kind 'clip' \\(choose from simulated, learned, precomputed\\)"):
        enc.check_kind("clip", "tiny", "walk")
    with pytest.raises(SessionError, match="has no stored patch features"):
        enc.check_kind("precomputed", "tiny", "walk")
    assert enc.features_path("tiny", "walk").name == "features.npz"


def test_a_learned_encoder_not_on_disk_falls_back_to_the_simulated_one(session):
    s = session
    assert s.encoders.learned_ready() is False  # an empty cache, nothing shipped
    enc, kind = s.encoders.encoder_or_fallback("learned", s.config, s.encoder_config)
    assert kind == "simulated" and isinstance(enc, SimulatedEncoder) and s.encoder_source is None


def test_ensure_learned_does_nothing_unless_the_learned_one_is_wanted(session):
    s = session
    s.encoders.ensure_learned()
    assert s.encoders.training is None and s.encoders._trainer is None and s.encoder_training is None


def test_a_failed_background_training_reports_and_gives_up_the_wish(session, monkeypatch):
    s = session
    rec = Recorder()
    s.add_listener(rec)

    def failing(graph, folder, grid, cam, config, cache_dir, progress):
        assert graph is s.graph and tuple(grid) == tuple(s.config.patch_grid)
        progress("render", 1, 1)
        raise RuntimeError("no GPU here\nsecond line")

    monkeypatch.setattr(choice, "learned_encoder", failing)
    s.configure(encoder={"kind": "learned"}).result()
    assert s.encoder_kind == "simulated"  # meanwhile the filter keeps a simulated encoder
    wait_for(lambda: any(k == "error" for k, _ in rec.events))
    wait_for(lambda: s.encoder_wanted == "simulated")
    kinds = [k for k, _ in rec.events]
    assert kinds.index("encoder") < kinds.index("error")
    assert ("error", {"message": "learned encoder: RuntimeError: no GPU here"}) in rec.events
    assert rec.events[-1] == ("encoder", {"training": None})
    assert s.encoder_training is None
    assert any(e["event"] == "encoder_training" for e in s.log)


def test_learned_done_swaps_nothing_in_when_another_kind_is_wanted_by_then(session):
    s = session
    assert s.submit(lambda: s.encoders.learned_done(None)).result() is True
    assert s.encoder_kind == s.encoder_wanted == "simulated"
    assert not any(e["event"] == "config" for e in s.log)


def test_a_trainer_that_ends_at_once_does_not_break_the_start_event(session, monkeypatch):
    """The "encoder" event at the start carries the training as it began, even when the
    trainer thread has already ended (training None) by the time it is emitted."""
    s = session
    rec = Recorder()
    s.add_listener(rec)
    monkeypatch.setattr(choice, "learned_encoder", lambda *a: (_ for _ in ()).throw(RuntimeError("at once")))
    log = s._log

    def slow_log(event, **info):
        if event == "encoder_training":
            wait_for(lambda: s.encoders.training is None)  # the trainer has failed and cleared it
        return log(event, **info)

    monkeypatch.setattr(s, "_log", slow_log)
    s.configure(encoder={"kind": "learned"}).result()
    assert rec.events[0] == ("encoder", {"training": {"map": "tiny", "stage": "render", "done": 0, "total": 0}})
    wait_for(lambda: s.encoder_wanted == "simulated")


def test_training_text_names_an_ensembles_member():
    """The explorer's progress line: one network as before, an ensemble's member (stage
    "train 2/2", sg2loc.learned.encoder.member_progress) by number."""
    from app.viewer.controls import training_text
    from sg2loc.learned.encoder import member_progress

    assert training_text({"map": "m", "stage": "train", "done": 3, "total": 4}) == \
        "learned encoder for map **m**: training 3/4 steps (75%)"
    got = []
    member_progress(lambda *a: got.append(a), 1, 2)("render", 5, 10)
    assert got == [("render 2/2", 5, 10)]
    assert training_text({"map": "m", "stage": got[0][0], "done": 5, "total": 10}) == \
        "learned encoder for map **m**: network 2/2: rendering training views 5/10 views (50%)"
    f = lambda *a: None  # noqa: E731
    assert member_progress(f, 0, 1) is f and member_progress(None, 0, 2) is None


def test_encoder_text_says_how_many_networks_are_averaged():
    from types import SimpleNamespace as NS

    from app.viewer.controls import encoder_text

    src = {"map": "m", "source": "shipped", "key": "aaa+bbb", "held_out_accuracy": 0.5, "networks": 2}
    s = NS(encoder_kind="learned", encoder_wanted="learned", encoder_training=None, encoder_source=src,
           pairing=NS(map_scene="m"))
    assert "(shipped with the map; 2 networks averaged; held-out render accuracy 50%)" in encoder_text(s)
    s.encoder_source = {**src, "depth_networks": 1}
    assert "(shipped with the map; 2 networks averaged, 1 with depth; held-out render accuracy 50%)" in encoder_text(s)
    s.encoder_source = {**src, "key": "aaa", "networks": 1}
    assert "(shipped with the map; held-out render accuracy 50%)" in encoder_text(s)

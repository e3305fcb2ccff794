"""app.session.encoders: the EncoderChoice collaborator (kinds, learned by default, steps that
wait while the learned encoder trains, never the oracle meanwhile, what a failed training
leaves, and the dataset's patch-grid hint)."""

from __future__ import annotations

import json
import threading
import time

import pytest

import sg2loc.learned.choice as choice
from app.session import LearnedOptions, Session, SessionError, SessionSpec
from app.session.encoders import PendingEncoder, training_progress
from sg2loc.core.config import DEFAULT_PRESET
from sg2loc.core.encoders import SimulatedEncoder
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.learned.choice import learned_config

from conftest import LEARNED_FAST, build_tiny_root, tiny_learned_options

SPEC = dict(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False})


class Recorder:
    def __init__(self):
        self.events = []

    def on_snapshot(self, session, snap):
        pass

    def on_event(self, session, kind, info):
        self.events.append((kind, info))


@pytest.fixture
def fresh(tmp_path):
    """LearnedOptions (the fast config) with an empty cache: the tiny room's encoder must train."""
    return LearnedOptions(learned_config("tiny", LEARNED_FAST), str(tmp_path / "cache"))


@pytest.fixture
def session(tiny_root, fresh):
    """An oracle session (asked for explicitly) whose learned encoder is not on disk."""
    s = Session(SampleRoot(tiny_root), SessionSpec(**SPEC, encoder={"kind": "simulated"}), learned=fresh)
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
    assert enc.kinds() == ["learned", "simulated"]  # no features.npz in the tiny walk
    assert enc.check_kind(None, "tiny", "walk") == "learned"  # the default
    assert enc.check_kind("simulated", "tiny", "walk") == "simulated"
    with pytest.raises(SessionError, match="unknown encoder kind 'clip' \\(choose from learned, simulated, precomputed\\)"):
        enc.check_kind("clip", "tiny", "walk")
    with pytest.raises(SessionError, match="has no stored patch features"):
        enc.check_kind("precomputed", "tiny", "walk")
    assert enc.features_path("tiny", "walk").name == "features.npz"


def test_a_new_session_defaults_to_the_learned_encoder_and_the_default_preset(tiny_root):
    spec = SessionSpec(scene="tiny", length=3, overrides={"refine.enabled": False})
    assert spec.preset == DEFAULT_PRESET and "kind" not in spec.encoder
    s = Session(SampleRoot(tiny_root), spec, learned=tiny_learned_options())  # its cache holds the weights
    try:
        assert s.spec.preset == DEFAULT_PRESET and s.encoder_wanted == s.encoder_kind == "learned"
        assert type(s.encoder).__name__ == "LearnedEncoder" and s.encoder_source["source"] == "cache"
        init = s.latest()
        assert init.phase == "init" and s.snapshot_encoder(init)["kind"] == "learned"
        d = s.describe()
        assert d["status"] == "idle" and d["message"] is None and d["encoder_title"] == "learned (from pixels)"
        assert d["snapshot_encoder"]["key"] == s.encoder_source["key"]
    finally:
        s.close()


def test_a_learned_encoder_not_on_disk_is_pending_never_the_oracle(session):
    s = session
    assert s.encoders.learned_ready() is False  # an empty cache, nothing shipped
    enc, kind = s.encoders.build("learned", s.config, s.encoder_config)
    assert kind is None and isinstance(enc, PendingEncoder) and s.encoder_source is None
    with pytest.raises(SessionError, match="waiting for the learned encoder"):
        enc.encode(None, "k")


def test_steps_wait_while_the_learned_encoder_trains_and_the_oracle_never_runs(tiny_root, fresh, monkeypatch):
    """A session on a map without learned weights: no snapshot until the encoder is trained
    (the init and the asked-for frame are queued), none of them made by the oracle."""
    oracle_calls = []
    real_encode = SimulatedEncoder.encode
    monkeypatch.setattr(SimulatedEncoder, "encode",
                        lambda self, *a, **k: oracle_calls.append(1) or real_encode(self, *a, **k))
    gate = threading.Event()
    real_train = choice.learned_encoder

    def gated(*a, **k):  # the real (fast) training, started once the test has looked at the wait
        assert gate.wait(60), "the test never opened the gate"
        return real_train(*a, **k)

    monkeypatch.setattr(choice, "learned_encoder", gated)
    rec = Recorder()
    t0 = time.monotonic()
    s = Session(SampleRoot(tiny_root), SessionSpec(**SPEC), learned=fresh)  # answers at once
    try:
        s.add_listener(rec)
        assert time.monotonic() - t0 < 20 and s.encoder_wanted == "learned" and s.encoder_kind is None
        assert s.waiting_for_encoder and s.latest() is None and s.n_snapshots == 0
        fut = s.step("frame")
        time.sleep(0.5)
        assert not fut.done() and s.n_snapshots == 0  # queued, not run with a stand-in
        d = s.describe()
        assert d["status"] == "waiting_for_encoder" and d["encoder"] is None and d["encoder_status"] == "training"
        assert d["encoder_training"]["map"] == "tiny" and "waiting for the learned encoder" in d["message"]
        json.dumps(d)  # plain JSON
        gate.set()
        snap = fut.result(timeout=240)
        assert snap.phase == "update" and s.encoder_kind == "learned"
        assert [x.phase for x in s.snapshots()] == ["init", "update"]  # the queued init, then the frame
        assert all(s.snapshot_encoder(x)["kind"] == "learned" for x in s.snapshots())
        assert oracle_calls == []  # the simulated encoder never encoded a frame
        swap = [e for e in s.log if e["event"] == "config" and e.get("source") == "encoder"]
        assert swap and swap[-1]["encoder"]["kind"] == ["waiting", "learned"]
        stages = {i["training"]["stage"] for k, i in rec.events if k == "encoder" and i.get("training")}
        assert {"render", "train"} <= stages
        last = [i["training"] for k, i in rec.events if k == "encoder" and i.get("training")][-1]
        assert last["percent"] == 100.0 and last["eta_s"] == 0.0
    finally:
        gate.set()
        s.close()


def test_training_progress_gives_percent_and_the_stage_time_left():
    tr = {"map": "m", "stage": "train", "done": 25, "total": 100, "stage_t0": 10.0}
    out = training_progress(tr, now=20.0)
    assert out == {"map": "m", "stage": "train", "done": 25, "total": 100, "percent": 25.0, "elapsed_s": 10.0,
                   "eta_s": 30.0}
    assert training_progress({**tr, "done": 0}, now=20.0)["eta_s"] is None  # no rate yet
    assert training_progress(None) is None


def test_ensure_learned_does_nothing_unless_the_learned_one_is_wanted(session):
    s = session
    s.encoders.ensure_learned()
    assert s.encoders.training is None and s.encoders._trainer is None and s.encoder_training is None


def test_a_failed_background_training_fails_the_queued_steps_and_can_be_retried(session, monkeypatch):
    s = session
    rec = Recorder()
    s.add_listener(rec)
    calls = []

    def failing(graph, folder, grid, cam, config, cache_dir, progress):
        assert graph is s.graph and tuple(grid) == tuple(s.config.patch_grid)
        calls.append(1)
        progress("render", 1, 1)
        raise RuntimeError("no GPU here\nsecond line")

    monkeypatch.setattr(choice, "learned_encoder", failing)
    s.configure(encoder={"kind": "learned"}).result()
    assert s.encoder_kind is None and s.waiting_for_encoder  # no oracle meanwhile
    wait_for(lambda: any(k == "error" for k, _ in rec.events))
    wait_for(lambda: s.encoder_status() == "failed")
    assert s.encoder_wanted == "learned"  # the wish stays; nothing falls back to the oracle
    kinds = [k for k, _ in rec.events]
    assert kinds.index("encoder") < kinds.index("error")
    assert ("error", {"message": "learned encoder: RuntimeError: no GPU here"}) in rec.events
    assert rec.events[-1] == ("encoder", {"training": None})
    with pytest.raises(SessionError, match="failed to train \\(RuntimeError: no GPU here\\): retry") as e:
        s.step("phase")
    assert e.value.status == 409 and "\n" not in e.value.message
    assert s.train_encoder().result() is True  # the retry runs the training again
    wait_for(lambda: len(calls) == 2 and s.encoder_status() == "failed")
    s.configure(encoder={"kind": "simulated"}).result()  # the user picks the oracle: it runs
    assert s.encoder_kind == "simulated" and s.encoders.error is None
    assert s.step("phase").result(60).phase == "update"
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
    kind, info = rec.events[0]
    assert kind == "encoder" and {k: info["training"][k] for k in ("map", "stage", "done", "total")} == \
        {"map": "tiny", "stage": "render", "done": 0, "total": 0}
    wait_for(lambda: s.encoder_status() == "failed")


def test_a_datasets_patch_grid_hint_is_used_unless_overridden(tmp_path):
    root = build_tiny_root(tmp_path / "scenes")
    (root / "index.json").write_text(json.dumps({"importers": {"tiny": {"patch_grid_hint": [8, 6]}}}))
    r = SampleRoot(root)
    oracle = {"kind": "simulated"}  # the grid is what is tested: no training for the 8x6 grid
    s = Session(r, SessionSpec(**SPEC, encoder=oracle), learned=tiny_learned_options())
    try:
        assert tuple(s.config.patch_grid) == (8, 6) and s.latest().predicted_labels.shape == (6, 8)
        s.configure(preset="ci").result()  # a preset replaces the overrides, not the dataset's hint
        assert tuple(s.config.patch_grid) == (8, 6)
        s.configure(overrides={"patch_grid": "4,3"}).result()
        assert tuple(s.config.patch_grid) == (4, 3)
    finally:
        s.close()
    s = Session(r, SessionSpec(**{**SPEC, "overrides": {"patch_grid": "16,9"}}, encoder=oracle),
                learned=tiny_learned_options())
    try:
        assert tuple(s.config.patch_grid) == (16, 9)  # the user's grid wins
    finally:
        s.close()
    (root / "index.json").write_text(json.dumps({"importers": {"tiny": {"patch_grid_hint": "x"}}}))
    with pytest.raises(Exception):
        SampleRoot(root).patch_grid_hint(["tiny"])


def test_training_text_names_an_ensembles_member():
    """The explorer's progress line: one network as before, an ensemble's member (stage
    "train 2/2", sg2loc.learned.encoder.member_progress) by number."""
    from app.viewer.controls import training_text
    from sg2loc.learned.encoder import member_progress

    assert training_text({"map": "m", "stage": "train", "done": 3, "total": 4}) == \
        "learned encoder for map **m**: training 3/4 steps (75%)"
    assert training_text({"map": "m", "stage": "train", "done": 3, "total": 4, "eta_s": 12.4}) == \
        "learned encoder for map **m**: training 3/4 steps (75%), about 12 s left in this stage"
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

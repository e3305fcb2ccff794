"""app.session.recordings: the Recordings collaborator (branch table, save, load, the window
of teleported segments), driven directly on the session's worker."""

from __future__ import annotations

import numpy as np
import pytest

from app.session import Session, SessionError, SessionSpec
from sg2loc.io.recording import read_recording

from conftest import TINY_SPEC as SPEC, on_worker, tiny_learned_options, wait_for
from session_aliases import root, session  # noqa: F401


def same(a, b) -> bool:
    return (a.step == b.step and a.phase == b.phase and np.array_equal(a.xyz, b.xyz)
            and np.array_equal(a.weight, b.weight))


def branched(s):
    """A: to the end; B: forked at snapshot 3 with another sigma, teleported, one frame on."""
    s.step("all").result()
    s.fork(3, overrides={"observation.sigma": 0.4}).result()
    s.teleport(1).result()
    s.step("frame").result()


def test_meta_lists_each_branch_with_its_own_snapshots_and_parameters(session):
    s = session
    branched(s)
    meta = on_worker(s, s.recordings.meta)
    assert meta["kind"] == "sg2loc-session" and meta["current"] == 1 and meta["compare"] is None
    a, b = meta["branches"]
    assert a["own"] == len(s.branches[0].snapshots) and a["overrides"] == {"refine.enabled": False}
    assert b["own"] == s.n_snapshots - 4 and b["fork_index"] == 3 and b["parent"] == 0
    assert b["overrides"]["observation.sigma"] == 0.4 and b["segments"] == [list(x) for x in s.segments]
    assert len(b["segments"]) == 2 and a["segments"] == [["walk", 0, 4]]


def test_a_recording_round_trips_branches_segments_and_state(session, root, tmp_path):
    s = session
    branched(s)
    n = on_worker(s, lambda: s.recordings.save(tmp_path / "r.sg2rec"))
    snaps, meta = read_recording(tmp_path / "r.sg2rec")
    assert n == len(snaps) == len(s.branches[0].snapshots) + s.n_snapshots - 4
    r = Session(root, SessionSpec(**SPEC), recording=(snaps, meta), learned=tiny_learned_options())
    try:
        assert r.branch_id == 1 and sorted(r.branches) == [0, 1] and r.segments == s.segments
        assert r.window.keys == s.window.keys  # rebuilt from the segments (the teleport included)
        assert all(same(x, y) for x, y in zip(r.snapshots(), s.snapshots()))
        assert r.branches[1].snapshots[3] is r.branches[0].snapshots[3]  # the shared prefix
        assert r.state.step_index == s.state.step_index and r.config.observation.sigma == 0.4
        assert same(r.step("phase").result(), s.step("phase").result())  # resumes exactly
    finally:
        r.close()


def test_a_plain_localize_recording_opens_as_one_branch(session, root):
    s = session
    s.step("frame").result()
    snaps = s.snapshots()
    r = Session(root, SessionSpec(**SPEC), recording=(snaps, {"kind": "localize"}), learned=tiny_learned_options())
    try:
        assert r.n_snapshots == len(snaps) and r.state is snaps[-1].state and len(r.branch_list()) == 1
    finally:
        r.close()


def test_a_recording_without_its_main_branch_is_refused(root):
    meta = {"kind": "sg2loc-session", "branches": [{"id": 1, "name": "B", "own": 0}]}
    with pytest.raises(SessionError, match="the recording has no main branch"):
        Session(root, SessionSpec(**SPEC), recording=([], meta), learned=tiny_learned_options())


def test_saving_where_nothing_can_be_written_says_so(session, tmp_path):
    with pytest.raises(SessionError, match="cannot write the recording"):
        on_worker(session, lambda: session.recordings.save(tmp_path))  # a folder, not a file


def test_segments_window_joins_the_parts_as_a_teleport_does(session, root):
    s = session
    s.step("frame").result()
    s.teleport(2).result()
    win = s.recordings.segments_window(s.segments)
    assert win.keys == s.window.keys and len(win) == 4
    for a, b in zip(win.frames, s.window.frames):
        assert np.allclose(a.odom_from_cam, b.odom_from_cam) and np.array_equal(a.world_from_cam_gt, b.world_from_cam_gt)


def test_a_recording_names_the_encoder_of_every_snapshot(session, root, tmp_path):
    s = session
    s.step("frame").result()
    s.configure(encoder={"kind": "simulated"}).result()  # the oracle from here on, asked for
    s.step("frame").result()
    on_worker(s, lambda: s.recordings.save(tmp_path / "r.sg2rec"))
    snaps, meta = read_recording(tmp_path / "r.sg2rec")
    kinds = [meta["encoders"][i]["kind"] for i in meta["snapshot_encoders"]]
    assert kinds == [s.snapshot_encoder(x)["kind"] for x in s.snapshots()]
    assert kinds[0] == "learned" and kinds[-1] == "simulated" and "simulated" in set(kinds)
    learned = meta["encoders"][0]
    assert learned["title"] == "learned (from pixels)" and learned["key"] and learned["map"] == "tiny"
    assert meta["encoders"][1]["title"] == "oracle (reads the frame's ground-truth labels)"
    assert meta["branches"][0]["encoder_kind"] == "simulated"
    r = Session(root, SessionSpec(**SPEC), recording=(snaps, meta), learned=tiny_learned_options())
    try:
        assert [r.snapshot_encoder(x) for x in r.snapshots()] == [s.snapshot_encoder(x) for x in s.snapshots()]
    finally:
        r.close()


def test_a_replay_whose_learned_encoder_is_missing_says_so_and_trains_it_on_request(session, root, tmp_path):
    from app.session import LearnedOptions
    from sg2loc.learned.choice import learned_config

    from conftest import LEARNED_FAST

    s = session
    s.step("frame").result()
    on_worker(s, lambda: s.recordings.save(tmp_path / "r.sg2rec"))
    snaps, meta = read_recording(tmp_path / "r.sg2rec")
    elsewhere = LearnedOptions(learned_config("tiny", LEARNED_FAST), str(tmp_path / "empty_cache"))
    r = Session(root, SessionSpec(**SPEC), recording=(snaps, meta), learned=elsewhere)
    try:
        assert r.n_snapshots == len(snaps) and r.encoder_kind is None and r.encoder_status() == "missing"
        assert r.encoders.training is None  # nothing re-run or trained by opening it
        d = r.describe()
        assert d["status"] == "waiting_for_encoder" and d["encoder_missing"]["map"] == "tiny"
        assert d["encoder_missing"]["recorded_key"] == s.encoder_source["key"]
        assert "is not on disk here: train it" in d["message"] and d["snapshot_encoder"]["kind"] == "learned"
        with pytest.raises(SessionError, match="not on disk here") as e:
            r.step("phase")  # never the oracle in its place
        assert e.value.status == 409
        assert r.train_encoder().result() is True
        wait_for(lambda: r.encoder_kind == "learned", 240, "the replay's learned encoder")
        assert r.encoder_kind == "learned" and r.encoder_status() == "ready"
        snap = r.step("phase").result(120)
        assert r.snapshot_encoder(snap)["kind"] == "learned" and snap.step == snaps[-1].step + 1
    finally:
        r.close()

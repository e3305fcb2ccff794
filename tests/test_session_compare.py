"""app.session.compare: the A/B Comparison collaborator (B stepped in lock-step, quietly)."""

from __future__ import annotations

import numpy as np
import pytest

from app.session import Session, SessionError, SessionSpec
from sg2loc.io.datasets.native import SampleRoot
from conftest import tiny_learned_options

SPEC = dict(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False})


class Recorder:
    def __init__(self):
        self.snaps, self.events = [], []

    def on_snapshot(self, session, snap):
        self.snaps.append(snap)

    def on_event(self, session, kind, info):
        self.events.append((kind, info))


@pytest.fixture
def session(tiny_root):
    s = Session(SampleRoot(tiny_root), SessionSpec(**SPEC), learned=tiny_learned_options())
    yield s
    s.close()


def start_b(s, sigma=0.6):
    cfg, enc_cfg, base = s._resolve(None, {"observation.sigma": sigma}, None)
    return s.submit(lambda: s.comparison.start(None, cfg, enc_cfg, base, None)).result(timeout=60)


def test_b_is_stepped_in_lockstep_and_its_snapshots_are_not_emitted(session):
    s = session
    rec = Recorder()
    s.add_listener(rec)
    cid = start_b(s)
    assert s.compare_id == cid and s.branch_id == 0
    assert len(s.comparison.snapshots()) == s.n_snapshots == 1  # synced at once: B's init
    assert s.branches[cid].saved["config"].observation.sigma == 0.6
    for _ in range(5):
        s.step("phase").result()
        assert len(s.comparison.snapshots()) == s.n_snapshots
    b, a = s.comparison.snapshots(), s.snapshots()
    assert not any(x is y for x, y in zip(a, b))
    assert all(any(x is y for y in a) for x in rec.snaps)  # the viewer only heard of A's snapshots
    assert ("compare", {"branch": cid}) in rec.events
    # Same seed and RNG stream, different sigma: the weights part after the first update.
    upd = [i for i, x in enumerate(a) if x.phase == "update"][0]
    assert not np.array_equal(a[upd].weight, b[upd].weight)


def test_compare_with_an_existing_branch_refuses_the_current_and_unknown_ones(session):
    s = session
    with pytest.raises(SessionError, match="cannot compare with branch 0") as e:
        s.submit(lambda: s.comparison.start(0)).result()
    assert e.value.status == 400
    with pytest.raises(SessionError, match="cannot compare with branch 7") as e:
        s.submit(lambda: s.comparison.start(7)).result()
    assert e.value.status == 404
    assert s.compare_id is None


def test_stop_ends_the_compare_but_keeps_the_branch(session):
    s = session
    cid = start_b(s)
    assert s.submit(s.comparison.stop).result() is True
    assert s.compare_id is None and cid in s.branches and s.comparison.snapshots() == []
    n_b = len(s.branches[cid].snapshots)
    s.step("phase").result()
    assert len(s.branches[cid].snapshots) == n_b  # no longer stepped along
    assert any(e["event"] == "compare_off" for e in s.log)


def test_a_failing_b_ends_the_compare_with_an_error_event(session):
    s = session
    cid = start_b(s)
    rec = Recorder()
    s.add_listener(rec)

    class Broken:
        def step(self, state):
            raise RuntimeError("B is broken")

    s.branches[cid].saved["loc"] = Broken()
    s.step("phase").result()  # A steps; syncing B fails
    assert s.compare_id is None and s.branch_id == 0
    assert any(k == "error" and "compare branch fork 1" in i["message"] and "B is broken" in i["message"]
               for k, i in rec.events)


def test_check_new_refuses_a_learned_b_that_would_have_to_train_first(session, monkeypatch):
    s = session
    monkeypatch.setattr(s.encoders, "learned_ready", lambda cfg=None: False)
    with pytest.raises(SessionError, match="not trained yet") as e:
        s.comparison.check_new(s.config, "learned")
    assert e.value.status == 409
    with pytest.raises(SessionError, match="not trained yet"):  # no kind: the session's, learned by default
        s.comparison.check_new(s.config, None)
    s.comparison.check_new(s.config, "simulated")

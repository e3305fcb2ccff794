"""app.session.manager: the SessionManager (cap, idle eviction of API sessions, step slots)."""

from __future__ import annotations

import time

import pytest

from app.session import SessionError, SessionManager, SessionSpec
from app.session.manager import SessionLimitError
from sg2loc.io.datasets.native import SampleRoot
from conftest import tiny_learned_options

SPEC = dict(scene="tiny", length=3, preset="ci", overrides={"refine.enabled": False})


@pytest.fixture
def root(tiny_root):
    return SampleRoot(tiny_root)


def test_idle_api_sessions_are_evicted_and_viewer_sessions_kept(root):
    gone = []
    m = SessionManager(root, max_sessions=3, idle_timeout_s=1000, on_evict=gone.append, learned=tiny_learned_options())
    try:
        a = m.create(SessionSpec(**SPEC))
        v = m.create(SessionSpec(**SPEC), kind="viewer")
        fresh = m.create(SessionSpec(**SPEC))
        a.last_active = v.last_active = time.time() - 2000
        assert m.evict_idle() == [a.id]
        assert a.closed and not v.closed and not fresh.closed and gone == [a] and m.evicted == 1
        assert {s.id for s in m.list()} == {v.id, fresh.id}
    finally:
        m.close_all()
    assert len(m) == 0 and v.closed


def test_a_full_manager_evicts_an_idle_session_before_refusing(root):
    m = SessionManager(root, max_sessions=1, idle_timeout_s=1000, learned=tiny_learned_options())
    try:
        a = m.create(SessionSpec(**SPEC))
        with pytest.raises(SessionLimitError, match="the explorer is full: 1 of 1") as e:
            m.create(SessionSpec(**SPEC))
        assert e.value.status == 429 and not a.closed
        a.last_active = time.time() - 2000
        b = m.create(SessionSpec(**SPEC))
        assert a.closed and m.list() == [b]
    finally:
        m.close_all()


def test_get_keeps_a_session_alive_and_sessions_share_the_step_slots(root):
    m = SessionManager(root, max_sessions=2, idle_timeout_s=None, max_workers=1, learned=tiny_learned_options())
    try:
        assert m._reaper is None and m.evict_idle() == []
        a = m.create(SessionSpec(**SPEC))
        a.last_active = 0.0
        assert m.get(a.id) is a and m.idle_seconds(a) < 5
        assert a.step_slots is m._slots and m.max_workers == 1
        with pytest.raises(SessionError, match="no session 'zzz'") as e:
            m.get("zzz")
        assert e.value.status == 404
        with pytest.raises(SessionError, match="no session 'zzz'"):
            m.delete("zzz")
    finally:
        m.close_all()


def test_a_bad_spec_gives_its_reservation_back(root):
    m = SessionManager(root, max_sessions=1, idle_timeout_s=None, learned=tiny_learned_options())
    try:
        with pytest.raises(SessionError, match="unknown scene 'nope'"):
            m.create(SessionSpec(scene="nope"))
        assert m._reserved == 0 and len(m) == 0
        m.create(SessionSpec(**SPEC))  # the cap was not used up by the failed one
    finally:
        m.close_all()

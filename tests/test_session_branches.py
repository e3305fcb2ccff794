"""app.session.branches: the Timeline collaborator (new branches, context swap, fork, switch)
and its helpers, driven directly on the session's worker."""

from __future__ import annotations

import pytest

from app.session import SessionError
from app.session.branches import branch_name, describe_changes
from sg2loc.core.config import preset

from conftest import on_worker


@pytest.fixture
def session(tiny_session):
    return tiny_session


def test_a_new_branch_at_k_shares_snapshots_0_to_k_and_starts_from_snapshot_k(session):
    s = session
    s.step("all").result()
    old = s.snapshots()
    b = on_worker(s, lambda: s.timeline.new_branch(2, "a note"))
    assert len(b.snapshots) == 3 and all(x is y for x, y in zip(b.snapshots, old[:3]))
    assert b.saved["state"] is old[2].state and b.saved["last_error"] is None
    assert b.parent == 0 and b.fork_index == 2 and b.label() == f"fork 1 (from frame {old[2].frame + 1} · snapshot 2 of main: a note)"
    assert s.timeline.current == 0 and s.snapshots() == old  # the current branch is untouched
    start = on_worker(s, lambda: s.timeline.new_branch(None, ""))
    assert start.snapshots == [] and start.saved["state"].step_index == 0 and start.name == "fork 2"


def test_swap_to_saves_one_branch_context_and_loads_the_other(session):
    s = session
    s.step("frame").result()
    s.step("frame").result()  # init, update, resample, predict, update
    cfg, enc_cfg, base = s._resolve(None, {"observation.sigma": 0.5}, None)
    bid = on_worker(s, lambda: s.timeline.fork(1, cfg, enc_cfg, base, None, None, "test"))
    assert s.branch_id == bid and s.config.observation.sigma == 0.5 and s.n_snapshots == 2
    forked_loc = s.loc
    on_worker(s, lambda: s.timeline.swap_to(0))
    assert s.config.observation.sigma == preset("ci").observation.sigma and s.n_snapshots == 5
    assert s.branches[bid].saved["loc"] is forked_loc and s.branches[0].saved is None
    on_worker(s, lambda: s.timeline.swap_to(bid))
    assert s.loc is forked_loc and s.config.observation.sigma == 0.5 and s.n_snapshots == 2
    assert s.branches[bid].note == "observation.sigma 0.2→0.5"


def test_fork_from_the_start_replays_the_init_under_the_new_config(session):
    s = session
    s.step("frame").result()
    cfg, enc_cfg, base = s._resolve(None, {"observation.sigma": 0.7}, None)
    bid = on_worker(s, lambda: s.timeline.fork(None, cfg, enc_cfg, base, None, "mine", "test"))
    assert s.branches[bid].name == "mine" and s.n_snapshots == 1 and s.snapshots()[0].phase == "init"
    assert s.log[-1]["event"] == "fork" and s.log[-1]["at"] is None


def test_check_index_counts_from_the_end_and_refuses_out_of_range(session):
    s = session
    s.step("frame").result()
    s.step("frame").result()  # init, update, resample, predict, update
    assert s.timeline.check_index(None) is None
    assert s.timeline.check_index(-1) == 4 and s.timeline.check_index(0) == 0
    with pytest.raises(SessionError, match=r"no snapshot 5: this branch has snapshots 0\.\.4") as e:
        s.timeline.check_index(5)
    assert e.value.status == 404


def test_switching_to_the_compare_branch_swaps_the_roles_of_a_and_b(session):
    s = session
    b = on_worker(s, lambda: s.timeline.new_branch(0, ""))
    s.compare_id = b.id
    assert on_worker(s, lambda: s.timeline.switch(b.id)) == b.id
    assert s.branch_id == b.id and s.compare_id == 0
    assert s.timeline.others() == ["main"]
    assert [x["current"] for x in s.branch_list()] == [False, True]
    with pytest.raises(SessionError, match="no branch 9"):
        on_worker(s, lambda: s.timeline.switch(9))


def test_branch_names_and_change_notes():
    assert [branch_name(i) for i in (0, 1, 25, 26)] == ["main", "fork 1", "fork 25", "fork 26"]
    assert describe_changes({"observation.sigma": [0.2, 0.45]}, {"noise": [0.0, 0.5]}) == \
        "observation.sigma 0.2→0.45, encoder.noise 0→0.5"
    many = {f"k{i}": [i, i + 1] for i in range(5)}
    assert describe_changes(many, {}) == "k0 0→1, k1 1→2, k2 2→3 (+2)"
    assert describe_changes({}, {}) == ""

import numpy as np
import pytest

from sg2loc.core.config import ConfigError, preset, with_overrides
from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.core.geometry import pose_errors, state_from_pose
from sg2loc.core.localizer import Localizer

from render_fixture import tiny_window


@pytest.fixture(scope="module")
def setup(tiny_scene):
    win = tiny_window(tiny_scene)
    enc = SimulatedEncoder(tiny_scene, (16, 9), SimulatedEncoderConfig(accuracy=0.8))
    cfg = with_overrides(preset("ci"), {"refine.enabled": "false"})
    return tiny_scene, win, enc, cfg


def test_phases_in_order_and_frame0_scored(setup):
    scene, win, enc, cfg = setup
    loc = Localizer(scene, win, enc, cfg)
    snaps = list(loc.run(seed=1))
    phases = [(s.round, s.frame, s.phase) for s in snaps]
    L = len(win)
    r0 = [("init", 0)] + [x for k in range(L) for x in ([("predict", k)] if k else []) + [("update", k)] + ([("resample", k)] if k < L - 1 else [])]
    assert [(p, f) for r, f, p in phases if r == 0] == r0
    assert (0, 0, "update") in phases  # frame 0 is scored (docs/reference.md, B8)
    assert [p for _, _, p in phases].count("reinit") == len(cfg.rounds.strides) - 1
    assert snaps[-1].phase == "done"
    strides = {s.round: s.stride for s in snaps}
    assert strides == {0: 20, 1: 10}


def test_localizes_the_tiny_room(setup):
    scene, win, enc, cfg = setup
    done = Localizer(scene, win, enc, cfg).localize(seed=0)
    pe, re = pose_errors(done.mle_pose, win.gt(len(win) - 1))
    assert pe < 0.05 and re < 2.5, (pe, re)  # measured 0.023 m, 1.41° (ci preset, exact renders)


def test_step_is_pure_and_resumable(setup):
    scene, win, enc, cfg = setup
    loc = Localizer(scene, win, enc, cfg)
    st = loc.initial_state(seed=5)
    snaps = []
    for _ in range(6):
        st, s = loc.step(st)
        snaps.append(s)
    mid = snaps[2].state
    a1, sa = loc.step(mid)
    a2, sb = loc.step(mid)  # same input state -> same output
    assert np.array_equal(sa.xyz, sb.xyz) and np.array_equal(sa.weight, sb.weight)
    assert sa.phase == snaps[3].phase and np.array_equal(sa.xyz, snaps[3].xyz)
    # Resume with a changed config: the same state steps under the new sigma.
    loc2 = loc.with_config(with_overrides(cfg, {"observation.sigma": 1.0}))
    s_upd = [s for s in snaps if s.phase == "update"][0]
    before = [s for s in snaps if s.step == s_upd.step - 1][0].state
    _, u1 = loc.step(before)
    _, u2 = loc2.step(before)
    assert u1.phase == u2.phase == "update"
    assert u2.ess > u1.ess  # a wider likelihood keeps more particles alive


def test_no_gt_heading_in_particles(setup):
    """Regression for docs/reference.md, B5: the particle rotations use only gravity in the camera
    frame; the odometry frame's arbitrary heading cannot leak into them."""
    scene, win, enc, cfg = setup
    for k in range(len(win)):
        _, _, tilt_gt = state_from_pose(win.gt(k))
        assert np.allclose(win.tilt(k), tilt_gt, atol=1e-6)
    # Shuffling the GT poses (which the filter must not read) changes nothing.
    import dataclasses
    frames = tuple(dataclasses.replace(f, world_from_cam_gt=np.eye(4)) for f in win.frames)
    blind = dataclasses.replace(win, frames=frames)
    a = Localizer(scene, win, enc, cfg).localize(seed=3)
    b = Localizer(scene, blind, enc, cfg).localize(seed=3)
    assert np.allclose(a.mle_pose, b.mle_pose)


def test_back_propagation_through_odometry(setup):
    scene, win, enc, cfg = setup
    loc = Localizer(scene, win, enc, cfg)
    L = len(win)
    xyz, yaw, _ = state_from_pose(win.gt(L - 1))
    x0, y0 = loc.back_to_first(xyz[None], np.array([yaw]), L - 1)
    g0, gy, _ = state_from_pose(win.gt(0))
    assert np.allclose(x0[0], g0, atol=1e-4) and abs(y0[0] - gy) < 1e-4


def test_mode_pool_merges_modes_of_the_round(setup):
    """rounds.mode_pool = "round" (the reference code's pass-wide list): modes of every update
    are brought back to frame 0 and merged; a nearby mode replaces an entry only if heavier."""
    from sg2loc.core.filter import ParticleSet

    scene, win, enc, cfg = setup
    cfg8 = with_overrides(cfg, {"rounds.reinit_modes": "8", "rounds.mode_pool": "round"})
    loc = Localizer(scene, win, enc, cfg8)
    L = len(win)
    xyz, yaw, _ = state_from_pose(win.gt(L - 1))
    far = xyz + np.array([2.0, 0.0, 0.0])
    # Two modes at the last frame: 0.7 of the mass at the GT pose, 0.3 two metres away.
    ps = ParticleSet(np.array([xyz, xyz + 0.01, far]), np.array([yaw, yaw, yaw]), np.log([0.4, 0.3, 0.3]))
    pool = loc._pooled_modes((), ps, L - 1)
    assert len(pool) == 2 and np.isclose(pool[0][2], 0.7) and np.isclose(pool[1][2], 0.3)
    x0, y0 = loc.back_to_first(xyz[None], np.array([yaw]), L - 1)
    assert np.allclose(pool[0][0], x0[0]) and np.isclose(pool[0][1], y0[0])  # at frame 0
    # A lighter mode near an entry is dropped, a heavier one replaces it; a new place is appended.
    lighter = loc._pooled_modes(pool, ParticleSet(np.array([xyz]), np.array([yaw]), np.log([0.5])), L - 1)
    assert len(lighter) == 2 and np.isclose(lighter[0][2], 0.7)
    ps2 = ParticleSet(np.array([far, xyz + [0.0, 3.0, 0.0]]), np.array([yaw, yaw]), np.log([0.9, 0.1]))
    merged = loc._pooled_modes(pool, ps2, L - 1)
    assert len(merged) == 3 and np.isclose(merged[1][2], 0.9) and np.isclose(merged[2][2], 0.1)


def test_mode_pool_round_keeps_modes_and_reseeds_from_them(setup):
    scene, win, enc, cfg = setup
    cfg8 = with_overrides(cfg, {"rounds.reinit_modes": "8", "rounds.mode_pool": "round"})
    loc = Localizer(scene, win, enc, cfg8)
    st = loc.initial_state(seed=2)
    seen, mid = 0, None
    while st.next_phase != "reinit":
        st, snap = loc.step(st)
        if snap.phase == "update":
            seen += 1
            if seen == 1:
                mid = st  # round 1, after its first update
            assert 1 <= len(st.round_modes) and all(m[2] > 0 for m in st.round_modes)
    assert seen == len(win)
    pool = sorted(st.round_modes, key=lambda m: -m[2])[:8]
    st2, snap = loc.step(st)  # the re-initialisation: the heaviest pooled mode is its box centre
    assert snap.phase == "reinit" and st2.round_modes == ()
    assert np.allclose(snap.box[0], pool[0][0])
    # The seeds the round started from (drawn by the viewer, listed by the CLI and the API).
    seeds = st2.round_seeds
    assert len(seeds) == min(8, len(pool)) >= 2
    assert np.allclose(seeds[0][0], snap.box[0]) and np.isclose(sum(m for _, _, m, _ in seeds), 1.0)
    assert [m for _, _, m, _ in seeds] == sorted((m for _, _, m, _ in seeds), reverse=True)
    assert sum(n for _, _, _, n in seeds) == len(st2.particles)
    # A user's pose estimate (or a global re-initialisation) drops the seeds and the pool.
    st3, _ = loc.with_particles(st2, st2.particles, box=(np.zeros(3), 1.0))
    assert st3.round_seeds == ()
    assert mid.round_modes and loc.with_particles(mid, mid.particles)[0].round_modes == ()
    # The final round pools nothing; "last" (the default) never pools.
    done = loc.localize(seed=2)
    assert done.state.round_modes == ()
    loc_last = Localizer(scene, win, enc, cfg)
    st_last = loc_last.initial_state(seed=2)
    for _ in range(4):
        st_last, _ = loc_last.step(st_last)
    assert st_last.round_modes == ()
    while st_last.next_phase != "reinit":
        st_last, _ = loc_last.step(st_last)
    st_last, _ = loc_last.step(st_last)
    (c, _, m, n), = st_last.round_seeds  # the paper's one mode: the MLE, all particles
    assert m == 1.0 and n == len(st_last.particles)
    with pytest.raises(ConfigError, match="rounds.mode_pool must be 'last' or 'round', got 'all'"):
        with_overrides(cfg, {"rounds.mode_pool": "all"})


def test_multimode_preset_is_paper_with_pooled_modes():
    from sg2loc.core.config import preset as P

    paper, multi = P("paper").to_dict(), P("multimode").to_dict()
    assert multi["rounds"]["reinit_modes"] == 8 and multi["rounds"]["mode_pool"] == "round"
    multi["rounds"].update(reinit_modes=1, mode_pool="last")
    assert multi == paper
    assert P("reference").rounds.mode_pool == "round" and P("paper").rounds.mode_pool == "last"

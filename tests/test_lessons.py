"""The three teaching lessons, run headless on the shipped sample scenes (the Session API, no
browser): each must show the effect it teaches, against its contrast run.

- depletion: σ 0.03 collapses ESS to ~1 and leaves one distinct particle after every resample;
  the filter stays ~1.5 m off while σ 0.3 keeps a wide cloud and converges.
- ambiguity: at encoder accuracy 0.3 the office's identical desks keep several separated modes
  for frames 2-4; at 0.9 there is one.
- symmetry: in the symmetric room the two biggest modes are twins (180° apart about the room
  centre) for the first frames, the MLE flips between them, and later frames leave one mode.

Each lesson's round 1 takes 1-3 s with the teaching preset.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.session import Session
from app.viewer.teaching import LESSON_BY_KEY, distinct_particles, weight_modes
from sg2loc.io.datasets.native import SampleRoot, default_root
from sg2loc.core.geometry import wrap_angle

ROOT = default_root()
pytestmark = pytest.mark.skipif(not (ROOT / "office").is_dir(), reason="sample scenes not built")


@pytest.fixture(scope="module")
def root():
    return SampleRoot(ROOT)


def round_one(root, key: str, contrast: bool = False):
    """(updates, resamples, session graph) of round 1 of lesson ``key`` (or its contrast)."""
    s = Session(root, LESSON_BY_KEY[key].spec(contrast))
    try:
        s.step("round").result(timeout=120)
        snaps = s.snapshots()
        ups = [x for x in snaps if x.phase == "update"]
        res = [x for x in snaps if x.phase == "resample"]
        return ups, res, s.graph
    finally:
        s.close()


def test_lesson_sigma_too_small_depletes_the_particles(root):
    ups, res, _ = round_one(root, "depletion")
    ups_c, res_c, _ = round_one(root, "depletion", contrast=True)
    assert LESSON_BY_KEY["depletion"].spec().overrides["observation.sigma"] == 0.03
    ess, ess_c = [u.ess for u in ups], [u.ess for u in ups_c]
    distinct, distinct_c = [distinct_particles(r.state.particles) for r in res], \
        [distinct_particles(r.state.particles) for r in res_c]
    assert max(ess) < 1.5 and max(distinct) <= 3, (ess, distinct)  # one particle carries everything
    assert max(ess_c) > 20 and max(distinct_c) > 40, (ess_c, distinct_c)  # σ 0.3 keeps a cloud
    err, err_c = ups[-1].pos_error, ups_c[-1].pos_error
    assert err > 1.0 and err_c < 0.3 and err > 4 * err_c, (err, err_c)


def test_lesson_low_encoder_accuracy_keeps_several_modes_in_the_office(root):
    ups, _, _ = round_one(root, "ambiguity")
    ups_c, _, _ = round_one(root, "ambiguity", contrast=True)
    modes = [len(weight_modes(u.state.particles)) for u in ups]
    modes_c = [len(weight_modes(u.state.particles)) for u in ups_c]
    # Frames 1-3: several separated clusters at accuracy 0.3, one at 0.9 from frame 2 on (with
    # SSIM clipped to [0, 1], as the paper defines it, the clusters merge one frame earlier).
    assert all(m >= 2 for m in modes[0:3]), modes
    assert all(m == 1 for m in modes_c[1:4]), modes_c
    assert sum(modes) >= sum(modes_c) + 3, (modes, modes_c)  # measured 13 vs 10


def test_lesson_symmetric_room_has_two_twin_modes_until_the_tie_breaks(root):
    ups, _, graph = round_one(root, "symmetry")
    centre = (np.asarray(graph.bounds_min[:2], float) + np.asarray(graph.bounds_max[:2], float)) / 2

    def twins(ps) -> bool:
        m = weight_modes(ps)
        if len(m) < 2:
            return False
        i, j = m[0][0], m[1][0]
        mirror = 2 * centre - ps.xyz[i, :2]
        return (np.linalg.norm(ps.xyz[j, :2] - mirror) < 1.0
                and abs(wrap_angle(ps.yaw[j] - ps.yaw[i] - np.pi)) < 0.8)

    modes = [len(weight_modes(u.state.particles)) for u in ups]
    tw = [twins(u.state.particles) for u in ups]
    err = [u.pos_error for u in ups]
    assert all(m >= 2 for m in modes[:6]) and sum(tw[:6]) >= 4, (modes, tw)  # two twin modes
    assert max(err[:6]) > 2.0, err  # the MLE flips to the twin at least once
    assert all(m == 1 for m in modes[-3:]) and max(err[-3:]) < 0.5, (modes, err)  # the tie is broken

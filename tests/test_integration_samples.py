"""End to end on the shipped sample scenes: queries from the detailed model, map coarse,
cross-temporal (studio_rescan queries against the studio map), simulated 60 % encoder."""

import numpy as np
import pytest

from sg2loc.core.config import preset, with_overrides
from sg2loc.io.datasets.native import SampleRoot, default_root
from sg2loc.core.encoders import SimulatedEncoder
from sg2loc.experiments.windows import make_window
from sg2loc.io.datasets.pairing import pairings
from sg2loc.core.geometry import pose_errors
from sg2loc.core.localizer import Localizer

ROOT = default_root()
pytestmark = pytest.mark.skipif(not (ROOT / "studio_rescan").is_dir(), reason="sample scenes not built")


def test_localizes_a_short_cross_temporal_sample_sequence():
    root = SampleRoot(ROOT)
    pr = pairings(root, ["studio_rescan"])[0]
    assert pr.map_scene == "studio" and not np.allclose(pr.map_from_query, np.eye(4))
    win = make_window(root, pr, "seq0", 0, 6)
    scene = root.scene_graph(pr.map_scene)
    # The paper preset with two rounds (20 / 8) and no PnP keeps this test at ~10 s.
    cfg = with_overrides(preset("paper"), {"rounds.strides": "20,8", "refine.enabled": "false",
                                           "resample.min_particles": "300"})
    done = Localizer(scene, win, SimulatedEncoder(scene), cfg).localize(seed=0)
    pe, re = pose_errors(done.mle_pose, win.gt(5))
    # Measured: the filter pose 0.083 m, 1.04°; 0.005 m, 0.20° after the depth refinement.
    assert pe < 0.15 and re < 2.0, (pe, re)
    # The first update saw the whole floor; the filter then ran on the KLD minimum.
    assert done.state.round_particles[0] > 2000 and min(done.state.round_particles) >= 300

"""Query windows of a native benchmark: the paper's evaluation windows and the
:class:`~sg2loc.core.localizer.QueryWindow` of one of them, for a
:class:`~sg2loc.io.datasets.pairing.Pairing` (which map a query scene is localised against: a
property of the dataset, in sg2loc/io/datasets/pairing.py). Shared by the evaluation
(evaluate.py), scene retrieval, the merged-map experiment, the CLI and the explorer, so none
of them imports another for it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.io.datasets.pairing import Pairing, pairings  # noqa: F401  (pairings: benchmarks/ and app/ name it here)
from sg2loc.learned.choice import EncoderFactory
from sg2loc.core.localizer import QueryWindow


def window_starts(n_frames: int, length: int, limit: int | None = None) -> list[int]:
    """Start frames of the non-overlapping windows of ``length`` in a sequence of ``n_frames``
    (the paper's evaluation windows), the first ``limit`` of them if given."""
    return list(range(0, n_frames - length + 1, length))[:limit]


def make_window(root: SampleRoot, pairing: Pairing, seq: str, start: int, length: int) -> QueryWindow:
    s = root.sequence(pairing.query_scene, seq)
    if start < 0 or length < 1 or start + length > len(s):
        raise ValueError(f"{pairing.query_scene}/{seq} has {len(s)} frames; cannot take {length} from frame {start}")
    frames = tuple(s.frame(k) for k in range(start, start + length))
    keys = tuple(f"{pairing.query_scene}/{seq}/{f.frame_id}" for f in frames)
    return QueryWindow(frames=frames, keys=keys, intrinsics=s.intrinsics,
                       depth_intrinsics=s.depth_intrinsics, map_from_query=pairing.map_from_query)


def seen_graph(root: SampleRoot, pairing: Pairing):
    """The query scan's own scene graph when its map is another scan (a rescan pairing), else
    None: the simulated encoder aims at the objects as the query's scan shows them
    (``SimulatedEncoder(seen=...)``, docs/scale.md), as scene retrieval does."""
    if pairing.query_scene == pairing.map_scene:
        return None
    return root.scene_graph(pairing.query_scene)


@dataclass(frozen=True)
class SimulatedEncoderFactory(EncoderFactory):
    """The oracle: each window's SimulatedEncoder, built from the frame's GT labels against its
    map (the query scan's own graph as ``seen`` for a rescan pairing). Only on request: every
    default path localizes with the learned encoder (sg2loc.learned.choice.DEFAULT_ENCODER)."""

    config: SimulatedEncoderConfig = SimulatedEncoderConfig()

    name = "simulated"

    def for_window(self, root, pairing, cfg, scene, window):
        return SimulatedEncoder(scene, tuple(cfg.patch_grid), self.config, seen=seen_graph(root, pairing))

    def describe(self) -> dict:
        return {"config": asdict(self.config)}


def window_encoder(encoder):
    """What a run uses when given ``encoder``: itself, or (None) the default, each map's learned
    encoder (localization from pixels)."""
    if encoder is not None:
        return encoder
    from sg2loc.learned.choice import LearnedEncoderFactory

    return LearnedEncoderFactory()

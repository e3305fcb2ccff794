"""Which map each query scene of a native dataset is localised against: its :class:`Pairing`.

Pairing is cross-temporal where a rescan exists: a rescan's queries are localised against the
original's map and the original's queries against the rescan's map (the stored
``reference_from_scan`` alignment brings GT into the map frame); other scenes use their own
map. A property of the dataset, so it lives with the reader (native.py): the evaluation, scene
retrieval, the merged-map experiment, the sample generator (which ships each map's encoder),
the CLI and the explorer all take it from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sg2loc.core.geometry import invert

from .native import SampleRoot


@dataclass(frozen=True)
class Pairing:
    """A query scene and the map it is localised against (GT brought into that map's frame)."""

    query_scene: str
    map_scene: str
    map_from_query: np.ndarray


def pairings(root: SampleRoot, scenes: list[str] | None = None) -> list[Pairing]:
    names = scenes or list(root.scenes)
    out = []
    for name in names:
        info = root._check(name)
        if info.rescan_of and info.rescan_of in root.scenes:
            m, T = root.map_for(name)
            out.append(Pairing(name, m, T))
            continue
        rescans = [s for s, i in root.scenes.items() if i.rescan_of == name]
        if rescans:
            T = np.asarray(root.scene_graph(rescans[0]).meta.get("reference_from_scan", np.eye(4)), float)
            out.append(Pairing(name, rescans[0], invert(T)))
        else:
            out.append(Pairing(name, name, np.eye(4)))
    return out

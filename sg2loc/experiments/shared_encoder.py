"""A learned encoder shared by several maps: scene retrieval and merged environments from pixels.

A per-map learned encoder is a classifier over *its* map's objects: asked about a frame of
another room it still names one of its own objects, with no less confidence, so its outputs
cannot rank maps against each other. Here one encoder is trained, from the maps alone, on all
of them at once: the maps are set side by side (``merge.merge_scenes``, rooms ``gap`` metres
apart along +x, so no training view sees two rooms) and the ordinary recipe
(sg2loc/learned) trains on the union, each map getting ``VIEWS_SHARE`` of the views one map
alone would get. Its patch
embedding is the probability-weighted embedding of the objects of *every* map, so it lives in
the object-embedding space that all maps share, and SceneGraphLoc's score (retrieval.py:
mean over patches of the best cosine to a map's objects) compares maps with it unchanged; the
same embeddings localize in the merged map or in one room of it. It reads only the query's
RGB, like the per-map one; what it must learn grows with the number of maps (one network's
classes are every map's objects).

The weights are cached like any learned encoder's (the key hashes the union's content), so a
database is trained once.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from sg2loc.core.encoders import PatchEmbeddings
from sg2loc.core.scene import SceneGraph
from .retrieval import QuerySequence

VIEWS_SHARE = 1 / 3
"""Each map of a union gets this share of the training views (``n_views``) a map alone gets
(the default recipe: 500 of 1500), the union at least ``n_views``: it must tell rooms apart,
not see every view of one room as often."""


def shared_config(config, n_maps: int):
    """The learned config for a union of ``n_maps`` maps: the recipe with views scaled to the maps."""
    import math

    from sg2loc.learned import LearnedEncoderConfig

    cfg = (config or LearnedEncoderConfig()).validate()
    return replace(cfg, n_views=max(cfg.n_views, math.ceil(cfg.n_views * VIEWS_SHARE * int(n_maps)))).validate()


class SharedLearnedEncoder:
    """The learned encoder of ``union`` (maps merged side by side) for each query camera.

    ``n_maps``: how many maps the union holds (its training views scale with it);
    ``progress(stage, done, total)`` reports training as sg2loc.learned does."""

    name = "learned"

    def __init__(self, union: SceneGraph, n_maps: int, grid: tuple[int, int], config=None,
                 cache_dir: str | Path | None = None, progress=None):
        self.union = union
        self.grid = tuple(int(v) for v in grid)
        self.config = shared_config(config, n_maps)
        self.cache_dir = cache_dir
        self.progress = progress
        self.sources: list[dict] = []  #: LearnedSource records of the encoders loaded or trained
        self._by_camera: dict = {}

    def for_camera(self, camera):
        """The LearnedEncoder for query frames of ``camera`` (trained once, then cached)."""
        import json

        from sg2loc.learned.choice import learned_encoder

        k = json.dumps(camera.to_dict(), sort_keys=True)
        if k not in self._by_camera:
            enc, src = learned_encoder(self.union, None, self.grid, camera, self.config, self.cache_dir,
                                       self.progress)
            self._by_camera[k] = enc
            self.sources.append({**src.as_dict(), "camera": camera.to_dict()})
        return self._by_camera[k]

    def describe(self) -> dict:
        return {"encoder": "learned", "shared_over": self.union.meta.get("merged_from"),
                "config": self.config.to_dict(), "encoders": self.sources}


class LearnedQueryEncoder:
    """Retrieval's query encoder from pixels (the interface of retrieval.QueryEncoder):
    ``encode(query, k)`` -> the shared encoder's PatchEmbeddings of frame k, cached."""

    name = "learned"
    view_noise = None  # the oracle's simulation settings do not apply
    view_correlation = None

    def __init__(self, shared: SharedLearnedEncoder):
        self.shared = shared
        self._cache: dict = {}

    def encode(self, q: QuerySequence, k: int) -> PatchEmbeddings:
        key = (str(q.root.root), q.scene, q.sequence, k)
        if key not in self._cache:
            seq = q.root.sequence(q.scene, q.sequence)
            f = seq.frame(k)
            self._cache[key] = self.shared.for_camera(seq.intrinsics).encode(f, f"{q.scene}/{q.sequence}/{f.frame_id}")
        return self._cache[key]

    def describe(self) -> dict:
        return self.shared.describe()

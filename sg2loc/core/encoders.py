"""Patch encoders: query frame -> one embedding per patch of the image's patch grid.

The SceneGraphLoc image encoder (DINOv2 + trained patch head) cannot ship (no weights can be
downloaded), so :class:`SimulatedEncoder` stands in for it: from the frame's *own* ground-truth
instance labels it takes each patch's majority object and emits a noisy embedding near that
object's scene-graph embedding, pointing to a wrong object (more often one of the same class)
at a configurable rate. :class:`PrecomputedEncoder` reads stored features (real data).

Layout: embeddings are always returned in *image* layout, row-major over the patch grid
(row 0 = top of the image). Stored features in another layout (3RScan's rotated 16 x 9 grid)
are converted by one explicit mapping applied to the whole feature array, so labels and
similarities can never be indexed in different orders (docs/reference.md, B1).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .scene import SceneGraph


@dataclass(frozen=True, eq=False)
class PatchEmbeddings:
    """Per-patch query embeddings on a (cols x rows) grid, image layout, row-major."""

    embeddings: np.ndarray  #: (P, D) float32, L2-normalised rows
    valid: np.ndarray  #: (P,) bool; False = the encoder saw no object there (never matches)
    grid: tuple[int, int]  #: (cols, rows)
    true_ids: np.ndarray | None = None  #: (P,) int32 GT instance id per patch (display/eval only)
    pred_index: np.ndarray | None = None  #: (P,) int32 the encoder's top map object index, -1 invalid (display)
    confidence: np.ndarray | None = None  #: (P,) float32 the encoder's top object probability (display)


class PatchEncoder(Protocol):
    def encode(self, frame, key: str) -> PatchEmbeddings:
        """Embed one query frame; ``key`` identifies it (e.g. "scene/seq/000012")."""


def patch_majority(labels: np.ndarray, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Majority id per patch of an (H, W) id image and its pixel share.

    -> (ids (P,) int32, share (P,) float32), row-major over the (cols, rows) grid. Pixels are
    assigned to patches by their coordinate, as the rays are.
    """
    H, W = labels.shape
    cols, rows = grid
    pr = np.minimum((np.arange(H) * rows) // H, rows - 1)
    pc = np.minimum((np.arange(W) * cols) // W, cols - 1)
    pidx = (pr[:, None] * cols + pc[None, :]).ravel()
    vals, inv = np.unique(labels.ravel(), return_inverse=True)
    P, K = rows * cols, len(vals)
    hist = np.bincount(pidx * K + inv.ravel(), minlength=P * K).reshape(P, K)
    best = hist.argmax(1)
    share = hist[np.arange(P), best] / np.maximum(hist.sum(1), 1)
    return vals[best].astype(np.int32), share.astype(np.float32)


@dataclass(frozen=True)
class SimulatedEncoderConfig:
    accuracy: float = 0.6
    """Probability that a patch's embedding points to its true object."""
    same_class_share: float = 0.6
    """Of the wrong patches, the share pointing to another object of the same class (when one
    exists): the confusions a real encoder makes between two chairs."""
    noise: float = 0.3
    """Std. dev. of the Gaussian added to the target embedding (relative to its unit norm)."""
    min_share: float = 0.3
    """A patch whose majority object covers less than this share of its pixels is treated
    as background (no object)."""
    seed: int = 0
    """Seed; combined with the frame key so every frame's output is reproducible."""
    errors: str = "independent"
    """"independent": each patch is right or wrong on its own draw. "structured": errors come
    as the learned encoder's do on real frames (docs/learned-encoder.md, "Structured simulated
    errors"): a confused object gives one contiguous region of its patches to one look-alike
    object (confident, ``noise``, when a look-alike: same class or most similar embedding);
    the rest are scattered errors. The patch accuracy is ``accuracy`` in expectation either
    way."""
    region_share: float = 0.9
    """Structured only: of the wrong patches, the share inside confused-object regions."""
    region_coverage: float = 0.9
    """Structured only: share of a confused object's patches its region covers (a band of
    the object's patches along a random image direction)."""
    lookalike_share: float = 0.1
    """Structured only: a confused object whose class has no other map object (or that is
    not given a same-class confusion) goes to its most similar map embedding with this
    probability, else to a random map object."""
    unsure_noise: float = 0.45
    """Structured only: embedding noise of the wrong patches aimed at a random (not
    look-alike) object: the learned encoder is less sure of those than of the rest."""

    def __post_init__(self):
        if self.errors not in ("independent", "structured"):
            raise ValueError(f"encoder errors must be 'independent' or 'structured', got {self.errors!r}")
        for k in ("region_share", "region_coverage", "lookalike_share"):
            v = getattr(self, k)
            if not 0.0 <= v <= 1.0 or (k == "region_coverage" and v == 0.0):
                raise ValueError(f"encoder {k} must be in {'(0, 1]' if k == 'region_coverage' else '[0, 1]'}, got {v!r}")
        if not self.unsure_noise >= 0.0:
            raise ValueError(f"encoder unsure_noise must be >= 0, got {self.unsure_noise!r}")


class SimulatedEncoder:
    """Stand-in for the SceneGraphLoc patch encoder (see module docstring).

    It sees the query frame's own GT instance labels and the map's object embeddings, nothing
    else (no pose, no depth, no other frame).

    ``seen``: the query scan's own scene graph when the map is another scan (a rescan pairing,
    or a merged map). A correct patch then aims at the object *as the query's scan shows it*
    (``seen``'s embedding, e.g. the rescan-perturbed one), not at the map's vector; the map
    only matches it by similarity, as a real encoder's output would be (docs/scale.md).
    Without ``seen`` (same scan) the map's own embeddings are the targets.

    ``match_ids``: the frame's instance ids name map objects (a scan and its rescan share
    them). Then an object absent from the map is confused with a random map object, and the
    map object with the patch's id is never a wrong target. False for a merged map: the
    encoder may know which object a patch shows but not which room holds it, so no map
    object is singled out as the patch's own; every ``seen`` object is embedded, and wrong
    patches draw among the same-class objects of every room.
    """

    def __init__(self, scene: SceneGraph, grid: tuple[int, int] = (16, 9),
                 config: SimulatedEncoderConfig | None = None, seen: SceneGraph | None = None,
                 match_ids: bool = True):
        self.scene = scene
        self.grid = tuple(grid)
        self.config = config or SimulatedEncoderConfig()
        self._emb = scene.embeddings
        self._labels = np.array(scene.labels())
        self._index = scene.index_of_id
        if seen is None and not match_ids:
            raise ValueError("the simulated encoder needs the query's scene graph (seen) when the "
                             "frame's ids do not name map objects")
        if seen is not None and seen.embeddings.shape[1] != self._emb.shape[1]:
            raise ValueError(f"query scene {seen.name!r} has {seen.embeddings.shape[1]}-D embeddings, "
                             f"the map {scene.name!r} {self._emb.shape[1]}-D")
        self.seen, self.match_ids = seen, bool(match_ids)
        self._seen_emb = None if seen is None else seen.embeddings
        self._seen_labels = None if seen is None else seen.labels()
        self._seen_index = None if seen is None else seen.index_of_id

    def encode(self, frame, key: str) -> PatchEmbeddings:
        if frame.labels is None:
            raise ValueError(f"{key}: the simulated encoder needs GT instance labels for this frame")
        c = self.config
        rng = np.random.default_rng([c.seed, zlib.crc32(key.encode())])
        ids, share = patch_majority(frame.labels, self.grid)
        P, D = len(ids), self._emb.shape[1]
        O = len(self._emb)
        valid = (ids > 0) & (share >= c.min_share)
        target = np.full(P, -1, np.int64)  # map object a wrong (or, without seen, correct) patch aims at
        own = np.full(P, -1, np.int64)  # seen object a correct patch aims at (with seen)
        if c.errors == "structured":
            return self._encode_structured(ids, valid, rng)
        u_correct, u_same, u_pick, noise = rng.random(P), rng.random(P), rng.random(P), rng.normal(size=(P, D))
        for p in np.flatnonzero(valid):
            true = self._index.get(int(ids[p]), -1) if self.match_ids else -1
            s = -1 if self.seen is None else self._seen_index.get(int(ids[p]), -1)
            present = true >= 0 if self.match_ids else s >= 0
            if present and u_correct[p] < c.accuracy:
                if s >= 0:
                    own[p] = s
                else:
                    target[p] = true
                continue
            # A wrong object: same class if possible (or for objects absent from the map: a
            # map object of the class the encoder would confuse it with, when one exists).
            if true >= 0:
                same = np.flatnonzero((self._labels == self._labels[true]) & (np.arange(O) != true))
                others = np.flatnonzero(np.arange(O) != true)
            elif present:  # a merged map: the same class in every room, none singled out
                same = np.flatnonzero(self._labels == self._seen_labels[s])
                others = np.arange(O)
            else:
                same = np.array([], np.int64)
                others = np.arange(O)
            pool = same if (len(same) and u_same[p] < c.same_class_share) else others
            if len(pool) == 0:  # a one-object map: nothing to confuse it with, the patch stays empty
                continue
            target[p] = pool[min(int(u_pick[p] * len(pool)), len(pool) - 1)]
        emb = np.zeros((P, D), np.float32)
        v = (target >= 0) | (own >= 0)
        aim = self._emb[np.maximum(target, 0)]
        if self.seen is not None:
            aim = np.where((own >= 0)[:, None], self._seen_emb[np.maximum(own, 0)], aim)
        e = aim[v] + c.noise * noise[v] / np.sqrt(D)
        emb[v] = e / np.linalg.norm(e, axis=1, keepdims=True)
        return PatchEmbeddings(embeddings=emb, valid=v, grid=self.grid,
                               true_ids=np.where(valid, ids, 0).astype(np.int32))

    def _wrong_pools(self, pid: int):
        """(map index of the patch's own object or -1, seen index or -1, present, same-class
        pool, other pool) for instance id ``pid``, by the independent mode's rules."""
        O = len(self._emb)
        true = self._index.get(pid, -1) if self.match_ids else -1
        s = -1 if self.seen is None else self._seen_index.get(pid, -1)
        present = true >= 0 if self.match_ids else s >= 0
        if true >= 0:
            same = np.flatnonzero((self._labels == self._labels[true]) & (np.arange(O) != true))
            others = np.flatnonzero(np.arange(O) != true)
        elif present:
            same = np.flatnonzero(self._labels == self._seen_labels[s])
            others = np.arange(O)
        else:
            same = np.array([], np.int64)
            others = np.arange(O)
        return true, s, present, same, others

    def _encode_structured(self, ids: np.ndarray, valid: np.ndarray, rng: np.random.Generator) -> PatchEmbeddings:
        """errors="structured" (see SimulatedEncoderConfig.errors).

        Per object in view: confused with probability q, then a band covering
        ``region_coverage`` of its patches (ordered along a random direction) aims at one
        wrong object; otherwise each patch is wrong with probability r. q and r are set so a
        patch is wrong with probability 1 - accuracy and ``region_share`` of the errors are in
        regions. Objects absent from the map are wholly one region (as the independent mode,
        every patch of theirs is wrong).
        """
        c = self.config
        P, D = len(ids), self._emb.shape[1]
        cols, rows = self.grid
        err = 1.0 - c.accuracy
        q = min(1.0, err * c.region_share / c.region_coverage)
        cover = err * c.region_share / q if q > 0 else 0.0
        rest = err - q * cover  # error mass left for scattered patches
        r = rest / (1.0 - q * cover) if q * cover < 1.0 else 0.0
        target = np.full(P, -1, np.int64)
        own = np.full(P, -1, np.int64)
        noisy = np.zeros(P, bool)  # wrong, aimed at no look-alike: unsure_noise
        xy = np.stack([np.arange(P) % cols, np.arange(P) // cols], 1).astype(np.float64)
        for pid in np.unique(ids[valid]):
            m = np.flatnonzero(valid & (ids == pid))
            true, s, present, same, others = self._wrong_pools(int(pid))
            u_conf, u_same, u_look, u_pick, u_band = rng.random(5)
            ang = rng.random() * 2 * np.pi
            u_patch, u_spick, u_ssame = rng.random(len(m)), rng.random(len(m)), rng.random(len(m))
            region = np.zeros(len(m), bool)
            if not present:
                region[:] = True
            elif u_conf < q:
                # the band: patches ranked along a random direction, a random start, cyclic
                rank = np.argsort(np.argsort(xy[m] @ np.array([np.cos(ang), np.sin(ang)]), kind="stable"))
                pos = (rank + u_band * len(m)) % len(m)
                region = pos < cover * len(m)
            scattered = ~region & (u_patch < r) if present else np.zeros(len(m), bool)
            if region.any() and len(others):
                ref = self._emb[true] if true >= 0 else (self._seen_emb[s] if s >= 0 else None)
                if len(same) and u_same < c.same_class_share:
                    t = same[min(int(u_pick * len(same)), len(same) - 1)]
                elif ref is not None and u_look < c.lookalike_share:
                    t = others[int(np.argmax(self._emb[others] @ ref))]
                else:  # a random object (absent objects resemble nothing): unsure
                    t = others[min(int(u_pick * len(others)), len(others) - 1)]
                    noisy[m[region]] = True
                target[m[region]] = t
            for j in np.flatnonzero(scattered):
                look = len(same) and u_ssame[j] < c.same_class_share
                pool = same if look else others
                if len(pool):
                    target[m[j]] = pool[min(int(u_spick[j] * len(pool)), len(pool) - 1)]
                    noisy[m[j]] = not look
            ok = m[~region & ~scattered]
            if present:
                if s >= 0:
                    own[ok] = s
                else:
                    target[ok] = true
        noise = rng.normal(size=(P, D))
        emb = np.zeros((P, D), np.float32)
        v = (target >= 0) | (own >= 0)
        aim = self._emb[np.maximum(target, 0)]
        if self.seen is not None:
            aim = np.where((own >= 0)[:, None], self._seen_emb[np.maximum(own, 0)], aim)
        sigma = np.where(noisy, c.unsure_noise, c.noise)[:, None]
        e = aim[v] + sigma[v] * noise[v] / np.sqrt(D)
        emb[v] = e / np.linalg.norm(e, axis=1, keepdims=True)
        return PatchEmbeddings(embeddings=emb, valid=v, grid=self.grid,
                               true_ids=np.where(valid, ids, 0).astype(np.int32))


# ------------------------------------------------------------------------------------------
# Stored features


def to_image_layout(features: np.ndarray, grid: tuple[int, int], layout: str) -> np.ndarray:
    """Reorder stored patch features (P, D) into image layout, row-major over (cols, rows).

    ``layout``: "image" (already image layout; ScanNet), or "rot90cw" (3RScan: the features
    were computed on the image rotated 90° clockwise, i.e. a grid of ``cols`` rows x ``rows``
    columns, row-major over the rotated image).
    """
    cols, rows = grid
    f = np.asarray(features)
    if layout == "image":
        return f.reshape(rows * cols, -1)
    if layout == "rot90cw":
        # Rotated image R = rot90cw(I): R[i, j] = I[rows - 1 - j, i], R has `cols` rows.
        rot = f.reshape(cols, rows, -1)
        img = np.rot90(rot, k=1, axes=(0, 1))  # undo the clockwise rotation
        return np.ascontiguousarray(img).reshape(rows * cols, -1)
    raise ValueError(f"unknown feature layout {layout!r} (use 'image' or 'rot90cw')")


class PrecomputedEncoder:
    """Reads stored per-frame patch features (already projected to the object-embedding space).

    ``features``: mapping key -> (P, D) array in ``layout``; rows are L2-normalised here.
    """

    name = "precomputed"  #: the encoder kind results and panels name (sg2loc.learned.choice)

    def __init__(self, features: dict, grid: tuple[int, int], layout: str = "image"):
        self.features = features
        self.grid = tuple(grid)
        self.layout = layout

    def encode(self, frame, key: str) -> PatchEmbeddings:
        if key not in self.features:
            raise KeyError(f"no stored patch features for {key}")
        f = to_image_layout(np.asarray(self.features[key], np.float32), self.grid, self.layout)
        n = np.linalg.norm(f, axis=1, keepdims=True)
        valid = n[:, 0] > 0
        return PatchEmbeddings(embeddings=(f / np.maximum(n, 1e-12)).astype(np.float32),
                               valid=valid, grid=self.grid)

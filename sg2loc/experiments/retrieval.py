"""Sequential scene retrieval (paper Sec. 4): which scene graph of a database is the agent in?

SceneGraphLoc scores a scene graph G_i against a query image I_t by the mean, over the image's
patches q, of the best cosine similarity between the patch embedding e_q and the embeddings e_v
of G_i's object nodes; the sequential extension sums these per-frame scores over the sequence:

    score_t(G_i, I_t) = 1/|Q_t| sum_{q in Q_t} max_{v in V_i} cos(e_q, e_v)
    score(G_i)        = sum_{t=1..T} score_t(G_i, I_t)

and ranks the scene graphs by score (highest first). Q_t are the patches the encoder embedded
(``PatchEmbeddings.valid``; the simulated encoder marks patches that show no object as
invalid, a real encoder embeds them all).

Evaluation (:func:`evaluate_retrieval`) follows the paper's Table 4 protocol: for each query
window the correct scene is ranked among a candidate set of 10 or 50 scenes (itself plus
randomly drawn others, seeded per query), R^t@1/3/5 is the fraction of windows whose scene is
among the top 1/3/5, time is the scoring time per query (all of its frames against the
candidate set; encoding excluded), storage is the database's stored object embeddings.
Ties (equal scores, e.g. frames with no embedded patch, or two scenes with the same objects)
are broken at random, seeded per query: the correct scene is listed first among the
candidates and must not win them by its position.

The database holds the *reference* scenes of one or more native roots (scenes that are not a
rescan); a query sequence's correct scene is the scene it was captured in, or for a rescan the
scan it is a rescan of (the paper's cross-temporal setting: queries come from another time
than the map). The simulated encoder embeds each query frame from its own labels against the
objects *as they are at query time* (the query scene's own graph), never the database's.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sg2loc.io.datasets.native import SampleRoot
from sg2loc.core.encoders import PatchEmbeddings, SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.core.scene import SceneFormatError, SceneGraph
from sg2loc.learned.choice import encoder_title
from .windows import window_starts

RECALL_KS = (1, 3, 5)


@dataclass(frozen=True, eq=False)
class RetrievalDatabase:
    """The object embeddings of S scene graphs, concatenated for one matrix product."""

    names: tuple[str, ...]  #: (S,) scene names
    embeddings: np.ndarray  #: (N, D) float32, L2-normalised object embeddings of all scenes
    offsets: np.ndarray  #: (S + 1,) int64; scene i owns rows offsets[i]:offsets[i + 1]
    storage_bytes: int = 0  #: bytes of the stored embeddings (embeddings.npz) of all scenes

    @classmethod
    def from_graphs(cls, graphs: dict[str, SceneGraph], storage_bytes: int = 0) -> "RetrievalDatabase":
        if not graphs:
            raise ValueError("a retrieval database needs at least one scene graph")
        empty = [n for n, g in graphs.items() if not g.objects]
        if empty:
            raise ValueError(f"scene {empty[0]!r} has no objects to retrieve it by")
        embs = [g.embeddings for g in graphs.values()]
        E = np.concatenate(embs).astype(np.float32)
        E /= np.maximum(np.linalg.norm(E, axis=1, keepdims=True), 1e-12)
        offs = np.cumsum([0] + [len(e) for e in embs]).astype(np.int64)
        return cls(tuple(graphs), E, offs, int(storage_bytes))

    def __len__(self) -> int:
        return len(self.names)

    def subset(self, indices) -> "RetrievalDatabase":
        """The database of scenes ``indices`` (in that order)."""
        idx = [int(i) for i in indices]
        E = np.concatenate([self.embeddings[self.offsets[i]:self.offsets[i + 1]] for i in idx])
        offs = np.cumsum([0] + [int(self.offsets[i + 1] - self.offsets[i]) for i in idx]).astype(np.int64)
        return RetrievalDatabase(tuple(self.names[i] for i in idx), E, offs)

    def frame_scores(self, patches: PatchEmbeddings) -> np.ndarray:
        """score_t of every scene for one frame -> (S,) float32 (0 when no patch is valid)."""
        q = patches.embeddings[np.asarray(patches.valid, bool)]
        if len(q) == 0:
            return np.zeros(len(self), np.float32)
        sims = q @ self.embeddings.T  # (P', N) cosines: both sides unit norm
        best = np.maximum.reduceat(sims, self.offsets[:-1], axis=1)  # (P', S) max over each scene's objects
        return best.mean(axis=0).astype(np.float32)

    def sequence_scores(self, frames: list[PatchEmbeddings]) -> np.ndarray:
        """score(G_i) = sum over the frames of score_t -> (S,) float32."""
        total = np.zeros(len(self), np.float32)
        for p in frames:
            total += self.frame_scores(p)
        return total


def ranking(scores: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """Scene indices, best first. Equal scores come in a random order drawn from ``rng``
    (evaluation: the correct scene is listed first, so "lower index first" would count every
    tie as a hit); without ``rng`` ties keep index order (display only)."""
    s = np.asarray(scores, np.float64)
    if rng is None:
        return np.argsort(-s, kind="stable")
    perm = rng.permutation(len(s))
    return perm[np.argsort(-s[perm], kind="stable")]


# ------------------------------------------------------------------------------------------
# Databases and queries from native roots


@dataclass(frozen=True)
class QuerySequence:
    root: SampleRoot
    scene: str  #: the scene the sequence was captured in
    sequence: str
    target: str  #: the database scene that is the correct answer


def open_roots(paths) -> list[SampleRoot]:
    return [SampleRoot(Path(p)) for p in paths]


def reference_graphs(roots: list[SampleRoot]) -> dict[str, SceneGraph]:
    """The reference scenes (not a rescan) of ``roots``: {name: map}, in database order."""
    graphs: dict[str, SceneGraph] = {}
    where: dict[str, SampleRoot] = {}
    for r in roots:
        for name, info in r.scenes.items():
            if info.rescan_of:
                continue
            if name in graphs:
                raise SceneFormatError(f"scene {name!r} is in both {where[name].root} and {r.root}")
            graphs[name] = SceneGraph.load(r.root / name / "map")
            where[name] = r
    return graphs


def database_from_roots(roots: list[SampleRoot]) -> tuple[RetrievalDatabase, list[QuerySequence]]:
    """The reference scenes of ``roots`` as a database, and every query sequence with its target."""
    graphs = reference_graphs(roots)
    storage = sum((r.root / name / "map" / "embeddings.npz").stat().st_size
                  for r in roots for name in r.scenes if name in graphs and not r.scenes[name].rescan_of)
    db = RetrievalDatabase.from_graphs(graphs, storage)
    queries = []
    for r in roots:
        for name, info in r.scenes.items():
            target = info.rescan_of or name
            if target not in graphs:
                continue
            queries += [QuerySequence(r, name, s, target) for s in info.sequences]
    if not queries:
        raise SceneFormatError("the database has no query sequences")
    return db, queries


QUERY_GRID = (16, 9)
"""Patch grid (cols, rows) of the query encoders here (the localizer's default grid)."""
VIEW_NOISE = 5.0
"""Default view noise of the query encoder (see :class:`QueryEncoder`)."""
VIEW_CORRELATION = 0.5
"""Default share of the view noise's variance that persists over a whole query sequence."""


class QueryEncoder:
    """The oracle's patch embeddings of query frames (they start from each frame's GT labels:
    an upper bound; from pixels: shared_encoder.LearnedQueryEncoder), cached per (scene,
    sequence, frame).

    The simulated encoder (encoders.py) aims every patch at an object of the query scene's own
    graph, with per-patch noise that averages out over a frame's patches: on its own it makes
    retrieval trivial (R@1 = 1 at every length; docs/scale.md). A real image encoder's
    embedding of an object also changes with the view (pose, lighting, occlusion) in a way that
    is shared by all patches of that object in one frame and only averages out over views.
    ``view_noise`` models that: every (frame, visible object) pair gets one Gaussian vector of
    norm ~view_noise (in units of the unit embedding), added to all of that object's patches in
    that frame before re-normalisation. Consecutive views of an object, and a rescanned object
    seen at another time than the map, look alike: a share ``view_correlation`` of the noise
    variance is drawn once per (sequence, object) and persists over the sequence, the rest is
    drawn per frame. 0 noise gives the plain simulated encoder.
    """

    def __init__(self, grid: tuple[int, int] = QUERY_GRID, config: SimulatedEncoderConfig | None = None,
                 view_noise: float = VIEW_NOISE, view_correlation: float = VIEW_CORRELATION):
        if view_noise < 0:
            raise ValueError(f"view noise must be >= 0, got {view_noise}")
        if not 0 <= view_correlation <= 1:
            raise ValueError(f"view correlation must be in [0, 1], got {view_correlation}")
        self.grid, self.config, self.view_noise = tuple(grid), config or SimulatedEncoderConfig(), float(view_noise)
        self.view_correlation = float(view_correlation)
        self.name = "simulated"
        self._enc: dict = {}
        self._cache: dict = {}

    def encode_frame(self, enc: SimulatedEncoder, frame, key: str) -> PatchEmbeddings:
        """One frame through the simulated encoder plus the view noise."""
        p = enc.encode(frame, key)
        if self.view_noise == 0 or not p.valid.any():
            return p
        rng = np.random.default_rng([self.config.seed, zlib.crc32(key.encode()), 77])
        seq_key = zlib.crc32(key.rsplit("/", 1)[0].encode())
        ids = p.true_ids
        uniq = np.unique(ids[p.valid])
        D = p.embeddings.shape[1]
        per_frame = rng.normal(size=(len(uniq), D))
        persist = np.stack([np.random.default_rng([self.config.seed, seq_key, int(i), 78]).normal(size=D)
                            for i in uniq])
        c = self.view_correlation
        noise = ((np.sqrt(c) * persist + np.sqrt(1 - c) * per_frame) * (self.view_noise / np.sqrt(D))).astype(np.float32)
        e = p.embeddings.copy()
        v = np.flatnonzero(p.valid)
        e[v] += noise[np.searchsorted(uniq, ids[v])]
        e[v] /= np.linalg.norm(e[v], axis=1, keepdims=True)
        return PatchEmbeddings(embeddings=e, valid=p.valid, grid=p.grid, true_ids=p.true_ids)

    def encoder_for(self, root: SampleRoot, scene: str) -> SimulatedEncoder:
        ek = (str(root.root), scene)
        if ek not in self._enc:
            self._enc[ek] = SimulatedEncoder(SceneGraph.load(root.root / scene / "map"), self.grid, self.config)
        return self._enc[ek]

    def encode(self, q: QuerySequence, k: int) -> PatchEmbeddings:
        key = (str(q.root.root), q.scene, q.sequence, k)
        if key not in self._cache:
            f = q.root.sequence(q.scene, q.sequence).frame(k)
            self._cache[key] = self.encode_frame(self.encoder_for(q.root, q.scene), f,
                                                 f"{q.scene}/{q.sequence}/{f.frame_id}")
        return self._cache[key]


def candidate_indices(n_scenes: int, target: int, k: int, query_key: str, seed: int = 0) -> np.ndarray:
    """The target plus k - 1 other scenes drawn without replacement (seeded by the query)."""
    if k > n_scenes:
        raise ValueError(f"the database has {n_scenes} scenes; cannot draw {k} candidates")
    rng = np.random.default_rng([seed, zlib.crc32(query_key.encode()), k])
    others = np.array([i for i in range(n_scenes) if i != target], np.int64)
    pick = rng.choice(others, size=k - 1, replace=False) if k > 1 else np.array([], np.int64)
    return np.concatenate([[target], np.sort(pick)]).astype(np.int64)


def evaluate_retrieval(db: RetrievalDatabase, queries: list[QuerySequence], lengths: list[int],
                       candidates: list[int], *, seed: int = 0, grid: tuple[int, int] = QUERY_GRID,
                       encoder: QueryEncoder | None = None, view_noise: float = VIEW_NOISE,
                       view_correlation: float = VIEW_CORRELATION, progress=None) -> dict:
    """R^t@1/3/5 and ms per query for every candidate-set size and window length.

    Windows are the non-overlapping windows of length L of every query sequence (as in the
    localization benchmark). -> ``{"candidates": {"<K>": {"<L>": {"r1", "r3", "r5", "ms",
    "queries"}}}, "storage_mb", "scenes", "query_sequences"}``.
    """
    for L in lengths:
        if L < 1:
            raise ValueError(f"sequence length must be at least 1, got {L}")
    for K in candidates:
        if not 1 <= K <= len(db):
            raise ValueError(f"the database has {len(db)} scenes; cannot draw {K} candidates")
    enc = encoder or QueryEncoder(grid, SimulatedEncoderConfig(seed=seed), view_noise, view_correlation)
    index = {n: i for i, n in enumerate(db.names)}
    kind = getattr(enc, "name", "simulated")
    out: dict = {"candidates": {}, "storage_mb": db.storage_bytes / 1e6, "scenes": len(db),
                 "query_sequences": len(queries), "encoder": kind, "encoder_title": encoder_title(kind),
                 "upper_bound": kind == "simulated", "view_noise": enc.view_noise,
                 "view_correlation": enc.view_correlation}
    for K in candidates:
        per_len = {}
        for L in lengths:
            ranks, secs = [], 0.0
            for q in queries:
                n = len(q.root.sequence(q.scene, q.sequence))
                for start in window_starts(n, L):
                    qkey = f"{q.scene}/{q.sequence}/{start}/{L}"
                    cand = candidate_indices(len(db), index[q.target], K, qkey, seed)
                    sub = db.subset(cand)
                    frames = [enc.encode(q, k) for k in range(start, start + L)]
                    tie = np.random.default_rng([seed, zlib.crc32(qkey.encode()), K, 79])
                    t0 = time.perf_counter()
                    scores = sub.sequence_scores(frames)
                    order = ranking(scores, tie)
                    secs += time.perf_counter() - t0
                    ranks.append(int(np.flatnonzero(order == 0)[0]))  # the target is candidate 0
            r = np.asarray(ranks)
            per_len[str(L)] = {**{f"r{k}": float(np.mean(r < k)) if len(r) else float("nan") for k in RECALL_KS},
                               "ms": 1e3 * secs / max(len(r), 1), "queries": int(len(r))}
            if progress:
                s = per_len[str(L)]
                progress(f"K={K} L={L}: {s['queries']} queries, R@1 {s['r1']:.3f} R@3 {s['r3']:.3f} "
                         f"R@5 {s['r5']:.3f}, {s['ms']:.2f} ms")
        out["candidates"][str(K)] = per_len
    if hasattr(enc, "describe"):
        out["encoder_source"] = enc.describe()
    return out


def retrieval_table(res: dict, lengths: list[int]) -> str:
    """The paper's Table 4 layout (one row per sequence length, a column block per K), under a
    line naming the encoder (the oracle's rows as the upper bound they are)."""
    Ks = list(res["candidates"])
    kind = res.get("encoder", "simulated")
    note = f"Encoder: {encoder_title(kind)}" + (
        "; an upper bound, not retrieval from images.\n\n" if kind == "simulated" else ".\n\n")
    head = "| # frames | " + " | ".join(f"{K} scenes: R@1 | R@3 | R@5 | ms" for K in Ks) + " | storage MB |"
    lines = [head, "|" + "---|" * (2 + 4 * len(Ks))]
    for L in lengths:
        cells = [str(L)]
        for K in Ks:
            s = res["candidates"][K].get(str(L))
            cells += [f"{s['r1']:.3f}", f"{s['r3']:.3f}", f"{s['r5']:.3f}", f"{s['ms']:.2f}"] if s else ["–"] * 4
        cells.append(f"{res['storage_mb']:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return note + "\n".join(lines) + "\n"


def rank_frames(db: RetrievalDatabase, frames: list[PatchEmbeddings]) -> list[tuple[str, float]]:
    """(scene, score) best first for the frames seen so far (the explorer's panel)."""
    s = db.sequence_scores(frames)
    return [(db.names[i], float(s[i])) for i in ranking(s)]

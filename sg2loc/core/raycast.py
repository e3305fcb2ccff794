"""Embree-backed batched ray casting over a set of meshes (the coarse map, or a detailed model).

One Embree geometry per mesh, so Embree's ``geomID`` *is* the mesh (object) index and no
face-to-object lookup is needed (docs/performance.md). Particles are cast in chunks on
two Python threads; both Embree calls release the GIL, so threads scale ~2x while chunks
keep the working set in cache and memory bounded.

Two ways to call Embree, with bit-identical hits (``backend``): "direct" (the default when
numba imports) calls ``rtcIntersect1`` from a compiled loop (sg2loc/core/embree_calls.py),
"embreex" goes through embreex's ``EmbreeScene.run``, which fills six output arrays per ray
(the fallback, and the reference in tests). ``SG2LOC_RAYCAST=embreex`` picks the fallback
for every caster of a process (A/B timing).
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from . import embree_calls
from .geometry import RayBundle

MISS = -1

#: Ray-casting backends of :class:`RayCaster` ("auto": direct when available, else embreex).
BACKENDS = ("auto", "direct", "embreex")


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh with per-vertex colours."""

    vertices: np.ndarray  #: (V, 3) float32
    faces: np.ndarray  #: (F, 3) int32
    colors: np.ndarray  #: (V, 3) uint8


@dataclass(frozen=True, eq=False)
class Hits:
    """First hits of N poses x R rays."""

    mesh_index: np.ndarray  #: (N, R) int32, MISS (-1) where nothing was hit
    range: np.ndarray  #: (N, R) float32 Euclidean distance along the unit ray, inf on a miss
    rgb: np.ndarray | None  #: (N, R, 3) float32 in [0, 1], 0 on a miss
    normal: np.ndarray | None  #: (N, R, 3) float32 world geometric normal facing the camera


def default_threads() -> int:
    return max(1, min(2, os.cpu_count() or 1))


class RayCaster:
    """Closest-hit caster. Build once per map (``build_seconds`` is the mapping time).

    ``robust=True`` by default: the fast mode lets rays through shared triangle edges (seen on
    a plain box room: 5 of 576 rays), i.e. the see-through artifacts of docs/reference.md, B6.
    """

    def __init__(self, meshes: Sequence[Mesh], robust: bool = True, threads: int | None = None,
                 chunk: int = 96, backend: str | None = None):
        if not meshes:
            raise ValueError("RayCaster needs at least one mesh")
        backend = backend or os.environ.get("SG2LOC_RAYCAST") or "auto"
        if backend not in BACKENDS:
            raise ValueError(f"ray-casting backend must be one of {BACKENDS}, got {backend!r}")
        auto = backend == "auto"
        if auto:
            backend = "direct" if embree_calls.available() else "embreex"
        elif backend == "direct" and not embree_calls.available():
            raise ValueError("ray-casting backend 'direct' needs numba and the libembree4 of embreex's wheel")
        t0 = time.perf_counter()
        self.backend = backend
        self._scene = None  # the embreex scene (backend "embreex")
        self._direct = None  # the direct scene (backend "direct")
        self._keep = []
        offsets, colors, faces_all = [0], [], []
        for m in meshes:
            V = np.ascontiguousarray(m.vertices, dtype=np.float32)
            F = np.ascontiguousarray(m.faces, dtype=np.int32)
            if len(F) == 0:
                # Keep geomIDs aligned with mesh indices: a degenerate single triangle far away.
                V = np.zeros((3, 3), np.float32) + 1e6
                F = np.array([[0, 1, 2]], np.int32)
            self._keep.append((V, F))
            faces_all.append(len(F))
            offsets.append(offsets[-1] + len(F))
            c = np.asarray(m.colors, dtype=np.float32) / 255.0
            if len(c) != len(V):
                c = np.zeros((len(V), 3), np.float32)
            fcol = c[F]  # (F, 3 vertices, 3 channels)
            # Stored as (c0, c1 - c0, c2 - c0): the barycentric blend is then c0 + u d1 + v d2.
            colors.append(np.stack([fcol[:, 0], fcol[:, 1] - fcol[:, 0], fcol[:, 2] - fcol[:, 0]], 1))
        self.n_meshes = len(meshes)
        self.face_offset = np.asarray(offsets, dtype=np.int64)
        self.face_colors = np.concatenate(colors, axis=0).astype(np.float32)  # (F_total, 3, 3)
        # Flat-coloured maps (the coarse scene graph: one colour per object) need no (prim, u, v)
        # gather: the colour is a lookup by geomID. (M + 1, 3) float32, last row 0 for a miss
        # (geomID -1); None when some mesh has more than one colour. Bit-identical to the blend.
        self.flat_colors = None
        if all(np.all(c[:, 1:] == 0) and np.all(c[:, 0] == c[:1, 0]) for c in colors if len(c)):
            first = [c[0, 0] if len(c) else np.zeros(3, np.float32) for c in colors]
            self.flat_colors = np.vstack(first + [np.zeros(3, np.float32)]).astype(np.float32)
        self.n_triangles = int(self.face_offset[-1])
        self.n_vertices = int(sum(len(v) for v, _ in self._keep))
        if backend == "direct":
            try:
                self._direct = embree_calls.DirectScene(self._keep, robust=robust)  # committed
                embree_calls.warm_up_in_background()  # the compiled loop, before the first cast
            except (embree_calls.EmbreeUnavailable, OSError):
                if not auto:
                    raise
                self.backend = "embreex"  # e.g. no device: the embreex scene instead
        if self.backend == "embreex":
            self._scene = rtcore_scene.EmbreeScene(robust=robust)
            for V, F in self._keep:
                TriangleMesh(self._scene, V, F)
            # embreex commits (builds the BVH) lazily on the first run: do it now to time it.
            self._scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32))
        self.build_seconds = time.perf_counter() - t0
        self.threads = threads or default_threads()
        self.chunk = chunk
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    # ------------------------------------------------------------------------------------
    def cast(self, world_from_cam: np.ndarray, bundle: RayBundle, *, rgb: bool = True,
             normals: bool = False) -> Hits:
        """Cast ``bundle`` from every pose. world_from_cam (N, 4, 4) -> Hits over (N, R)."""
        T = np.asarray(world_from_cam, dtype=np.float32)
        if T.ndim == 2:
            T = T[None]
        N, R = len(T), bundle.n_rays
        mesh = np.empty((N, R), np.int32)
        rng = np.empty((N, R), np.float32)
        col = np.empty((N, R, 3), np.float32) if rgb else None
        nrm = np.empty((N, R, 3), np.float32) if normals else None

        def work(a: int, b: int) -> None:
            h = self._cast_chunk(T[a:b], bundle, rgb, normals)
            mesh[a:b], rng[a:b] = h.mesh_index, h.range
            if col is not None:
                col[a:b] = h.rgb
            if nrm is not None:
                nrm[a:b] = h.normal

        # Big bundles (stride-1 renders) get smaller particle chunks to bound memory.
        pchunk = max(1, min(self.chunk, (1 << 18) // max(R, 1)))
        if self._pool is not None and -(-N // pchunk) < self.threads and R >= 2 * self.chunk_rays_target:
            # Fewer chunks than threads (one full-resolution render): split each pose's rays
            # instead, so a PnP or viewer render uses every thread.
            span = -(-R // (2 * self.threads))
            mesh2, rng2 = mesh.reshape(-1), rng.reshape(-1)
            col2 = None if col is None else col.reshape(-1, 3)
            nrm2 = None if nrm is None else nrm.reshape(-1, 3)

            def work_rays(a: int, b: int) -> None:
                for i in range(a // R, (b - 1) // R + 1):  # the poses that [a, b) touches
                    lo, hi = max(a, i * R) - i * R, min(b, (i + 1) * R) - i * R
                    dirs = bundle.dirs_cam[lo:hi] @ T[i, :3, :3].T
                    orig = np.ascontiguousarray(T[i, :3, 3][None], np.float32)
                    h = self._trace(orig, np.ascontiguousarray(dirs, np.float32), 1, rgb, normals)
                    o = i * R + lo
                    mesh2[o:o + hi - lo], rng2[o:o + hi - lo] = h.mesh_index[0], h.range[0]
                    if col2 is not None:
                        col2[o:o + hi - lo] = h.rgb[0]
                    if nrm2 is not None:
                        nrm2[o:o + hi - lo] = h.normal[0]

            self.map_chunks(work_rays, N * R, span)
        else:
            self.map_chunks(work, N, pchunk)
        return Hits(mesh_index=mesh, range=rng, rgb=col, normal=nrm)

    def cast_chunk(self, world_from_cam: np.ndarray, bundle: RayBundle, *, rgb: bool = True,
                   normals: bool = False) -> Hits:
        """Like :meth:`cast`, on the calling thread (for work already spread by map_chunks)."""
        T = np.asarray(world_from_cam, dtype=np.float32).reshape(-1, 4, 4)
        return self._cast_chunk(T, bundle, rgb, normals)

    def any_hit(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(N,) bool: does the ray from each origin (N, 3) along each direction (N, 3) hit?"""
        return self.trace(origins, directions)["geomID"] >= 0

    def map_chunks(self, fn, n: int, chunk: int) -> None:
        """Run ``fn(start, stop)`` over [0, n) in chunks, on the caster's worker threads."""
        spans = [(i, min(i + chunk, n)) for i in range(0, n, chunk)]
        if self._pool is not None and len(spans) > 1:
            for f in [self._pool.submit(fn, a, b) for a, b in spans]:
                f.result()  # re-raises a worker's exception here
        else:
            for a, b in spans:
                fn(a, b)

    def cast_and_score(self, cast, score, n: int, chunk: int, max_pending: int = 4,
                       concurrent: bool = False) -> None:
        """Run ``cast(start, stop) -> hits`` over [0, n) in chunks and ``score(start, stop, hits)``
        on every result, on the caster's threads, with at most one thread scoring at a time
        (``concurrent=False``) or each thread scoring the chunks it cast (``concurrent=True``:
        for a ``score`` that releases the GIL, the compiled kernels of sg2loc/core/kernels.py).

        Why: numpy work on two threads at once serialises on the GIL, with a costly hand-off
        at every operation (two threads each scoring the same chunks took 1.6-4.6x as long
        as one thread alone). Embree releases the GIL, so a thread that finds the scorer
        busy casts the next chunk instead (at most ``max_pending`` cast chunks wait); one
        that finds it free scores what is waiting. Each chunk is scored once, whatever the
        order, so results do not depend on the schedule.
        """
        spans = [(i, min(i + chunk, n)) for i in range(0, n, chunk)]
        if self._pool is None or len(spans) < 2:
            for a, b in spans:
                score(a, b, cast(a, b))
            return
        if concurrent:
            self.map_chunks(lambda a, b: score(a, b, cast(a, b)), n, chunk)
            return
        state = threading.Lock()  # guards `todo`, `pending` and `failed`
        scorer = threading.Lock()
        todo = list(reversed(spans))
        pending: list = []
        failed: list = []

        def drain() -> None:  # holding `scorer`: score until nothing waits
            while True:
                with state:
                    if not pending or failed:
                        return
                    a, b, h = pending.pop()
                score(a, b, h)

        def worker() -> None:
            try:
                while True:
                    with state:
                        if failed:
                            return
                        span = todo.pop() if todo and len(pending) < max_pending else None
                        waiting = bool(pending)
                    if span is None:
                        if not waiting:  # nothing left to cast or score: a chunk still being
                            return       # cast is scored by the thread that casts it
                        with scorer:
                            drain()
                        continue
                    if waiting and scorer.acquire(blocking=False):
                        try:
                            drain()
                        finally:
                            scorer.release()
                    h = cast(*span)
                    with state:
                        pending.append((*span, h))
                    if scorer.acquire(blocking=False):
                        try:
                            drain()
                        finally:
                            scorer.release()
            except BaseException as exc:
                with state:
                    failed.append(exc)
                raise

        futures = [self._pool.submit(worker) for _ in range(self.threads)]
        for f in futures:
            f.result()  # re-raises a worker's exception here

    def trace(self, origins: np.ndarray, dirs: np.ndarray, per_origin: int = 1, *, uv: bool = False,
              normals: bool = False) -> dict:
        """The Embree call itself: closest hits of rays dirs (n k, 3) from origins (n, 3), each
        origin casting ``per_origin`` = k consecutive rays, tfar from inf. -> dict "geomID"
        (n k,) int32 (-1 on a miss), "tfar" (n k,) float32 (inf on a miss), with ``uv``
        "primID", "u", "v", with ``normals`` "Ng" (n k, 3) float32 (unnormalised). Benchmarks
        time this call alone as the raw cast."""
        orig = np.ascontiguousarray(origins, np.float32).reshape(-1, 3)
        dirs = np.ascontiguousarray(dirs, np.float32).reshape(-1, 3)
        if self._scene is None:
            return self._direct.trace(orig, dirs, per_origin, uv=uv, normals=normals)
        if per_origin != 1:
            orig = np.ascontiguousarray(np.repeat(orig, per_origin, axis=0))
        if len(orig) != len(dirs):
            raise ValueError(f"trace: {len(orig)} origins for {len(dirs)} directions")
        res = self._scene.run(orig, dirs, dists=np.inf, output=1)
        return {k: np.asarray(res[k]) for k in ("geomID", "tfar") + (("primID", "u", "v") if uv else ())
                + (("Ng",) if normals else ())}

    #: Rays per chunk of a filter update (``update_chunk``): 57 particles at stride 20 on a
    #: 640 x 360 image, 2 at stride 4. Chunks of ~33k rays keep the per-ray arrays (~100 B
    #: a ray) in cache at every stride; the former fixed chunks of 96 particles made a
    #: stride-4 chunk 1.4 M rays. 16k-55k rays measured alike; 110k was 5-10 % slower.
    chunk_rays_target = 32768

    def update_chunk(self, n_rays: int) -> int:
        """Particles per chunk that :func:`observation.score_poses` uses for ``n_rays`` rays."""
        return int(max(1, min(self.chunk, round(self.chunk_rays_target / max(n_rays, 1)))))

    def chunk_rays(self, T: np.ndarray, bundle: RayBundle) -> tuple[np.ndarray, np.ndarray]:
        """Camera centres (n, 3) and world ray directions (n R, 3), float32, of poses T (n, 4, 4):
        pose i casts rays i R ... (i + 1) R - 1 (``trace(..., per_origin=R)``)."""
        # (R, 3) @ (n, 3, 3)^T as one batched float32 matmul (einsum here was 15x slower).
        dirs = np.matmul(bundle.dirs_cam[None], np.swapaxes(T[:, :3, :3], 1, 2)).reshape(-1, 3)
        return np.ascontiguousarray(T[:, :3, 3], dtype=np.float32), dirs

    def _cast_chunk(self, T, bundle, rgb: bool, normals: bool) -> Hits:
        orig, dirs = self.chunk_rays(T, bundle)
        return self._trace(orig, dirs, len(T), rgb, normals)

    def _trace(self, orig: np.ndarray, dirs: np.ndarray, n: int, rgb: bool, normals: bool) -> Hits:
        """Cast rays (n R, 3) of n poses from their centres orig (n, 3); -> Hits over (n, R)."""
        # tfar starts at inf, so a miss keeps range = inf; Embree reports geomID -1 on a miss.
        uv = rgb and self.flat_colors is None
        res = self.trace(orig, dirs, len(dirs) // max(len(orig), 1), uv=uv, normals=normals)
        geom = res["geomID"].reshape(n, -1)
        rng = res["tfar"].reshape(n, -1)
        col = nrm = None
        if rgb and self.flat_colors is not None:
            col = np.take(self.flat_colors, geom, axis=0, mode="wrap")  # (n, R, 3); row -1 (0) on a miss
        elif rgb:
            hit = geom >= 0
            prim = res["primID"].reshape(n, -1)
            gface = np.where(hit, self.face_offset[np.maximum(geom, 0)] + prim, 0)
            u = res["u"].reshape(n, -1, 1).astype(np.float32)
            v = res["v"].reshape(n, -1, 1).astype(np.float32)
            fc = self.face_colors[gface]  # (n, R, 3, 3) rows: c0, c1 - c0, c2 - c0
            c = fc[:, :, 0] + u * fc[:, :, 1] + v * fc[:, :, 2]
            col = np.where(hit[..., None], c, np.float32(0.0))
        if normals:
            hit = geom >= 0
            ng = res["Ng"].reshape(n, -1, 3).astype(np.float32)
            ng /= np.maximum(np.linalg.norm(ng, axis=-1, keepdims=True), 1e-12)
            d = dirs.reshape(n, -1, 3)
            flip = np.sum(ng * d, axis=-1, keepdims=True) > 0
            ng = np.where(flip, -ng, ng)
            nrm = np.where(hit[..., None], ng, np.float32(0.0))
        return Hits(mesh_index=geom, range=rng, rgb=col, normal=nrm)

    def close(self) -> None:
        if self._direct is not None:
            self._direct.close()
            self._direct = None
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None


#: Patches of at most this many rays (all patches equal) vote by pairwise comparison instead
#: of a (pose, patch, label) histogram: at stride 20 (4 rays a patch) the histogram of
#: N x P x (labels + 1) bins costs more than the votes themselves.
PAIRWISE_MAX_RAYS = 9

#: The histogram vote uses int32 (pose, patch, label) keys below this many bins, else int64.
KEY32_LIMIT = 2 ** 31


def patch_labels(mesh_index: np.ndarray, bundle: RayBundle, n_labels: int,
                 min_fraction: float = 0.5) -> np.ndarray:
    """Per (pose, patch) majority label with the "mixed" rule.

    mesh_index (N, R) int (MISS = -1) -> (N, P) int32: the most frequent label among the rays
    of each patch (ties: the smallest label), or MISS when no label covers at least
    ``min_fraction`` of the patch's rays (mixed) or the patch is mostly empty.
    Small equal patches: pairwise votes over the patch-ordered rays; otherwise a vectorised
    bincount over (pose, patch, label) keys. Both give the same labels.
    """
    N, R = mesh_index.shape
    P = bundle.n_patches
    r = bundle.rays_per_patch
    if 0 < r <= PAIRWISE_MAX_RAYS:
        # Slot-major (N, r, P): every comparison below runs over the contiguous patch axis
        # (a trailing axis of r = 4 made numpy's inner loops 3x slower).
        lab = np.take(mesh_index, bundle.slot_order, axis=1).reshape(N, r, P)
        if r == 1:
            return lab[:, 0].astype(np.int32)  # one ray: its label (MISS stays MISS)
        # Votes for each ray's label within its patch (misses get none).
        cnt = (lab == lab[:, :1]).astype(np.int32)
        for j in range(1, r):
            cnt += lab == lab[:, j:j + 1]
        cnt *= lab >= 0
        # The most votes, then the smallest label: as the histogram's argmax.
        # key = votes (L + 2) + (L - label), L - label in [1, L + 1]: its maximum encodes both.
        base = np.int32(n_labels + 2)
        cnt *= base
        cnt += np.int32(n_labels)
        cnt -= lab
        kmax = cnt.max(axis=1)
        count = kmax // base
        best = np.int32(n_labels) - (kmax - count * base)
        out = np.where((count >= min_fraction * r) & (count > 0), best, MISS)
        return out.astype(np.int32)
    K = n_labels + 1  # last bin = miss
    # int32 keys where they fit (most calls): 35 % faster than int64 at stride 8.
    dt = np.int32 if N * P * K < KEY32_LIMIT else np.int64
    keys = np.where(mesh_index < 0, n_labels, mesh_index).astype(dt, copy=False)
    keys += (bundle.patch_index.astype(dt) * dt(K))[None, :]
    keys += (np.arange(N, dtype=dt) * dt(P * K))[:, None]
    hist = np.bincount(keys.ravel(), minlength=N * P * K).reshape(N, P, K)
    hist[:, :, n_labels] = 0  # misses never win
    best = hist.argmax(axis=2)
    count = np.take_along_axis(hist, best[..., None], 2)[..., 0]
    need = min_fraction * bundle.patch_counts[None, :]
    out = np.where((count >= need) & (count > 0), best, MISS)
    return out.astype(np.int32)

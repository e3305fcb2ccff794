"""Compiled per-chunk scoring kernels (``observation.kernels = "numba"``; docs/performance.md).

The numpy scoring of :func:`observation.score_poses` (patch vote, semantic, depth and SSIM
terms) holds the GIL, so only one caster thread can score at a time. These kernels do the
same arithmetic in numba with ``nogil=True``: both threads score while the other casts.
The numpy functions stay the reference (``observation.kernels = "numpy"``), and the kernels
reproduce them operation by operation:

- patch labels: the same vote and "mixed" rule as :func:`raycast.patch_labels` (bit-identical);
- sums in float32 in numpy's pairwise order (:func:`_pairwise_sum`), divisions and clips as
  numpy promotes them, so the semantic and depth scores are bit-identical;
- SSIM: the box sums in float64 (as OpenCV's ``blur`` of float32 images; the sums of a few
  float32 values are exact in float64, so the order does not matter) then the same float32
  formula as :func:`observation.ssim_score`: bit-identical in every test (tests/test_kernels.py).
  They could differ, by float32 rounding, only where OpenCV's running sums round (values
  some 2^29 apart in one column of a chunk).

Each term is one pass over a chunk's rays, per particle (its rays stay in cache): vote +
semantic, depth, colour lookup + box filter + SSIM. They are three kernels, not one, so
``score_poses`` keeps its per-stage timings.

Compilation: ``cache=True`` (the machine code is kept in ``__pycache__`` next to this file,
or in numba's user-wide cache when that is not writable, and without caching if neither is);
:func:`warm_up` compiles (or loads) every kernel on tiny inputs, in the background when asked.
If numba is not importable, :func:`resolve` falls back to numpy with one warning.
"""

from __future__ import annotations

import threading
import warnings

import numpy as np

#: numpy's pairwise summation: blocks of at most this many values are summed with 8
#: accumulators (numpy/_core/src/umath/loops_utils.h.src, PW_BLOCKSIZE).
PW_BLOCKSIZE = 128

KERNELS = ("numba", "numpy")

#: The functions compiled by :func:`load`, callees first (a kernel's callees must be compiled
#: dispatchers in this module's globals when numba compiles it).
_COMPILED = ("_pairwise_sum", "_reduce_sum", "_add_row", "_sub_row", "_ssim_row", "labels_semantic",
             "depth_scores", "ssim_scores")


def _import_numba():
    import numba

    return numba


# ------------------------------------------------------------------------------------------
# Shared pieces


def _pairwise_sum(a, start, n):
    """float32 sum of a[start:start + n] (1-D float32) in numpy's pairwise order
    (an explicit stack instead of numpy's recursion)."""
    stack_s = np.empty(64, np.int64)
    stack_n = np.empty(64, np.int64)
    # numpy returns pairwise(left) + pairwise(right); the stack below reproduces the
    # additions in the same tree: partial results are combined in the order they close.
    vals = np.empty(64, np.float32)
    depth = np.empty(64, np.int64)  # tree level of each pending value
    nv = 0
    stack_s[0] = start
    stack_n[0] = n
    level = np.empty(64, np.int64)
    level[0] = 0
    top = 1
    while top > 0:
        top -= 1
        s = stack_s[top]
        m = stack_n[top]
        lv = level[top]
        if m > PW_BLOCKSIZE:
            m2 = m // 2
            m2 -= m2 % 8
            # push right then left: the left half is summed first
            stack_s[top] = s + m2
            stack_n[top] = m - m2
            level[top] = lv + 1
            stack_s[top + 1] = s
            stack_n[top + 1] = m2
            level[top + 1] = lv + 1
            top += 2
            continue
        if m < 8:
            res = np.float32(0.0)
            for i in range(m):
                res += a[s + i]
        else:
            r0 = a[s]
            r1 = a[s + 1]
            r2 = a[s + 2]
            r3 = a[s + 3]
            r4 = a[s + 4]
            r5 = a[s + 5]
            r6 = a[s + 6]
            r7 = a[s + 7]
            i = 8
            while i < m - (m % 8):
                r0 += a[s + i]
                r1 += a[s + i + 1]
                r2 += a[s + i + 2]
                r3 += a[s + i + 3]
                r4 += a[s + i + 4]
                r5 += a[s + i + 5]
                r6 += a[s + i + 6]
                r7 += a[s + i + 7]
                i += 8
            res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
            while i < m:
                res += a[s + i]
                i += 1
        # combine with the sibling when both halves are done (left + right, as numpy)
        vals[nv] = res
        depth[nv] = lv
        nv += 1
        while nv >= 2 and depth[nv - 1] == depth[nv - 2] and depth[nv - 1] > 0:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            depth[nv - 2] -= 1
            nv -= 1
    return vals[0] if nv > 0 else np.float32(0.0)


def _reduce_sum(a, start, n):
    """A float32 row sum as numpy's ``add.reduce`` of a contiguous row: 0 + pairwise(row)."""
    return np.float32(0.0) + _pairwise_sum(a, start, n)


# ------------------------------------------------------------------------------------------
# Patch vote + semantic term


def labels_semantic(mesh, patch_order, patch_start, n_labels, min_fraction, pred, pred_sim, sims,
                    valid, top1, labels_out, sem_out):
    """Patch labels and the semantic score of a chunk.

    mesh (n, R) int32 ray-cast object per ray (-1 miss); patch_order (R,) int64 ray indices
    grouped by patch, patch_start (P + 1,) int64 its offsets; pred (P,) int32, pred_sim (P,)
    float32, sims (P, O) float32, valid (P,) bool: the frame's query side. Writes
    labels_out (n, P) int32 (as :func:`raycast.patch_labels`) and sem_out (n,) float32 (as
    :func:`observation.semantic_score`)."""
    n = mesh.shape[0]
    P = patch_start.shape[0] - 1
    top = n_labels
    for i in range(n):
        for k in range(mesh.shape[1]):
            if mesh[i, k] >= top:
                top = mesh[i, k] + 1
    cnt = np.zeros(top + 1, np.int32)
    terms = np.empty(P, np.float32)
    for i in range(n):
        for p in range(P):
            a = patch_start[p]
            e = patch_start[p + 1]
            for k in range(a, e):
                m = mesh[i, patch_order[k]]
                if m >= 0:
                    cnt[m] += 1
            best = -1
            bestc = 0
            for k in range(a, e):
                m = mesh[i, patch_order[k]]
                if m >= 0:
                    c = cnt[m]
                    if c > bestc or (c == bestc and m < best):
                        best = m
                        bestc = c
            for k in range(a, e):
                m = mesh[i, patch_order[k]]
                if m >= 0:
                    cnt[m] = 0
            lab = -1
            if bestc > 0 and np.float64(bestc) >= min_fraction * np.float64(e - a):
                lab = best
            labels_out[i, p] = lab
            if top1:
                terms[p] = pred_sim[p] if (lab >= 0 and lab == pred[p]) else np.float32(0.0)
            else:
                terms[p] = (np.float32(1.0) + sims[p, lab]) if (lab >= 0 and valid[p]) else np.float32(0.0)
        # numpy: float32 row sum, then / P in float32
        sem_out[i] = _reduce_sum(terms, 0, P) / np.float32(P)


# ------------------------------------------------------------------------------------------
# Depth term


def depth_scores(ranges, idx, qd, zf, cap, reference, out):
    """Depth score of a chunk, as :func:`observation.depth_score`.

    ranges (n, R) float32 (inf = miss); idx (S,) int64 rays with valid query depth, qd (S,)
    float32 their query Z-depth, zf (S,) float32 their z-factor; cap float32; reference:
    the "reference" mode, else "paper". Writes out (n,) float32."""
    n = ranges.shape[0]
    S = idx.shape[0]
    err = np.empty(S, np.float32)
    for i in range(n):
        for s in range(S):
            z = ranges[i, idx[s]] * zf[s]
            z = z - qd[s]
            z = abs(z)
            if not np.isfinite(z):
                z = cap
            if reference and z > cap:
                z = cap
            err[s] = z
        mean = np.float32(np.float64(_reduce_sum(err, 0, S)) / np.float64(S))
        if reference:
            e = mean if mean < cap else cap
            out[i] = np.float32(2.0) * (np.float32(1.0) - e / cap)
        else:
            out[i] = np.float32(1.0) - mean


# ------------------------------------------------------------------------------------------
# Colour lookup + SSIM


def _add_row(acc, row, n):
    """acc[:n] += row[:n] (float64 rows)."""
    for c in range(n):
        acc[c] += row[c]


def _sub_row(acc, row, n):
    """acc[:n] -= row[:n] (float64 rows)."""
    for c in range(n):
        acc[c] -= row[c]


def _ssim_row(sx, sxx, sxy, my, syy, out, n, scale, corr):
    """SSIM of one output row of one channel from its float64 box sums, in float32 in the
    order of :func:`observation.ssim_score`'s in-place updates. my, syy: the query's (n,)."""
    c1 = np.float32(0.01 ** 2)
    c2 = np.float32(0.03 ** 2)
    two = np.float32(2.0)
    for c in range(n):
        mx = np.float32(sx[c] * scale)
        bxx = np.float32(sxx[c] * scale)
        bxy = np.float32(sxy[c] * scale)
        myv = my[c]
        mxmx = mx * mx
        mxmy = mx * myv
        vxx = (bxx - mxmx) * corr
        vxy = (bxy - mxmy) * corr
        num = (mxmy * two + c1) * (vxy * two + c2)
        den = ((mxmx + myv * myv) + c1) * ((vxx + syy[c]) + c2)
        out[c] = num / den


def ssim_scores(mesh, table, render, use_table, rows, cols, y, my, syy, window, out):
    """SSIM colour score of a chunk (before ``rgb_scale``), as :func:`observation.ssim_score`.

    mesh (n, R) int32; the render is ``table[mesh]`` ((M + 1, C) float32, last row the miss
    colour) when ``use_table``, else ``render`` (n, R, C) float32; rows x cols = R. y (rows,
    cols, C) float32 the query, my / syy (C, rows - 2h, cols - 2h) its box mean and corrected
    variance, channel-major. Windows holding a miss are left out; the mean is clipped to [0, 1]. Writes out
    (n,) float32.

    Box sums as OpenCV's blur: running sums in float64 along the row, then down the columns,
    times 1 / window² and rounded to float32."""
    n = mesh.shape[0]
    C = y.shape[2]
    h = window // 2
    ar = rows - 2 * h
    ac = cols - 2 * h
    scale = 1.0 / (window * window)
    corr = np.float32(window * window / (window * window - 1.0))
    # planar per channel: every running sum below walks a contiguous row
    x = np.empty((C, rows, cols), np.float32)
    yq = np.empty((C, rows, cols), np.float32)
    for r in range(rows):
        for c in range(cols):
            for ch in range(C):
                yq[ch, r, c] = y[r, c, ch]
    miss = np.empty((rows, cols), np.int32)
    hs = np.empty((3, C, rows, ac), np.float64)  # row window sums of x, x*x, x*y
    hm = np.empty((rows, ac), np.int32)
    col = np.empty((3, C, ac), np.float64)  # running column sums of hs
    colm = np.empty(ac, np.int32)
    ss = np.empty((C, ac), np.float32)
    vals = np.empty(ar * ac, np.float32)
    last = table.shape[0] - 1
    for i in range(n):
        for r in range(rows):
            for c in range(cols):
                m = mesh[i, r * cols + c]
                miss[r, c] = 1 if m < 0 else 0
                if use_table:
                    t = m if m >= 0 else last
                    for ch in range(C):
                        x[ch, r, c] = table[t, ch]
                else:
                    for ch in range(C):
                        x[ch, r, c] = render[i, r * cols + c, ch]
        # horizontal running sums
        for r in range(rows):
            k = 0
            for d in range(window):
                k += miss[r, d]
            hm[r, 0] = k
            for c in range(1, ac):
                k += miss[r, c + window - 1] - miss[r, c - 1]
                hm[r, c] = k
            for ch in range(C):
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                for d in range(window):
                    v = x[ch, r, d]
                    s0 += np.float64(v)
                    s1 += np.float64(v * v)
                    s2 += np.float64(v * yq[ch, r, d])
                hs[0, ch, r, 0] = s0
                hs[1, ch, r, 0] = s1
                hs[2, ch, r, 0] = s2
                for c in range(1, ac):
                    va = x[ch, r, c + window - 1]
                    vb = x[ch, r, c - 1]
                    s0 += np.float64(va) - np.float64(vb)
                    s1 += np.float64(va * va) - np.float64(vb * vb)
                    s2 += np.float64(va * yq[ch, r, c + window - 1]) - np.float64(vb * yq[ch, r, c - 1])
                    hs[0, ch, r, c] = s0
                    hs[1, ch, r, c] = s1
                    hs[2, ch, r, c] = s2
        # vertical running sums, then SSIM of each window of output row r
        colm[:] = 0
        col[:] = 0.0
        for d in range(window - 1):
            colm += hm[d]
            for q in range(3):
                for ch in range(C):
                    _add_row(col[q, ch], hs[q, ch, d], ac)
        nfull = 0
        for r in range(ar):
            rp = r + window - 1
            for c in range(ac):
                colm[c] += hm[rp, c]
            for q in range(3):
                for ch in range(C):
                    _add_row(col[q, ch], hs[q, ch, rp], ac)
            for ch in range(C):
                _ssim_row(col[0, ch], col[1, ch], col[2, ch], my[ch, r], syy[ch, r], ss[ch], ac, scale, corr)
            for c in range(ac):
                if C == 3:
                    sm = ((ss[0, c] + ss[1, c]) + ss[2, c]) / np.float32(3.0)  # as the numpy channel mean
                else:
                    sm = ss[0, c]
                if colm[c] == 0:
                    vals[r * ac + c] = sm
                    nfull += 1
                else:
                    vals[r * ac + c] = sm * np.float32(0.0)  # as ssim * full (nan stays nan)
            # drop the window's first row from the running sums
            for c in range(ac):
                colm[c] -= hm[r, c]
            for q in range(3):
                for ch in range(C):
                    _sub_row(col[q, ch], hs[q, ch, r], ac)
        if nfull > 0:
            mean = np.float64(_reduce_sum(vals, 0, ar * ac)) / np.float64(nfull)
        else:
            mean = 0.0
        out[i] = np.float32(min(max(mean, 0.0), 1.0))


# ------------------------------------------------------------------------------------------
# Loading, fallback and warm-up

_lock = threading.RLock()
_state: dict = {}  # "loaded": bool, "error": the import error, "warned": bool, "warm": bool


def load() -> bool:
    """Import numba and compile-wrap the kernels (once; numba is imported only here, so
    ``import sg2loc`` does not pay for it). -> whether the compiled kernels are available."""
    with _lock:
        if "loaded" in _state:
            return _state["loaded"]
        try:
            numba = _import_numba()
        except ImportError as exc:
            _state.update(loaded=False, error=exc)
            return False
        g = globals()
        for name in _COMPILED:
            g[name] = _njit(numba, g[name])
        _state.update(loaded=True, error=None)
        return True


def _njit(numba, fn):
    try:
        return numba.njit(nogil=True, cache=True, fastmath=False, error_model="numpy")(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available for file"
        return numba.njit(nogil=True, cache=False, fastmath=False, error_model="numpy")(fn)


def compile_function(fn):
    """``fn`` compiled as the kernels here are (nogil, cached, numpy's error model), for
    kernels of other modules (sg2loc/core/embree_calls.py). Raises ImportError without numba."""
    if not load():
        raise ImportError(f"numba is not importable ({_state['error']})")
    return _njit(_import_numba(), fn)


def resolve(kind: str) -> str:
    """The kernels to use for ``observation.kernels = kind``: "numba" falls back to
    "numpy" (one warning per process) when numba is not importable."""
    if kind not in KERNELS:
        raise ValueError(f"observation.kernels must be one of {KERNELS}, got {kind!r}")
    if kind == "numba" and not load():
        with _lock:
            if not _state.get("warned"):
                _state["warned"] = True
                warnings.warn(f"numba is not importable ({_state['error']}); scoring with the numpy "
                              "kernels (observation.kernels = 'numpy')", RuntimeWarning, stacklevel=2)
        return "numpy"
    return kind


def warm_up() -> float:
    """Compile (or load from the cache) every kernel for the argument types ``score_poses``
    passes, on tiny inputs. -> seconds it took (0 when done before or without numba).
    Thread-safe; a no-op after the first call."""
    import time

    t0 = time.perf_counter()
    if not load():
        return 0.0
    with _lock:
        if _state.get("warm"):
            return 0.0
        rows, cols, R, P = 8, 8, 64, 4
        mesh = np.zeros((1, R), np.int32)
        order = np.arange(R, dtype=np.int64)
        start = np.arange(0, R + 1, R // P, dtype=np.int64)
        lab = np.empty((1, P), np.int32)
        sem = np.empty(1, np.float32)
        for top1 in (True, False):
            labels_semantic(mesh, order, start, 2, 0.5, np.zeros(P, np.int32), np.ones(P, np.float32),
                            np.zeros((P, 2), np.float32), np.ones(P, np.bool_), top1, lab, sem)
        ranges = np.ones((1, R), np.float32)
        for ref in (True, False):
            depth_scores(ranges, order, np.ones(R, np.float32), np.ones(R, np.float32), np.float32(0.5), ref, sem)
        for C in (1, 3):
            y = np.zeros((rows, cols, C), np.float32)
            m = np.zeros((C, rows - 6, cols - 6), np.float32)
            ssim_scores(mesh, np.zeros((2, C), np.float32), np.zeros((1, 1, C), np.float32), True,
                        rows, cols, y, m, m, 7, sem)
            ssim_scores(mesh, np.zeros((1, C), np.float32), np.zeros((1, R, C), np.float32), False,
                        rows, cols, y, m, m, 7, sem)
        _state["warm"] = True
        return time.perf_counter() - t0


def warm_up_in_background() -> threading.Thread | None:
    """:func:`warm_up` on a daemon thread (started), so that the compilation or cache load
    overlaps whatever the caller does next; None when already warm."""
    if _state.get("warm"):
        return None
    t = threading.Thread(target=warm_up, name="sg2loc-kernels-warm-up", daemon=True)
    t.start()
    return t

"""Embree's closest-hit query called from compiled code: ``rtcIntersect1`` in a numba loop.

Why: embreex's ``EmbreeScene.run`` fills six per-ray output arrays (u, v, Ng, primID, geomID,
tfar) through Python-level array objects on every ray. The filter needs two of them (geomID,
tfar), and the loop around the call is most of the cost on this kind of machine: for the
update's own rays, ``rtcIntersect1`` from a numba loop casts 1.65x as many rays a second at
stride 20 and 1.2x at stride 4 (one thread, studio; docs/performance.md).

The library is the one embreex's wheel ships (``embreex.libs/libembree4*.so``), loaded with
ctypes; no other binary is added. The scene is built the way embreex builds it (one
triangle geometry per mesh, so geomID is the mesh index; vertices as FLOAT3 with a 16-byte
stride, faces as UINT3; the robust flag; default build quality), so the hits are bit-identical
to embreex's (tests/test_embree_calls.py: geomID, primID, tfar, u, v, Ng on every sample map).

The kernel takes the ``rtcIntersect1`` ctypes function as an argument rather than a global,
so numba can cache it (a global function pointer would be baked into the machine code).
It runs with the GIL released, so the caster's threads cast concurrently.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import os
import threading
from typing import Sequence

import numpy as np

from . import kernels

# Embree 4 API constants (include/embree4/rtcore_*.h).
_GEOMETRY_TYPE_TRIANGLE = 0
_BUFFER_TYPE_INDEX = 0
_BUFFER_TYPE_VERTEX = 1
_FORMAT_UINT3 = 0x5003
_FORMAT_FLOAT3 = 0x9003
_SCENE_FLAG_ROBUST = 1 << 2
INVALID_ID = 0xFFFFFFFF

#: float32 words of the per-thread RTCRayHit buffer: the struct is 96 bytes in Embree 4.4
#: (RTCRay 48 + RTCHit with instID and instPrimID, padded to 16); a spare word is harmless.
RAYHIT_WORDS = 32

_lock = threading.RLock()
_state: dict = {}


class EmbreeUnavailable(RuntimeError):
    """The direct calls cannot be used (no library found, or numba missing)."""


def _library_path() -> str:
    import embreex

    here = os.path.dirname(os.path.dirname(os.path.abspath(embreex.__file__)))
    found = sorted(glob.glob(os.path.join(here, "embreex.libs", "libembree4*.so*")))
    if found:
        return found[0]
    name = ctypes.util.find_library("embree4")
    if name:
        return name
    raise EmbreeUnavailable("libembree4 not found next to embreex (embreex.libs) or on the library path")


def library() -> ctypes.CDLL:
    """The Embree library (loaded once), with the argument types of the calls used here."""
    with _lock:
        if "lib" in _state:
            return _state["lib"]
        lib = ctypes.CDLL(_library_path())
        vp, c_int, c_uint, c_size = ctypes.c_void_p, ctypes.c_int, ctypes.c_uint, ctypes.c_size_t
        sig = {
            "rtcNewDevice": ([ctypes.c_char_p], vp),
            "rtcReleaseDevice": ([vp], None),
            "rtcNewScene": ([vp], vp),
            "rtcReleaseScene": ([vp], None),
            "rtcSetSceneFlags": ([vp, c_int], None),
            "rtcCommitScene": ([vp], None),
            "rtcNewGeometry": ([vp, c_int], vp),
            "rtcSetNewGeometryBuffer": ([vp, c_int, c_uint, c_int, c_size, c_size], vp),
            "rtcCommitGeometry": ([vp], None),
            "rtcAttachGeometry": ([vp, vp], c_uint),
            "rtcReleaseGeometry": ([vp], None),
            "rtcIntersect1": ([vp, vp, vp], None),
        }
        for name, (args, res) in sig.items():
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = args, res
        _state["lib"] = lib
        return lib


def available() -> bool:
    """Whether the direct calls can be used: numba imports and the library loads."""
    try:
        library()
    except (EmbreeUnavailable, OSError):
        return False
    return kernels.load()


class DirectScene:
    """An Embree scene of ``meshes`` [(V (n, 3) float32, F (m, 3) int32)], one geometry each,
    committed (its BVH built) on construction. Closest hits: :meth:`trace`."""

    def __init__(self, meshes: Sequence[tuple[np.ndarray, np.ndarray]], robust: bool = True):
        lib = library()
        self._lib = lib
        self._device = lib.rtcNewDevice(None)
        if not self._device:
            raise EmbreeUnavailable("rtcNewDevice failed")
        self._scene = lib.rtcNewScene(self._device)
        lib.rtcSetSceneFlags(self._scene, _SCENE_FLAG_ROBUST if robust else 0)
        for V, F in meshes:
            V = np.asarray(V, np.float32).reshape(-1, 3)
            F = np.asarray(F, np.int64).reshape(-1, 3)
            g = lib.rtcNewGeometry(self._device, _GEOMETRY_TYPE_TRIANGLE)
            pv = lib.rtcSetNewGeometryBuffer(g, _BUFFER_TYPE_VERTEX, 0, _FORMAT_FLOAT3, 16, len(V))
            vbuf = np.ctypeslib.as_array((ctypes.c_float * (4 * len(V))).from_address(pv)).reshape(-1, 4)
            vbuf[:, :3] = V
            vbuf[:, 3] = 0.0
            pf = lib.rtcSetNewGeometryBuffer(g, _BUFFER_TYPE_INDEX, 0, _FORMAT_UINT3, 12, len(F))
            fbuf = np.ctypeslib.as_array((ctypes.c_uint32 * (3 * len(F))).from_address(pf)).reshape(-1, 3)
            fbuf[:] = F.astype(np.uint32)
            lib.rtcCommitGeometry(g)
            lib.rtcAttachGeometry(self._scene, g)
            lib.rtcReleaseGeometry(g)  # the scene holds it
        lib.rtcCommitScene(self._scene)

    def trace(self, origins: np.ndarray, dirs: np.ndarray, per_origin: int, *, uv: bool = False,
              normals: bool = False) -> dict:
        """Closest hits of rays dirs (n k, 3) float32 from origins (n, 3) float32 (each origin
        casts the next ``per_origin`` = k rays), tfar starting at inf. -> dict of "geomID"
        (n k,) int32 (-1 on a miss), "tfar" (n k,) float32 (inf on a miss), and with ``uv``
        "primID", "u", "v", with ``normals`` "Ng" (n k, 3): the fields embreex's run returns."""
        trace = _kernel()
        n = len(dirs)
        if len(origins) * per_origin != n:
            raise ValueError(f"trace: {len(origins)} origins x {per_origin} rays != {n} directions")
        geom = np.empty(n, np.int32)
        tfar = np.empty(n, np.float32)
        k = n if uv else 0
        prim, u, v = np.empty(k, np.int32), np.empty(k, np.float32), np.empty(k, np.float32)
        ng = np.empty((n if normals else 0, 3), np.float32)
        trace(self._lib.rtcIntersect1, self._scene, np.ascontiguousarray(origins, np.float32),
              np.ascontiguousarray(dirs, np.float32), int(per_origin), geom, tfar, prim, u, v, ng,
              bool(uv), bool(normals))
        out = {"geomID": geom, "tfar": tfar}
        if uv:
            out.update(primID=prim, u=u, v=v)
        if normals:
            out["Ng"] = ng
        return out

    def close(self) -> None:
        if getattr(self, "_scene", None):
            self._lib.rtcReleaseScene(self._scene)
            self._scene = None
        if getattr(self, "_device", None):
            self._lib.rtcReleaseDevice(self._device)
            self._device = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: the library may already be gone
            pass


def _trace_closest(intersect1, scene, origins, dirs, per_origin, geom, tfar, prim, u, v, ng, want_uv,
                   want_ng):
    """The loop of :meth:`DirectScene.trace` (compiled by :func:`_kernel`): one ``rtcIntersect1``
    per ray on a 16-byte aligned RTCRayHit, initialised as embreex initialises it."""
    buf = np.zeros(RAYHIT_WORDS + 4, np.float32)
    off = ((16 - buf.ctypes.data % 16) % 16) // 4
    rh = buf[off:off + RAYHIT_WORDS]
    ri = rh.view(np.uint32)
    ptr = rh.ctypes.data
    inf = np.float32(np.inf)
    for i in range(dirs.shape[0]):
        o = i // per_origin
        # RTCRay: org, tnear, dir, time, tfar, mask, id, flags
        rh[0] = origins[o, 0]
        rh[1] = origins[o, 1]
        rh[2] = origins[o, 2]
        rh[3] = 0.0
        rh[4] = dirs[i, 0]
        rh[5] = dirs[i, 1]
        rh[6] = dirs[i, 2]
        rh[7] = 0.0
        rh[8] = inf
        ri[9] = INVALID_ID
        ri[10] = 0
        ri[11] = 0
        # RTCHit: Ng (12-14), u, v (15, 16), primID, geomID, instID[0], instPrimID[0]
        ri[17] = INVALID_ID
        ri[18] = INVALID_ID
        ri[19] = INVALID_ID
        ri[20] = INVALID_ID
        intersect1(scene, ptr, 0)
        gid = ri[18]
        hit = gid != INVALID_ID
        geom[i] = np.int32(gid) if hit else -1
        tfar[i] = rh[8]
        # On a miss Embree leaves the hit fields as they were: report 0 (embreex reports the
        # previous ray's values there; RayCaster masks them either way).
        if want_uv:
            prim[i] = np.int32(ri[17]) if hit else -1
            u[i] = rh[15] if hit else 0.0
            v[i] = rh[16] if hit else 0.0
        if want_ng:
            ng[i, 0] = rh[12] if hit else 0.0
            ng[i, 1] = rh[13] if hit else 0.0
            ng[i, 2] = rh[14] if hit else 0.0


def _kernel():
    """The compiled :func:`_trace_closest` (compiled, or loaded from numba's cache, once)."""
    fn = _state.get("kernel")
    if fn is None:
        with _lock:
            fn = _state.get("kernel")
            if fn is None:
                fn = kernels.compile_function(_trace_closest)
                _state["kernel"] = fn
    return fn


def warm_up() -> None:
    """Compile (or load from the cache) the trace kernel on a one-triangle scene."""
    if _state.get("warm"):
        return
    tri = DirectScene([(np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], np.float32), np.array([[0, 1, 2]], np.int32))])
    d = np.array([[0.1, 0.1, 1.0]], np.float32)
    for uv, normals in ((False, False), (True, True)):
        tri.trace(np.zeros((1, 3), np.float32), d, 1, uv=uv, normals=normals)
    tri.close()
    _state["warm"] = True


def warm_up_in_background() -> threading.Thread | None:
    """:func:`warm_up` on a daemon thread (started); None when already warm."""
    if _state.get("warm"):
        return None
    t = threading.Thread(target=warm_up, name="sg2loc-embree-warm-up", daemon=True)
    t.start()
    return t

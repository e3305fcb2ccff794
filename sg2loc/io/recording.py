"""Recordings: a run's snapshots on disk, read back without re-running the filter.

A recording is a zip of ``meta.json`` (the config, the scene/sequence, and each snapshot's
fields as JSON with array placeholders) and one ``.npy`` per array. Snapshot states are stored
too (particles, RNG state), so a recorded run can be resumed with a changed config.
"""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from sg2loc.core import depth_refine as _depth
from sg2loc.core import filter as _filter
from .atomic import atomic_path
from sg2loc.core import localizer as _loc
from sg2loc.core import observation as _obs
from sg2loc.core import refine as _refine

_TYPES = {c.__name__: c for c in (
    _loc.Snapshot, _loc.FilterState, _refine.RefineSummary, _filter.ParticleSet,
    _filter.ResampleInfo, _obs.Scores, _depth.DepthRefineSummary)}


def _encode(obj: Any, arrays: dict, path: str) -> Any:
    if isinstance(obj, np.ndarray):
        key = f"a{len(arrays)}"
        arrays[key] = obj
        return {"__array__": key}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        name = type(obj).__name__
        if name not in _TYPES:
            raise TypeError(f"cannot record {name}")
        return {"__type__": name, **{f.name: _encode(getattr(obj, f.name), arrays, f"{path}.{f.name}")
                                      for f in dataclasses.fields(obj)}}
    if isinstance(obj, (list, tuple)):
        return {"__tuple__": [_encode(v, arrays, path) for v in obj]}
    if isinstance(obj, dict):
        return {"__dict__": {str(k): _encode(v, arrays, path) for k, v in obj.items()}}
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def _decode(obj: Any, arrays: dict) -> Any:
    if isinstance(obj, dict):
        if "__array__" in obj:
            return arrays[obj["__array__"]]
        if "__type__" in obj:
            cls = _TYPES[obj["__type__"]]
            return cls(**{k: _decode(v, arrays) for k, v in obj.items() if k != "__type__"})
        if "__tuple__" in obj:
            return tuple(_decode(v, arrays) for v in obj["__tuple__"])
        if "__dict__" in obj:
            return {k: _decode(v, arrays) for k, v in obj["__dict__"].items()}
    return obj


def write_recording(path: str | Path, snapshots: list, meta: dict) -> None:
    arrays: dict[str, np.ndarray] = {}
    body = {"format": "sg2loc-recording", "version": 1, "meta": meta,
            "snapshots": [_encode(s, arrays, "s") for s in snapshots]}
    # Written to a temporary file and renamed: a crash or a kill mid-write leaves the previous
    # recording (or none), never a truncated zip.
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("meta.json", json.dumps(body))
        for k, a in arrays.items():
            buf = io.BytesIO()
            np.save(buf, a, allow_pickle=False)
            zf.writestr(f"{k}.npy", buf.getvalue())


def read_recording(path: str | Path) -> tuple[list, dict]:
    """-> (snapshots, meta)."""
    try:
        with zipfile.ZipFile(path) as zf:
            body = json.loads(zf.read("meta.json"))
            if body.get("format") != "sg2loc-recording":
                raise ValueError("not an sg2loc recording")
            arrays = {n[:-4]: np.load(io.BytesIO(zf.read(n)), allow_pickle=False)
                      for n in zf.namelist() if n.endswith(".npy")}
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError, EOFError) as e:
        raise ValueError(f"{path}: unreadable recording ({_one_line(e)})") from None
    except ValueError as e:  # a bad .npy header, or the format check above
        raise ValueError(f"{path}: unreadable recording ({_one_line(e)})") from None
    try:
        return [_decode(s, arrays) for s in body["snapshots"]], body["meta"]
    except (KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: malformed recording ({type(e).__name__}: {_one_line(e)})") from None


def _one_line(e: BaseException) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0]

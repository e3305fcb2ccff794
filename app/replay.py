"""Recordings the explorer can open without re-running: files given to `sg2loc replay FILE`
and files uploaded from the landing page. Each gets a short id; the viewer opens one with
``/viewer/?recording=<id>``: a session whose snapshots (and branches) come from the file,
with the scene referenced by the recording loaded from the scene root."""

from __future__ import annotations

import secrets
import tempfile
import threading
from pathlib import Path

from sg2loc.core.config import preset as make_preset
from sg2loc.io.recording import read_recording
from sg2loc.learned.choice import UNRECORDED_ENCODER

from .session import DEFAULT_PRESET, SessionError, SessionSpec, flatten_config

RECORDING_MAX_BYTES = 256 << 20  #: the upload limit (POST /api/recordings)


def _clean_name(name: str | None) -> str | None:
    """A listed name: the last path part, printable, at most 100 characters (None if empty)."""
    if not name:
        return None
    base = str(name).replace("\\", "/").rsplit("/", 1)[-1]
    base = "".join(c for c in base if c.isprintable()).strip()[:100]
    return base or None


def spec_from_meta(meta: dict) -> SessionSpec:
    """The session spec a recording refers to (explorer recordings and `sg2loc localize --record`)."""
    if meta.get("kind") == "sg2loc-session":
        b0 = next((b for b in meta.get("branches", []) if b.get("id") == 0), {})
        return SessionSpec(scene=meta["scene"], sequence=meta.get("sequence"), start=int(meta.get("start", 0)),
                           length=meta.get("length"), preset=b0.get("preset", DEFAULT_PRESET),
                           overrides=dict(b0.get("overrides") or {}), seed=meta.get("seed"),
                           # the branch's encoder kind (older files: simulated, then the only kind)
                           encoder={**dict(b0.get("encoder") or {}), "kind": b0.get("encoder_kind") or UNRECORDED_ENCODER})
    res = meta.get("result") or {}
    if "scene" not in res:
        raise SessionError("the recording names no scene (neither an explorer nor a `sg2loc localize` recording)")
    preset_name = res.get("preset") or "paper"
    ov = {}
    if isinstance(meta.get("config"), dict):
        base = flatten_config(make_preset(preset_name))
        cur: dict = {}

        def walk(d: dict, prefix: str) -> None:
            for k, v in d.items():
                if isinstance(v, dict):
                    walk(v, f"{prefix}{k}.")
                else:
                    cur[f"{prefix}{k}"] = v

        walk(meta["config"], "")
        ov = {k: v for k, v in cur.items() if k in base and base.get(k) != v and k != "seed"}
    return SessionSpec(scene=res["scene"], sequence=res.get("sequence"), start=int(res.get("start", 0)),
                       length=res.get("length"), preset=preset_name, overrides=ov, seed=res.get("seed"),
                       encoder={"kind": res.get("encoder") or UNRECORDED_ENCODER})


def summary(snaps: list, meta: dict) -> dict:
    """What the landing page lists for a recording: scene, sequence, snapshot and branch counts."""
    spec = spec_from_meta(meta)
    branches = meta.get("branches") if meta.get("kind") == "sg2loc-session" else None
    return {"scene": spec.scene, "sequence": spec.sequence, "snapshots": len(snaps),
            "branches": len(branches) if branches else 1}


def upload_error(message: str, path: Path, name: str | None) -> str:
    """One clean line for a bad upload: the uploader's file name, not the server's temporary
    path, and what is wrong in words, not the Python exception's text."""
    shown = _clean_name(name) or "the uploaded file"
    msg = message.replace(f"{path}: ", "").replace(str(path), shown)
    low = msg.lower()
    if "not a zip file" in low:
        return f"{shown} is not an SG2Loc recording (a recording is a .sg2rec zip archive; this file is not one)"
    if "no item named" in low:
        return f"{shown} is not an SG2Loc recording (the archive has no meta.json)"
    return f"{shown}: {msg}"


class RecordingStore:
    def __init__(self):
        self._paths: dict[str, Path] = {}
        self._info: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._dir: tempfile.TemporaryDirectory | None = None

    def add_path(self, path: str | Path, name: str | None = None) -> str:
        """Register a recording file (checked now); -> its id. ``name``: the name to list it
        under (default: the file's)."""
        p = Path(path)
        snaps, meta = self._read(p)
        info = {"name": _clean_name(name) or p.name, **summary(snaps, meta)}
        rid = secrets.token_hex(4)
        with self._lock:
            self._paths[rid] = p
            self._info[rid] = info
        return rid

    def add_bytes(self, data: bytes, name: str | None = None) -> str:
        with self._lock:
            if self._dir is None:
                self._dir = tempfile.TemporaryDirectory(prefix="sg2loc-recordings-")
            p = Path(self._dir.name) / f"{secrets.token_hex(6)}.sg2rec"
        p.write_bytes(data)
        try:
            return self.add_path(p, name=name)
        except SessionError as e:
            p.unlink(missing_ok=True)
            raise SessionError(upload_error(e.message, p, name), e.status) from None

    @staticmethod
    def _read(p: Path):
        try:
            return read_recording(p)
        except ValueError as e:
            raise SessionError(str(e).split("\n")[0], 400) from None

    def open(self, rid: str):
        """-> ((snapshots, meta), spec) of recording ``rid``."""
        with self._lock:
            p = self._paths.get(rid)
        if p is None:
            raise SessionError(f"no recording {rid!r} (upload it again from the landing page)", 404)
        snaps, meta = self._read(p)
        return (snaps, meta), spec_from_meta(meta)

    def list(self) -> list[dict]:
        with self._lock:
            items = list(self._paths.items())
        out = []
        for rid, p in items:
            info = self._info.get(rid, {"name": p.name})
            out.append({"id": rid, **info, "viewer": f"/viewer/?recording={rid}"})
        return out

    def close(self) -> None:
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None

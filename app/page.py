"""The explorer page (``/explore/``, ``static/explorer.html``): our own HTML around viser's 3D view.

viser 1.1.1 docks panels only at the left or right edge and its plots send no clicks back, so
the page draws the timeline, the plots, the image views and the status itself, and embeds
viser's client (``/viewer/o/<token>/``, the token carrying ``page=<id>``) for the 3D view and
the control panel. What it reads and sends:

- ``GET /api/pages/{page}``: the session the page's embedded viewer opened (404 until it has);
- ``GET /api/sessions/{id}/events``: a server-sent event stream: ``snapshot`` (a step appended
  one), ``shown`` (the 3D view drew snapshot k), and the session's events (``reset``, ``opened``,
  ``branch``, ``compare``, ``config``, ``playing``, ...), so the page follows Step and Play from
  any client (viser's panel, the REST API, another script);
- ``GET /api/sessions/{id}/series``: every snapshot's numbers of the current branch (and of run B
  in an A/B compare), so a timeline drag shows each snapshot's numbers at once, with no request;
- ``POST /api/sessions/{id}/view``: ``{"index": k | null}`` draws snapshot k in the 3D view
  (null: live), ``{"graph": bool}`` the scene graph toggle, ``{"panel": "expand" | "minimize"}``
  viser's control column;
- ``GET /api/sessions/{id}/patches?k=``: the patch grid of snapshot k's frame for the hover
  tooltip: object names and colours, the predicted labels, the labels rendered at the estimate
  and at GT, and the encoder's top 3 objects per patch.
"""

from __future__ import annotations

import asyncio
import json
import re
import threading
import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from sg2loc.experiments.metrics import RECALLS
from sg2loc.learned.choice import encoder_title

from .session import SessionError

PAGE_ID = re.compile(r"^[0-9a-f]{8,32}$")
FOUND = RECALLS["0.25m,10deg"]  #: (m, deg): a final pose this close to GT is "found"
KEEPALIVE_S = 10.0


def estimate_at(snaps: list, j: int) -> bool:
    """Whether snapshot ``j`` of ``snaps`` has an estimate to draw: an update has happened since
    the last init or global re-initialisation (a "reinit" without a search box: Kidnap →
    Reinitialise globally). Until then every particle weighs the same and the "MLE" would be
    particle 0 (4.66 m off after a global re-init on studio_rescan)."""
    for s in reversed(snaps[:j + 1]):
        if s.phase in ("update", "refine", "done"):
            return True
        if s.phase == "init" or (s.phase == "reinit" and s.box is None):
            return False
    return False


class EventHub:
    """Server-sent event subscribers per session; :meth:`publish` is thread-safe (called from
    the session's worker, viser's callback threads and the viewer's draws)."""

    def __init__(self):
        self._subs: dict[str, list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]]] = {}
        self._lock = threading.Lock()
        self.closing = threading.Event()

    def subscribe(self, sid: str) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=1000)
        with self._lock:
            self._subs.setdefault(sid, []).append((asyncio.get_running_loop(), q))
        return q

    def unsubscribe(self, sid: str, q: asyncio.Queue) -> None:
        with self._lock:
            subs = self._subs.get(sid, [])
            self._subs[sid] = [(lp, x) for lp, x in subs if x is not q]
            if not self._subs[sid]:
                del self._subs[sid]

    def subscribers(self, sid: str) -> int:
        with self._lock:
            return len(self._subs.get(sid, []))

    def publish(self, sid: str, event: dict) -> None:
        with self._lock:
            subs = list(self._subs.get(sid, []))
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(_put, q, event)
            except RuntimeError:  # the loop is closed (server stopping)
                pass


def _put(q: asyncio.Queue, event: dict) -> None:
    if q.full():  # a stalled client: drop the oldest, never grow
        try:
            q.get_nowait()
        except asyncio.QueueEmpty:
            pass
    q.put_nowait(event)


class HubListener:
    """A session listener that forwards snapshots and events to the hub."""

    def __init__(self, hub: EventHub):
        self.hub = hub

    def on_snapshot(self, session, snap) -> None:
        self.hub.publish(session.id, {"type": "snapshot", "n": session.n_snapshots, "phase": snap.phase})

    def on_event(self, session, kind: str, info: dict) -> None:
        ev = {"type": kind}
        if kind == "playing":
            ev["playing"] = bool(info.get("playing"))
        self.hub.publish(session.id, ev)


def ensure_listener(session, hub: EventHub) -> None:
    """Forward ``session``'s snapshots and events to ``hub`` (once per session)."""
    with session._lock:
        if not any(isinstance(li, HubListener) for li in session._listeners):
            session._listeners.append(HubListener(hub))


def _num(x) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 5)


def series_rows(snaps: list, offset: int) -> list[dict]:
    """One row a snapshot (index, round, frame, phase, N, ESS, entropy, errors; the errors are
    null while there is no estimate)."""
    rows = []
    est = False
    for j, s in enumerate(snaps):
        if s.phase in ("update", "refine", "done"):
            est = True
        elif s.phase == "init" or (s.phase == "reinit" and s.box is None):
            est = False
        rows.append({"i": offset + j, "step": int(s.step), "round": int(s.round), "n_rounds": int(s.n_rounds),
                     "frame": int(s.frame), "phase": s.phase, "n": int(s.n_particles), "ess": _num(s.ess),
                     "entropy": _num(s.entropy), "estimate": est,
                     "pos": _num(s.pos_error) if est else None, "rot": _num(s.rot_error) if est else None})
    return rows


def verdict(session, rows: list[dict]) -> dict | None:
    """The final line: found / failed at the run's end (or None while it runs)."""
    if not rows or rows[-1]["phase"] != "done":
        return None
    last = rows[-1]
    tp, tr = FOUND
    if last["pos"] is None:
        return {"found": False, "text": "failed: no estimate"}
    ok = last["pos"] < tp and (last["rot"] is None or last["rot"] < tr)
    word = "found" if ok else "failed"
    return {"found": ok, "text": f"{word}: final pose {last['pos']:.2f} m / {last['rot']:.1f}° from GT "
                                 f"({'within' if ok else 'beyond'} {tp} m / {tr:.0f}°)"}


def series_out(session, viewer) -> dict:
    s = session
    snaps = s.snapshots()
    offset = s.n_snapshots - len(snaps)
    rows = series_rows(snaps, offset)
    b = s.compare_snapshots() if s.compare_id is not None else []
    branches = {bb["id"]: bb for bb in s.branch_list()} if hasattr(s, "branch_list") else {}
    latest = snaps[-1] if snaps else None
    enc = s.snapshot_encoder(latest) if latest is not None else None
    shown = None
    if viewer is not None and viewer._shown is not None:
        shown = int(viewer._shown[0])
    st = s.describe()
    return {
        "session": s.id, "scene": s.spec.scene, "sequence": s.spec.sequence, "start": s.spec.start,
        "length": len(s.window), "map_scene": s.pairing.map_scene, "preset": s.spec.preset,
        "encoder": (enc or {}).get("title") or encoder_title(s.encoder_wanted),
        "encoder_kind": (enc or {}).get("kind") or s.encoder_wanted,
        "oracle": ((enc or {}).get("kind") or s.encoder_wanted) == "simulated",
        "status": st["status"], "message": st["message"], "playing": bool(s.playing), "n": s.n_snapshots,
        "shown": shown, "live": viewer is None or viewer.cursor is None,
        "rows": rows, "b": series_rows(b, 0) if b else None,
        "b_name": (branches.get(s.compare_id) or {}).get("label") if s.compare_id is not None else None,
        "branch": (branches.get(s.branch_id) or {}).get("label", "main"),
        "verdict": verdict(s, rows), "verdict_b": verdict(s, series_rows(b, 0)) if b else None,
        "found_threshold": {"m": FOUND[0], "deg": FOUND[1]},
    }


def patches_out(session, snap) -> dict:
    """The patch grid of ``snap``'s frame for the page's hover tooltip."""
    from .viewer.common import instance_color

    s = session
    names = {int(o.instance_id): o.label for o in s.graph.objects}
    pred = snap.predicted_labels
    if pred is None:  # 200, not 404: a browser logs every 4xx as a console error
        return {"grid": None, "frame": int(snap.frame), "names": {}, "colors": {}, "predicted": None,
                "rendered_mle": None, "rendered_gt": None, "top3": None, "confidence": None,
                "encoder": encoder_title((s.snapshot_encoder(snap) or {}).get("kind") or s.encoder_wanted),
                "none": f"snapshot {snap.step} has no predicted labels"}
    pred = np.asarray(pred)
    rows_, cols = pred.shape
    top3 = None
    try:
        emb = s.loc.embeddings(int(snap.frame))
        objs = s.loc.scene
        sims = np.asarray(emb.embeddings, np.float32) @ np.asarray(objs.embeddings, np.float32).T
        order = np.argsort(-sims, axis=1)[:, :3]
        ids = np.asarray(objs.instance_ids)
        top3 = [[[int(ids[o]), round(float(sims[p, o]), 3)] for o in order[p]] if bool(emb.valid[p]) else []
                for p in range(sims.shape[0])]
        if len(top3) != pred.size:
            top3 = None
    except Exception:  # noqa: BLE001 - a teleported / re-opened window: names only
        top3 = None
    conf = None
    try:
        from .session import predicted_confidence

        c = predicted_confidence(s, snap)
        conf = None if c is None else np.round(c, 3).ravel().tolist()
    except Exception:  # noqa: BLE001
        conf = None
    snaps = s.snapshots()
    j = next((i for i in range(len(snaps) - 1, -1, -1) if snaps[i] is snap), None)
    est = True if j is None else estimate_at(snaps, j)

    def ids(a):
        return None if a is None else np.asarray(a).astype(int).ravel().tolist()

    used = set(int(v) for v in pred.ravel()) | set(names)
    return {"none": None, "grid": [int(cols), int(rows_)], "frame": int(snap.frame),
            "names": {str(i): f"{names.get(i, 'nothing')} #{i}" for i in sorted(used) if i > 0},
            "colors": {str(i): list(instance_color(i, names.get(i))) for i in sorted(used) if i > 0},
            "predicted": ids(pred), "rendered_mle": ids(snap.rendered_labels_mle) if est else None,
            "rendered_gt": ids(snap.rendered_labels_gt), "top3": top3, "confidence": conf,
            "encoder": encoder_title((s.snapshot_encoder(snap) or {}).get("kind") or s.encoder_wanted)}


class ViewRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    index: int | None = Field(None, ge=0, le=10_000_000, description="snapshot to draw in the 3D view (null: live)")
    live: bool = Field(False, description="follow the newest snapshot")
    graph: bool | None = Field(None, description="scene graph (spheres, labels, relations) on / off")
    panel: str | None = Field(None, pattern="^(expand|minimize)$", description="viser's control column")


def build_page_router(explorer) -> APIRouter:
    r = APIRouter(prefix="/api")
    hub: EventHub = explorer.hub

    def viewer_of(sid: str):
        s = explorer.sessions.get(sid)  # 404 in one line
        return s, explorer.viewer_for_session(sid)

    @r.get("/pages/{page}", summary="The session the explorer page's embedded viewer opened")
    def page_session(page: str) -> dict:
        if not PAGE_ID.match(page):
            raise SessionError("a page id is 8-32 lowercase hex digits", 400)
        err = explorer.page_errors.get(page)
        sid = explorer.pages.get(page)
        if sid is None:
            if err:
                raise SessionError(err, 409)
            # 200, not 404, while the 3D view connects: a browser logs every 4xx as a console error
            return {"session": None, "notice": None, "waiting": "the page's 3D view is still connecting"}
        return {"session": sid, "notice": err, "waiting": None}

    @r.get("/sessions/{sid}/series", summary="Every snapshot's numbers (the page's plots and timeline)")
    def series(sid: str) -> dict:
        s, v = viewer_of(sid)
        return series_out(s, v)

    @r.get("/sessions/{sid}/patches", summary="The patch grid of a snapshot's frame (names, labels, top 3)")
    def patches(sid: str, k: int | None = Query(None, ge=-1_000_000, le=1_000_000)) -> dict:
        s, _ = viewer_of(sid)
        return patches_out(s, s.snapshot(-1 if k is None else k))

    @r.post("/sessions/{sid}/view", summary="Draw a snapshot in the 3D view; scene graph and panel toggles")
    def view(sid: str, body: ViewRequest) -> dict:
        s, v = viewer_of(sid)
        if v is None:
            raise SessionError(f"session {sid} has no 3D view (an API session)", 409)
        if body.graph is not None:
            v.set_graph(bool(body.graph))
        if body.panel is not None:
            v.set_panel(body.panel)
        if body.index is not None or body.live:
            if body.index is not None and body.index >= s.n_snapshots:
                raise SessionError(f"no snapshot {body.index} (this branch has {s.n_snapshots})", 404)
            v.show_index(None if body.live else body.index)
        return {"shown": None if v._shown is None else int(v._shown[0]), "live": v.cursor is None,
                "graph": bool(v.show_graph.value)}

    @r.get("/sessions/{sid}/events", summary="Server-sent events: snapshots, the 3D view's shown snapshot, "
                                             "session events")
    async def events(sid: str, request: Request):
        ensure_listener(explorer.sessions.get(sid), hub)  # an API session's too
        q = hub.subscribe(sid)

        async def gen():
            # One q.get() at a time, never cancelled on a quiet second: asyncio.wait_for (3.11)
            # can drop the item a cancelled get had just taken.
            quiet = 0.0
            getter = None
            try:
                yield "retry: 1000\n\n"
                yield f"data: {json.dumps({'type': 'hello', 'session': sid})}\n\n"
                while not hub.closing.is_set():
                    if getter is None:
                        getter = asyncio.ensure_future(q.get())
                    done, _ = await asyncio.wait({getter}, timeout=1.0)
                    if not done:
                        if await request.is_disconnected():
                            return
                        quiet += 1.0
                        if quiet >= KEEPALIVE_S:
                            quiet = 0.0
                            yield ": keepalive\n\n"
                        continue
                    ev, getter = getter.result(), None
                    yield f"data: {json.dumps(ev)}\n\n"
                    if ev.get("type") == "closed":
                        return
            finally:
                if getter is not None:
                    getter.cancel()
                hub.unsubscribe(sid, q)

        return StreamingResponse(gen(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    return r


__all__ = ["EventHub", "HubListener", "build_page_router", "series_out", "patches_out", "estimate_at",
           "series_rows", "verdict", "PAGE_ID", "FOUND"]

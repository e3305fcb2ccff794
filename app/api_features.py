"""REST routes of the explorer's features: branches (re-run from a snapshot), A/B compare,
the particle inspector (and its depth refinement), kidnap/relocalisation, recordings and
server-side exports.

Same conventions as api.py: errors are ``{"detail": "<one line>"}`` (404 unknown session,
snapshot or branch; 400/422 bad input; 409 not possible now).
"""

from __future__ import annotations

import tempfile
from pathlib import Path as FsPath
from typing import Literal

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from .api import STEP_TIMEOUT_S, ConfigureRequest, summary_json
from .session import SessionError, encoder_label, encoders_label

from .replay import RECORDING_MAX_BYTES as MAX_RECORDING_BYTES


class ForkRequest(ConfigureRequest):  # + the parameters to change, validated as a config change
    index: int | None = Field(None, description="snapshot to continue from (None: from the very start, same seed)")


class CompareRequest(ConfigureRequest):
    branch: int | None = Field(None, description="an existing branch; else a new run B from the start")


class KidnapRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    action: Literal["teleport", "reinit", "pose"]
    start: int | None = Field(None, ge=0, description="teleport: the frame the query jumps to")
    sequence: str | None = Field(None, max_length=200, description="teleport: default the session's")
    xyz: list[float] | None = Field(None, min_length=3, max_length=3, description="pose: position (m)")
    yaw: float | None = Field(None, description="pose: heading (rad)")
    edge: float = Field(0.6, gt=0, le=10, description="pose: cube edge (m) of the particles")


def build_feature_router(explorer) -> APIRouter:
    r = APIRouter(prefix="/api")

    def sess(sid: str):
        return explorer.sessions.get(sid)

    @r.get("/sessions/{sid}/branches", summary="The branches (re-runs) of a session")
    def branches(sid: str) -> list[dict]:
        return sess(sid).branch_list()

    @r.post("/sessions/{sid}/fork", summary="Re-run from a snapshot with changed parameters (new branch)")
    def fork(sid: str, body: ForkRequest) -> dict:
        s = sess(sid)
        bid = s.fork(body.index, preset=body.preset, overrides=dict(body.overrides or {}),
                     encoder=body.encoder.given() if body.encoder else None).result(timeout=STEP_TIMEOUT_S)
        return {"branch": bid, "branches": s.branch_list()}

    @r.post("/sessions/{sid}/branches/{bid}", summary="Make a branch current")
    def switch(sid: str, bid: int) -> dict:
        s = sess(sid)
        s.switch_branch(bid).result(timeout=60)
        return {"branch": bid, "branches": s.branch_list()}

    @r.post("/sessions/{sid}/compare", summary="A/B: run another config (or show a branch) in lockstep")
    def compare(sid: str, body: CompareRequest) -> dict:
        s = sess(sid)
        bid = s.compare(body.branch, preset=body.preset, overrides=dict(body.overrides or {}),
                        encoder=body.encoder.given() if body.encoder else None).result(timeout=STEP_TIMEOUT_S)
        return {"branch": bid, "branches": s.branch_list()}

    @r.delete("/sessions/{sid}/compare", summary="Stop the A/B compare")
    def stop_compare(sid: str) -> dict:
        s = sess(sid)
        s.stop_compare().result(timeout=60)
        return {"branches": s.branch_list()}

    @r.get("/sessions/{sid}/inspect", summary="Score one pose of snapshot k term by term")
    def inspect(sid: str, k: int = Query(-1, ge=-1_000_000, le=1_000_000),
                pose: Literal["MLE", "GT", "best of round", "particle"] = "MLE",
                rank: int = Query(1, ge=1, le=1_000_000)) -> dict:
        from .viewer.inspector import inspect_snapshot

        s = sess(sid)
        snap = s.snapshot(k)

        def run():
            try:
                return inspect_snapshot(s, snap, pose, rank)
            except ValueError as e:
                raise SessionError(str(e), 404) from None

        res = s.submit(run).result(timeout=STEP_TIMEOUT_S)
        return {"pose": pose, "step": res["step"], "frame": res["frame"], "round": res["round"],
                "world_from_cam": res["pose"].round(6).tolist(), "scores": res["table"],
                "likelihood_ranks_from": res["ll_source"]}

    @r.get("/sessions/{sid}/depth_refine", summary="Run the depth refinement from one pose of snapshot k")
    def depth_refine(sid: str, k: int = Query(-1, ge=-1_000_000, le=1_000_000),
                     pose: Literal["MLE", "GT", "best of round", "particle"] = "MLE",
                     rank: int = Query(1, ge=1, le=1_000_000),
                     points: int = Query(0, ge=0, le=5000, description="depth points to include, before and after "
                                                                      "(evenly thinned; 0: none)")) -> dict:
        from .viewer.depth_refine import Unavailable, depth_refine_from

        s = sess(sid)
        snap = s.snapshot(k)

        def run():
            try:
                return depth_refine_from(s, snap, pose, rank, max_points=max(points, 1))
            except Unavailable as e:  # refinement off, no query depth
                raise SessionError(str(e), 409) from None
            except ValueError as e:  # no such pose in the snapshot
                raise SessionError(str(e), 404) from None

        res = s.submit(run).result(timeout=STEP_TIMEOUT_S)
        out = {"pose": pose, "title": res["title"], "step": res["step"], "frame": res["frame"],
               "last_frame": res["last_frame"], "world_from_cam": res["pose"].round(6).tolist(),
               "start_pose": res["start_pose"].round(6).tolist(), "depth_refine": summary_json(res["summary"]),
               "errors": None if res["errors"] is None else {k_: {"position_m": e[0], "rotation_deg": e[1]}
                                                             for k_, e in res["errors"].items()}}
        if points:
            out["points"] = {name: None if pr is None else {
                "total": pr.total, "inliers": pr.inliers, "gate": pr.gate,
                "xyz": np.asarray(pr.points, float).round(4).tolist(),
                "residual": [None if not np.isfinite(v) else round(float(v), 5) for v in pr.residual],
                "inlier": pr.inlier.astype(bool).tolist()} for name, pr in (("before", res["before"]),
                                                                            ("after", res["after"]))}
        return out

    @r.post("/sessions/{sid}/kidnap", summary="Teleport the query, reinitialise globally, or set a pose estimate")
    def kidnap(sid: str, body: KidnapRequest) -> dict:
        s = sess(sid)
        if body.action == "teleport":
            if body.start is None:
                raise SessionError("teleport needs a start frame")
            s.teleport(body.start, body.sequence).result(timeout=60)
        elif body.action == "reinit":
            s.reinit_global().result(timeout=60)
        else:
            if body.xyz is None or body.yaw is None:
                raise SessionError("a pose estimate needs xyz and yaw")
            s.set_pose(body.xyz, body.yaw, body.edge).result(timeout=60)
        return s.describe()

    @r.get("/sessions/{sid}/recording", response_class=Response, summary="Download the session as a recording",
           responses={200: {"content": {"application/zip": {}}}})
    def recording(sid: str):
        s = sess(sid)
        with tempfile.TemporaryDirectory() as d:
            p = FsPath(d) / "session.sg2rec"
            s.save_recording(p).result(timeout=STEP_TIMEOUT_S)
            data = p.read_bytes()
        return Response(data, media_type="application/zip",
                        headers={"Content-Disposition": f'attachment; filename="sg2loc-{s.id}.sg2rec"'})

    @r.post("/recordings", status_code=201, summary="Upload a recording (the raw file as the body)")
    async def upload(request: Request, name: str | None = Query(None, max_length=300,
                                                                description="the file name to list it under")) -> dict:
        data = await request.body()
        if not data:
            raise SessionError("the request body is empty: send the recording file as the body")
        if len(data) > MAX_RECORDING_BYTES:
            raise SessionError(f"recording too large ({len(data) >> 20} MB; the limit is {MAX_RECORDING_BYTES >> 20} MB)",
                               413)
        rid = explorer.recordings.add_bytes(data, name=name)
        return {"id": rid, "viewer": f"/viewer/?recording={rid}"}

    @r.get("/recordings", summary="Recordings this server can open")
    def recordings() -> list[dict]:
        return explorer.recordings.list()

    @r.get("/sessions/{sid}/export.{fmt}", response_class=Response,
           responses={200: {"content": {"image/png": {}, "image/gif": {}, "video/mp4": {}}}},
           summary="Server-side render: png (snapshot k from above), gif or mp4 (the whole timeline)")
    def export(sid: str, fmt: str, k: int = Query(-1, ge=-1_000_000, le=1_000_000),
               fps: float = Query(4.0, gt=0, le=30)):
        from sg2loc.io.export import ExportError, export_timeline, render_topdown

        from .thumbnails import png_bytes

        s = sess(sid)
        if fmt not in ("png", "gif", "mp4"):
            raise SessionError(f"unknown export format {fmt!r} (choose png, gif or mp4)", 404)
        title = f"{s.spec.scene}/{s.spec.sequence} · branch {s.branch.name}"
        if fmt == "png":
            snap = s.snapshot(k)
            title += f" · encoder: {encoder_label(s.snapshot_encoder(snap))}"
            return Response(png_bytes(render_topdown(s.graph, snap, title=title)), media_type="image/png")
        snaps = s.snapshots()
        title += f" · encoder: {encoders_label(s, snaps)}"
        others = s.compare_snapshots() or None
        with tempfile.TemporaryDirectory() as d:
            try:
                p = export_timeline(FsPath(d) / f"timeline.{fmt}", s.graph, snaps, others, fps=fps, title=title)
            except ExportError as e:
                raise SessionError(str(e), 501) from None
            data = p.read_bytes()
        return Response(data, media_type="image/gif" if fmt == "gif" else "video/mp4")

    return r

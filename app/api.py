"""REST API of the explorer (pydantic models; OpenAPI at /docs).

Every error answers ``{"detail": "<one line>"}`` with a 4xx status (404 unknown scene/session/
snapshot, 400/422 bad input, 409 a step failed, 429 session cap); the server keeps serving.
Viewer sessions (one per browser client) are listed here too, under the id the viewer shows.
"""

from __future__ import annotations

import asyncio
import logging
import math
from typing import Annotated, Any, Literal, Union

import cv2
import numpy as np
from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from sg2loc.core.config import DEFAULT_PRESET, MAX_PARTICLES, PRESETS, field_docs
from sg2loc.learned.choice import DEFAULT_ENCODER, ENCODER_KINDS, ORACLE, encoder_title
from sg2loc.io.visualize import depth_image, label_image

from sg2loc.core.scene import SceneFormatError

from .session import SessionError, SessionSpec, flatten_config, predicted_confidence, snapshot_summary
from .thumbnails import png_bytes

log = logging.getLogger("sg2loc.app")

IMAGE_KINDS = ("query", "depth", "predicted_labels", "predicted_confidence", "rendered_labels_mle",
               "rendered_labels_gt")
STEP_TIMEOUT_S = 600.0

# Limits on every field of every request: strings, lists and maps are bounded, numbers
# finite; the config's own validation (sg2loc.core.config.validate, MAX_PARTICLES) then checks values.
Name = Annotated[str, StringConstraints(min_length=1, max_length=200)]
SessionId = Annotated[str, Path(min_length=1, max_length=64, description="a session id (GET /api/sessions)")]
OverrideKey = Annotated[str, StringConstraints(min_length=1, max_length=100)]
OverrideValue = Union[bool, int, Annotated[float, Field(allow_inf_nan=False)],
                      Annotated[str, StringConstraints(max_length=200)],
                      Annotated[list[Union[int, Annotated[float, Field(allow_inf_nan=False)]]], Field(max_length=16)],
                      None]
Overrides = Annotated[dict[OverrideKey, OverrideValue], Field(max_length=64)]


# ---- models ------------------------------------------------------------------------------
class SequenceInfo(BaseModel):
    name: str
    frames: int


class SceneSummary(BaseModel):
    name: str
    rescan_of: str | None = None
    map_scene: str = Field(description="the map this scene's queries are localised against")
    objects: int
    sequences: list[SequenceInfo]
    thumbnail: str = Field(description="URL of a PNG overview of the scene's own map")


class ObjectInfo(BaseModel):
    instance_id: int
    label: str
    semantic_class: int


class SceneDetail(SceneSummary):
    floor_z: float
    bounds_min: list[float]
    bounds_max: list[float]
    edges: int
    object_list: list[ObjectInfo]


ENCODER_KIND_DOC = (f"learned (the default: {encoder_title('learned')}; the map's encoder trained from the map "
                    "alone, shipped or cached, else trained in the background first while the session's steps "
                    "wait: see status and encoder_training in the state), simulated (an " + ORACLE + ": its "
                    "numbers are an upper bound, never localization from images; accuracy, same_class_share "
                    "and noise are its knobs), or precomputed (stored patch features, where the scene has them)")
ORACLE_KNOB = "the simulated encoder (the oracle) only: "
EncoderKind = Literal[ENCODER_KINDS]  # type: ignore[valid-type]


class EncoderSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: EncoderKind | None = Field(None, description=ENCODER_KIND_DOC + f"; default {DEFAULT_ENCODER}")
    accuracy: float | None = Field(None, ge=0, le=1, description=ORACLE_KNOB + "P(a patch points to its true object)")
    same_class_share: float | None = Field(None, ge=0, le=1,
                                           description=ORACLE_KNOB + "share of wrong patches on the same class")
    noise: float | None = Field(None, ge=0, le=5, description=ORACLE_KNOB + "embedding noise std. dev.")

    def given(self) -> dict:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class CreateSession(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"scene": "studio_rescan", "sequence": None, "start": 0, "length": 8, "preset": "teaching",
                      "overrides": {"observation.sigma": 0.3}}]})
    scene: str = Field(min_length=1, max_length=200, description="a scene name (GET /api/scenes); never a path")
    sequence: str | None = Field(None, min_length=1, max_length=200)
    start: int | None = Field(None, ge=0, le=1_000_000)
    length: int | None = Field(None, ge=1, le=100_000)
    preset: str | None = Field(None, max_length=40,
                               description=f"{' | '.join(PRESETS)} (default: {DEFAULT_PRESET})")
    overrides: Overrides | None = Field(
        None, description='dotted config keys, e.g. {"observation.sigma": 0.3, "rounds.strides": "20,8"}')
    seed: int | None = Field(None, ge=0, lt=2 ** 32)
    encoder: EncoderSettings | None = Field(None, description=f"default: the {DEFAULT_ENCODER} encoder")


class SessionCreated(BaseModel):
    id: str
    status: str = Field("idle", description="waiting_for_encoder while the learned encoder trains (the init "
                                            "step runs once it is ready), else idle")
    message: str | None = Field(None, description="why the session waits, in one line")


class StepRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    unit: Literal["phase", "frame", "round", "all"] = "phase"


class ResetRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seed: int | None = Field(None, ge=0, lt=2 ** 32, description="a new seed (default: keep)")


class PlayRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    playing: bool = True
    speed: float | None = Field(None, gt=0, le=60, allow_inf_nan=False, description="steps per second")


class ConfigureRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    preset: str | None = Field(None, max_length=40, description="replaces all overrides with this preset")
    overrides: Overrides | None = None
    encoder: EncoderSettings | None = None


class SessionState(BaseModel):
    id: str
    kind: Literal["viewer", "api"]
    scene: str
    map_scene: str
    sequence: str
    start: int
    length: int
    preset: str
    seed: int
    snapshots: int = Field(description="snapshots recorded; the latest is snapshots - 1")
    playing: bool
    busy: bool
    next_phase: str
    done: bool
    last_error: str | None = None
    step: int | None = None
    round: int | None = None
    n_rounds: int | None = None
    frame: int | None = None
    phase: str | None = None
    stride: int | None = None
    n_particles: int | None = None
    ess: float | None = None
    entropy: float | None = None
    mle_pose: list[list[float]] | None = Field(None, description="world_from_cam (4x4) of the MLE")
    gt_pose: list[list[float]] | None = Field(None, description="world_from_cam (4x4), map frame")
    pos_error: float | None = Field(None, description="m")
    rot_error: float | None = Field(None, description="degrees")
    kld_bins: int | None = None
    timings: dict[str, float] = Field(default_factory=dict, description="seconds per stage")
    status: str = Field("idle", description="waiting_for_encoder (no step runs: the learned encoder trains, is "
                                            "missing or failed; steps are queued) | busy | playing | done | "
                                            "error | idle")
    message: str | None = Field(None, description="why the session waits, in one line (null when it does not)")
    encoder: str | None = Field(None, description="the encoder kind that runs the steps; null while waiting for the "
                                                  "learned encoder (nothing runs with the oracle meanwhile)")
    encoder_wanted: str = Field(DEFAULT_ENCODER, description="the kind asked for: " + ENCODER_KIND_DOC)
    encoder_title: str = Field(encoder_title(DEFAULT_ENCODER), description="the wanted kind's name as the "
                                                                          "explorer shows it (the oracle named as one)")
    encoder_kinds: list[str] = Field(default_factory=list, description="the kinds this window can use")
    encoder_status: str = Field("ready", description="ready | training | missing (a replay's learned encoder not "
                                                     "on disk: POST .../encoder/train) | failed")
    encoder_training: dict | None = Field(None, description="{map, stage (render | train, with 'k/n' for an "
                                                            "ensemble's member), done, total, percent, elapsed_s, "
                                                            "eta_s (the stage's time left)} while it trains")
    encoder_missing: dict | None = Field(None, description="a replay's learned encoder not on disk: {map, key, "
                                                           "recorded_key}")
    encoder_error: str | None = Field(None, description="why training the learned encoder failed")
    encoder_source: dict | None = Field(None, description="the learned encoder's file: map, key, source "
                                                          "(shipped | cache | trained), path, held_out_accuracy")
    snapshot_encoder: dict | None = Field(None, description="the encoder that produced the latest snapshot: kind, "
                                                            "title and, for the learned one, map, key, networks")


class Particles(BaseModel):
    shown: int
    total: int
    xyz: list[list[float]]
    yaw: list[float]
    weight: list[float]


class SnapshotOut(BaseModel):
    index: int = Field(description="position in the session's history (0 = the init snapshot)")
    encoder: dict | None = Field(None, description="the encoder that produced this snapshot's predicted labels: "
                                                   "kind, title (the simulated one: the oracle) and, for the "
                                                   "learned one, map, key, networks, depth_networks, source")
    step: int
    round: int
    n_rounds: int
    frame: int
    phase: str
    stride: int
    n_particles: int
    ess: float
    entropy: float
    mle_pose: list[list[float]] | None
    gt_pose: list[list[float]] | None
    pos_error: float | None
    rot_error: float | None
    kld_bins: int | None
    timings: dict[str, float]
    box: dict | None = Field(None, description="search cube {centre, edge} on reinit")
    predicted_labels: list[list[int]] | None
    predicted_confidence: list[list[float]] | None = Field(
        None, description="the encoder's top object probability per patch (the learned encoder; else null)")
    rendered_labels_mle: list[list[int]] | None
    rendered_labels_gt: list[list[int]] | None
    depth_refine: dict | None = Field(
        None, description="the depth refinement's outcome on the refine and done snapshots (DepthRefineSummary: "
                          "accepted, reason, cost, inliers and RMS before / after, corrections, poses); else null")
    particles: Particles


class ConfigOut(BaseModel):
    preset: str
    overrides: dict[str, Any]
    config: dict[str, Any]
    encoder: dict[str, float] = Field(description="the simulated encoder's (the oracle's) settings")
    encoder_kind: str | None = Field(None, description="the encoder in use (null while waiting for the learned one)")
    encoder_wanted: str = Field(DEFAULT_ENCODER, description="the encoder asked for")
    encoder_kinds: list[str] = Field(default_factory=list)
    encoder_training: dict | None = None
    log: list[dict]


class Deleted(BaseModel):
    id: str
    deleted: bool = True


# ---- routes ------------------------------------------------------------------------------
def build_router(explorer) -> APIRouter:
    r = APIRouter(prefix="/api")

    def scene_summary(name: str) -> dict:
        root = explorer.root
        if name not in root.scenes:
            raise SessionError(f"unknown scene {name!r} (available: {', '.join(root.scenes) or 'none'})", 404)
        info = root.scenes[name]
        m = explorer.map_scene(name)
        g = root.scene_graph(m)
        return {"name": name, "rescan_of": info.rescan_of, "map_scene": m, "objects": len(g.objects),
                "sequences": [{"name": s, "frames": len(root.sequence(name, s))} for s in info.sequences],
                "thumbnail": f"/api/scenes/{name}/thumbnail.png"}

    @r.get("/scenes", response_model=list[SceneSummary], summary="The sample scenes")
    def list_scenes():
        out = []
        for n in explorer.root.scenes:
            try:
                out.append(scene_summary(n))
            except SceneFormatError as e:  # a broken scene is left out of the list, not the whole list
                log.warning("scene %s left out of /api/scenes: %s", n, e)
        return out

    @r.get("/scenes/{name}", response_model=SceneDetail, summary="One scene with its map's objects")
    def get_scene(name: str = Path(max_length=200)):
        d = scene_summary(name)
        g = explorer.root.scene_graph(d["map_scene"])
        d.update(floor_z=float(g.floor_z), bounds_min=[float(x) for x in g.bounds_min],
                 bounds_max=[float(x) for x in g.bounds_max], edges=len(g.edges),
                 object_list=[{"instance_id": int(o.instance_id), "label": o.label,
                               "semantic_class": int(o.semantic_class)} for o in g.objects])
        return d

    @r.get("/scenes/{name}/thumbnail.png", response_class=Response, summary="PNG overview of the scene's map",
           responses={200: {"content": {"image/png": {}}}})
    def scene_thumbnail(name: str = Path(max_length=200)):
        scene_summary(name)
        return Response(explorer.thumbnail_png(name), media_type="image/png",
                        headers={"Cache-Control": "max-age=3600"})

    @r.get("/sessions", response_model=list[SessionState], summary="All sessions (viewer and API)")
    def list_sessions():
        return [s.describe() for s in explorer.sessions.list()]

    @r.post("/sessions", response_model=SessionCreated, status_code=201,
            summary="Open a session (runs its init phase)")
    def create_session(body: CreateSession):
        spec = SessionSpec(scene=body.scene, sequence=body.sequence, start=body.start or 0, length=body.length,
                           preset=body.preset or explorer.default_preset, overrides=dict(body.overrides or {}),
                           seed=body.seed, encoder=body.encoder.given() if body.encoder else {})
        s = explorer.sessions.create(spec, kind="api")
        return {"id": s.id, "status": s.status(), "message": s.encoders.waiting_message()}

    @r.post("/sessions/{sid}/step", response_model=SessionState,
            summary="Advance: one phase, to the next frame, to the end of the round, or to the end")
    async def step(sid: SessionId, body: StepRequest | None = None):
        s = explorer.sessions.get(sid)
        fut = s.step((body or StepRequest()).unit)
        if s.waiting_for_encoder:  # queued behind the training: answer now, never hold the thread for minutes
            return JSONResponse(s.describe(), status_code=202)
        await _wait(fut, STEP_TIMEOUT_S, "step")
        return s.describe()

    @r.post("/sessions/{sid}/reset", response_model=SessionState,
            summary="Start over (same scene, window and parameters; optionally a new seed)")
    async def reset(sid: SessionId, body: ResetRequest | None = None):
        s = explorer.sessions.get(sid)
        await _wait(s.reset(seed=(body or ResetRequest()).seed), STEP_TIMEOUT_S, "reset")
        return s.describe()

    @r.post("/sessions/{sid}/play", response_model=SessionState, summary="Play (or pause) at a speed")
    async def play(sid: SessionId, body: PlayRequest):
        s = explorer.sessions.get(sid)
        await _wait(s.play(body.speed) if body.playing else s.pause(), 60, "play")
        return s.describe()

    @r.post("/sessions/{sid}/encoder/train", response_model=SessionState, status_code=202,
            summary="Train the learned encoder the session waits for (a replay's missing one, a retry)")
    async def train_encoder(sid: SessionId):
        s = explorer.sessions.get(sid)
        await _wait(s.train_encoder(), 60, "train")
        return s.describe()

    @r.get("/sessions/{sid}/state", response_model=SessionState, summary="Where the filter stands")
    def state(sid: SessionId):
        return explorer.sessions.get(sid).describe()

    @r.get("/sessions/{sid}/config", response_model=ConfigOut, summary="Current parameters and the change log")
    def get_config(sid: SessionId):
        return config_out(explorer.sessions.get(sid))

    @r.post("/sessions/{sid}/config", response_model=ConfigOut,
            summary="Change parameters; they apply from the next step and are logged")
    async def set_config(sid: SessionId, body: ConfigureRequest):
        s = explorer.sessions.get(sid)
        await _wait(s.configure(preset=body.preset, overrides=dict(body.overrides or {}),
                                encoder=body.encoder.given() if body.encoder else None, source="api"), 60, "config")
        return config_out(s)

    @r.get("/sessions/{sid}/snapshots/{k}", response_model=SnapshotOut, summary="Snapshot k (0 = init)")
    def snapshot(sid: SessionId, k: int = Path(ge=-1_000_000, le=1_000_000),
                 particles: int = Query(100, ge=0, le=MAX_PARTICLES, description="particles to include, heaviest first")):
        s = explorer.sessions.get(sid)
        snap = s.snapshot(k)
        index = k if k >= 0 else s.n_snapshots + k
        out = snapshot_out(snap, index, particles, s.snapshot_encoder(snap))
        conf = predicted_confidence(s, snap)
        out["predicted_confidence"] = None if conf is None else np.round(conf, 4).tolist()
        return out

    @r.get("/sessions/{sid}/images/{kind}.png", response_class=Response,
           responses={200: {"content": {"image/png": {}}}},
           summary="query | depth | predicted_labels | predicted_confidence | rendered_labels_mle | rendered_labels_gt")
    def image(sid: SessionId, kind: str = Path(max_length=40),
              k: int | None = Query(None, ge=-1_000_000, le=1_000_000, description="snapshot (default latest)")):
        s = explorer.sessions.get(sid)
        if kind not in IMAGE_KINDS:
            raise SessionError(f"unknown image {kind!r} (choose from {', '.join(IMAGE_KINDS)})", 404)
        snap = s.snapshot(-1 if k is None else k)
        return Response(png_bytes(session_image(s, snap, kind)), media_type="image/png")

    @r.delete("/sessions/{sid}", response_model=Deleted, summary="Close a session")
    def delete(sid: SessionId):
        explorer.close_session(sid)
        return {"id": sid, "deleted": True}

    @r.get("/config/fields", summary="Documentation of every config field (dotted keys)")
    def config_fields() -> dict[str, str]:
        return field_docs()

    @r.get("/health", summary="Liveness")
    async def health(request: Request) -> dict:
        # async: answered on the event loop, so it never queues behind busy worker threads
        return {"ok": True, "sessions": len(explorer.sessions), "max_sessions": explorer.sessions.max_sessions}

    return r


async def _wait(fut, timeout: float, what: str):
    """Await a session command's future without holding a server thread (busy sessions cannot
    exhaust the thread pool); on a time-out the command goes on in the background."""
    try:
        return await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(fut)), timeout)
    except asyncio.TimeoutError:
        raise SessionError(f"{what} did not finish in {timeout:.0f} s; it goes on in the background", 504) from None


def config_out(s) -> dict:
    return {"preset": s.spec.preset, "overrides": s.overrides(), "config": flatten_config(s.config),
            "encoder": {k: float(getattr(s.encoder_config, k)) for k in ("accuracy", "same_class_share", "noise")},
            "encoder_kind": s.encoder_kind, "encoder_wanted": s.encoder_wanted, "encoder_kinds": s.encoder_kinds(),
            "encoder_training": s.encoder_training,
            "log": [{k: v for k, v in e.items()} for e in s.log[-200:]]}


def _ids(a) -> list | None:
    return None if a is None else np.asarray(a).astype(int).tolist()


def summary_json(d) -> dict | None:
    """A DepthRefineSummary as JSON (as_dict; nan, where a number was not computed, as null)."""
    if d is None:
        return None
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.as_dict().items()}


def snapshot_out(snap, index: int, n_particles: int, encoder: dict | None = None) -> dict:
    d = snapshot_summary(snap, encoder)
    m = min(n_particles, len(snap.xyz))
    d.update(index=index, box=None if snap.box is None else {
        "centre": [float(x) for x in snap.box[0]], "edge": float(snap.box[1]),
        # every mode the re-initialisation seeded (one unless rounds.reinit_modes > 1)
        "modes": [{"centre": [float(x) for x in c], "yaw": float(y), "mass": float(m), "particles": int(n)}
                  for c, y, m, n in snap.state.round_seeds]},
        predicted_labels=_ids(snap.predicted_labels), rendered_labels_mle=_ids(snap.rendered_labels_mle),
        rendered_labels_gt=_ids(snap.rendered_labels_gt),
        depth_refine=summary_json(getattr(snap, "depth_refine", None)),
        particles={"shown": m, "total": int(snap.n_particles),
                   "xyz": np.asarray(snap.xyz[:m], float).round(4).tolist(),
                   "yaw": np.asarray(snap.yaw[:m], float).round(5).tolist(),
                   "weight": [float(w) for w in snap.weight[:m]]})
    return d


def confidence_image(conf: np.ndarray, width: int = 320) -> np.ndarray:
    """(rows, cols) probabilities -> an RGB image (viridis: dark = 0, yellow = 1), ``width`` px wide."""
    g = (np.clip(np.asarray(conf, np.float32), 0, 1) * 255).astype(np.uint8)
    img = cv2.applyColorMap(g, cv2.COLORMAP_VIRIDIS)[:, :, ::-1]
    scale = max(1, width // max(img.shape[1], 1))
    return np.ascontiguousarray(cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale),
                                           interpolation=cv2.INTER_NEAREST))


def session_image(s, snap, kind: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of one kind for a snapshot of a session."""
    f = s.window.frames[int(snap.frame)]
    if kind == "query":
        return np.asarray(f.rgb)
    if kind == "depth":
        d = f.depth if f.depth is not None else np.zeros(f.rgb.shape[:2], np.float32)
        return depth_image(d)
    if kind == "predicted_confidence":
        conf = predicted_confidence(s, snap)
        if conf is None:
            raise SessionError(f"snapshot {snap.step} has no encoder confidence (only the learned encoder gives one)",
                               404)
        return confidence_image(conf)
    ids = {"predicted_labels": snap.predicted_labels, "rendered_labels_mle": snap.rendered_labels_mle,
           "rendered_labels_gt": snap.rendered_labels_gt}[kind]
    if ids is None:
        raise SessionError(f"snapshot {snap.step} has no {kind.replace('_', ' ')}", 404)
    img = label_image(ids)
    scale = max(1, 320 // max(img.shape[1], 1))
    return cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)

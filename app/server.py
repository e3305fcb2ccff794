"""The explorer's server: FastAPI (REST, landing page, viewer proxy) and viser in one process.

- ``/``            landing page (``static/``): scenes with thumbnails, "Open in explorer".
- ``/viewer/``     viser's web client, served from FastAPI; its websocket (same origin,
                   ``/viewer`` or ``/viewer/o/<token>``) is relayed to the viser server, which
                   is bound to 127.0.0.1 on a free port and never exposed.
- ``/viewer/?scene=S&sequence=Q&start=&length=&preset=`` redirects to ``/viewer/o/<token>/``
                   (the token encodes the request), so the relay can tell the viewer what to
                   open: viser's client drops the query string from its websocket URL.
- ``/api/...``     REST (see api.py), OpenAPI at ``/docs``.

Each browser client gets its own session (capped, default 4); viewer state is per client
(``client.scene`` / ``client.gui``), so clients never see each other's particles.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import io
import json
import logging
import os
import socket
import sys
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from sg2loc.io.datasets.native import SampleRoot, default_root
from sg2loc.core.scene import SceneFormatError

from .page import PAGE_ID, EventHub, ensure_listener
from .session import DEFAULT_PRESET, LearnedOptions, SessionError, SessionManager, SessionSpec

log = logging.getLogger("sg2loc.app")

STATIC = Path(__file__).resolve().parents[1] / "static"
DEFAULT_SCENES = ("studio_rescan", "studio")  #: first present is the default (cross-temporal pair)
OPEN_KEYS = ("scene", "sequence", "start", "length", "preset", "seed", "recording", "page", "lesson")
#: ``page``: the explorer page (``/explore/``) whose embedded 3D view this is (app/page.py);
#: ``lesson``: a lesson link (the landing page's "Start the lesson"): only then a lesson starts


def encode_open(params: dict) -> str:
    raw = json.dumps({k: params[k] for k in OPEN_KEYS if params.get(k) not in (None, "")},
                     separators=(",", ":"), sort_keys=True).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_open(token: str) -> dict:
    """Token -> open parameters; raises ValueError with a one-line reason."""
    if len(token) > 2000:
        raise ValueError("viewer link too long")
    try:
        raw = base64.urlsafe_b64decode(token + "=" * (-len(token) % 4))
        d = json.loads(raw)
    except (binascii.Error, ValueError, UnicodeDecodeError):
        raise ValueError("this viewer link is malformed") from None
    if not isinstance(d, dict):
        raise ValueError("this viewer link is malformed")
    out = {}
    for k in OPEN_KEYS:
        if k in d and d[k] is not None:
            v = d[k]
            if k in ("start", "length", "seed"):
                try:
                    v = int(v)
                except (TypeError, ValueError):
                    raise ValueError(f"{k} must be an integer, got {v!r}") from None
            elif not isinstance(v, str):
                raise ValueError(f"{k} must be a string")
            elif k == "page" and not PAGE_ID.match(v):
                raise ValueError("page must be 8-32 lowercase hex digits")
            out[k] = v
    return out


class Explorer:
    """Owns the scene root, the sessions, the viser server and the per-client viewers."""

    def __init__(self, root: str | Path | None = None, scene: str | None = None, max_sessions: int = 4,
                 default_preset: str = DEFAULT_PRESET, render_profile: str = "lite",
                 idle_timeout_s: float | None = 900.0, max_workers: int | None = None,
                 learned: LearnedOptions | None = None):
        self.root = SampleRoot(root or os.environ.get("SG2LOC_SCENES") or default_root())
        if not self.root.scenes:
            raise SceneFormatError(f"{self.root.root}: no scenes found (build them with `sg2loc samples build`)")
        if scene is not None and scene not in self.root.scenes:
            raise SceneFormatError(f"unknown scene {scene!r} (available: {', '.join(self.root.scenes)})")
        self.default_scene = scene or next((s for s in DEFAULT_SCENES if s in self.root.scenes),
                                           next(iter(self.root.scenes)))
        self.default_preset = default_preset
        self.render_profile = render_profile
        self.sessions = SessionManager(self.root, max_sessions, idle_timeout_s=idle_timeout_s,
                                       max_workers=max_workers, learned=learned)
        self.viser = None
        self.viewers: dict[int, object] = {}
        self._viewer_lock = threading.Lock()
        self._thumbs: dict[str, bytes] = {}
        self.relay_bytes = 0  #: bytes relayed from viser to browsers (all viewers; for benchmarks)
        self.relay_frames = 0
        self._maps: dict[str, str] = {}
        self.hub = EventHub()  #: server-sent events for the explorer page (app/page.py)
        self.pages: dict[str, str] = {}  #: explorer page id -> the session its 3D view opened
        self.page_errors: dict[str, str] = {}  #: explorer page id -> why its link could not open as asked
        from .replay import RecordingStore

        self.recordings = RecordingStore()  #: files `sg2loc replay` and the landing page open

    # ---- scenes --------------------------------------------------------------------------
    def map_scene(self, name: str) -> str:
        if name not in self._maps:
            from sg2loc.experiments.windows import pairings

            self._maps[name] = pairings(self.root, [name])[0].map_scene
        return self._maps[name]

    def thumbnail_png(self, name: str) -> bytes:
        if name not in self._thumbs:
            from .thumbnails import png_bytes, thumbnail

            self._thumbs[name] = png_bytes(thumbnail(self.root.scene_graph(name)))  # the scene's own map
        return self._thumbs[name]

    # ---- viser ---------------------------------------------------------------------------
    def start(self) -> None:
        import viser

        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its internal URL: not for users
            srv = viser.ViserServer(host="127.0.0.1", port=0, label="SG2Loc explorer", verbose=False)
        srv.gui.configure_theme(show_share_button=False, show_logo=False, control_width="large",
                                brand_color=(40, 100, 235))
        srv.scene.set_up_direction("+z")
        if self.render_profile == "lite":
            srv.scene.configure_environment_map(None)
            srv.scene.configure_default_lights(enabled=True, cast_shadow=False)
            srv.scene.add_light_hemisphere("/hemi", sky_color=(255, 255, 255), ground_color=(150, 150, 150),
                                           intensity=1.6)
        srv.on_client_connect(self._on_connect)
        srv.on_client_disconnect(self._on_disconnect)
        self.viser = srv

    @property
    def viser_port(self) -> int:
        return int(self.viser.get_port())

    def stop(self) -> None:
        self.hub.closing.set()  # ends the pages' event streams
        with self._viewer_lock:
            viewers, self.viewers = list(self.viewers.values()), {}
        for v in viewers:
            v.close()
        self.sessions.close_all()
        if self.viser is not None:
            self.viser.stop()
            self.viser = None

    def _open_params(self, client) -> tuple[dict, str | None]:
        """What the browser asked to open (from the relayed websocket path), and an error."""
        try:
            conn = self.viser._websock_server._live_connections.get(client.client_id)  # private in viser 1.1.1
            path = conn.request.path if conn is not None and conn.request is not None else "/"
        except AttributeError:
            return {}, None
        path = path.split("?")[0].strip("/")
        if not path.startswith("o/"):
            return {}, None
        try:
            return decode_open(path[2:]), None
        except ValueError as e:
            return {}, str(e)

    def _on_connect(self, client) -> None:
        from .viewer import Viewer

        params, err = self._open_params(client)
        page = params.get("page")
        spec = SessionSpec(scene=params.get("scene", self.default_scene), sequence=params.get("sequence"),
                           start=params.get("start", 0), length=params.get("length"),
                           preset=params.get("preset", self.default_preset), seed=params.get("seed"))
        extra = {}
        if params.get("recording"):  # a recording: its scene and snapshots, nothing re-run
            try:
                extra["recording"], spec = self.recordings.open(params["recording"])
            except SessionError as e:
                err = e.message
        try:
            session = self.sessions.create(spec, kind="viewer", **extra)
        except SessionError as e:
            if e.status == 429:
                if page:
                    self.page_errors[page] = e.message
                self._show_full(client, e.message)
                return
            # A bad link: say so and open the default scene instead.
            err = e.message
            try:
                session = self.sessions.create(SessionSpec(scene=self.default_scene, preset=self.default_preset),
                                               kind="viewer")
            except SessionError as e2:
                if page:
                    self.page_errors[page] = e2.message
                self._show_full(client, e2.message)
                return
        if page:
            ensure_listener(session, self.hub)
        try:
            viewer = Viewer(client, session, client=client, scenes=list(self.root.scenes), page_mode=bool(page),
                            lesson=params.get("lesson"),
                            on_shown=(lambda ev, sid=session.id: self.hub.publish(sid, ev)) if page else None)
        except Exception:
            log.exception("viewer for client %s failed", client.client_id)
            self.sessions.discard(session)
            raise
        with self._viewer_lock:
            self.viewers[client.client_id] = viewer
            if page:
                self.pages[page] = session.id
                if err:
                    self.page_errors[page] = f"{err}; opened {session.spec.scene} instead"
                while len(self.pages) > 1000:  # old pages' ids
                    self.pages.pop(next(iter(self.pages)))
        if err:
            viewer.notify("Could not open the link", f"{err}; opened {session.spec.scene} instead", error=True)
        if client.client_id not in {c for c in self.viser.get_clients()}:  # left while we built it
            self._on_disconnect(client)

    def _show_full(self, client, message: str) -> None:
        client.gui.add_markdown(f"### The explorer is full\n{message[0].upper() + message[1:]}.\n\n"
                                "Reload this page when a session is free.")
        with client.gui.add_modal("The explorer is full") as modal:
            client.gui.add_markdown(message[0].upper() + message[1:] + ".")
            client.gui.add_button("OK").on_click(lambda _: modal.close())

    def _on_disconnect(self, client) -> None:
        with self._viewer_lock:
            viewer = self.viewers.pop(client.client_id, None)
        if viewer is not None:
            self.hub.publish(viewer.session.id, {"type": "closed"})
            viewer.close()
            self.sessions.discard(viewer.session)

    def viewer_for_session(self, sid: str):
        with self._viewer_lock:
            for v in self.viewers.values():
                if v.session.id == sid:
                    return v
        return None

    def close_session(self, sid: str) -> None:
        s = self.sessions.get(sid)
        v = self.viewer_for_session(sid)
        if v is not None:
            v.notify("Session closed", "this session was closed through the API; reload to start a new one",
                     error=True)
            v.close()
        self.sessions.delete(s.id)


# ---- FastAPI -----------------------------------------------------------------------------
def _one_line_validation(exc: RequestValidationError) -> str:
    parts = []
    for e in exc.errors()[:3]:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x not in ("body",)) or "body"
        msg = e.get("msg", "invalid")
        if e.get("type") == "json_invalid":
            return "request body is not valid JSON"
        parts.append(f"{loc}: {msg}")
    more = len(exc.errors()) - 3
    return "; ".join(parts) + (f" (+{more} more)" if more > 0 else "")


# ---- limits and access (pure ASGI middleware: they see HTTP and websocket alike) ----------
MAX_BODY_BYTES = 1 << 20  #: request bodies above this are refused with 413 (the API needs < 10 KB)
TOKEN_COOKIE = "sg2loc_token"
OPEN_PATHS = ("/api/health", "/favicon.ico")  #: answered without the token (liveness checks)


def host_warning(host: str) -> str | None:
    """The warning ``serve`` prints when it listens beyond the loopback interface."""
    if host in ("127.0.0.1", "localhost", "::1"):
        return None
    return (f"sg2loc: warning: listening on {host}: anyone who can reach this machine can use the explorer; "
            "set --token and put it behind a reverse proxy (docs/deployment.md)")


async def _send_json(send, status: int, detail: str, headers: list | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
                + (headers or [])})
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    """413 for a request body over ``max_bytes``: by Content-Length up front, and by counting
    the bytes of a streamed (chunked) body, so a client cannot make the server buffer more."""

    def __init__(self, app, max_bytes: int = MAX_BODY_BYTES):
        self.app, self.max_bytes = app, int(max_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        if scope.get("path") == "/api/recordings":  # recording uploads are files, not API calls
            from .replay import RECORDING_MAX_BYTES

            limit = RECORDING_MAX_BYTES
        else:
            limit = self.max_bytes
        msg = f"request body too large (limit {limit} bytes)"
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    too_big = int(v) > limit
                except ValueError:
                    return await _send_json(send, 400, "bad Content-Length header")
                if too_big:
                    return await _send_json(send, 413, msg)
        seen = 0
        started = False

        async def counted_receive():
            nonlocal seen
            m = await receive()
            if m["type"] == "http.request":
                seen += len(m.get("body", b""))
                if seen > limit:
                    raise _BodyTooLarge(limit)
            return m

        async def tracked_send(m):
            nonlocal started
            if m["type"] == "http.response.start":
                started = True
            await send(m)

        try:
            await self.app(scope, counted_receive, tracked_send)
        except _BodyTooLarge:
            if not started:
                await _send_json(send, 413, msg)


class _BodyTooLarge(StarletteHTTPException):
    """Raised while the body streams in; FastAPI passes HTTP exceptions through its body
    parsing, so the app's handler answers 413 with a JSON detail."""

    def __init__(self, limit: int):
        super().__init__(413, f"request body too large (limit {limit} bytes)")


class TokenMiddleware:
    """With a shared secret set, every request but OPEN_PATHS must carry it: header
    ``Authorization: Bearer <token>`` (or ``X-SG2Loc-Token``), cookie ``sg2loc_token``, or
    ``?token=`` (which also sets the cookie, so the viewer's websocket, on the same origin,
    carries it). Refused HTTP requests get 401 JSON; refused websockets are closed (403)."""

    def __init__(self, app, token: str):
        self.app, self.token = app, token.encode()

    def _given(self, scope) -> tuple[list[bytes], bool]:
        from http.cookies import SimpleCookie
        from urllib.parse import parse_qs

        found, from_query = [], False
        for k, v in scope.get("headers", []):
            if k == b"authorization" and v[:7].lower() == b"bearer ":
                found.append(v[7:].strip())
            elif k == b"x-sg2loc-token":
                found.append(v.strip())
            elif k == b"cookie":
                try:
                    c = SimpleCookie(v.decode("latin-1"))
                except Exception:  # noqa: BLE001 - a malformed cookie header is no token
                    continue
                if TOKEN_COOKIE in c:
                    found.append(c[TOKEN_COOKIE].value.encode())
        q = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        for t in q.get("token", [])[:1]:
            found.append(t.encode())
            from_query = True
        return found, from_query

    async def __call__(self, scope, receive, send):
        import hmac

        if scope["type"] not in ("http", "websocket") or scope.get("path") in OPEN_PATHS:
            return await self.app(scope, receive, send)
        given, from_query = self._given(scope)
        if not any(hmac.compare_digest(g, self.token) for g in given):
            if scope["type"] == "websocket":
                await receive()  # websocket.connect
                return await send({"type": "websocket.close", "code": 1008})
            return await _send_json(send, 401, "this explorer needs its access token: open it with ?token=..., "
                                    "or send 'Authorization: Bearer <token>'",
                                    [(b"www-authenticate", b"Bearer")])
        if not from_query or scope["type"] != "http":
            return await self.app(scope, receive, send)
        cookie = f"{TOKEN_COOKIE}={self.token.decode()}; Path=/; HttpOnly; SameSite=Strict".encode()

        async def with_cookie(m):
            if m["type"] == "http.response.start":
                m = {**m, "headers": list(m.get("headers", [])) + [(b"set-cookie", cookie)]}
            await send(m)

        await self.app(scope, receive, with_cookie)


def create_app(explorer: Explorer | None = None, token: str | None = None, max_body_bytes: int = MAX_BODY_BYTES,
               **kwargs) -> FastAPI:
    """The FastAPI app; ``explorer`` (or Explorer(**kwargs)) is started in the lifespan.

    ``token``: a shared secret every request must carry (TokenMiddleware); ``max_body_bytes``:
    the request body cap (413 beyond)."""
    import viser

    from .api import build_router

    explorer = explorer or Explorer(**kwargs)
    viewer_html = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_bytes()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        explorer.start()
        try:
            yield
        finally:
            explorer.stop()

    app = FastAPI(title="SG2Loc explorer", version="0.1.0", lifespan=lifespan,
                  description="Sequential visual localization on 3D scene graphs, step by step. "
                              "The viewer is at /viewer/; sessions opened there are listed under /api/sessions.")
    app.state.explorer = explorer

    @app.exception_handler(SessionError)
    async def session_error(request: Request, exc: SessionError):
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.exception_handler(SceneFormatError)
    async def scene_error(request: Request, exc: SceneFormatError):
        return JSONResponse({"detail": str(exc).split("\n")[0]}, status_code=400)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        return JSONResponse({"detail": _one_line_validation(exc)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no such page: {request.url.path}"
        return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception):
        log.exception("unhandled error on %s", request.url.path)
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"},
                            status_code=500)

    app.include_router(build_router(explorer))
    from .api_features import build_feature_router

    app.include_router(build_feature_router(explorer))
    from .page import build_page_router

    app.include_router(build_page_router(explorer))
    app.add_middleware(BodyLimitMiddleware, max_bytes=max_body_bytes)
    if token:
        app.add_middleware(TokenMiddleware, token=token)  # added last = runs first

    @app.get("/", include_in_schema=False)
    def landing():
        return FileResponse(STATIC / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/explore/", include_in_schema=False)
    def explore_page():
        """The explorer page: viser's 3D view embedded, our timeline, plots, images and status."""
        return FileResponse(STATIC / "explorer.html", media_type="text/html", headers={"Cache-Control": "no-cache"})

    @app.get("/explore", include_in_schema=False)
    def explore_redirect(request: Request):
        q = f"?{request.url.query}" if request.url.query else ""
        return RedirectResponse(f"/explore/{q}", status_code=307)

    def viewer_page() -> HTMLResponse:
        return HTMLResponse(viewer_html, headers={"Cache-Control": "no-cache"})

    @app.get("/viewer", include_in_schema=False)
    def viewer_redirect(request: Request):
        q = f"?{request.url.query}" if request.url.query else ""
        return RedirectResponse(f"/viewer/{q}", status_code=307)

    @app.get("/viewer/", include_in_schema=False)
    def viewer_index(request: Request):
        params = {k: request.query_params[k] for k in OPEN_KEYS if request.query_params.get(k)}
        if params:
            return RedirectResponse(f"/viewer/o/{encode_open(params)}/", status_code=303)
        return viewer_page()

    @app.get("/viewer/o/{token}/", include_in_schema=False)
    def viewer_open(token: str):
        return viewer_page()

    @app.get("/viewer/o/{token}", include_in_schema=False)
    def viewer_open_slash(token: str):
        return RedirectResponse(f"/viewer/o/{token}/", status_code=307)

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon():
        return FileResponse(STATIC / "favicon.svg", media_type="image/svg+xml")

    @app.websocket("/viewer")
    async def viewer_ws(ws: WebSocket):
        await _relay(ws, explorer, "/")

    @app.websocket("/viewer/o/{token}")
    async def viewer_ws_open(ws: WebSocket, token: str):
        await _relay(ws, explorer, f"/o/{token}")

    return app


async def _relay(ws: WebSocket, explorer: Explorer, path: str) -> None:
    """Relay a browser websocket to the viser server (bytes both ways, viser's subprotocol)."""
    import websockets

    proto = next((p for p in ws.scope.get("subprotocols", []) if p.startswith("viser-v")), None)
    await ws.accept(subprotocol=proto)
    if explorer.viser is None:
        await ws.close(code=1013)
        return
    try:
        async with websockets.connect(f"ws://127.0.0.1:{explorer.viser_port}{path}",
                                      subprotocols=[proto] if proto else None, max_size=None,
                                      compression=None, open_timeout=10) as up:
            async def b2v():
                while True:
                    m = await ws.receive()
                    if m["type"] == "websocket.disconnect":
                        return
                    data = m.get("bytes")
                    await up.send(data if data is not None else m.get("text", ""))

            async def v2b():
                async for m in up:
                    explorer.relay_bytes += len(m)
                    explorer.relay_frames += 1
                    if isinstance(m, bytes):
                        await ws.send_bytes(m)
                    else:
                        await ws.send_text(m)

            tasks = [asyncio.create_task(b2v()), asyncio.create_task(v2b())]
            done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in pending:
                t.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
    except (OSError, websockets.exceptions.WebSocketException) as e:
        log.debug("viewer relay ended: %s", e)
    except Exception as e:  # noqa: BLE001 - a relay must never take the server down
        if type(e).__name__ not in ("WebSocketDisconnect", "ClientDisconnected", "CancelledError"):
            log.debug("viewer relay error: %r", e)
    finally:
        try:
            await ws.close()
        except Exception:  # already closed
            pass


# ---- running -----------------------------------------------------------------------------
def _uvicorn_config(app, host: str, port: int):
    import uvicorn

    # timeout_graceful_shutdown: an explorer page's open event stream must not hold a stop up
    return uvicorn.Config(app, host=host, port=port, log_level="warning", ws_per_message_deflate=False,
                          ws_max_size=64 << 20, lifespan="on", timeout_graceful_shutdown=3)


class BackgroundServer:
    """The app under uvicorn on a thread (tests, benchmarks): ``with BackgroundServer(...) as s: s.url``."""

    def __init__(self, explorer: Explorer | None = None, host: str = "127.0.0.1", port: int = 0,
                 token: str | None = None, max_body_bytes: int = MAX_BODY_BYTES, **kwargs):
        import uvicorn

        self.explorer = explorer or Explorer(**kwargs)
        self.app = create_app(self.explorer, token=token, max_body_bytes=max_body_bytes)
        self.server = uvicorn.Server(_uvicorn_config(self.app, host, port))
        self.server.install_signal_handlers = lambda: None  # not the main thread
        self.thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)
        self.host = host
        self.port = port

    def __enter__(self) -> "BackgroundServer":
        self.thread.start()
        t0 = time.time()
        while not self.server.started:
            if not self.thread.is_alive() or time.time() - t0 > 30:
                raise RuntimeError("the explorer server did not start")
            time.sleep(0.02)
        self.port = self.server.servers[0].sockets[0].getsockname()[1]
        return self

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=20)


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def serve(host: str = "127.0.0.1", port: int = 8000, scene: str | None = None, root: str | None = None,
          max_sessions: int = 4, token: str | None = None, idle_timeout_s: float | None = 900.0,
          max_workers: int | None = None, max_body_bytes: int = MAX_BODY_BYTES, recording: str | None = None,
          learned: LearnedOptions | None = None) -> int:
    """Run the explorer until interrupted; the exit code (2 on a bad argument). ``recording``:
    a recording file to open (`sg2loc replay FILE`); its viewer link is printed."""
    import uvicorn

    if max_sessions < 1 or (max_workers is not None and max_workers < 1) or (idle_timeout_s or 0) < 0:
        print("sg2loc: error: --max-sessions and --max-workers must be >= 1, --idle-timeout >= 0", file=sys.stderr)
        return 2
    if token is not None and len(token) < 8:
        print("sg2loc: error: --token must be at least 8 characters", file=sys.stderr)
        return 2
    try:
        explorer = Explorer(root=root, scene=scene, max_sessions=max_sessions, idle_timeout_s=idle_timeout_s,
                            max_workers=max_workers, learned=learned)
    except (SceneFormatError, SessionError, ValueError) as e:
        print(f"sg2loc: error: {e}", file=sys.stderr)
        return 2
    if not 0 < port < 65536:
        print(f"sg2loc: error: port {port} is not in 1..65535", file=sys.stderr)
        return 2
    if not _port_free(host, port):
        print(f"sg2loc: error: cannot listen on {host}:{port} (in use?); choose another with --port",
              file=sys.stderr)
        return 2
    warning = host_warning(host)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    if recording is not None:
        try:
            rid = explorer.recordings.add_path(recording)
        except SessionError as e:
            print(f"sg2loc: error: {e.message}", file=sys.stderr)
            return 2
        print(f"replay: http://{shown}:{port}/viewer/?recording={rid}{'&token=<token>' if token else ''}", flush=True)
    print(f"SG2Loc explorer: http://{shown}:{port}/{'?token=<token>' if token else ''}  (viewer /viewer/, "
          f"API docs /docs; default scene {explorer.default_scene}; Ctrl+C to stop)", flush=True)
    server = uvicorn.Server(_uvicorn_config(create_app(explorer, token=token, max_body_bytes=max_body_bytes),
                                            host, port))
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    return 0

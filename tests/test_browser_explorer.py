"""Real-browser tests: headless Chromium (Debian's /usr/bin/chromium) driven by Playwright.

The recipe: a persistent context with SwiftShader WebGL, readiness
waits (three.js canvas, "Connecting..." gone, the server has registered the client, a few
frames rendered), role-based selectors, and state checked through the REST API.
These tests fail (they do not skip) when Chromium is missing: install it (apt-get install
chromium), or set SG2LOC_SKIP_BROWSER=1 to skip them deliberately.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.server import BackgroundServer
from conftest import tiny_learned_options


pytestmark = pytest.mark.browser

CHROMIUM = os.environ.get("SG2LOC_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--enable-unsafe-swiftshader"]
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
# viser's client revokes an image's blob URL when a newer image replaces it (or the panel holding
# it remounts); an <img> still loading the old one logs ERR_FILE_NOT_FOUND with that blob: URL.
# The explorer avoids it at open and on steps (panels docked before their images exist, unchanged
# images not re-sent), but it is a race in the client: a loaded CI machine still saw two at open.
# So only that message *with a blob: URL* is tolerated; the same error for any other URL (a
# missing file of ours) fails the tests.
BENIGN = re.compile(r"^Failed to load resource: net::ERR_FILE_NOT_FOUND$")


def poll(fn, timeout=30.0, what="condition"):
    t0 = time.time()
    last = None
    while time.time() - t0 < timeout:
        last = fn()
        if last:
            return last
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what} (last: {last!r})")


@pytest.fixture(scope="module")
def browser_ctx():
    if os.environ.get("SG2LOC_SKIP_BROWSER"):
        pytest.skip("SG2LOC_SKIP_BROWSER is set")
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: install Chromium (apt-get install chromium) for the browser tests")
    from playwright.sync_api import sync_playwright

    ud = tempfile.mkdtemp(prefix="pw-sg2loc-")
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(ud, executable_path=CHROMIUM, args=ARGS, headless=True,
                                                   viewport={"width": 1400, "height": 900})
        yield ctx
        ctx.close()
    shutil.rmtree(ud, ignore_errors=True)


@pytest.fixture(scope="module")
def srv(tiny_root):  # noqa: F811
    with BackgroundServer(root=tiny_root, learned=tiny_learned_options()) as s:
        yield s


@pytest.fixture(scope="module")
def api(srv):
    with httpx.Client(base_url=srv.url, timeout=60) as c:
        yield c


class Page:
    """A page with its console log."""

    def __init__(self, page):
        self.page = page
        self.console: list[tuple[str, str, str]] = []  # (type, text, URL of the resource)
        page.on("console", lambda m: self.console.append((m.type, m.text, (m.location or {}).get("url", ""))))
        page.on("pageerror", lambda e: self.console.append(("pageerror", str(e), "")))

    def errors(self) -> list[str]:
        """Console errors but viser's revoked image blobs (see BENIGN)."""
        return [f"{t} ({u})" for k, t, u in self.console
                if k in ("error", "pageerror") and not (BENIGN.match(t) and u.startswith("blob:"))]

    def all_errors(self) -> list[str]:
        """Every console error, the revoked-blob ones included."""
        return [f"{t} ({u})" for k, t, u in self.console if k in ("error", "pageerror")]


def wait_viewer_ready(page, srv):
    page.wait_for_selector("canvas[data-engine^='three.js']", state="visible", timeout=60_000)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60_000)
    poll(lambda: srv.explorer.viewers, 60, "the server to register the client and build its viewer")
    page.wait_for_function("() => window.__viserMutable && window.__viserMutable.nodeRefFromName['/particles']",
                           timeout=60_000)
    page.wait_for_function("() => window.__viserTestpoints && window.__viserTestpoints.rendererInfo.render.frame >= 3",
                           timeout=60_000)
    sid = poll(lambda: re.search(r"session\s+([0-9a-f]{8})", page.inner_text("body")), 30, "the session id")
    return sid.group(1)


def open_viewer(page, srv, query: str = "scene=tiny&length=5&preset=ci"):
    """Open the viewer at ``/viewer/?query``, wait until it draws, close the WebGL notice.
    -> (session id, the server-side Viewer)."""
    page.goto(srv.url + "/viewer/?" + query)
    sid = wait_viewer_ready(page, srv)
    close_webgl_toast(page)
    return sid, srv.explorer.viewer_for_session(sid)


def close_webgl_toast(page):
    try:
        note = page.locator(".mantine-Notification-root", has_text="Software WebGL")
        note.wait_for(timeout=5000)
        note.get_by_role("button").click()
    except Exception:  # the toast may not appear (real GPU) — nothing to close
        pass


@pytest.fixture(scope="module")
def viewer(browser_ctx, srv, api):
    """viser's own page opened from the landing page's "3D only" button of tiny/walk (the
    explorer page around it: test_browser_page.py)."""
    p = Page(browser_ctx.new_page())
    p.page.goto(srv.url + "/")
    p.page.locator(".card[data-scene='tiny'] a[data-layout='panels']").first.click()
    p.page.wait_for_url(re.compile(r"/viewer/o/"), timeout=30_000)
    sid = wait_viewer_ready(p.page, srv)
    close_webgl_toast(p.page)
    p.sid = sid
    yield p
    p.page.close()


def test_landing_page_lists_scenes(browser_ctx, srv):
    p = Page(browser_ctx.new_page())
    try:
        p.page.goto(srv.url + "/")
        card = p.page.locator(".card[data-scene='tiny']")
        card.wait_for(timeout=20_000)
        assert "walk · 6 frames" in card.inner_text()
        link = card.get_by_role("link", name="Open tiny/walk in the explorer")  # each button names its window
        assert link.get_attribute("href") == "/explore/?scene=tiny&sequence=walk"  # the explorer page
        only3d = card.get_by_role("link", name="3D only")  # viser's own page, every panel in its columns
        assert only3d.get_attribute("href") == "/viewer/?scene=tiny&sequence=walk"
        p.page.wait_for_function("() => document.querySelector('.card img').naturalWidth > 0", timeout=20_000)
        assert p.page.get_by_role("link", name=re.compile("OpenAPI")).get_attribute("href") == "/docs"
        assert p.errors() == [], p.errors()
    finally:
        p.page.close()


def test_viewer_renders_the_scene(viewer, srv, api):
    st = api.get(f"/api/sessions/{viewer.sid}/state")
    assert st.status_code == 200 and st.json()["kind"] == "viewer" and st.json()["scene"] == "tiny"
    n = viewer.page.evaluate("""() => {
        let n = 0; window.__viserMutable.nodeRefFromName['/particles'].traverse(o => {
            if (o.isPoints) n = o.geometry.attributes.position.count; });
        return n; }""")
    assert n == st.json()["n_particles"]
    assert viewer.page.evaluate("() => !!window.__viserMutable.nodeRefFromName['/map/obj_10']")
    assert viewer.errors() == [], viewer.errors()  # nothing but (racy) revoked image blobs


def test_step_button_advances_the_filter(viewer, api):
    before = api.get(f"/api/sessions/{viewer.sid}/state").json()
    viewer.page.get_by_role("button", name="Step", exact=True).click()
    after = poll(lambda: (s := api.get(f"/api/sessions/{viewer.sid}/state").json())["step"] > before["step"] and s,
                 30, "the step to reach the server")
    assert after["phase"] == "update" and before["phase"] == "init"
    viewer.page.get_by_role("button", name="Next frame", exact=True).click()
    poll(lambda: api.get(f"/api/sessions/{viewer.sid}/state").json()["frame"] == 1, 30, "next frame")
    viewer.page.get_by_text("phase update").first.wait_for(timeout=20_000)
    assert viewer.errors() == [], viewer.errors()


def test_sigma_slider_changes_the_session_config(viewer, srv, api):
    page = viewer.page
    page.get_by_text("Parameters", exact=True).click()  # the folder starts collapsed
    row = page.locator("label", has_text="σ likelihood").first.locator(
        "xpath=ancestor::div[contains(@class,'Flex-root')][1]")
    box = row.locator("input:not([type='hidden'])").first
    box.wait_for(timeout=10_000)
    box.fill("0.55")
    box.press("Enter")
    cfg = poll(lambda: (c := api.get(f"/api/sessions/{viewer.sid}/config").json())
               ["config"]["observation.sigma"] == 0.55 and c, 30, "sigma to reach the session")
    assert cfg["log"][-1]["changes"]["observation.sigma"][1] == 0.55
    assert cfg["log"][-1]["source"] == "viewer"
    page.get_by_text("observation.sigma 0.2 → 0.55").first.wait_for(timeout=20_000)  # the history panel
    # The keyboard moves it too (one step per arrow press).
    uuid = srv.explorer.viewer_for_session(viewer.sid).controls.widgets["observation.sigma"]._impl.uuid
    handle = page.locator(f'[id="{uuid}"]').get_by_role("slider")
    handle.focus()
    handle.press("ArrowRight")
    poll(lambda: api.get(f"/api/sessions/{viewer.sid}/config").json()["config"]["observation.sigma"] == 0.56,
         30, "keyboard slider move")
    assert viewer.errors() == [], viewer.errors()


def test_run_to_end_and_screenshot(viewer, api):
    page = viewer.page
    page.get_by_role("button", name="Run to end", exact=True).click()
    done = poll(lambda: (s := api.get(f"/api/sessions/{viewer.sid}/state").json())["done"] and s, 60, "the run")
    assert done["phase"] == "done"
    page.get_by_text("run finished").first.wait_for(timeout=20_000)
    page.wait_for_timeout(1500)
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / "browser_explorer_done.png"
    page.screenshot(path=str(path))
    import cv2

    img = cv2.imread(str(path))
    assert img is not None and img.shape[:2] == (900, 1400) and float(np.std(img)) > 10
    assert viewer.errors() == [], viewer.errors()  # none after the steps and the run either


def test_closing_the_tab_ends_its_session(browser_ctx, srv, api):
    p = Page(browser_ctx.new_page())
    p.page.goto(srv.url + "/viewer/?scene=tiny&sequence=walk")
    n0 = len(srv.explorer.viewers)
    p.page.wait_for_selector("canvas[data-engine^='three.js']", state="visible", timeout=60_000)
    poll(lambda: len(srv.explorer.viewers) > n0 or None, 60, "a second viewer")
    ids = {s["id"] for s in api.get("/api/sessions").json()}
    p.page.close()
    poll(lambda: len({s["id"] for s in api.get("/api/sessions").json()}) == len(ids) - 1, 30,
         "the session to close with its tab")


def test_past_the_cap_the_viewer_says_so(browser_ctx, srv, api):
    free = srv.explorer.sessions.max_sessions - len(srv.explorer.sessions)
    ids = [api.post("/api/sessions", json={"scene": "tiny", "preset": "ci"}).json()["id"] for _ in range(free)]
    p = Page(browser_ctx.new_page())
    try:
        p.page.goto(srv.url + "/viewer/")
        p.page.get_by_text("The explorer is full").first.wait_for(timeout=60_000)
        assert "4 of 4 sessions are in use" in p.page.inner_text("body")
    finally:
        p.page.close()
        for i in ids:
            api.delete(f"/api/sessions/{i}")


def test_a_bad_link_opens_the_default_scene_and_says_why(browser_ctx, srv, api):
    p = Page(browser_ctx.new_page())
    try:
        p.page.goto(srv.url + "/viewer/?scene=nope")
        p.page.get_by_text("Could not open the link").first.wait_for(timeout=60_000)
        assert "unknown scene 'nope'" in p.page.inner_text("body")
        sid = poll(lambda: re.search(r"session\s+([0-9a-f]{8})", p.page.inner_text("body")), 30, "session id")
        assert api.get(f"/api/sessions/{sid.group(1)}/state").json()["scene"] == "tiny"
    finally:
        p.page.close()

"""The explorer page (issue 36) in headless Chromium, at 1600x1000 and 1280x720: a sample scene
opened from the landing page's "Open studio_rescan/seq0 in the explorer" (the learned encoder
shipped with the map, the default preset).

- the first screen: the 3D view covers >= 45 % of the viewport; the timeline, >= 2 plots
  (>= 150 px tall) and the query image (>= 320 px wide) lie fully inside it, nothing scrolls;
  the status names the encoder and the preset and always fits;
- Step from viser's panel and from the REST API reach the page's plots (the event stream);
- a click on a plot moves the timeline to that snapshot and the 3D view draws it; a timeline
  drag changes the numbers at once and draws the 3D only after the release; the keys;
- hovering the query image names an object of the map (and the encoder's top 3);
- no page error and no console error of any kind.

How fast each of these answers is measured by ``python -m app.page_tour`` (docs/explorer.md),
never asserted here. The recipe (Chromium, readiness waits) is test_browser_explorer.py's.
"""

from __future__ import annotations

import re

import httpx
import pytest

from app.server import BackgroundServer
from sg2loc.core.config import DEFAULT_PRESET
from sg2loc.learned.choice import encoder_title
from test_browser_explorer import ARTIFACTS, Page, browser_ctx, poll  # noqa: F401

pytestmark = pytest.mark.browser

SIZES = [(1600, 1000), (1280, 720)]
SCENE, SEQUENCE = "studio_rescan", "seq0"


@pytest.fixture(scope="module")
def srv():
    """The sample scenes (their learned encoders shipped), one server for the module."""
    with BackgroundServer() as s:
        yield s


@pytest.fixture(scope="module")
def api(srv):
    with httpx.Client(base_url=srv.url, timeout=120) as c:
        yield c


@pytest.fixture(scope="module", params=SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def opened(request, browser_ctx, srv, api):  # noqa: F811
    """The page opened from the landing page at one viewport size (one tab a size)."""
    w, h = request.param
    p = Page(browser_ctx.new_page())
    p.page.set_viewport_size({"width": w, "height": h})
    p.size = (w, h)
    p.page.goto(srv.url + "/", wait_until="domcontentloaded")
    link = p.page.locator(f".card[data-scene='{SCENE}'] a[data-layout='page'][data-sequence='{SEQUENCE}']")
    assert link.inner_text() == f"Open {SCENE}/{SEQUENCE} in the explorer"
    link.click()
    p.page.wait_for_url(re.compile(r"/explore/\?"), timeout=60_000, wait_until="domcontentloaded")
    p.page.wait_for_function("() => window.__sg2locPage && window.__sg2locPage.sid && window.__sg2locPage.data "
                             "&& window.__sg2locPage.data.rows.length > 0", timeout=120_000)
    p.sid = p.page.evaluate("() => window.__sg2locPage.sid")
    p.frame = poll(lambda: next((f for f in p.page.frames if "/viewer/o/" in f.url), None), 30, "the 3D view's frame")
    p.frame.wait_for_selector("canvas[data-engine^='three.js']", state="visible", timeout=120_000)
    p.frame.wait_for_function("() => window.__viserTestpoints && "
                              "window.__viserTestpoints.rendererInfo.render.frame >= 3", timeout=120_000)
    p.viewer = poll(lambda: srv.explorer.viewer_for_session(p.sid), 60, "the session's viewer")
    try:  # headless Chromium's "Software WebGL" notice (inside the 3D view)
        note = p.page.frame_locator("[data-role=view3d] iframe").locator(".mantine-Notification-root",
                                                                          has_text="Software WebGL")
        note.wait_for(timeout=5000)
        note.get_by_role("button").click()
    except Exception:  # noqa: BLE001 - no notice on a real GPU
        pass
    yield p
    p.page.close()
    poll(lambda: srv.explorer.viewer_for_session(p.sid) is None, 30, "the closed tab's viewer to go")


def box(page, sel):
    return page.evaluate("(s) => { const b = document.querySelector(s).getBoundingClientRect(); "
                         "return {x: b.x, y: b.y, w: b.width, h: b.height}; }", sel)


def inside(b, w, h) -> bool:
    return b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["w"] <= w + 0.5 and b["y"] + b["h"] <= h + 0.5 and b["w"] > 0


def n_rows(page) -> int:
    return page.evaluate("() => window.__sg2locPage.data.rows.length")


def plot_points(page) -> int:
    """Samples drawn in the first plot (uPlot's data: run A's position errors that are not gaps)."""
    return page.evaluate("() => window.__sg2locPage.plots[0].data[1].filter(v => v !== null).length")


def test_the_first_screen_holds_the_3d_view_timeline_plots_and_query(opened):
    p, (w, h) = opened, opened.size
    page = p.page
    v3 = box(page, "[data-role=view3d]")
    assert v3["w"] * v3["h"] >= 0.45 * w * h, (v3, w, h)
    assert inside(box(page, "[data-role=timeline]"), w, h)
    plots = page.evaluate("() => [...document.querySelectorAll('[data-role=plot]')].map(e => { "
                          "const b = e.getBoundingClientRect(); return {x: b.x, y: b.y, w: b.width, h: b.height}; })")
    full = [b for b in plots if inside(b, w, h) and b["h"] >= 150]
    assert len(plots) == 3 and len(full) >= 2, plots
    q = box(page, "[data-role=query-image]")
    assert q["w"] >= 320 and inside(q, w, h), q
    assert page.evaluate("() => document.documentElement.scrollHeight <= innerHeight "
                         "&& document.documentElement.scrollWidth <= innerWidth")
    # the plots have real ticks (uPlot draws them on its canvas: its axes' tick values), and units
    ticks = page.evaluate("() => window.__sg2locPage.plots.map(u => u.axes.map(a => (a._values || [])"
                          ".filter(v => v !== '' && v !== null).length))")
    assert all(t[0] >= 3 and t[1] >= 3 for t in ticks), ticks  # every x and y axis: >= 3 labelled ticks
    titles = page.evaluate("() => [...document.querySelectorAll('[data-role=plot] .u-title')].map(e => e.innerText)")
    assert titles and all(re.search(r"\((m|nats|log scale|position m)", t) for t in titles), titles
    status = page.inner_text("[data-role=status]")
    assert f"encoder: {encoder_title('learned')}" in status and f"preset {DEFAULT_PRESET}" in status, status
    assert "found" in status and "failed" in status  # what the run's end line will say
    # the status always fits: three single lines in a box that never scrolls
    assert page.evaluate("() => { const s = document.querySelector('[data-role=status]'); "
                         "return s.scrollHeight <= s.clientHeight && [...s.children].every(l => l.clientHeight <= 17); }")
    key = page.inner_text("[data-role=key]")  # the teaching key, on the canvas
    assert "GT camera" in key and "estimate (MLE)" in key
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"page_first_screen_{w}x{h}.png"))
    assert p.all_errors() == [], p.all_errors()


def test_step_from_the_viser_panel_and_the_rest_api_reaches_the_plots(opened, api):
    p = opened
    page = p.page
    n0, pts0 = n_rows(page), plot_points(page)
    page.locator("button[data-act=panel]").click()  # open viser's control column
    page.wait_for_function("() => document.querySelector('button[data-act=panel]').classList.contains('active')")
    step = page.frame_locator("[data-role=view3d] iframe").get_by_role("button", name="Next frame", exact=True)
    try:
        step.wait_for(timeout=60_000)
    except Exception:
        w, h = p.size
        page.screenshot(path=str(ARTIFACTS / f"page_controls_failed_{w}x{h}.png"))
        raise
    step.click()
    poll(lambda: n_rows(page) > n0, 60, "viser's Next frame to reach the page")
    poll(lambda: plot_points(page) > pts0, 30, "the plots to draw the new snapshots")
    n1 = n_rows(page)
    r = api.post(f"/api/sessions/{p.sid}/step", json={"unit": "frame"})
    assert r.status_code == 200, r.text
    want = r.json()["snapshots"]
    poll(lambda: n_rows(page) == want, 30, "the REST step to reach the page")
    assert want > n1
    page.locator("button[data-act=panel]").click()  # and close it again
    # the plots hold an A series each and sample only scored frames (no estimate before the first update)
    errs = page.evaluate("() => window.__sg2locPage.plots[0].data[1]")
    assert errs[0] is None and any(e is not None for e in errs)
    assert p.all_errors() == [], p.all_errors()


def test_a_click_on_a_plot_seeks_and_the_3d_view_follows(opened, api):
    p = opened
    page = p.page
    n = n_rows(page)
    assert n >= 5
    target = 2
    xy = page.evaluate("(k) => { const u = window.__sg2locPage.plots[1]; const r = u.over.getBoundingClientRect(); "
                       "return [r.left + u.valToPos(k, 'x'), r.top + r.height / 2]; }", target)
    renders = p.viewer.renders
    page.mouse.click(*xy)
    page.wait_for_function(f"() => document.querySelector('[data-role=timeline]').dataset.cursor === '{target}'",
                           timeout=10_000)
    poll(lambda: p.viewer.renders > renders, 60, "the 3D view to draw the seek")
    assert p.viewer._shown[0] == target and p.viewer.cursor == target
    page.wait_for_function(f"() => document.querySelector('[data-role=timeline]').dataset.shown === '{target}'",
                           timeout=30_000)
    assert f"viewing snapshot {target} of" in p.viewer.status.content  # viser's own status block says so too
    assert f"snapshot {target} (viewing" in page.inner_text("[data-role=status]")
    # the keys: → steps the cursor (and the 3D once it pauses), End returns to live
    page.locator("[data-role=timeline]").focus()
    page.keyboard.press("ArrowRight")
    poll(lambda: p.viewer._shown[0] == target + 1, 60, "→ to reach the 3D view")
    page.keyboard.press("End")
    poll(lambda: p.viewer.cursor is None, 60, "End: live")
    assert p.all_errors() == [], p.all_errors()


def test_a_timeline_drag_shows_numbers_at_once_and_draws_the_3d_on_release(opened):
    p = opened
    page = p.page
    tl = box(page, "[data-role=timeline] .track")
    y = tl["y"] + tl["h"] / 2
    renders = p.viewer.renders
    page.mouse.move(tl["x"] + 8, y)
    page.mouse.down()
    seen = set()
    for f in (0.2, 0.4, 0.6):
        page.mouse.move(tl["x"] + tl["w"] * f, y, steps=3)
        seen.add(page.evaluate("() => document.querySelector('[data-role=timeline]').dataset.cursor"))
    assert len(seen) >= 2, seen  # the numbers follow the drag, from the page's own data
    assert p.viewer.renders == renders  # ... and the 3D view is not redrawn while it goes on
    page.mouse.up()
    want = int(page.evaluate("() => document.querySelector('[data-role=timeline]').dataset.cursor"))
    poll(lambda: p.viewer.renders > renders, 60, "the 3D view to draw the release")
    page.wait_for_timeout(500)
    assert p.viewer._shown[0] == want and p.viewer.renders == renders + 1  # one draw, for the release
    page.keyboard.press("End")
    poll(lambda: p.viewer.cursor is None, 60, "End: live")
    assert p.all_errors() == [], p.all_errors()


def test_hovering_the_query_image_names_an_object_of_the_map(opened, api):
    p = opened
    page = p.page
    objects = {o["label"] for o in api.get(f"/api/scenes/{api.get(f'/api/sessions/{p.sid}/state').json()['map_scene']}")
               .json()["object_list"]}
    q = box(page, "[data-role=query-image]")
    page.wait_for_function("() => window.__sg2locPage.patches.size > 0", timeout=30_000)
    tip = page.locator("[data-role=tooltip]")
    names = []
    for fx, fy in ((0.5, 0.5), (0.25, 0.6), (0.75, 0.4)):
        page.mouse.move(q["x"] + q["w"] * fx, q["y"] + q["h"] * fy)
        tip.wait_for(state="visible", timeout=10_000)
        text = tip.inner_text()
        assert "predicted" in text and "top 3" in text, text
        names += [m.group(1) for m in re.finditer(r"([A-Za-z_ ]+) #\d+", text)]
    assert {n.strip() for n in names} & objects, (names, sorted(objects)[:10])
    page.mouse.move(2, 2)
    tip.wait_for(state="hidden", timeout=10_000)
    assert p.all_errors() == [], p.all_errors()


def test_run_to_end_says_found_or_failed(opened, api):
    p = opened
    page = p.page
    page.locator("button[data-act=all]").click()
    poll(lambda: api.get(f"/api/sessions/{p.sid}/state").json()["done"], 180, "the run to finish")
    page.wait_for_function("() => /^(found|failed): final pose/.test("
                           "document.querySelector('[data-role=status] [data-line=verdict]').innerText)", timeout=30_000)
    st = api.get(f"/api/sessions/{p.sid}/state").json()
    line = page.inner_text("[data-role=status] [data-line=verdict]")
    assert line.startswith("found" if st["pos_error"] < 0.25 and st["rot_error"] < 10 else "failed"), (line, st)
    w, h = p.size
    page.screenshot(path=str(ARTIFACTS / f"page_done_{w}x{h}.png"))
    assert p.all_errors() == [], p.all_errors()

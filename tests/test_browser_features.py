"""Real-browser tests of the explorer's features (headless Chromium, the recipe of
test_browser_explorer.py): scrubbing the timeline, the particle inspector (a click on a
particle in the 3D view: the click's ray is picked on the server), and starting an A/B
compare. Each saves a screenshot in test-artifacts/; the documentation's screenshots on the
sample scenes come from ``python -m app.feature_shots``."""

from __future__ import annotations

import numpy as np
import pytest

from test_browser_explorer import (ARTIFACTS, Page, browser_ctx, close_webgl_toast, poll,  # noqa: F401
                                   srv, wait_viewer_ready)

pytestmark = pytest.mark.browser


def shot(page, name):
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"feature_{name}.png"))


@pytest.fixture(scope="module")
def opened(browser_ctx, srv):  # noqa: F811
    p = Page(browser_ctx.new_page())
    p.page.goto(srv.url + "/viewer/?scene=tiny&length=5&preset=ci")
    sid = wait_viewer_ready(p.page, srv)
    close_webgl_toast(p.page)
    viewer = srv.explorer.viewer_for_session(sid)
    yield p, viewer
    p.page.close()


def test_timeline_scrub_redraws_a_stored_snapshot(opened):
    p, v = opened
    page = p.page
    page.get_by_role("button", name="Run round", exact=True).click()
    poll(lambda: v.session.latest().phase == "update" and v.session.state.next_phase == "reinit"
         and v._shown[1] is v.session.latest(), 60, "a round")
    poll(lambda: v.timeline.slider.max == v.session.n_snapshots - 1, 30, "the slider range")
    target = 3
    row = page.locator("label", has_text="snapshot").first.locator("xpath=ancestor::div[contains(@class,'Flex-root')][1]")
    box = row.locator("input:not([type='hidden'])").first
    box.fill(str(target))
    box.press("Enter")
    poll(lambda: v.cursor == target and v._shown[0] == target, 30, "the viewer to show the scrubbed snapshot")
    want = v.session.snapshot(target)
    assert v._shown[1] is want
    assert np.allclose(v.particles.cloud.points, want.xyz)  # drawn from the stored snapshot
    assert v.session.n_snapshots - 1 > target  # nothing was recomputed or dropped
    page.get_by_text("viewing snapshot 3").first.wait_for(timeout=30_000)
    # The status line describes the shown snapshot, not the live filter.
    status = v.status.content
    assert f"phase **{want.phase}** (then: {want.state.next_phase})" in status and "(next:" not in status
    assert f"step {want.step}:" in status
    shot(page, "timeline")
    assert not p.errors()


def project(cam, xyz, bb):
    """Page pixel (u, v) of world points (N, 3) in the client's camera (viser: OpenCV axes,
    +z forward, +y down; vertical fov over the canvas height), and the depth z."""
    import viser.transforms as vtf

    R = vtf.SO3(np.asarray(cam.wxyz, float)).as_matrix()
    rel = (np.asarray(xyz, float) - np.asarray(cam.position, float)) @ R  # R^T (p - c), row-wise
    f = (bb["height"] / 2) / np.tan(cam.fov / 2)
    z = rel[:, 2]
    u = bb["x"] + bb["width"] / 2 + f * rel[:, 0] / z
    v = bb["y"] + bb["height"] / 2 + f * rel[:, 1] / z
    return u, v, z


def clickable_particle(page, cam, snap, bb, why: dict | None = None):
    """(index, u, v) of a displayed particle drawn alone on screen (no other particle within
    14 px except ones at the same spot), over the three.js canvas and not under a panel (the
    panels are docked beside the canvas now, so most of its width is open; elementFromPoint checks).
    ``why``: filled with the counts behind a None (particles, in view, crowded, covered)."""
    u, v, z = project(cam, snap.xyz, bb)
    uv = np.stack([u, v], 1)
    inside = (z > 0.2) & (u > bb["x"] + 0.1 * bb["width"]) & (u < bb["x"] + 0.9 * bb["width"]) \
        & (v > bb["y"] + 0.15 * bb["height"]) & (v < bb["y"] + 0.85 * bb["height"])
    if why is not None:
        why.update(particles=len(uv), in_view=int(inside.sum()), crowded=0, covered=0)
    for i in np.flatnonzero(inside):
        d = np.linalg.norm(uv - uv[i], axis=1)
        if np.any((d > 0.5) & (d < 14)):
            if why is not None:
                why["crowded"] += 1
            continue
        group = np.flatnonzero(d <= 0.5)  # duplicates (same position, another heading)
        on_canvas = page.evaluate(
            "([x, y]) => { const e = document.elementFromPoint(x, y); return !!e && e.tagName === 'CANVAS' "
            "&& (e.dataset.engine || '').startsWith('three.js'); }", [float(u[i]), float(v[i])])
        if on_canvas:
            return int(group.min()), float(u[i]), float(v[i])
        if why is not None:
            why["covered"] += 1
    return None


def test_inspector_click_on_a_particle(opened):
    """A click on a particle's projected screen position inspects exactly that particle."""
    p, v = opened
    page = p.page
    page.get_by_role("button", name="Live", exact=True).click()
    poll(lambda: v.cursor is None, 30, "live")
    page.get_by_role("button", name="Next frame", exact=True).click()  # to an update: unequal weights
    poll(lambda: v.session.latest().phase == "update" and not v.session.busy and v._shown[1] is v.session.latest(),
         60, "an update")
    snap = v.displayed()
    canvas = page.locator("canvas[data-engine^='three.js']")
    why: dict = {}
    # The client's camera and the page's overlays settle a moment after the update is drawn
    # (one CI run of many found no free particle at once): look again for a few seconds.
    try:
        i, u, w = poll(lambda: clickable_particle(page, v.client.camera, snap, canvas.bounding_box(), why),
                       10, "a particle alone on screen")
    except AssertionError:
        raise AssertionError(f"no particle stands alone on screen: {why}") from None
    v.inspector.last = None
    page.mouse.click(u, w)
    poll(lambda: v.last_pick is not None, 20, "the click to reach the server and hit a particle")
    assert v.last_pick == i, (v.last_pick, i)
    poll(lambda: v.inspector.last is not None, 30, "the inspector to score the clicked particle")
    res = v.inspector.last
    assert res["which"] == "particle" and res["title"] == f"particle of weight rank {i + 1}"
    assert np.allclose(res["pose"][:3, 3], snap.xyz[i], atol=1e-4)  # the clicked particle's pose
    assert {"selected", "MLE", "GT"} <= set(res["table"]) and res["table"]["selected"]["weight_rank"] == i + 1
    page.get_by_text("Inspector", exact=True).first.click()
    page.get_by_text(f"particle of weight rank {i + 1}").first.wait_for(timeout=30_000)
    # A click on empty space (no particle within 60 px) picks nothing.
    bb = canvas.bounding_box()
    uv = np.stack(project(v.client.camera, snap.xyz, bb)[:2], 1)
    spots = [(bb["x"] + fx * bb["width"], bb["y"] + fy * bb["height"])
             for fy in (0.2, 0.35, 0.5, 0.65, 0.8) for fx in (0.35, 0.45, 0.55, 0.65)]
    empty = next((xy for xy in spots if np.linalg.norm(uv - np.array(xy), axis=1).min() > 60), None)
    assert empty is not None, "no empty spot on screen"
    v.last_pick = -1
    page.mouse.click(*empty)
    poll(lambda: v.last_pick != -1, 20, "the empty click")
    assert v.last_pick is None
    assert not p.errors()


def test_ab_compare_start(opened):
    p, v = opened
    page = p.page
    page.get_by_text("A/B compare", exact=True).click()  # the folder starts collapsed
    row = page.locator("label", has_text="B value").first.locator("xpath=ancestor::div[contains(@class,'Flex-root')][1]")
    box = row.locator("input:not([type='hidden'])").first
    box.fill("0.8")
    box.press("Enter")
    poll(lambda: abs(v.compare.value.value - 0.8) < 1e-9, 20, "the B value")
    page.get_by_role("button", name="Start A/B", exact=True).click()
    s = v.session
    poll(lambda: s.compare_id is not None and len(s.compare_snapshots()) == s.n_snapshots, 60, "run B")
    assert s.branches[s.compare_id].note.startswith("observation.sigma")
    poll(lambda: v.compare.cloud.visible, 30, "B's particles")
    page.get_by_role("button", name="Next frame", exact=True).click()
    poll(lambda: len(s.compare_snapshots()) == s.n_snapshots and not s.busy, 60, "lockstep")
    poll(lambda: not np.isnan(v.plots.errors.data[4]).all(), 30, "B's error curve")
    page.get_by_text("**B**", exact=False).count()
    shot(page, "compare")
    assert not p.errors()

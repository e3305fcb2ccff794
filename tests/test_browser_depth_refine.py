"""Real-browser test of the explorer's depth-refinement view (issue 16; the recipe of
test_browser_explorer.py): the preset picker offers ``refined``; a short refined run on the tiny
room reaches the refine phase, the 3D view gets the depth points before and after, and the
status line the decision; the inspector's "Depth refine from this particle" shows its table.
Saves test-artifacts/browser_depth_refine.png."""

from __future__ import annotations

import re

import pytest

from test_app_depth_refine import FAST
from test_browser_explorer import (ARTIFACTS, Page, api, browser_ctx, open_viewer, poll,  # noqa: F401
                                   srv)

pytestmark = pytest.mark.browser


def _row_input(page, label: str):
    row = page.locator("label", has_text=label).first.locator("xpath=ancestor::div[contains(@class,'Flex-root')][1]")
    return row.locator("input:not([type='hidden'])").first


def _node_visible(page, name: str) -> bool:
    return page.evaluate("(n) => { const r = window.__viserMutable.nodeRefFromName[n]; "
                         "return !!r && r.visible === true; }", name)


def test_refined_run_shows_the_depth_points_and_the_decision(browser_ctx, srv, api):  # noqa: F811
    p = Page(browser_ctx.new_page())
    page = p.page
    try:
        sid, v = open_viewer(page, srv)
        # The preset picker offers "refined": pick it there.
        page.get_by_text("Parameters", exact=True).first.click()  # the folder starts collapsed
        box = _row_input(page, "preset")
        box.scroll_into_view_if_needed()
        box.click()
        page.get_by_role("option", name="refined", exact=True).first.click()
        poll(lambda: v.session.spec.preset == "refined" and v.session.config.depth_refine.enabled, 30,
             "the refined preset")
        # ... at the ci preset's sizes (seconds on the tiny room), from the start.
        assert api.post(f"/api/sessions/{sid}/config", json={"overrides": FAST}).status_code == 200
        assert api.post(f"/api/sessions/{sid}/reset", json={}).status_code == 200
        assert v.session.spec.preset == "refined" and v.session.config.resample.max_particles == 600
        page.get_by_role("button", name="Run to end", exact=True).click()
        poll(lambda: v.session.latest().phase == "done" and not v.session.busy
             and v._shown[1] is v.session.latest(), 240, "the run to end")
        d = v.session.latest().depth_refine
        assert d is not None and d.solver_pose is not None
        verdict = "accepted" if d.accepted else "refused"
        page.get_by_text(re.compile(rf"depth refine {verdict}")).first.wait_for(timeout=30_000)  # the status line
        page.get_by_text(f"cost {d.cost_before:.3f} → {d.cost_after:.3f}", exact=False).first.wait_for(timeout=30_000)
        page.wait_for_function("() => ['/depth_refine/before', '/depth_refine/after'].every("
                               "n => window.__viserMutable.nodeRefFromName[n])", timeout=30_000)
        poll(lambda: _node_visible(page, "/depth_refine/after") and _node_visible(page, "/depth_refine/before"),
             30, "the two clouds drawn in the browser")
        assert len(v.depth.after.points) > 100
        # The toggle hides the "before" cloud in the browser.
        page.get_by_text("Depth refinement", exact=True).first.click()
        page.get_by_role("checkbox", name="depth points before").uncheck()
        poll(lambda: not _node_visible(page, "/depth_refine/before"), 30, "the before cloud to hide")
        assert _node_visible(page, "/depth_refine/after")
        page.get_by_role("checkbox", name="depth points before").check()
        poll(lambda: _node_visible(page, "/depth_refine/before"), 30, "the before cloud back")
        # The inspector: depth refine from the heaviest particle.
        page.get_by_text("Inspector", exact=True).first.click()
        box = _row_input(page, "inspect")
        box.click()
        page.get_by_role("option", name="particle", exact=True).first.click()
        page.get_by_role("button", name="Depth refine from this particle", exact=True).click()
        page.get_by_text("depth refine from the particle of weight rank 1").first.wait_for(timeout=60_000)
        assert v.depth.last is not None and "error" not in v.depth.last
        page.get_by_text("inspector: from the particle of weight rank 1").first.wait_for(timeout=30_000)
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "browser_depth_refine.png"))
        assert p.errors() == [], p.errors()
    finally:
        page.close()

"""Real-browser test of the explorer's encoder picker (issue 15; the recipe of
test_browser_explorer.py): picking "learned" trains the map's encoder in the background (a
fast config), the progress line says so, and the predicted-labels panel then shows the
learned encoder's predictions with their confidence; the simulated sliders are disabled."""

from __future__ import annotations

import pytest

from app.server import BackgroundServer
from app.session import LearnedOptions
from sg2loc.learned.choice import learned_config

from conftest import build_tiny_root
from test_browser_explorer import ARTIFACTS, Page, browser_ctx, open_viewer, poll  # noqa: F401

pytestmark = pytest.mark.browser

FAST = {"n_views": "16", "n_holdout": "8", "steps": "10", "batch_size": "4"}  # plumbing, not accuracy


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    root = build_tiny_root(tmp_path_factory.mktemp("browser_enc_root"))
    opts = LearnedOptions(learned_config("tiny", FAST), str(tmp_path_factory.mktemp("browser_enc_cache")))
    with BackgroundServer(root=root, learned=opts) as s:
        yield s


def test_picking_the_learned_encoder_changes_the_predicted_panel(browser_ctx, srv):  # noqa: F811
    p = Page(browser_ctx.new_page())
    page = p.page
    try:
        _, v = open_viewer(page, srv)
        page.get_by_role("button", name="Next frame", exact=True).click()
        poll(lambda: v.session.latest().phase == "update", 30, "a first update")
        page.get_by_text("predicted patch labels (simulated encoder)").first.wait_for(timeout=20_000)
        assert not v.images.confidence.visible and not v.controls.widgets["encoder.accuracy"].disabled

        page.get_by_text("Encoder", exact=True).first.click()  # the folder starts collapsed
        row = page.locator("label", has_text="encoder").first.locator(
            "xpath=ancestor::div[contains(@class,'Flex-root')][1]")
        row.locator("input:not([type='hidden'])").first.click()
        page.get_by_role("option", name="learned", exact=True).first.click()
        poll(lambda: v.session.encoder_wanted == "learned", 30, "the pick to reach the session")
        # trained in the background (the weights were not on disk): the progress line, then the swap
        # the viewer syncs the picker on the session's "encoder" event (its own thread)
        poll(lambda: v.controls.widgets["encoder.accuracy"].disabled, 30, "the simulated sliders disabled")
        poll(lambda: v.session.encoder_kind == "learned", 90, "the learned encoder")
        page.get_by_text("Learned encoder ready").first.wait_for(timeout=30_000)
        assert any(e["event"] == "encoder_training" for e in v.session.log)
        page.get_by_role("button", name="Next frame", exact=True).click()
        poll(lambda: v.session.latest().frame == 1 and v._shown[1] is v.session.latest(), 30, "the next frame")
        page.get_by_text("predicted patch labels (learned encoder)").first.wait_for(timeout=20_000)
        page.get_by_text("encoder confidence per patch").first.wait_for(timeout=20_000)
        page.get_by_text("encoder confidence of the").first.wait_for(timeout=20_000)  # the stats line
        assert v.images.confidence.visible and "learned encoder of map" in v.controls.encoder_info.content
        emb = v.session.loc.embeddings(1)
        assert emb.confidence is not None and type(v.session.encoder).__name__ == "LearnedEncoder"
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "browser_learned_encoder.png"))
        assert p.errors() == [], p.errors()
    finally:
        page.close()

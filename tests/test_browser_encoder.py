"""Real-browser test of the explorer's encoder (issues 15, 34; the recipe of
test_browser_explorer.py): the learned default, not on disk, trains in the background (a fast
config) with its progress in place of the predicted labels, then the panel shows the learned
encoder's predictions with their confidence (the oracle's sliders disabled); picking the
oracle by its title enables them and renames the panel."""

from __future__ import annotations

import pytest

from app.server import BackgroundServer
from app.session import LearnedOptions
from sg2loc.learned.choice import ORACLE, learned_config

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


def test_the_learned_default_trains_with_progress_then_predicts_and_the_oracle_is_named(browser_ctx, srv):  # noqa: F811
    p = Page(browser_ctx.new_page())
    page = p.page
    try:
        _, v = open_viewer(page, srv)
        # no weights on disk: the learned default trains; its progress stands where the labels go
        assert v.session.encoder_wanted == "learned"
        poll(lambda: v.session.encoder_kind == "learned" or v.session.waiting_for_encoder, 30, "the session")
        if v.session.waiting_for_encoder:  # fast config: it may already be done on a quick machine
            page.get_by_text("learned encoder training").first.wait_for(timeout=30_000)
        poll(lambda: v.session.encoder_kind == "learned", 120, "the learned encoder")
        # the notification shows for 3 s only: checked where it was sent (the page then shows the labels)
        poll(lambda: any(t == "Learned encoder ready" for t, _ in v.notices), 30, "the ready notice")
        assert any(e["event"] == "encoder_training" for e in v.session.log)
        poll(lambda: v.session.n_snapshots >= 1 and v._shown is not None, 60, "the queued init, drawn")
        page.get_by_role("button", name="Next frame", exact=True).click()
        poll(lambda: v.session.latest().phase == "update" and v._shown[1] is v.session.latest(), 60,
             "the first update")
        page.get_by_text("predicted patch labels · learned (from pixels)").first.wait_for(timeout=20_000)
        page.get_by_text("encoder confidence per patch").first.wait_for(timeout=20_000)
        page.get_by_text("encoder confidence of the").first.wait_for(timeout=20_000)  # the stats line
        assert v.images.confidence.visible and "learned encoder of map" in v.controls.encoder_info.content
        assert all(v.session.snapshot_encoder(x)["kind"] == "learned" for x in v.session.snapshots())
        assert v.controls.widgets["encoder.accuracy"].disabled
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "browser_learned_encoder.png"))

        page.get_by_text("Encoder", exact=True).first.click()  # the folder starts collapsed
        row = page.locator("label", has_text="encoder").first.locator(
            "xpath=ancestor::div[contains(@class,'Flex-root')][1]")
        row.locator("input:not([type='hidden'])").first.click()
        page.get_by_role("option", name=ORACLE, exact=True).first.click()
        poll(lambda: v.session.encoder_kind == "simulated", 30, "the oracle, picked")
        poll(lambda: not v.controls.widgets["encoder.accuracy"].disabled, 30, "its knobs enabled")
        page.get_by_role("button", name="Next frame", exact=True).click()
        poll(lambda: v.session.latest().frame == 1 and v._shown[1] is v.session.latest(), 30, "the next frame")
        page.get_by_text("predicted patch labels · " + ORACLE).first.wait_for(timeout=20_000)
        assert not v.images.confidence.visible
        assert p.errors() == [], p.errors()
    finally:
        page.close()

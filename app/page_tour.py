"""The three users' tour of the explorer page (issue 36), before/after in one run.

    python -m app.page_tour --layouts panels page --out-prefix docs/img/page --json /tmp/page_tour.json

``panels``: viser's own page at ``/viewer/`` (everything in its two side columns, the layout
before issue 36); ``page``: the explorer page at ``/explore/`` (viser's 3D view embedded, our
timeline, plots, images and status around it). Starts ``sg2loc serve`` on 127.0.0.1 (free port,
the sample scenes) in a subprocess, drives headless Chromium (/usr/bin/chromium) at 1600x1000
and 1280x720, and records click -> visible change in ms (a DOM text polled every 50 ms) for:
explorer ready (landing click -> status shown), Step, Play (first change), inspect (the
heaviest particle), seek (to snapshot 2) and a timeline drag (first change, and until the 3D
view has drawn the snapshot the drag ended on). Screenshots ``<prefix>_<layout>_<user>_<W>x<H>.png``:
the visitor (studio_rescan/seq0 run to the end), the researcher (symmetric/seq2, the twin-room
failure, rewound and inspected) and the teacher (the sigma lesson, from its lesson link).

Imports only the standard library and Playwright: the explorer is reached through the browser
and its REST API, never imported.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

from app.ux_tour import ARGS, CHROMIUM, STATUS_JS, TIMELINE_JS, VIEWPORTS, Server

RESEARCHER = "scene=symmetric&sequence=seq2&start=0&length=10&preset=teaching"
LESSON = "depletion"


def post_json(srv, path: str, body: dict) -> dict:
    import urllib.request

    req = urllib.request.Request(srv.url + path, data=json.dumps(body).encode(), method="POST",
                                 headers={"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=300) as r:
        return json.loads(r.read())


def ms_since(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1000.0, 1)


class Run:
    def __init__(self, page, srv, layout: str, size, prefix: str | None):
        self.page, self.srv, self.layout = page, srv, layout
        self.w, self.h = size
        self.prefix = prefix
        self.times: dict[str, float | None] = {}
        self.console: list[str] = []
        page.on("pageerror", lambda e: self.console.append(f"pageerror: {e}"))
        page.on("console", lambda m: m.type == "error" and self.console.append(
            f"{m.text} ({(m.location or {}).get('url', '?')})"))

    # -- where viser's panel lives: the page itself, or the page's iframe --
    @property
    def gui(self):
        return self.page if self.layout == "panels" else self.page.frame_locator("[data-role=view3d] iframe")

    @property
    def frame(self):
        if self.layout == "panels":
            return self.page
        t0 = time.time()
        while time.time() - t0 < 120:
            f = next((f for f in self.page.frames if "/viewer/o/" in f.url), None)
            if f is not None:
                return f
            time.sleep(0.1)
        raise RuntimeError("the page's 3D view (iframe) did not open")

    def wait_for(self, js: str, arg=None, timeout_ms: int = 30_000, where=None) -> bool:
        try:
            (where or self.page).wait_for_function(js, arg=arg, polling=50, timeout=timeout_ms)
            return True
        except Exception:  # noqa: BLE001 - playwright's TimeoutError
            return False

    def measure(self, name: str, do, probe_js: str, where=None, timeout_ms: int = 30_000):
        where = where or self.page
        before = where.evaluate(probe_js)
        t0 = time.perf_counter()
        do()
        ok = self.wait_for(f"(b) => ({probe_js})() !== b", before, timeout_ms, where)
        self.times[name] = ms_since(t0) if ok else None
        return self.times[name]

    def idle(self, probe_js: str, quiet_ms: int = 1000, timeout_s: float = 120.0, where=None):
        where = where or self.page
        t0, last, since = time.time(), None, time.time()
        while time.time() - t0 < timeout_s:
            s = where.evaluate(probe_js)
            if s != last:
                last, since = s, time.time()
            elif (time.time() - since) * 1000 >= quiet_ms:
                return s
            time.sleep(0.1)
        return last

    def wait_viser(self):
        f = self.frame
        f.wait_for_selector("canvas[data-engine^='three.js']", state="visible", timeout=120_000)
        f.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=120_000)
        f.wait_for_function(STATUS_JS, timeout=120_000)
        f.wait_for_function("() => window.__viserTestpoints && window.__viserTestpoints.rendererInfo.render.frame >= 3",
                            timeout=120_000)
        try:
            note = self.gui.locator(".mantine-Notification-root", has_text="Software WebGL")
            note.wait_for(timeout=4000)
            note.get_by_role("button").click()
        except Exception:  # noqa: BLE001
            pass

    def ready(self):
        self.wait_viser()
        if self.layout == "page":
            self.page.wait_for_function("() => document.querySelector('[data-role=status]') && "
                                        "/round \\d+\\/\\d+/.test(document.querySelector('[data-role=status]').innerText)",
                                        timeout=120_000)

    def button(self, name: str):
        b = self.gui.get_by_role("button", name=name, exact=True).first
        b.scroll_into_view_if_needed()
        return b

    def run_button(self, name: str):
        """A Run button: viser's (panels) or the page's own (page)."""
        if self.layout == "panels":
            return self.button(name)
        act = {"Step": "phase", "Next frame": "frame", "Run round": "round", "Run to end": "all", "Play": "play",
               "Pause": "play"}[name]
        return self.page.locator(f"button[data-act={act}]")

    def controls(self, open_: bool = True):
        """The page's viser control column (minimised at open) opened / closed."""
        if self.layout == "page":
            b = self.page.locator("button[data-act=panel]")
            if ("active" in (b.get_attribute("class") or "")) != open_:
                b.click()
                self.page.wait_for_timeout(800)

    def row_input(self, label: str):
        row = self.gui.locator("label", has_text=label).first.locator(
            "xpath=ancestor::div[contains(@class,'Flex-root')][1]")
        return row.locator("input:not([type='hidden'])").first

    def status_js(self) -> str:
        if self.layout == "panels":
            return STATUS_JS
        return "() => { const e = document.querySelector('[data-role=status]'); return e ? e.innerText : ''; }"

    def shot(self, user: str, settle_ms: int = 1500):
        if not self.prefix:
            return None
        self.page.mouse.move(3, 3)
        self.page.wait_for_timeout(settle_ms)
        path = f"{self.prefix}_{self.layout}_{user}_{self.w}x{self.h}.png"
        self.page.screenshot(path=path)
        print(path, flush=True)
        return path

    def open_url(self, query: str):
        path = "/viewer/?" if self.layout == "panels" else "/explore/?"
        self.page.goto(self.srv.url + path + query, wait_until="domcontentloaded")
        self.ready()


# ---- the measured steps -------------------------------------------------------------------------
def visitor(r: Run):
    p = r.page
    p.goto(r.srv.url + "/", wait_until="domcontentloaded")
    p.wait_for_selector(".card a[data-scene='studio_rescan']", timeout=60_000)
    link = p.locator(f".card a[data-scene='studio_rescan'][data-sequence='seq0'][data-layout='{r.layout}']").first
    t0 = time.perf_counter()
    link.click()
    r.ready()
    r.times["explorer ready (landing click -> status shown)"] = ms_since(t0)
    sj = r.status_js()
    for k in range(2):
        r.measure(f"Step #{k + 1}", r.run_button("Step").click, sj)
        r.idle(sj, 600)
    if r.layout == "page":  # a step from elsewhere: the REST API, and viser's own panel
        sid = p.evaluate("() => window.__sg2locPage.sid")
        rows = "() => window.__sg2locPage.data.rows.length"
        n = post_json(r.srv, f"/api/sessions/{sid}/step", {"unit": "phase"})["snapshots"]
        t0 = time.perf_counter()
        ok = r.wait_for(f"() => ({rows})() >= {n}")
        r.times["Step (REST, after it returns) -> the page's plots show it"] = ms_since(t0) if ok else None
        r.idle(sj, 600)
        r.controls(True)
        r.measure("Step (viser's panel) -> the page's plots show it", r.button("Step").click, rows)
        r.controls(False)
        r.idle(sj, 600)
    r.measure("Play (first change)", r.run_button("Play").click, sj)
    p.wait_for_timeout(1500)
    pause = (r.gui.get_by_role("button", name=re.compile("^Pause")).first if r.layout == "panels"
             else r.run_button("Pause"))
    try:
        pause.click(timeout=5000)
    except Exception:  # noqa: BLE001 - already finished
        pass
    r.idle(sj, 1000)
    r.run_button("Run to end").click()
    r.wait_for("() => /run finished|phase done/.test(document.body.innerText)", timeout_ms=300_000, where=r.frame)
    r.idle(sj, 1500)
    r.shot("visitor")


def researcher(r: Run):
    p = r.page
    r.open_url(RESEARCHER)
    sj = r.status_js()
    r.run_button("Run round").click()
    r.wait_for("() => /round 2\\/2|round 1\\/2 · frame 10\\/10|run finished/.test(document.body.innerText)",
               timeout_ms=180_000, where=r.frame)
    r.idle(sj, 1200)
    # inspect the heaviest particle (viser's Inspector tab, in both layouts)
    r.controls(True)
    r.gui.get_by_role("tab", name="Inspector").click()
    box = r.row_input("inspect")
    box.scroll_into_view_if_needed()
    box.click()
    r.gui.get_by_role("option", name="particle", exact=True).first.click()
    rk = r.row_input("particle (weight rank)")
    rk.fill("1")
    rk.press("Enter")
    ib = r.button("Inspect")
    body = "() => document.body.innerText"
    r.measure("inspect (Inspect -> table shown)", ib.click, body, where=r.frame)
    r.idle(body, 800, where=r.frame)
    # seek to snapshot 2
    if r.layout == "panels":
        r.measure("seek (to snapshot 2)", lambda: (r.row_input("snapshot").fill("2"), r.row_input("snapshot").press("Enter")),
                  TIMELINE_JS)
        r.idle(TIMELINE_JS, 800)
        # drag the slider handle to the right end
        row = r.row_input("snapshot").locator("xpath=ancestor::div[contains(@class,'Flex-root')][1]")
        hb = row.get_by_role("slider").bounding_box()
        track = row.locator(".mantine-Slider-track").first.bounding_box()
        t0 = time.perf_counter()
        before = p.evaluate(TIMELINE_JS)
        p.mouse.move(hb["x"] + hb["width"] / 2, hb["y"] + hb["height"] / 2)
        p.mouse.down()
        p.mouse.move(track["x"] + track["width"] - 1, hb["y"] + hb["height"] / 2, steps=12)
        p.mouse.up()
        ok = r.wait_for(f"(b) => ({TIMELINE_JS})() !== b", before)
        r.times["drag (first number shown)"] = ms_since(t0) if ok else None
        r.idle(TIMELINE_JS, 1500, 60)
        r.times["drag (3D settled, incl. 1.5 s quiet wait)"] = ms_since(t0)
        r.row_input("snapshot").fill("4")
        r.row_input("snapshot").press("Enter")
        r.idle(TIMELINE_JS, 800)
    else:
        r.controls(False)
        plot = p.locator("[data-role=plot]").first
        bb = plot.locator(".u-over").bounding_box()
        cursor_js = "() => document.querySelector('[data-role=timeline]').dataset.cursor"
        shown_js = "() => document.querySelector('[data-role=timeline]').dataset.shown"
        t0 = time.perf_counter()
        before = p.evaluate(cursor_js)
        p.mouse.click(bb["x"] + bb["width"] * 0.2, bb["y"] + bb["height"] / 2)
        r.wait_for(f"(b) => ({cursor_js})() !== b", before)
        r.times["seek (plot click -> timeline moved)"] = ms_since(t0)
        want = p.evaluate(cursor_js)
        ok = r.wait_for(f"(w) => ({shown_js})() === w", want, 30_000)
        r.times["seek (plot click -> 3D view shows it)"] = ms_since(t0) if ok else None
        p.wait_for_timeout(800)
        tl = p.locator("[data-role=timeline] .track").bounding_box()
        t0 = time.perf_counter()
        before = p.evaluate("() => document.querySelector('[data-role=status]').innerText")
        p.mouse.move(tl["x"] + tl["width"] * 0.2, tl["y"] + tl["height"] / 2)
        p.mouse.down()
        p.mouse.move(tl["x"] + tl["width"] - 2, tl["y"] + tl["height"] / 2, steps=12)
        ok = r.wait_for("(b) => document.querySelector('[data-role=status]').innerText !== b", before)
        r.times["drag (first number shown)"] = ms_since(t0) if ok else None
        t1 = time.perf_counter()
        p.mouse.up()
        want = p.evaluate(cursor_js)
        ok = r.wait_for(f"(w) => ({shown_js})() === w", want, 60_000)
        r.times["drag (release -> 3D view shows it)"] = ms_since(t1) if ok else None
        r.times["drag (3D settled, incl. 1.5 s quiet wait)"] = (ms_since(t0) + 1500.0) if ok else None
        p.keyboard.press("Home")
        for _ in range(4):
            p.keyboard.press("ArrowRight")
        p.wait_for_timeout(1500)
    r.shot("researcher")


def teacher(r: Run):
    p = r.page
    p.goto(r.srv.url + "/", wait_until="domcontentloaded")
    p.wait_for_selector(f"a[data-lesson='{LESSON}']", timeout=60_000)
    lesson = p.locator(f"a[data-lesson='{LESSON}']").first
    if r.layout == "panels":  # the lesson link opens the explorer page: viser's own page at the same window
        p.goto(r.srv.url + lesson.get_attribute("href").replace("/explore/", "/viewer/"), wait_until="domcontentloaded")
    else:
        lesson.click()
    r.ready()
    sj = r.status_js()
    r.idle(sj, 1500)
    nf = r.run_button("Next frame")
    for _ in range(3):
        nf.click()
        r.idle(sj, 900)
    r.shot("teacher")


JOURNEYS = {"visitor": visitor, "researcher": researcher, "teacher": teacher}


def tour(layouts, prefix, users) -> dict:
    from playwright.sync_api import sync_playwright

    out: dict = {"timings": {}, "errors": {}, "console": {}}
    with Server() as srv, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            for w, h in VIEWPORTS:
                for layout in layouts:
                    key = f"{layout} {w}x{h}"
                    out["timings"][key] = {}
                    for user in users:
                        ctx = browser.new_context(viewport={"width": w, "height": h})
                        page = ctx.new_page()
                        r = Run(page, srv, layout, (w, h), prefix)
                        try:
                            JOURNEYS[user](r)
                        except Exception as e:  # noqa: BLE001 - record it, go on
                            out["errors"][f"{key}/{user}"] = f"{type(e).__name__}: {str(e).splitlines()[0]}"
                            if prefix:
                                page.screenshot(path=f"{prefix}_{layout}_{user}-error_{w}x{h}.png")
                        out["timings"][key].update({f"{user}: {k}": v for k, v in r.times.items()})
                        out["console"][f"{key}/{user}"] = r.console[:10]
                        ctx.close()
                        time.sleep(1.0)
        finally:
            browser.close()
    return out


def table(paths) -> str:
    """A markdown table of the tours' timings (seconds), a column per layout and size."""
    cols: dict[str, dict] = {}
    for p in paths:
        for key, t in json.loads(Path(p).read_text())["timings"].items():
            cols[key] = t
    names: list[str] = []
    for t in cols.values():
        names += [n for n in t if n not in names]
    keys = list(cols)
    out = ["| click → visible change (s) | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for n in names:
        cells = []
        for k in keys:
            v = cols[k].get(n, "—")
            cells.append("—" if v == "—" else "no change" if v is None else f"{v / 1000:.1f}")
        out.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--layouts", nargs="+", default=["panels", "page"], choices=["panels", "page"])
    ap.add_argument("--users", nargs="+", default=list(JOURNEYS), choices=list(JOURNEYS))
    ap.add_argument("--out-prefix", default=None, help="screenshots: <prefix>_<layout>_<user>_<W>x<H>.png")
    ap.add_argument("--json", default=None)
    ap.add_argument("--table", nargs="+", default=None, help="print a markdown table of these tours' JSON files")
    a = ap.parse_args(argv)
    if a.table:
        print(table(a.table))
        return 0
    if not Path(CHROMIUM).exists():
        print(f"page_tour: error: {CHROMIUM} is missing (apt-get install chromium)", file=sys.stderr)
        return 2
    load0 = os.getloadavg()
    t0 = time.time()
    res = tour(a.layouts, a.out_prefix, a.users)
    res.update({"load_before": [round(x, 2) for x in load0], "load_after": [round(x, 2) for x in os.getloadavg()],
                "wall_s": round(time.time() - t0, 1), "cpus": os.cpu_count(),
                "note": "click -> visible change in ms (DOM text polled every 50 ms; null: no change in time); "
                        "headless Chromium with SwiftShader on a shared 2-vCPU machine"})
    print(json.dumps(res, indent=1, ensure_ascii=False))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(res, indent=1, ensure_ascii=False) + "\n")
    return 0 if not res["errors"] else 1


if __name__ == "__main__":
    raise SystemExit(main())

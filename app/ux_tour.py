"""A scripted tour of the web explorer as its three users meet it (issue 18): a visitor, a
researcher chasing a failure, a teacher. For the before/after comparison of a redesign.

    python app/ux_tour.py --out-prefix docs/img/ux_before --json benchmarks/results/ux_tour_before.json

Starts ``sg2loc serve`` on 127.0.0.1 (a free port, the sample scenes) as a subprocess with this
process's environment (so ``PYTHONPATH`` picks the code under test), drives headless Chromium
(/usr/bin/chromium, never downloaded) at 1600x1000 and 1280x720, and for every click records
click -> visible change in milliseconds (a DOM text the click should change, polled every 50 ms).
Writes ``<prefix>_<user>_<W>x<H>.png`` (plus ``<prefix>_landing_<W>x<H>.png``,
``<prefix>_teacher-kidnap_<W>x<H>.png``, and at 1600x1000 ``<prefix>_hover.png`` (the label grids
with their object names and the legend) and ``<prefix>_topdown.png`` (the 2D map mode)) and a JSON
``{"runs": [{"load": ..., "timings": {viewport: {user: {step: ms}}}, "evidence": {...}}]}``.
A step that shows no change within its timeout is recorded as ``null`` (with the reason under
``evidence``). Timings are noisy on a shared 2-vCPU machine: ``--runs 2`` repeats the tour.

Imports only the standard library and Playwright: the explorer is reached through the browser
and its REST API, never imported. Drives viser's GUI by visible labels (docs/explorer.md lists them).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

VIEWPORTS = ((1600, 1000), (1280, 720))
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"]
# The viewer's status line (two lines: round/frame/phase, then N/ESS/error).
STATUS_JS = r"""() => { const m = document.body.innerText.match(/round \d+\/\d+ · frame[^\n]*\n[^\n]*/);
                        return m ? m[0] : ''; }"""
# The whole fixed-height status block's top: its first line (live / viewing / teleport notice) and the above.
STATUS_BLOCK_JS = r"""() => { const m = document.body.innerText.match(/[^\n]*\nround \d+\/\d+ · frame[^\n]*\n[^\n]*/);
                              return m ? m[0] : ''; }"""
TIMELINE_JS = r"""() => { const m = document.body.innerText.match(/snapshot \d+ of \d+[^\n]*/); return m ? m[0] : ''; }"""
BODY_JS = "() => document.body.innerText"


# ---- server ------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``sg2loc serve`` in a subprocess, bound to 127.0.0.1; stopped on exit (also on error)."""

    def __init__(self, max_sessions: int = 4):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.max_sessions = max_sessions
        self.proc = None

    def __enter__(self):
        cmd = [sys.executable, "-c", "from sg2loc.cli import main; raise SystemExit(main())", "serve",
               "--host", "127.0.0.1", "--port", str(self.port), "--max-sessions", str(self.max_sessions)]
        self.log = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(cmd, env=dict(os.environ), stdout=self.log, stderr=subprocess.STDOUT)
        t0 = time.time()
        while time.time() - t0 < 300:  # a loaded 2-vCPU machine takes minutes to import and start
            if self.proc.poll() is not None:
                self.log.seek(0)
                raise RuntimeError(f"sg2loc serve exited ({self.proc.returncode}): {self.log.read()[-2000:]!r}")
            try:
                urllib.request.urlopen(self.url + "/api/scenes", timeout=2).read()
                return self
            except OSError:
                time.sleep(0.3)
        self.__exit__(None, None, None)
        raise RuntimeError("sg2loc serve did not answer within 300 s")

    def __exit__(self, *exc):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return False

    def get(self, path: str):
        with urllib.request.urlopen(self.url + path, timeout=30) as r:
            return json.loads(r.read())


# ---- the GUI, by label (the techniques of app/feature_shots.py) -----------------------------
class Tour:
    def __init__(self, page, srv: Server, prefix: str, size):
        self.page, self.srv, self.prefix = page, srv, prefix
        self.w, self.h = size
        self.times: dict[str, float | None] = {}
        self.evidence: dict[str, object] = {}
        self.console: list[str] = []
        page.on("pageerror", lambda e: self.console.append(f"pageerror: {e}"))
        page.on("console", lambda m: m.type == "error" and self.console.append(
            f"{m.text} ({(m.location or {}).get('url', '?')})"))  # the URL names the missing resource

    # -- waiting and measuring --
    def measure(self, name: str, do, probe_js: str = STATUS_JS, timeout_ms: int = 30_000, until_js: str | None = None):
        """Run ``do()`` (a click) and record ms until ``probe_js`` returns something else (or
        ``until_js`` is truthy); ``None`` (and an evidence note) when nothing changed in time."""
        before = self.page.evaluate(probe_js)
        t0 = time.perf_counter()
        do()
        cond = until_js or f"(b) => ({probe_js})() !== b"
        try:
            self.page.wait_for_function(cond, arg=before, polling=50, timeout=timeout_ms)
            ms = round((time.perf_counter() - t0) * 1000.0, 1)
        except Exception:  # noqa: BLE001 - playwright's TimeoutError: nothing visible changed
            ms = None
            self.evidence[f"{name}: no visible change"] = f"nothing changed within {timeout_ms / 1000:.0f} s"
        self.times[name] = ms
        return ms

    def status(self) -> str:
        return self.page.evaluate(STATUS_JS)

    def wait_ready(self):
        p = self.page
        p.wait_for_selector("canvas[data-engine^='three.js']", state="visible", timeout=120_000)
        p.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=120_000)
        p.wait_for_function(r"() => /session\s+[0-9a-f]{8}/.test(document.body.innerText)", timeout=120_000)
        p.wait_for_function(STATUS_JS, timeout=120_000)
        p.wait_for_function("() => window.__viserTestpoints && window.__viserTestpoints.rendererInfo.render.frame >= 3",
                            timeout=120_000)
        try:  # headless Chromium's "Software WebGL" toast covers the view
            note = p.locator(".mantine-Notification-root", has_text="Software WebGL")
            note.wait_for(timeout=5000)
            note.get_by_role("button").click()
        except Exception:  # noqa: BLE001 - no toast on a real GPU
            pass
        return re.search(r"session\s+([0-9a-f]{8})", p.inner_text("body")).group(1)

    def idle(self, quiet_ms: int = 1200, timeout_s: float = 120.0):
        """Wait until the status line has not changed for ``quiet_ms``."""
        t0, last, since = time.time(), None, time.time()
        while time.time() - t0 < timeout_s:
            s = self.status()
            if s != last:
                last, since = s, time.time()
            elif (time.time() - since) * 1000 >= quiet_ms:
                return s
            time.sleep(0.1)
        return last

    def button(self, name: str):
        b = self.page.get_by_role("button", name=name, exact=True).first
        b.scroll_into_view_if_needed()
        return b

    def folder(self, title: str, open_: bool = True):
        loc = self.page.get_by_text(title, exact=True).first
        loc.scroll_into_view_if_needed()
        # A folder's title sits inside its bordered Paper: open when the Paper is taller.
        is_open = self.page.evaluate("(el) => el.parentElement.getBoundingClientRect().height > "
                                     "el.getBoundingClientRect().height + 30", loc.element_handle())
        return loc, is_open != open_

    def row_input(self, label: str):
        row = self.page.locator("label", has_text=label).first.locator(
            "xpath=ancestor::div[contains(@class,'Flex-root')][1]")
        return row.locator("input:not([type='hidden'])").first

    def fill(self, label: str, value):
        box = self.row_input(label)
        box.scroll_into_view_if_needed()

        def do():
            box.fill(str(value))
            box.press("Enter")
        return do

    def choose(self, label: str, option: str):
        box = self.row_input(label)
        box.scroll_into_view_if_needed()
        box.click()
        self.page.get_by_role("option", name=option, exact=True).first.click()

    def open_folder(self, title: str, name: str, probe_js: str = BODY_JS):
        loc, needs_click = self.folder(title, True)
        if needs_click:
            self.measure(name, loc.click, probe_js, 10_000)
            self.page.wait_for_timeout(300)

    def box(self, locator):
        b = locator.bounding_box()
        return None if b is None else {k: round(v) for k, v in b.items()}

    def shot(self, user: str, settle_ms: int = 1500):
        self.page.mouse.move(5, 5)
        self.page.wait_for_timeout(settle_ms)
        path = f"{self.prefix}_{user}_{self.w}x{self.h}.png"
        self.page.screenshot(path=path)
        print(f"{path}: {self.status().replace(chr(10), ' / ')}", flush=True)
        return path


# ---- the three journeys ---------------------------------------------------------------------
def visitor(t: Tour):
    p, ev = t.page, t.evidence
    p.goto(t.srv.url + "/")
    p.wait_for_function("() => [...document.querySelectorAll('.card img')].length > 0 && "
                        "[...document.querySelectorAll('.card img')].every(i => i.complete && i.naturalWidth > 0)",
                        timeout=60_000)
    p.wait_for_timeout(500)
    p.screenshot(path=f"{t.prefix}_landing_{t.w}x{t.h}.png")
    links = p.evaluate("() => [...document.querySelectorAll('a')].map(a => a.textContent.trim())")
    ev["landing: 'Open in explorer' buttons"] = sum(x == "Open in explorer" for x in links)
    card_links = p.evaluate("() => [...document.querySelectorAll('.card a')].map(a => a.textContent.trim())")
    ev["landing: scene buttons / distinct texts"] = [len(card_links), len(set(card_links))]
    ev["landing: links mentioning lesson/teach"] = [x for x in links if re.search("lesson|teach", x, re.I)]

    link = p.locator(".card a[data-scene]").first
    t0 = time.perf_counter()
    link.click()
    t.wait_ready()
    t.times["open scene (landing click -> status shown)"] = round((time.perf_counter() - t0) * 1000.0, 1)
    p.mouse.move(5, 5)
    p.wait_for_timeout(1000)
    ev["first view: status"] = t.status()
    ev["first view: teaching text shown (teaching mode on)"] = "teaching mode" in p.evaluate(BODY_JS).lower()
    plots = p.get_by_text("Plots", exact=True).first
    ev["first view: Plots folder title box (viewport height %d)" % t.h] = t.box(plots)
    ev["first view: timeline slider box"] = t.box(t.row_input("snapshot"))
    imgs = p.evaluate("() => [...document.querySelectorAll('img')].filter(i => i.offsetParent)"
                      ".slice(0, 3).map(i => [Math.round(i.getBoundingClientRect().width), "
                      "Math.round(i.getBoundingClientRect().height)])")
    ev["first view: first image sizes in the left panel (w, h px)"] = imgs
    step = t.button("Step")
    ys = [t.box(step)["y"]]
    for k in range(3):
        t.measure(f"Step #{k + 1}", step.click)
        t.idle(600)
        ys.append(t.box(t.button("Step"))["y"])
    ev["Step button y after each step (layout jump)"] = ys
    play = t.button("Play")
    t0 = time.perf_counter()
    t.measure("Play (first change)", play.click)
    try:
        p.wait_for_function("() => /phase done|run finished/.test(document.body.innerText)", polling=200, timeout=300_000)
        t.times["Play -> phase done"] = round((time.perf_counter() - t0) * 1000.0, 1)
    except Exception:  # noqa: BLE001
        t.times["Play -> phase done"] = None
        ev["Play: not done in 300 s"] = t.status()
    t.idle(1000)
    ev["converged: status"] = t.status()
    p.get_by_text(re.compile(r"^SG2Loc explorer · session")).first.evaluate("(e) => e.scrollIntoView({block: 'start'})")
    t.shot("visitor")
    # The top-down 2D map mode (RViz/AMCL style) of the converged cloud.
    td = t.button("Top-down map (2D)")
    t.measure("Top-down map (2D)", td.click, BODY_JS, 10_000)
    path = t.shot("visitor-topdown")
    if t.w == VIEWPORTS[0][0]:  # the map mode, under its own name (docs/explorer.md)
        Path(path).with_name(Path(t.prefix).name + "_topdown.png").write_bytes(Path(path).read_bytes())


def researcher(t: Tour):
    p, ev = t.page, t.evidence
    t0 = time.perf_counter()
    p.goto(t.srv.url + "/viewer/?scene=office&sequence=seq0&preset=teaching")
    sid = t.wait_ready()
    t.times["open viewer URL -> status shown"] = round((time.perf_counter() - t0) * 1000.0, 1)
    t.open_folder("Encoder", "open Encoder folder")
    hist = r"() => { const m = document.body.innerText.match(/encoder\.accuracy [^\n]*/); return m ? m[0] : ''; }"
    t.measure("encoder accuracy -> 0.3 (History shows it)", t.fill("encoder accuracy", 0.3), hist)
    ev["History after accuracy change"] = p.evaluate(hist)
    nf = t.button("Next frame")
    for k in range(3):
        t.measure(f"Next frame #{k + 1}", nf.click)
        t.idle(800)
    if t.w == VIEWPORTS[0][0]:  # the label grids with their object names and the legend
        g = p.get_by_text("rendered patch labels at the MLE").first
        g.evaluate("(e) => e.scrollIntoView({block: 'center'})")
        p.mouse.move(5, 5)
        p.wait_for_timeout(1000)
        p.screenshot(path=f"{t.prefix}_hover.png")
        ev["label grids: names drawn, legend entries"] = p.evaluate(
            "() => (document.body.innerText.match(/#\\d+/g) || []).length")
    # The inspector tab (left panel): pick the heaviest particle and inspect it.
    tab = p.get_by_role("tab", name="Inspector")
    t.measure("open Inspector tab", tab.click, BODY_JS, 10_000)
    t.choose("inspect", "particle")
    t.fill("particle (weight rank)", 1)()
    ib = p.get_by_role("button", name="Inspect", exact=True).first
    ib.scroll_into_view_if_needed()
    t.measure("Inspect particle #1", ib.click, BODY_JS, 30_000)
    t.idle(800)
    insp_before = p.evaluate(r"() => { const m = document.body.innerText.match(/[^\n]*step \d+[^\n]*/g); "
                             r"return m ? m.slice(0, 3) : []; }")
    ev["inspector lines mentioning 'step' after Inspect"] = insp_before
    # Scrub the timeline back (type into the slider's box, as the keyboard user would).
    t.open_folder("Timeline", "open Timeline folder", TIMELINE_JS)
    t.measure("scrub timeline to snapshot 2", t.fill("snapshot", 2), TIMELINE_JS)
    t.idle(800)
    ev["timeline after scrub"] = p.evaluate(TIMELINE_JS)
    ev["inspector lines mentioning 'step' after the scrub"] = p.evaluate(
        r"() => { const m = document.body.innerText.match(/[^\n]*step \d+[^\n]*/g); return m ? m.slice(0, 3) : []; }")
    # Drag the slider handle from its place to the right end (every value on the way is drawn).
    handle = t.row_input("snapshot").locator("xpath=ancestor::div[contains(@class,'Flex-root')][1]").get_by_role("slider")
    hb = handle.bounding_box()
    track = t.row_input("snapshot").locator("xpath=ancestor::div[contains(@class,'Flex-root')][1]").locator(
        ".mantine-Slider-track").first.bounding_box()
    if hb and track:
        before = p.evaluate(TIMELINE_JS)
        t0 = time.perf_counter()
        p.mouse.move(hb["x"] + hb["width"] / 2, hb["y"] + hb["height"] / 2)
        p.mouse.down()
        p.mouse.move(track["x"] + track["width"] - 1, hb["y"] + hb["height"] / 2, steps=12)
        p.mouse.up()
        try:
            p.wait_for_function(f"(b) => ({TIMELINE_JS})() !== b", arg=before, polling=50, timeout=30_000)
            t.times["drag timeline (first change)"] = round((time.perf_counter() - t0) * 1000.0, 1)
        except Exception:  # noqa: BLE001
            t.times["drag timeline (first change)"] = None
        t.idle(1500, 60)
        ev["timeline after drag"] = p.evaluate(TIMELINE_JS)
        t.times["drag timeline (until settled)"] = round((time.perf_counter() - t0) * 1000.0, 1)
    t.fill("snapshot", 2)()
    t.idle(800)
    t.shot("researcher")
    # The sequence change: does the encoder accuracy survive it?
    t.open_folder("Query", "open Query folder")
    acc_before = t.row_input("encoder accuracy").input_value()
    t.choose("sequence", "seq1")
    t.page.wait_for_timeout(300)
    t.idle(1500)
    ev["encoder accuracy box before/after changing the sequence"] = [acc_before,
                                                                      t.row_input("encoder accuracy").input_value()]
    ev["History after the sequence change"] = p.evaluate(hist)
    try:  # what the session itself runs with (the REST API), not what the box shows
        ev["session encoder.accuracy after the sequence change (REST)"] = t.srv.get(
            f"/api/sessions/{sid}/config")["encoder"]["accuracy"]
    except Exception as e:  # noqa: BLE001
        ev["session encoder.accuracy after the sequence change (REST)"] = f"{type(e).__name__}: {e}"


def teacher(t: Tour):
    p, ev = t.page, t.evidence
    p.goto(t.srv.url + "/viewer/?scene=office&sequence=seq0&preset=teaching")
    t.wait_ready()
    run_y = t.box(t.button("Step"))["y"]
    t.open_folder("Teaching", "open Teaching folder")
    cb = p.get_by_role("checkbox", name="teaching mode")
    cb.scroll_into_view_if_needed()
    if cb.is_checked():  # on by default for the sample scenes the lessons use
        ev["teaching mode on at open"] = True
    else:
        t.measure("teaching mode on (explanation shown)", cb.check, BODY_JS, 15_000)
    t.idle(800)
    t.choose("lesson", "σ too small → particle depletion")
    sl = t.button("Start lesson")
    t.measure("Start lesson (status changes)", sl.click, STATUS_JS, 60_000)
    t.idle(1500)
    lesson_box = t.box(p.get_by_text(re.compile(r"^Compare with the contrast")).first)
    ev["Run buttons y vs 'Compare with the contrast' y (panel scroll px)"] = [
        run_y, p.evaluate("(e) => e.getBoundingClientRect().y + "
                          "(e.closest('[class*=ScrollArea-viewport]') || document.scrollingElement).scrollTop",
                          t.button("Start lesson").element_handle()), lesson_box]
    nf = t.button("Next frame")
    for k in range(4):
        t.measure(f"Next frame #{k + 1}", nf.click, STATUS_JS, 60_000)
        t.idle(800)
    t.measure("Step (to the resample: teaching names the depletion)", t.button("Step").click, STATUS_JS, 60_000)
    t.idle(800)
    body = p.evaluate(BODY_JS)
    ev["teaching text: 'distinct particles survive'"] = re.findall(r"[^\n]*distinct particles? survives?[^\n]*", body)
    ev["teaching text: 'particle depletion' (the σ lesson must say it)"] = len(re.findall("particle depletion: the cloud", body))
    ev["status after lesson steps"] = t.status()
    ev["sigma box in lesson"] = t.row_input("σ likelihood").input_value() if p.locator(
        "label", has_text="σ likelihood").count() else None
    sl = p.get_by_text(re.compile(r"σ too small")).last
    sl.evaluate("(e) => e.scrollIntoView({block: 'center'})")
    t.shot("teacher")
    # Kidnap: teleport the query, then a pose estimate at the gizmo.
    t.open_folder("Kidnap and relocalize", "open Kidnap folder")
    t.choose("teleport to sequence", "seq2")
    tp = t.button("Teleport the query")
    t.measure("Teleport the query (status changes)", tp.click, STATUS_BLOCK_JS, 10_000)
    ev["status block after teleport"] = p.evaluate(STATUS_BLOCK_JS)
    t.measure("Teleport: any text changes", lambda: None, BODY_JS, 3_000)
    gz = p.get_by_role("checkbox", name="pose estimate gizmo")
    gz.scroll_into_view_if_needed()
    t.measure("pose estimate gizmo on (any text changes)", gz.check, BODY_JS, 5_000)
    sp = t.button("Set pose estimate at gizmo")
    t.measure("Set pose estimate at gizmo (status changes)", sp.click, STATUS_JS, 10_000)
    t.idle(1000)
    ev["status after kidnap"] = t.status()
    p.mouse.move(5, 5)
    p.wait_for_timeout(1500)
    p.screenshot(path=f"{t.prefix}_teacher-kidnap_{t.w}x{t.h}.png")


JOURNEYS = {"visitor": visitor, "researcher": researcher, "teacher": teacher}


def tour(prefix: str, write_shots: bool) -> dict:
    from playwright.sync_api import sync_playwright

    timings: dict = {}
    evidence: dict = {}
    errors: dict = {}
    with Server() as srv, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            for w, h in VIEWPORTS:
                key = f"{w}x{h}"
                timings[key], evidence[key] = {}, {}
                for user, fn in JOURNEYS.items():
                    ctx = browser.new_context(viewport={"width": w, "height": h})
                    page = ctx.new_page()
                    t = Tour(page, srv, prefix if write_shots else tempfile.mkdtemp(prefix="ux-tour-") + "/x",
                             (w, h))
                    try:
                        fn(t)
                    except Exception as e:  # noqa: BLE001 - record and go on with the next journey
                        errors[f"{key}/{user}"] = f"{type(e).__name__}: {str(e).splitlines()[0]}"
                        try:
                            page.screenshot(path=f"{t.prefix}_{user}-error_{w}x{h}.png")
                        except Exception:  # noqa: BLE001
                            pass
                    timings[key][user] = t.times
                    evidence[key][user] = {**t.evidence, "console errors": t.console[:10]}
                    ctx.close()
                    time.sleep(1.0)  # let the server close the session of the closed tab
        finally:
            browser.close()
    return {"timings": timings, "evidence": evidence, "errors": errors}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out-prefix", default="docs/img/ux_tour", help="screenshots: <prefix>_<user>_<W>x<H>.png")
    ap.add_argument("--json", default=None, help="write the timings and evidence here")
    ap.add_argument("--runs", type=int, default=2, help="tours to run (screenshots from the first); default 2")
    a = ap.parse_args(argv)
    if not Path(CHROMIUM).exists():
        print(f"ux_tour: error: {CHROMIUM} is missing (apt-get install chromium)", file=sys.stderr)
        return 2
    Path(a.out_prefix).parent.mkdir(parents=True, exist_ok=True)
    runs = []
    for r in range(a.runs):
        load0 = os.getloadavg()
        t0 = time.time()
        res = tour(a.out_prefix, write_shots=(r == 0))
        runs.append({"run": r + 1, "load_before": [round(x, 2) for x in load0],
                     "load_after": [round(x, 2) for x in os.getloadavg()], "wall_s": round(time.time() - t0, 1),
                     **res})
        print(json.dumps({"run": r + 1, "timings": res["timings"], "errors": res["errors"]}, indent=1,
                         ensure_ascii=False), flush=True)
        write_json(a.json, runs)  # after every run: a long tour cut short keeps what it has
    return 0 if not any(r["errors"] for r in runs) else 1


def write_json(path, runs) -> None:
    if not path:
        return
    out = {"note": "click -> visible change in ms (a DOM text polled every 50 ms; null: no change within the "
                   "step's timeout); headless Chromium with SwiftShader on a shared 2-vCPU machine, so noisy; "
                   "load = os.getloadavg() (1, 5, 15 min)",
           "cpus": os.cpu_count(), "runs": runs}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=1, ensure_ascii=False) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())

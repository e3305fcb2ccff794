"""The broken-input corpus (tests/broken_corpus.py) through the CLI, the loaders and the API.

Each broken input gives one clear error: the CLI exits 2 with one line naming the file/field,
the API answers 4xx with a one-line JSON detail, the viewer shows a notification; never a
traceback, never a hang, never a half-written output file.
"""

from __future__ import annotations

import asyncio
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from app.server import BackgroundServer, encode_open
from sg2loc.io.atomic import TMP_PREFIX, atomic_open, write_text
from sg2loc.cli import main
from sg2loc.io.recording import read_recording

from broken_corpus import CASES, DATA, RECORDINGS, build_corpus
from conftest import build_tiny_root, tiny_learned_options

BY_NAME = {c.name: c for c in CASES}
PROGRESS = re.compile(r"^\s*round \d+/\d+ stride")  # tqdm bars on stderr


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    tiny = build_tiny_root(tmp_path_factory.mktemp("tiny"))
    return build_corpus(tmp_path_factory.mktemp("broken"), tiny)


def test_corpus_is_large_and_varied(corpus):
    broken = [c for c in CASES if c.expect]
    assert len(broken) >= 20
    assert len({c.name for c in CASES}) == len(CASES)
    assert sum(c.mutate is not None for c in CASES) >= 30  # broken files on disk, not just flags
    assert all((corpus / c.name).is_dir() for c in CASES if c.mutate is not None)


def _error_lines(err: str) -> list[str]:
    return [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not PROGRESS.match(ln)]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_cli_one_line_and_no_output(case, corpus, tmp_path, capsys):
    out_json, out_rec = tmp_path / "out" / "r.json", tmp_path / "out" / "r.sg2rec"
    rc = main(case.cli_args(corpus) + ["--json", str(out_json), "--record", str(out_rec)])
    err = capsys.readouterr().err
    lines = _error_lines(err)
    if not case.expect:  # inputs that are odd but valid: they localize
        assert rc == 0, err
        assert out_json.is_file() and out_rec.is_file()
        return
    assert rc == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("sg2loc: error: "), lines
    assert case.expect in lines[0], lines[0]
    assert not out_json.exists() and not out_rec.exists()  # nothing half-written
    assert not list(tmp_path.rglob(TMP_PREFIX + "*"))


@pytest.mark.parametrize("name", ["meshes_truncated", "pose_nan", "intrinsics_zero_focal", "particles_1e9"])
def test_cli_subprocess_exit_code(name, corpus):
    """The real process: exit code 2, one stderr line, no traceback, and it does not hang."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    env.pop("SG2LOC_DEBUG", None)
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "sg2loc.cli"] + BY_NAME[name].cli_args(corpus),
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 2, p.stderr
    lines = _error_lines(p.stderr)
    assert len(lines) == 1 and BY_NAME[name].expect in lines[0] and "Traceback" not in p.stderr, p.stderr
    assert time.monotonic() - t0 < 120


def test_scene_folder_and_name_agree(corpus, capsys):
    """--scene accepts a folder path or a name with --root; both give the same one-line error."""
    case = BY_NAME["pose_not_orthonormal"]
    assert main(case.cli_args(corpus)) == 2
    by_path = capsys.readouterr().err.strip()
    argv = ["--root", str(corpus), "localize", "--scene", case.name] + case.cli_args(corpus)[3:]
    assert main(argv) == 2
    by_name = capsys.readouterr().err.strip()
    assert by_path == by_name and case.expect in by_name
    # render takes a scene folder too
    assert main(["render", "--scene", str(corpus / "rgb_wrong_size"), "--sequence", "walk", "--frame", "1",
                 "--out", str(corpus / "x.png")]) == 2
    assert "image is 160x90" in capsys.readouterr().err and not (corpus / "x.png").exists()


@pytest.mark.parametrize("name,what,expect", RECORDINGS, ids=[r[0] for r in RECORDINGS])
def test_broken_recordings(name, what, expect):
    with pytest.raises(ValueError, match=expect) as e:
        read_recording(DATA / name)
    assert "\n" not in str(e.value) and name in str(e.value)


# ---- atomic writes --------------------------------------------------------------------------
def test_atomic_write_keeps_old_content_on_failure(tmp_path):
    target = tmp_path / "results.json"
    write_text(target, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_open(target, "w") as f:
            f.write("half of the new conte")
            raise RuntimeError("killed mid-write")
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    write_text(target, "new\n")
    assert target.read_text() == "new\n" and oct(target.stat().st_mode & 0o777) != "0o600"


def test_render_to_bad_suffix_is_one_line(corpus, tmp_path, capsys):
    out = tmp_path / "picture.txt"
    rc = main(["--root", str(corpus), "render", "--scene", "tiny", "--sequence", "walk", "--out", str(out)])
    assert rc == 2 and "cannot write an image with suffix '.txt'" in capsys.readouterr().err
    assert not out.exists()


# ---- the API and the viewer ------------------------------------------------------------------
@pytest.fixture(scope="module")
def srv(corpus):
    with BackgroundServer(root=corpus, scene="tiny", max_sessions=2, idle_timeout_s=None, learned=tiny_learned_options()) as s:
        yield s


@pytest.fixture(scope="module")
def http(srv):
    with httpx.Client(base_url=srv.url, timeout=120) as c:
        yield c


API_CASES = [c for c in CASES if c.api is not None]


@pytest.mark.parametrize("case", API_CASES, ids=[c.name for c in API_CASES])
def test_api_one_line_4xx(case, http):
    r = http.post("/api/sessions", json=case.api_body())
    if not case.expect:
        assert r.status_code == 201, r.text
        assert http.delete(f"/api/sessions/{r.json()['id']}").status_code == 200
        return
    assert 400 <= r.status_code < 500, r.text
    if case.api_status is not None:
        assert r.status_code == case.api_status, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str) and "\n" not in detail and "Traceback" not in detail
    if r.status_code != 422:  # pydantic's own wording for schema limits
        assert (case.api_expect or case.expect) in detail, detail
    assert http.get("/api/health").json()["sessions"] == 0  # nothing half-created


def test_api_lists_good_scenes_despite_broken_ones(http):
    r = http.get("/api/scenes")
    assert r.status_code == 200
    names = {s["name"] for s in r.json()}
    assert "tiny" in names and "graph_truncated" not in names and "meshes_empty" not in names
    assert "one_object" in names  # odd but valid
    r = http.get("/api/scenes/vertices_nan")
    assert r.status_code == 400 and "vertices must be finite" in r.json()["detail"]


@pytest.mark.parametrize("scene", ["../tiny", "..", "/etc/passwd", "tiny/../tiny", "tiny/map", "~", "tiny\x00"])
def test_api_refuses_paths_as_scene_names(http, scene):
    r = http.post("/api/sessions", json={"scene": scene, "preset": "ci"})
    assert r.status_code in (404, 422), r.text
    assert "unknown scene" in r.json()["detail"] or r.status_code == 422


@pytest.mark.parametrize("path", ["/api/scenes/..%2F..%2Fetc%2Fpasswd", "/api/scenes/%2e%2e/thumbnail.png",
                                  "/static/../pyproject.toml", "/static/%2e%2e/pyproject.toml",
                                  "/static/..%2f..%2fpyproject.toml", "/viewer/o/..%2f..%2f/"])
def test_path_traversal_is_refused(http, path):
    r = http.get(path)
    assert r.status_code in (400, 404), (path, r.status_code)
    assert "[project]" not in r.text and "root:" not in r.text


def test_body_size_cap(srv, http):
    big = b'{"scene": "tiny", "preset": "' + b"x" * (2 << 20) + b'"}'
    r = http.post("/api/sessions", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "request body too large" in r.json()["detail"]

    def chunks():  # no Content-Length: the cap counts the streamed bytes
        yield b'{"scene": "tiny", "preset": "'
        for _ in range(40):
            yield b"y" * 65536
        yield b'"}'

    r = http.post("/api/sessions", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "request body too large" in r.json()["detail"]
    assert http.get("/api/health").json()["ok"]


def test_viewer_link_to_broken_scene_notifies(srv, http):
    """A viewer link to a broken scene opens the default scene and shows a notification."""
    from viser_client import ViewerClient, wait_for

    ex = srv.explorer
    token = encode_open({"scene": "pose_nan", "length": 3, "preset": "ci"})

    async def visit():
        async with ViewerClient(srv.url, f"/viewer/o/{token}"):
            v = await wait_for(lambda: next((v for v in list(ex.viewers.values()) if v.notices), None), 60)
            return (v.session.spec.scene, list(v.notices)) if v else (None, [])

    scene, notices = asyncio.run(visit())
    assert scene == "tiny", notices
    assert any("Could not open the link" in t and "pose has NaN or infinite entries" in b for t, b in notices), notices
    deadline = time.monotonic() + 20
    while http.get("/api/health").json()["sessions"] and time.monotonic() < deadline:
        time.sleep(0.1)  # the tab closed: its session goes
    assert http.get("/api/health").json()["sessions"] == 0

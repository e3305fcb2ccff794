"""Regression tests for fixes of the authors' code that had none, and the checks that keep
docs/reference.md true: every test it names exists, and nothing in the repository cites a
document outside it."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from sg2loc.io.datasets.importers import face_majority, pose_is_valid
from sg2loc.core.geometry import Intrinsics, ray_bundle
from sg2loc.core.observation import _cell_average

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "docs" / "reference.md"


def test_a_face_takes_the_label_most_of_its_vertices_share():
    """B12: the authors' code labels a triangle by its first vertex (5 for the first face)."""
    faces = np.array([[0, 1, 2], [1, 2, 3], [0, 1, 4]])
    ids = np.array([5, 7, 7, 5, 9])
    assert face_majority(faces, ids).tolist() == [7, 7, 0]


def test_pose_check_rejects_a_scaled_rotation_with_det_one():
    """B15: the authors' check tests the determinant only, so diag(2, 0.5, 1) passes there."""
    T = np.eye(4)
    assert pose_is_valid(T)
    T[:3, :3] = np.diag([2.0, 0.5, 1.0])
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0) and not pose_is_valid(T)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, 1.0, -1.0])  # orthonormal, but a reflection
    assert not pose_is_valid(T)


def test_query_colour_is_area_averaged_onto_the_ray_cells():
    """B13: one bright column in every 8 reads 1/8 on every 8-pixel ray cell; a bilinear
    downsampling without antialiasing (the authors') reads the cell centre's columns: 0."""
    K = Intrinsics(100, 100, 63.5, 31.5, 128, 64)
    b = ray_bundle(K, 8, (1, 1))
    _, xx = np.mgrid[0:64, 0:128]
    img = (xx % 8 == 0).astype(np.float32)[..., None]
    cells = _cell_average(img, b)
    assert cells.shape == (b.rows, b.cols, 1)
    assert np.allclose(cells, 1 / 8, atol=1e-6)


def _named_tests(text: str) -> list[tuple[str, str]]:
    return sorted(set(re.findall(r"(tests/test_\w+\.py)::(test_\w+)", text)))


def test_every_test_docs_reference_names_exists():
    named = _named_tests(REFERENCE.read_text(encoding="utf-8"))
    assert len(named) >= 25
    missing = []
    for path, name in named:
        tree = ast.parse((ROOT / path).read_text(encoding="utf-8"))
        if name not in {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}:
            missing.append(f"{path}::{name}")
    assert not missing, missing


# "spec/x.md", "spec §3", "§ 6.18", "reference bug 9.4", "bug 9.15", "../shared/spec"
OUTSIDE_CITATION = re.compile(r"\bspec/|\bspec\s*§|§\s*\d|\bbugs?\s+\d+\.\d+|\.\./shared/spec")
SCANNED = ("sg2loc", "app", "tests", "docs", "benchmarks", "static", "README.md", ".ci")
SUFFIXES = {".py", ".md", ".js", ".html", ".css", ".toml", ".sh", ""}


def outside_citations(root: Path = ROOT) -> list[str]:
    """`path:line: text` of every citation of a document outside the repository."""
    out = []
    for top in SCANNED:
        base = root / top
        files = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file())
        for path in files:
            if path.suffix not in SUFFIXES or "__pycache__" in path.parts or path == Path(__file__).resolve():
                continue
            try:
                text = path.read_text(encoding="utf-8")
            except (UnicodeDecodeError, OSError):
                continue
            lines = text.splitlines()
            # a citation may be wrapped over two lines ("reference bug\n9.8"): match the lines
            # joined by single spaces, each without its indentation and comment "#"
            parts = [re.sub(r"^\s*(?:#\s*)?", "", x).rstrip() for x in lines]
            starts = np.cumsum([0] + [len(x) + 1 for x in parts])
            for m in OUTSIDE_CITATION.finditer(" ".join(parts)):
                i = int(np.searchsorted(starts, m.start(), side="right"))
                out.append(f"{path.relative_to(root)}:{i}: {lines[i - 1].strip()[:120]}")
    return out


def test_nothing_cites_documents_outside_the_repository():
    found = outside_citations()
    assert not found, "cite docs/reference.md or another docs/ file instead:\n" + "\n".join(found)


@pytest.mark.parametrize("line, hit", [
    ("Background: `spec/performance.md`", True), ("(spec §10)", True), ("reference bug 9.14", True),
    ("bugs 9.2 and 9.3", True), ("(docs/reference.md, B4)", False), ("spec = I.SequenceSpec(", False),
    ("paper Sec. 3.5", False), ("../shared/realdata", False),
])
def test_the_citation_pattern(line, hit):
    assert bool(OUTSIDE_CITATION.search(line)) is hit


def test_a_citation_wrapped_over_two_lines_is_found(tmp_path):
    (tmp_path / "sg2loc").mkdir()
    (tmp_path / "sg2loc" / "a.py").write_text('x = 1\n"""frame 0 is scored (reference bug\n9.8)."""\n# see spec\n# §3\n')
    assert [c.split(": ")[0] for c in outside_citations(tmp_path)] == ["sg2loc/a.py:2", "sg2loc/a.py:4"]

"""The broken-input corpus: every kind of bad input a demo server or a user can hand sg2loc.

``build_corpus(out)`` writes, under ``out``, one native scene folder per broken case (a copy of
the tiny test room with one thing broken: a truncated file, a NaN pose, a zero focal length, an
object with no faces, ...) plus the intact ``tiny`` scene for the argument cases (σ ≤ 0,
particle counts of 0 and 10^9, strides, lengths, presets). The fixed files in
``tests/data/broken/`` (empty and truncated npz/JSON, broken recordings) are copied in where a
case needs them. ``CASES`` says, per case, what is broken, the CLI arguments and REST body that
meet it, and the text the one-line error must contain.

Run ``python tests/broken_corpus.py OUT`` to write the corpus to a folder and look at it.
"""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
DATA = HERE / "data" / "broken"
SEQ = "walk"  #: the tiny root's sequence (conftest.build_tiny_root)

#: CLI arguments that localize a case's scene through its folder (``--scene DIR``).
LOCALIZE = ["localize", "--length", "3", "--preset", "ci", "--set", "refine.enabled=false",
            "--encoder", "simulated"]  # broken tiny maps ship no learned encoder: the oracle, by name
#: REST body that opens a session on a case's scene.
API_BODY = {"length": 3, "preset": "ci", "overrides": {"refine.enabled": False}}


@dataclass
class Case:
    name: str  #: also the scene folder's name in the corpus
    what: str  #: the broken input, in words (the report's table)
    expect: str  #: text the one-line error must contain ("" = it must succeed)
    mutate: Callable[[Path], None] | None = None  #: breaks the copied scene folder (None: intact tiny)
    argv: list[str] = field(default_factory=list)  #: extra CLI args (after LOCALIZE)
    api: dict | None = field(default_factory=dict)  #: REST body changes; None = no API form
    api_status: int | None = None  #: expected HTTP status (None: any 4xx)
    scene: str | None = None  #: the scene the case runs on (default: its own folder)
    api_expect: str | None = None  #: the API's wording, where it differs from the CLI's

    def cli_args(self, root: Path) -> list[str]:
        scene = root / (self.scene or self.name)
        return [LOCALIZE[0], "--scene", str(scene)] + LOCALIZE[1:] + self.argv

    def api_body(self) -> dict:
        body = {"scene": self.scene or self.name, **json.loads(json.dumps(API_BODY))}
        for k, v in (self.api or {}).items():
            if k == "overrides":
                body["overrides"].update(v)
            else:
                body[k] = v
        return body


# ---- helpers that break one file ------------------------------------------------------------
def _map(d: Path) -> Path:
    return d / "map"


def _seq(d: Path) -> Path:
    return d / "sequences" / SEQ


def _copy_data(name: str, dest: Path) -> None:
    shutil.copyfile(DATA / name, dest)


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _edit_graph(d: Path, fn: Callable[[dict], None]) -> None:
    p = _map(d) / "graph.json"
    g = json.loads(p.read_text())
    fn(g)
    p.write_text(json.dumps(g))


def _edit_npz(path: Path, fn: Callable[[dict], None]) -> None:
    with np.load(path) as z:
        arrays = {k: z[k].copy() for k in z.files}
    fn(arrays)
    np.savez(path, **arrays)


def _edit_poses(path: Path, line: int, fn: Callable[[list[str]], list[str]]) -> None:
    lines = path.read_text().splitlines()
    lines[line] = " ".join(fn(lines[line].split()))
    path.write_text("\n".join(lines) + "\n")


def _no_faces(arrays: dict) -> None:
    """Object 7 (the chair, index 7) loses all its faces."""
    foff = arrays["face_offsets"]
    k = 7
    n = int(foff[k + 1] - foff[k])
    arrays["faces"] = np.delete(arrays["faces"], np.s_[foff[k]:foff[k + 1]], axis=0)
    arrays["face_offsets"] = np.concatenate([foff[:k + 1], foff[k + 1:] - n])


def _one_object(d: Path) -> None:
    """Keep only the floor (object index 0)."""
    def g(gr):
        gr["objects"] = gr["objects"][:1]
        gr["edges"] = []
    _edit_graph(d, g)

    def m(a):
        nv, nf = int(a["vertex_offsets"][1]), int(a["face_offsets"][1])
        a["vertices"], a["colors"], a["faces"] = a["vertices"][:nv], a["colors"][:nv], a["faces"][:nf]
        a["vertex_offsets"], a["face_offsets"] = a["vertex_offsets"][:2], a["face_offsets"][:2]
    _edit_npz(_map(d) / "meshes.npz", m)


def _intrinsics(d: Path, fn: Callable[[dict], None]) -> None:
    p = _seq(d) / "intrinsics.json"
    j = json.loads(p.read_text())
    fn(j)
    p.write_text(json.dumps(j))


def _resize_image(path: Path, size: tuple[int, int]) -> None:
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), cv2.resize(a, size, interpolation=cv2.INTER_NEAREST))


def _labels_unknown(d: Path) -> None:
    for p in sorted((_seq(d) / "labels").glob("*.png")):
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.uint16)
        a[a == 11] = 777  # the chair becomes an object the map does not have
        cv2.imwrite(str(p), a)


def _set(key, value):
    return lambda g: g.__setitem__(key, value)


CASES: list[Case] = [
    # -- the map: graph.json, meshes.npz, embeddings.npz
    Case("graph_truncated", "graph.json cut in half", "graph.json: not readable JSON",
         lambda d: _truncate(_map(d) / "graph.json")),
    Case("graph_empty", "graph.json empty (0 bytes)", "graph.json: not readable JSON",
         lambda d: _copy_data("empty.json", _map(d) / "graph.json")),
    Case("graph_not_a_scene", "graph.json is valid JSON but not a scene graph", "not an sg2loc scene graph",
         lambda d: (_map(d) / "graph.json").write_text('["hello"]')),
    Case("meshes_truncated", "meshes.npz truncated (first 300 bytes)", "meshes.npz: unreadable scene file",
         lambda d: _copy_data("truncated.npz", _map(d) / "meshes.npz")),
    Case("meshes_empty", "meshes.npz empty (0 bytes)", "meshes.npz: unreadable scene file",
         lambda d: _copy_data("empty.npz", _map(d) / "meshes.npz")),
    Case("meshes_missing", "meshes.npz deleted", "meshes.npz is missing",
         lambda d: (_map(d) / "meshes.npz").unlink()),
    Case("embeddings_empty", "embeddings.npz empty (0 bytes)", "embeddings.npz: unreadable scene file",
         lambda d: _copy_data("empty.npz", _map(d) / "embeddings.npz")),
    Case("meshes_missing_array", "meshes.npz without its faces array", "array 'faces' is missing",
         lambda d: _edit_npz(_map(d) / "meshes.npz", lambda a: a.pop("faces"))),
    Case("vertices_nan", "a NaN vertex", "vertices must be finite",
         lambda d: _edit_npz(_map(d) / "meshes.npz", lambda a: a["vertices"].__setitem__((3, 1), np.nan))),
    Case("vertices_wrong_shape", "vertices stored as (V, 2)", "vertices and faces must be (V, 3) and (F, 3)",
         lambda d: _edit_npz(_map(d) / "meshes.npz", lambda a: a.__setitem__("vertices", a["vertices"][:, :2].copy()))),
    Case("object_no_faces", "an object (the chair) with no faces", "object 11 (chair) has no faces",
         lambda d: _edit_npz(_map(d) / "meshes.npz", _no_faces)),
    Case("face_index_out_of_range", "a face index past its object's vertices", "face indices outside",
         lambda d: _edit_npz(_map(d) / "meshes.npz", lambda a: a["faces"].__setitem__((0, 0), 10 ** 6))),
    Case("offsets_wrong_length", "vertex_offsets one entry short", "vertex_offsets must have one entry per object",
         lambda d: _edit_npz(_map(d) / "meshes.npz", lambda a: a.__setitem__("vertex_offsets", a["vertex_offsets"][:-1]))),
    Case("duplicate_ids", "two objects with instance id 10", "instance_id 10 is a duplicate id",
         lambda d: _edit_graph(d, lambda g: g["objects"][7].__setitem__("instance_id", 10))),
    Case("edge_unknown_object", "an edge to object 999, which does not exist", "names unknown object 999",
         lambda d: _edit_graph(d, lambda g: g["edges"].append({"source": 10, "target": 999, "relation": "next to"}))),
    Case("missing_embedding", "no embedding for object 12", "no embedding for object 12",
         lambda d: _edit_npz(_map(d) / "embeddings.npz", lambda a: a.update(
             instance_ids=a["instance_ids"][a["instance_ids"] != 12],
             embeddings=a["embeddings"][a["instance_ids"] != 12]))),
    Case("embeddings_inf", "an infinite embedding entry", "embeddings finite",
         lambda d: _edit_npz(_map(d) / "embeddings.npz", lambda a: a["embeddings"].__setitem__((0, 0), np.inf))),
    Case("bounds_inverted", "bounds_min above bounds_max", "bounds_max must exceed bounds_min",
         lambda d: _edit_graph(d, _set("bounds_min", [5.0, 0.0, 0.0]))),
    Case("bounds_nan", "bounds_max with a NaN (written as NaN in JSON)", "bounds_max must be three finite numbers",
         lambda d: _edit_graph(d, _set("bounds_max", [float("nan"), 3.0, 2.6]))),
    Case("bounds_huge", "a 10,000 km room (10^9 initial particles)", "a scene may span at most 1000 m",
         lambda d: _edit_graph(d, _set("bounds_max", [1e7, 1e7, 2.6]))),
    Case("one_object", "a scene with one object (only the floor)", "",
         _one_object, argv=["--set", "observation.lambda_rgb=0"]),
    # -- the query sequence
    Case("no_sequences", "a scene with no query sequences", "has no query sequences",
         lambda d: shutil.rmtree(d / "sequences")),
    Case("intrinsics_truncated", "intrinsics.json cut in half", "intrinsics.json: not readable JSON",
         lambda d: _truncate(_seq(d) / "intrinsics.json")),
    Case("intrinsics_zero_focal", "fx = 0", "focal lengths must be > 0",
         lambda d: _intrinsics(d, lambda j: j["rgb"].__setitem__("fx", 0.0))),
    Case("intrinsics_missing_field", "intrinsics without a height", "intrinsics: height is missing",
         lambda d: _intrinsics(d, lambda j: j["depth"].pop("height"))),
    Case("depth_scale_zero", "depth_scale = 0", "depth_scale must be a number > 0",
         lambda d: _intrinsics(d, lambda j: j.__setitem__("depth_scale", 0))),
    Case("pose_nan", "a NaN in a ground-truth pose", "poses_gt.txt:3: pose has NaN or infinite entries",
         lambda d: _edit_poses(_seq(d) / "poses_gt.txt", 2, lambda p: p[:4] + ["nan"] + p[5:])),
    Case("pose_inf", "an inf in an odometry pose", "odometry.txt:2: pose has NaN or infinite entries",
         lambda d: _edit_poses(_seq(d) / "odometry.txt", 1, lambda p: p[:2] + ["inf"] + p[3:])),
    Case("pose_not_orthonormal", "a rotation scaled by 1.2", "pose rotation is not orthonormal",
         lambda d: _edit_poses(_seq(d) / "poses_gt.txt", 0, lambda p: [p[0]] + [
             f"{float(x) * (1.2 if (i % 4 != 3 and i < 12) else 1.0):.6f}" for i, x in enumerate(p[1:])])),
    Case("pose_bad_last_row", "a pose whose last row is 0 0 1 1", "last row must be 0 0 0 1",
         lambda d: _edit_poses(_seq(d) / "poses_gt.txt", 1, lambda p: p[:15] + ["1.0", "1.0"])),
    Case("pose_short_line", "a pose line with 12 numbers (3x4)", "expected an id and 16 numbers, got 13 fields",
         lambda d: _edit_poses(_seq(d) / "odometry.txt", 4, lambda p: p[:13])),
    Case("pose_duplicate_frame", "frame 000001 listed twice", "frame id '000001' appears twice",
         lambda d: _edit_poses(_seq(d) / "odometry.txt", 2, lambda p: ["000001"] + p[1:])),
    Case("poses_frames_differ", "poses_gt.txt and odometry.txt list different frames", "list different frames",
         lambda d: _edit_poses(_seq(d) / "poses_gt.txt", 5, lambda p: ["000099"] + p[1:])),
    Case("odometry_empty", "odometry.txt empty: a sequence of 0 frames", "the sequence has no frames",
         lambda d: (_seq(d) / "odometry.txt").write_text("")),
    Case("frame_missing", "frame 000002's RGB image deleted", "rgb/000002.jpg: missing or unreadable image",
         lambda d: (_seq(d) / "rgb" / "000002.jpg").unlink()),
    Case("rgb_wrong_size", "an RGB image of 160x90 where intrinsics say 320x180",
         "000001.jpg: image is 160x90, intrinsics.json says 320x180",
         lambda d: _resize_image(_seq(d) / "rgb" / "000001.jpg", (160, 90))),
    Case("depth_wrong_size", "a depth image of 100x50 for a 320x180 depth camera",
         "000002.png: depth is 100x50, its intrinsics say 320x180",
         lambda d: _resize_image(_seq(d) / "depth" / "000002.png", (100, 50))),
    Case("depth_8bit", "a depth image stored as 8-bit", "depth must be 16-bit",
         lambda d: cv2.imwrite(str(_seq(d) / "depth" / "000000.png"), np.zeros((180, 320), np.uint8))),
    Case("labels_wrong_size", "a label image of 32x18", "000000.png: labels are 32x18, the RGB image is 320x180",
         lambda d: _resize_image(_seq(d) / "labels" / "000000.png", (32, 18))),
    Case("labels_truncated", "a truncated label PNG", "000001.png: missing or unreadable labels image",
         lambda d: _truncate(_seq(d) / "labels" / "000001.png", 0.3)),
    Case("labels_unknown_objects", "labels naming object 777, which the map does not have", "",
         _labels_unknown),
    # -- arguments and settings (on the intact scene)
    Case("length_0", "--length 0 (sequence length 0)", "cannot take 0 from frame 0", scene="tiny",
         argv=["--length", "0"], api={"length": 0}, api_status=422),
    Case("length_1", "--length 1 (a one-frame window)", "", scene="tiny", argv=["--length", "1"], api={"length": 1}),
    Case("length_too_long", "--length 99 on a 6-frame sequence", "has 6 frames; cannot take 99 from frame 0",
         scene="tiny", argv=["--length", "99"], api={"length": 99}, api_status=400),
    Case("start_past_end", "--start 6 on a 6-frame sequence", "cannot take", scene="tiny",
         argv=["--start", "6", "--length", "1"], api={"start": 6, "length": 1}, api_status=400,
         api_expect="start 6 is outside tiny/walk"),
    Case("particles_0", "resample.min_particles = 0", "need 1 <= min_particles <= max_particles", scene="tiny",
         argv=["--set", "resample.min_particles=0"], api={"overrides": {"resample.min_particles": 0}}, api_status=400),
    Case("particles_1e9", "resample.max_particles = 10^9", "resample.max_particles must be <= 200000", scene="tiny",
         argv=["--set", "resample.max_particles=1000000000"],
         api={"overrides": {"resample.max_particles": 10 ** 9}}, api_status=400),
    Case("fixed_particles_1e9", "resample.fixed_particles = 10^9", "resample.fixed_particles must be <= 200000",
         scene="tiny", argv=["--set", "resample.adaptive=false", "--set", "resample.fixed_particles=1000000000"],
         api={"overrides": {"resample.fixed_particles": 10 ** 9}}, api_status=400),
    Case("init_grid_huge", "init.cell_size 0.02 m with 1000 samples per cell (10^8 particles)",
         "the initial grid would hold", scene="tiny",
         argv=["--set", "init.cell_size=0.02", "--set", "init.samples_per_cell=1000"],
         api={"overrides": {"init.cell_size": 0.02, "init.samples_per_cell": 1000}}, api_status=409),
    Case("sigma_0", "observation.sigma = 0", "observation.sigma must be > 0", scene="tiny",
         argv=["--set", "observation.sigma=0"], api={"overrides": {"observation.sigma": 0}}, api_status=400),
    Case("sigma_negative", "observation.sigma = -0.5", "observation.sigma must be > 0", scene="tiny",
         argv=["--set", "observation.sigma=-0.5"], api={"overrides": {"observation.sigma": -0.5}}, api_status=400),
    Case("sigma_inf", "observation.sigma = inf", "observation.sigma", scene="tiny",
         argv=["--set", "observation.sigma=inf"], api={"overrides": {"observation.sigma": "inf"}}, api_status=400),
    Case("weight_negative", "observation.lambda_depth = -1", "score weights must be >= 0", scene="tiny",
         argv=["--set", "observation.lambda_depth=-1"], api={"overrides": {"observation.lambda_depth": -1}},
         api_status=400),
    Case("stride_0", "rounds.strides = 0", "rounds.strides must be >= 1", scene="tiny",
         argv=["--set", "rounds.strides=0"], api={"overrides": {"rounds.strides": [0]}}, api_status=400),
    Case("stride_larger_than_image", "rounds.strides = 1000 on a 320x180 image",
         "stride 1000 is larger than the 320x180 image", scene="tiny",
         argv=["--set", "rounds.strides=1000"], api={"overrides": {"rounds.strides": [1000]}}, api_status=400),
    Case("unknown_preset", "--preset fastest", "unknown preset 'fastest'", scene="tiny",
         argv=["--preset", "fastest"], api={"preset": "fastest"}, api_status=400),
    Case("unknown_setting", "--set observation.sigmaa=1", "unknown setting 'observation.sigmaa'", scene="tiny",
         argv=["--set", "observation.sigmaa=1"], api={"overrides": {"observation.sigmaa": 1}}, api_status=400),
]

#: Recordings that ``sg2loc.io.recording.read_recording`` must refuse in one line.
RECORDINGS = [
    ("recording_empty.sg2rec", "an empty recording (0 bytes)", "unreadable recording"),
    ("recording_truncated.sg2rec", "a recording cut off mid-write", "unreadable recording"),
    ("recording_not_a_recording.sg2rec", "a zip whose meta.json is not a recording", "not an sg2loc recording"),
]


def build_corpus(out: Path, tiny_root: Path) -> Path:
    """Write the corpus under ``out``: ``tiny`` (intact) and one broken scene per case."""
    out = Path(out)
    shutil.copytree(Path(tiny_root) / "tiny", out / "tiny", dirs_exist_ok=True)
    for c in CASES:
        if c.mutate is None:
            continue
        d = out / c.name
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(Path(tiny_root) / "tiny", d)
        c.mutate(d)
    return out


if __name__ == "__main__":  # python tests/broken_corpus.py OUT
    sys.path.insert(0, str(HERE))
    import tempfile

    from conftest import build_tiny_root

    with tempfile.TemporaryDirectory() as tmp:
        print(build_corpus(Path(sys.argv[1]), build_tiny_root(Path(tmp))))

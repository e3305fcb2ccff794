"""The map: coarse object meshes (coloured by instance, class or RGB) and the scene graph
(objects as labelled spheres above them, relations as lines)."""

from __future__ import annotations

import io
import json
import struct

import numpy as np

from sg2loc.core.scene import STRUCTURE_LABELS, SceneGraph

from .common import class_color, instance_color

COLOR_MODES = ("instance", "class", "RGB")
WALL_MODES = ("translucent", "solid", "hidden")
WALL_OPACITY = 0.35
RELATION_COLORS = {"standing on": (120, 120, 120), "next to": (230, 150, 30), "same class": (160, 60, 200)}
NODE_LIFT = 0.3  #: graph nodes float this far above their object's top (m)


def glb_nonmetal(glb: bytes, roughness: float = 0.9) -> bytes:
    """Give a trimesh GLB a non-metallic material (glTF's default is metal: black or grey)."""
    magic, ver, _ = struct.unpack("<4sII", glb[:12])
    jlen, _ = struct.unpack("<II", glb[12:20])
    doc = json.loads(glb[20:20 + jlen])
    rest = glb[20 + jlen:]
    doc.setdefault("materials", []).append({"pbrMetallicRoughness": {
        "baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0.0, "roughnessFactor": roughness}})
    for m in doc.get("meshes", []):
        for p in m["primitives"]:
            p.setdefault("material", len(doc["materials"]) - 1)
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + rest
    return struct.pack("<4sII", magic, ver, 12 + len(body)) + body


def object_rgb(obj) -> tuple[tuple[int, int, int], bool]:
    """(mean colour, True if the object's vertex colours are (nearly) uniform)."""
    c = np.asarray(obj.colors, np.float64).reshape(-1, 3)
    if len(c) == 0:
        return (160, 160, 160), True
    mean = tuple(int(round(v)) for v in c.mean(0))
    return mean, bool(np.ptp(c, axis=0).max() <= 6)


def graph_layout(graph: SceneGraph) -> tuple[dict[int, np.ndarray], list[tuple[int, int, str]]]:
    """Node positions (instance id -> (3,)) for non-structural objects, and the drawn edges
    (between drawn nodes; "standing on" the floor is implied and not drawn)."""
    pos = {}
    for o in graph.objects:
        if o.label in STRUCTURE_LABELS or len(o.vertices) == 0:
            continue
        lo, hi = o.aabb
        pos[int(o.instance_id)] = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + NODE_LIFT])
    edges = [(e.source, e.target, e.relation) for e in graph.edges if e.source in pos and e.target in pos]
    return pos, edges


class MapView:
    """Meshes and graph of one map; ``load`` swaps the map (e.g. on a scene change)."""

    def __init__(self, target):
        self.target = target
        self.graph: SceneGraph | None = None
        self.meshes: dict[int, object] = {}
        self.rgb_glbs: dict[int, object] = {}
        self.nodes: list = []
        self.labels: list = []
        self.edges = None
        self.color_mode = "instance"
        self.show_graph = False  #: the scene graph (spheres, labels, relations): off by default (a toggle)
        self.show_ceiling = False
        self.walls = "translucent"

    # ---- building ------------------------------------------------------------------------
    def clear(self) -> None:
        for h in [*self.meshes.values(), *self.rgb_glbs.values(), *self.nodes, *self.labels]:
            h.remove()
        if self.edges is not None:
            self.edges.remove()
        self.meshes, self.rgb_glbs, self.nodes, self.labels, self.edges = {}, {}, [], [], None

    def load(self, graph: SceneGraph) -> None:
        self.clear()
        self.graph = graph
        sc = self.target.scene
        for o in graph.objects:
            if len(o.faces) == 0:
                continue
            h = sc.add_mesh_simple(f"/map/obj_{o.instance_id}", np.asarray(o.vertices, np.float32),
                                   np.asarray(o.faces, np.uint32), color=self._color(o),
                                   flat_shading=True, side="double", cast_shadow=False,
                                   receive_shadow=False, visible=self._visible(o), opacity=self._opacity(o))
            self.meshes[int(o.instance_id)] = h
        pos, edges = graph_layout(graph)
        names = {int(o.instance_id): o.label for o in graph.objects}
        for iid, p in pos.items():
            self.nodes.append(sc.add_icosphere(f"/graph/node_{iid}", radius=0.06, color=instance_color(iid),
                                               subdivisions=2, position=p, cast_shadow=False,
                                               receive_shadow=False, visible=self.show_graph))
            self.labels.append(sc.add_label(f"/graph/label_{iid}", f"{names[iid]} #{iid}",
                                            position=p + np.array([0, 0, 0.09]), font_screen_scale=0.7,
                                            anchor="bottom-center", visible=self.show_graph))
        if edges:
            pts = np.array([[pos[a], pos[b]] for a, b, _ in edges], np.float32)
            cols = np.array([[RELATION_COLORS.get(r, (90, 90, 90))] * 2 for _, _, r in edges], np.uint8)
            self.edges = sc.add_line_segments("/graph/edges", pts, cols, thickness=0.007,
                                              visible=self.show_graph)
        self.n_graph_nodes, self.n_graph_edges = len(pos), len(edges)

    def _visible(self, o) -> bool:
        if o.label == "ceiling":
            return self.show_ceiling
        if o.label == "wall":
            return self.walls != "hidden"
        return True

    def _opacity(self, o) -> float | None:
        if o.label == "wall" and self.walls == "translucent":
            return WALL_OPACITY
        return None

    def _color(self, o) -> tuple[int, int, int]:
        if self.color_mode == "class":
            if o.label in STRUCTURE_LABELS:  # muted in every label colouring
                return instance_color(int(o.instance_id), o.label)
            return class_color(int(o.semantic_class))
        if self.color_mode == "RGB":
            return object_rgb(o)[0]
        return instance_color(int(o.instance_id), o.label)

    def _rgb_glb(self, o):
        """A per-vertex-coloured copy of an object (only for objects with varying colours)."""
        import trimesh

        if int(o.instance_id) not in self.rgb_glbs:
            m = trimesh.Trimesh(np.asarray(o.vertices), np.asarray(o.faces), process=False,
                                vertex_colors=np.asarray(o.colors, np.uint8))
            buf = io.BytesIO(m.export(file_type="glb"))
            self.rgb_glbs[int(o.instance_id)] = self.target.scene.add_glb(
                f"/map_rgb/obj_{o.instance_id}", glb_nonmetal(buf.getvalue()), visible=False)
        return self.rgb_glbs[int(o.instance_id)]

    # ---- toggles -------------------------------------------------------------------------
    def refresh(self) -> None:
        """Re-apply colour mode and visibility toggles in place."""
        if self.graph is None:
            return
        with self.target.atomic():
            for o in self.graph.objects:
                h = self.meshes.get(int(o.instance_id))
                if h is None:
                    continue
                vis = self._visible(o)
                varying = self.color_mode == "RGB" and not object_rgb(o)[1]
                if varying:
                    g = self._rgb_glb(o)
                    g.visible = vis
                    h.visible = False
                else:
                    if int(o.instance_id) in self.rgb_glbs:
                        self.rgb_glbs[int(o.instance_id)].visible = False
                    h.color = self._color(o)
                    h.opacity = self._opacity(o)
                    h.visible = vis
            for h in [*self.nodes, *self.labels] + ([self.edges] if self.edges is not None else []):
                h.visible = self.show_graph

    def set_color_mode(self, mode: str) -> None:
        if mode not in COLOR_MODES:
            raise ValueError(f"unknown colour mode {mode!r}")
        self.color_mode = mode
        self.refresh()

    def set_graph_visible(self, on: bool) -> None:
        self.show_graph = bool(on)
        self.refresh()

    def set_structure(self, walls: str | None = None, ceiling: bool | None = None) -> None:
        if walls is not None:
            if walls not in WALL_MODES:
                raise ValueError(f"unknown wall mode {walls!r}")
            self.walls = walls
        if ceiling is not None:
            self.show_ceiling = bool(ceiling)
        self.refresh()

    def top_view(self, fov: float, aspect: float, margin: float = 1.15,
                 covered: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(camera position, look-at) straight above the room, looking down (world +z stays the
        camera's up axis: the eye sits 1 % of the height south of the target, so the view is
        0.6° off vertical, +y up on screen), high enough that the whole floor is in the view
        (``fov``: vertical field of view in rad; ``aspect``: canvas width / height). The panels
        are docked beside the canvas, so nothing covers it (``covered``: a share of the canvas'
        right side to keep clear, 0 by default)."""
        g = self.graph
        lo = np.array([*g.bounds_min[:2], g.floor_z])
        hi = np.asarray(g.bounds_max, float)
        c = (lo + hi) / 2
        ext = hi - lo
        aspect = max(aspect, 1e-3)
        half = 0.5 * max(ext[1], ext[0] / (aspect * (1 - covered))) * margin  # half the view's height (m)
        h = half / np.tan(fov / 2) + 0.5  # + the camera height above the floor the particles sit at
        target = np.array([c[0] + covered * half * aspect, c[1], g.floor_z])
        return target + np.array([0.0, -0.01 * h, h]), target

    def home_view(self) -> tuple[np.ndarray, np.ndarray]:
        """(camera position, look-at) showing the whole room from above one corner."""
        g = self.graph
        lo = np.array([*g.bounds_min[:2], g.floor_z])
        hi = np.asarray(g.bounds_max, float)
        c = (lo + hi) / 2
        ext = hi - lo
        # From the south, slightly west, 58 degrees down, aimed at the room's centre (the panels
        # are docked beside the canvas, nothing floats over it), as far as the room's bounding
        # sphere needs to fit a 66 degree cone (viser's default vertical field of view is 75
        # degrees; the margin keeps the room whole on a canvas taller than wide).
        el, az = np.deg2rad(58.0), np.deg2rad(-100.0)
        radius = 0.5 * float(np.linalg.norm([ext[0], ext[1], max(ext[2], 1.0)]))
        d = max(radius / np.sin(np.deg2rad(33.0)), 2.5)
        centre = np.array([c[0], c[1], g.floor_z + 0.4])
        back = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return centre + d * back, centre

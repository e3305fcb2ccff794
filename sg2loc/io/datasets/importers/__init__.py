"""The dataset importers' toolkit (ScanNet, 3RScan, SceneGraphLoc features): file readers,
coarse per-object meshes, scene assembly, ground-truth label images, depth registration,
query sequences and the native writer, one module a concern:

- common.py: :class:`DatasetError` (one-line messages), IMPORTER_VERSION, :func:`say`.
- mesh_readers.py: :func:`read_ply` (ASCII and binary PLY, any vertex properties,
  triangle/polygon faces; trimesh parses it), :func:`read_obj` (Wavefront OBJ with UVs, its mtl texture; by hand: see its docstring),
  :func:`texture_vertex_colors`.
- text_readers.py: :func:`read_matrix`, :func:`pose_is_valid`, :func:`orthonormalize`,
  :func:`read_label_tsv` (ScanNet's label table).
- mesh_ops.py: :func:`split_by_instance` (faces whose three vertices share an instance id,
  re-indexed: the per-object meshes of README step 4), :func:`simplify_mesh` (quadric
  decimation), :func:`hull_pieces` (a coarse mesh from an object's *point set*: convex hulls
  of overlapping grid cells, so an L-shaped wall stays L-shaped; subdivided and coloured by
  k-point means, :func:`check_hull_options`).
- scene_assembly.py: :func:`build_scene_graph`, :func:`floor_and_bounds`, :func:`write_scene_map`,
  :func:`update_index` (scenes + sequences -> native folders and ``index.json``).
- label_projection.py: :class:`LabelProjector` ray-casts the labelled mesh (majority label per
  face) at every pixel of a frame from its GT pose (the per-pixel counterpart of ScanNet's
  ``gt_patch_anno``).
- depth_registration.py: :func:`register_depth`: depth image in its own camera -> Z-depth in
  the colour camera's optical centre (docs/reference.md); the library then samples it with its
  own intrinsics.
- sequences.py: :func:`split_sequences` (a time-ordered frame list -> runs of consecutive frames
  with moderate gaps), :func:`write_sequence`, the simulated odometry.

Everything an importer produces is the native layout of docs/scene-format.md, so the CLI, the
API and the explorer work on imported data unchanged. What is *not* real data is marked in the
metadata: object embeddings (class + instance prototypes, sg2loc/sim/object_embeddings.py, as for
the sample scenes, unless real SceneGraphLoc features are imported) and odometry (ground-truth
relative motion plus simulated drift, sg2loc/sim/odometry.py; real RGB-D scans ship no VIO).
The class vocabulary (NYU40 names) is sg2loc/sim/vocabulary.py.

The importers (scannet.py, scan3r.py, sgloc.py) use this package's names from here.
"""

from sg2loc.sim.vocabulary import NYU40_CATCH_ALL, NYU40_NAMES, nyu40_name
from .common import IMPORTER_VERSION, DatasetError, say
from .depth_registration import register_depth
from .label_projection import LabelProjector
from .mesh_ops import (ObjectPart, check_hull_options, face_majority, hull_pieces, simplify_mesh,
                       split_by_instance, transform_points)
from .mesh_readers import ObjMesh, PlyData, read_obj, read_ply, texture_vertex_colors
from .scene_assembly import build_scene_graph, floor_and_bounds, update_index, write_scene_map
from .sequences import (JPEG_QUALITY, ODOMETRY_NOTE, FrameRecord, SequenceSpec, native_frame_id,
                        simulated_odometry, split_sequences, write_sequence)
from .text_readers import orthonormalize, pose_is_valid, read_label_tsv, read_matrix

__all__ = [
    "NYU40_CATCH_ALL", "NYU40_NAMES", "nyu40_name", "IMPORTER_VERSION", "DatasetError", "say",
    "register_depth", "LabelProjector", "ObjectPart", "check_hull_options", "face_majority", "hull_pieces",
    "simplify_mesh", "split_by_instance", "transform_points", "ObjMesh", "PlyData", "read_obj", "read_ply",
    "texture_vertex_colors", "build_scene_graph", "floor_and_bounds", "update_index", "write_scene_map",
    "JPEG_QUALITY", "ODOMETRY_NOTE", "FrameRecord", "SequenceSpec", "native_frame_id",
    "simulated_odometry", "split_sequences", "write_sequence", "orthonormalize", "pose_is_valid",
    "read_label_tsv", "read_matrix",
]

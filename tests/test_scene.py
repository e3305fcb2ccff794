import json

import numpy as np
import pytest

from sg2loc.core.scene import SceneFormatError, SceneGraph


def test_round_trip_and_storage(tiny_scene, tmp_path):
    tiny_scene.save(tmp_path / "s")
    back = SceneGraph.load(tmp_path / "s")
    assert [o.instance_id for o in back.objects] == [o.instance_id for o in tiny_scene.objects]
    for a, b in zip(tiny_scene.objects, back.objects):
        assert a.label == b.label and np.array_equal(a.vertices, b.vertices)
        assert np.array_equal(a.faces, b.faces) and np.array_equal(a.colors, b.colors)
        assert np.allclose(a.embedding, b.embedding)
    assert back.edges == tiny_scene.edges
    size = SceneGraph.storage_bytes(tmp_path / "s")
    assert size == sum((tmp_path / "s" / f).stat().st_size for f in ("graph.json", "meshes.npz", "embeddings.npz"))
    # Saving twice is byte-identical (the sample set regenerates bit for bit).
    tiny_scene.save(tmp_path / "t")
    for f in ("graph.json", "meshes.npz", "embeddings.npz"):
        assert (tmp_path / "s" / f).read_bytes() == (tmp_path / "t" / f).read_bytes()


def test_embeddings_indexed_by_id_not_order(tiny_scene, tmp_path):
    """Regression for docs/reference.md, B7: reordering the embedding file cannot misalign objects."""
    tiny_scene.save(tmp_path / "s")
    f = tmp_path / "s" / "embeddings.npz"
    with np.load(f) as e:
        ids, emb = e["instance_ids"][::-1].copy(), e["embeddings"][::-1].copy()
    np.savez(f, instance_ids=ids, embeddings=emb)
    back = SceneGraph.load(tmp_path / "s")
    for a, b in zip(tiny_scene.objects, back.objects):
        assert np.allclose(a.embedding, b.embedding)


def test_edges(tiny_scene):
    rel = {(e.source, e.target, e.relation) for e in tiny_scene.edges}
    assert (10, 1, "standing on") in rel  # table on floor
    assert (10, 11, "next to") in rel     # chair next to table
    assert not any(r == "same class" for *_, r in rel)


def test_bad_folder_one_line_error(tmp_path):
    with pytest.raises(SceneFormatError, match="graph.json is missing"):
        SceneGraph.load(tmp_path)
    (tmp_path / "graph.json").write_text(json.dumps({"format": "x"}))
    (tmp_path / "meshes.npz").write_bytes(b"junk")
    (tmp_path / "embeddings.npz").write_bytes(b"junk")
    with pytest.raises(SceneFormatError, match="unreadable scene"):
        SceneGraph.load(tmp_path)

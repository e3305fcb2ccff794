"""Semantic class table for the synthetic scenes.

Ids follow NYU40 where NYU40 has the class; labels NYU40 lacks get ids above 40, so every label has
its own id (the simulated encoders and the viewer key colours and confusions on it).
`supercategory` groups classes that a learned encoder would find related (chair ~ sofa), which the
embeddings use for a small shared component.
"""
from __future__ import annotations

# label: (semantic_class, supercategory)
CLASS_TABLE: dict[str, tuple[int, str]] = {
    "wall": (1, "structure"),
    "floor": (2, "structure"),
    "cabinet": (3, "storage"),
    "bed": (4, "soft"),
    "chair": (5, "seating"),
    "sofa": (6, "seating"),
    "table": (7, "surface"),
    "door": (8, "structure"),
    "window": (9, "structure"),
    "bookshelf": (10, "storage"),
    "picture": (11, "wall_decor"),
    "counter": (12, "surface"),
    "desk": (14, "surface"),
    "shelf": (15, "storage"),
    "curtain": (16, "soft"),
    "ceiling": (22, "structure"),
    "refrigerator": (24, "appliance"),
    "tv": (25, "appliance"),
    "box": (29, "prop"),
    "whiteboard": (30, "wall_decor"),
    "nightstand": (32, "storage"),
    "lamp": (35, "light"),
    "rug": (20, "soft"),
    "trash can": (39, "prop"),
    "plant": (41, "prop"),
    "monitor": (42, "appliance"),
    "wardrobe": (43, "storage"),
    "armchair": (44, "seating"),
    "printer": (45, "appliance"),
}

SUPERCATEGORIES: tuple[str, ...] = tuple(sorted({sup for _, sup in CLASS_TABLE.values()}))


def semantic_class(label: str) -> int:
    return CLASS_TABLE[label][0]


def supercategory(label: str) -> str:
    """The label's supercategory; a label outside the table is its own supercategory."""
    entry = CLASS_TABLE.get(label)
    return entry[1] if entry else label

"""The semantic class vocabulary shared by the sample-scene generator and the importers.

Ids follow NYU40 where NYU40 has the class; labels NYU40 lacks get ids above 40, so every label has
its own id (the simulated encoders and the viewer key colours and confusions on it).
`supercategory` groups classes that a learned encoder would find related (chair ~ sofa), which the
object embeddings (sg2loc/sim/object_embeddings.py) use for a small shared component. Imported
scans label objects with NYU40 names (``NYU40_SUPER``, :func:`nyu40_supercategory`).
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


NYU40_NAMES = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror",
    "floor mat", "clothes", "ceiling", "books", "refridgerator", "television", "paper", "towel",
    "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink", "lamp",
    "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)  #: the NYU Depth v2 40-class names, index = nyu40 id - 1 (public class list)
NYU40_CATCH_ALL = frozenset({"otherstructure", "otherfurniture", "otherprop"})


def nyu40_name(i: int) -> str:
    return NYU40_NAMES[i - 1] if 1 <= i <= 40 else "unknown"


#: supercategories of NYU40 classes (a learned encoder finds chair ~ sofa related); other
#: labels use CLASS_TABLE's or are their own (:func:`nyu40_supercategory`).
NYU40_SUPER = {
    "wall": "structure", "floor": "structure", "ceiling": "structure", "door": "structure",
    "window": "structure", "blinds": "structure", "otherstructure": "structure",
    "cabinet": "storage", "bookshelf": "storage", "shelves": "storage", "dresser": "storage",
    "night stand": "storage", "bed": "soft", "pillow": "soft", "curtain": "soft", "clothes": "soft",
    "towel": "soft", "floor mat": "soft", "shower curtain": "soft", "chair": "seating", "sofa": "seating",
    "table": "surface", "desk": "surface", "counter": "surface", "picture": "wall_decor",
    "mirror": "wall_decor", "whiteboard": "wall_decor", "refridgerator": "appliance",
    "television": "appliance", "toilet": "sanitary", "sink": "sanitary", "bathtub": "sanitary",
    "lamp": "light", "books": "prop", "paper": "prop", "box": "prop", "bag": "prop", "person": "person",
    "otherfurniture": "furniture", "otherprop": "prop",
}


def nyu40_supercategory(label: str) -> str:
    """The supercategory of an imported (NYU40-named) label: NYU40_SUPER's, else CLASS_TABLE's,
    else the label itself."""
    if label in NYU40_SUPER:
        return NYU40_SUPER[label]
    return CLASS_TABLE[label][1] if label in CLASS_TABLE else label

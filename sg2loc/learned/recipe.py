"""The training recipe's code version, part of every learned encoder's cache key.

A cache key hashes the map, the patch grid, the camera and the config fields that training
reads (encoder.cache_key), but the code that turns them into weights changes too: a new loss,
augmentation or view sampler trains other networks from the same config. ``RECIPE_VERSION``
names the recipe; :func:`recipe_digest` hashes the code of the modules that make the weights
(``RECIPE_MODULES``), as their syntax trees without docstrings, so comments, docstrings and
formatting do not count but any code change does.

``RECIPE_DIGEST`` is the digest of version ``RECIPE_VERSION``'s code. When the code no longer
hashes to it, :func:`recipe_id` adds the new digest to the version, so every cache key changes
and old weights (cached or shipped) are never reused for a recipe that would not make them;
tests/test_learned_recipe.py fails until a developer either bumps ``RECIPE_VERSION`` (and
rebuilds the shipped encoders: ``sg2loc samples build``) or, for a change that cannot alter the
weights, records the new digest.
"""

from __future__ import annotations

import ast
import hashlib
from functools import lru_cache
from pathlib import Path

RECIPE_VERSION = 1
"""Version 1: the recipe the shipped sample encoders were trained with (docs/learned-encoder.md)."""
RECIPE_MODULES = ("model.py", "train.py", "views.py")
"""The modules whose code decides the trained weights (the network, its training, the views)."""
RECIPE_DIGEST = "68488706fce2f77d64d8"
"""recipe_digest() of RECIPE_VERSION's code. Recorded anew (weights unchanged) for the open-map
views of views.make_views: they start only where version 1 stopped with an error, so every map
version 1 trained gets the same views, byte for byte (checked on the tiny room, office and
symmetric against version 1's code, 2026-12-25). Recorded anew once more (weights unchanged: a
diagnostic moved out) when photo_difference and grey_world, which no training path calls, left
views.py for sg2loc/experiments/map_photo.py."""


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return tree


def _dump(node) -> str:
    """A node as text, its empty fields left out (so the Python versions that add fields such
    as ``type_params``, or print empty ones, dump the same code the same way)."""
    if isinstance(node, ast.AST):
        parts = [f"{f}={_dump(v)}" for f in node._fields
                 if (v := getattr(node, f, None)) is not None and v != []]
        return f"{type(node).__name__}({', '.join(parts)})"
    if isinstance(node, list):
        return "[" + ", ".join(_dump(v) for v in node) + "]"
    return repr(node)


def source_digest(sources: dict[str, str]) -> str:
    """sha256 (20 hex digits) of {module name: source}'s syntax trees, docstrings left out."""
    h = hashlib.sha256()
    for name, text in sources.items():
        tree = _strip_docstrings(ast.parse(text))
        h.update(name.encode() + b"\0" + _dump(tree).encode() + b"\0")
    return h.hexdigest()[:20]


@lru_cache(maxsize=1)
def recipe_digest() -> str:
    """source_digest of RECIPE_MODULES as installed."""
    here = Path(__file__).resolve().parent
    return source_digest({n: (here / n).read_text(encoding="utf-8") for n in RECIPE_MODULES})


def recipe_id() -> str:
    """What the cache key records of the code: the version, plus the digest when the code is
    not version RECIPE_VERSION's (a change nobody versioned yet)."""
    d = recipe_digest()
    return str(RECIPE_VERSION) if d == RECIPE_DIGEST else f"{RECIPE_VERSION}+{d}"

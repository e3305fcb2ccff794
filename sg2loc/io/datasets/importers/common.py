"""What every importer module shares: the error type, the importers' version recorded in
``index.json`` and the optional progress callback.
"""

from __future__ import annotations

from typing import Callable

from sg2loc.core.scene import SceneFormatError


IMPORTER_VERSION = "1.1"  # 1.1: hull pieces subdivided and coloured by 32-point means


class DatasetError(SceneFormatError):
    """An input folder or file is missing or malformed (one-line message)."""


def say(log: Callable[[str], None] | None, msg: str) -> None:
    if log:
        log(msg)

"""Atomic file writes: a reader (or a crash) never sees a half-written output file.

Every output of the CLI (``render`` PNGs, ``localize --json/--record``, the benchmark's
results) goes through these helpers: the data are written to a temporary file in the target's
own folder (same file system), flushed and fsync'ed, then moved over the target with
``os.replace``, which is atomic on POSIX and Windows. If anything fails before the rename, the
temporary file is removed and the target keeps its previous content (or stays absent).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

TMP_PREFIX = ".sg2loc-tmp-"  #: temporary files start with this (and are never left behind)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    For writers that want a file name (``zipfile.ZipFile(tmp, "w")``, ``fig.savefig(tmp)``).
    The folder is created if needed. On an exception the temporary file is deleted and the
    exception propagates; ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        with open(tmp, "rb+") as f:  # the writer closed it; make its bytes durable
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs) -> Iterator[IO]:
    """``open(path, mode)`` whose content appears at ``path`` only once the block succeeds."""
    if mode not in ("w", "wb", "wt"):
        raise ValueError(f"atomic_open supports write modes only, not {mode!r}")
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as f:
            yield f


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    with atomic_open(path, "w", encoding=encoding) as f:
        f.write(text)


def _read_umask() -> int:
    mask = os.umask(0o022)  # read once at import (os.umask is process-wide: never in a thread)
    os.umask(mask)
    return mask


_UMASK = _read_umask()

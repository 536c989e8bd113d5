"""Atomic file writes: a crash or a failed write mid-way leaves the previous file intact.

The new content goes to a temporary file in the same folder (so the final rename never crosses file systems), is
flushed to disk, and replaces the target with :func:`os.replace`, which is atomic on POSIX and Windows.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary sibling of ``path`` for writing; on success it replaces ``path``, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> Path:
    with atomic_open(path, "w") as fh:
        fh.write(text)
    return Path(path)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = 2) -> Path:
    """``json.dumps`` first (a value that cannot be serialised raises before anything is touched), then write."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, default=float))


def atomic_save(path: str | Path, save: Callable[[IO[bytes]], None]) -> Path:
    """Call ``save(fh)`` on a temporary binary file that replaces ``path`` only when ``save`` returns."""
    with atomic_open(path, "wb") as fh:
        save(fh)
    return Path(path)

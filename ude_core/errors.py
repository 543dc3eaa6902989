"""User-facing errors and atomic file output.

Every problem caused by the user's input (a missing file, a malformed BVH, a bad
prompt) is raised as `UDEError` with a one-line message naming the problem. The
CLI and the add-on show that line; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


class UDEError(Exception):
    """A problem with the user's input, reported as one line."""


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; move it into place only on success.

    A failed or interrupted write leaves any existing file at `path` untouched and
    no partial file behind.
    """
    path = Path(path)
    if not path.parent.exists():
        raise UDEError(f"{path}: folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


class Cancelled(UDEError):
    """The caller's cancel hook asked generation to stop."""

"""User-facing errors and atomic file output.

Every problem caused by the user's input (a missing file, a malformed BVH, a bad
prompt) is raised as `UDEError` with a one-line message naming the problem. The
CLI and the add-on show that line; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings
from pathlib import Path
from typing import Callable, Iterator


class UDEError(Exception):
    """A problem with the user's input, reported as one line."""


class UDEWarning(UserWarning):
    """Something the user should know that does not stop the run (a prompt cut to the
    encoder's limit): the CLI prints it as one line, the add-on reports it."""


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; move it into place only on success.

    A failed or interrupted write leaves any existing file at `path` untouched and
    no partial file behind. The file gets the permissions a plain open() would give
    (an existing file's own, else 0666 less the umask), not mkstemp's private 0600,
    so that others on a render farm can read what a job wrote.
    """
    path = Path(path)
    if not path.parent.exists():
        raise UDEError(f"{path}: folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, _mode_for(path))
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def _mode_for(path: Path) -> int:
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        umask = os.umask(0o022)  # reading the umask means setting it; put it straight back
        os.umask(umask)
        return 0o666 & ~umask


@contextlib.contextmanager
def user_warnings(handle: Callable[[str], None]) -> Iterator[None]:
    """Hand every UDEWarning raised inside to `handle` as one line; other warnings go on
    as usual. The warning hooks are the process's: restored on the way out."""
    with warnings.catch_warnings():
        shown = warnings.showwarning

        def show(message, category, *args, **kw):
            if issubclass(category, UDEWarning):
                handle(" ".join(str(message).split()))
            else:
                shown(message, category, *args, **kw)

        warnings.showwarning = show
        warnings.simplefilter("always", UDEWarning)
        yield


class Cancelled(UDEError):
    """The caller's cancel hook asked generation to stop."""

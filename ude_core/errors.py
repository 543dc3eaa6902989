"""User-facing errors and atomic file output.

Every problem caused by the user's input (a missing file, a malformed BVH, a bad
prompt) is raised as `UDEError` with a one-line message naming the problem. The
CLI and the add-on show that line; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from pathlib import Path
from typing import Callable, Iterator


class UDEError(Exception):
    """A problem with the user's input, reported as one line."""


def unknown_keys(where: str, keys, hint: str = "") -> UDEError:
    """The error for keys a file may not hold, on one line whatever the keys contain
    (TOML and JSON keys may hold a newline: those are shown quoted)."""
    shown = ", ".join(k if k.isprintable() else repr(k) for k in sorted(map(str, keys)))
    return UDEError(f"{where}: unknown key(s) {shown}" + (f" ({hint})" if hint else ""))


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
    tmp_path = _new_temp(path)
    fresh_mode = tmp_path.stat().st_mode & 0o7777
    try:
        yield tmp_path
        if tmp_path.exists():
            # writers that replace the file (safetensors writes its own 0600 file) lose our mode
            mode = path.stat().st_mode & 0o7777 if path.exists() else fresh_mode
            if tmp_path.stat().st_mode & 0o7777 != mode:
                os.chmod(tmp_path, mode)
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def _new_temp(path: Path) -> Path:
    """An empty new file beside `path`, created 0666 so that the kernel applies the umask
    (reading the umask would mean setting it, for every thread of the process at once)."""
    for _ in range(100):
        tmp = path.parent / f".{path.stem}.{os.urandom(4).hex()}{path.suffix}.tmp"
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return tmp
        except FileExistsError:
            continue
    raise UDEError(f"{path}: could not create a temporary file beside it")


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

"""A pickle reader that cannot run code: numpy arrays and plain containers only.

SMPL model files and AIST++ motions are pickles, and a pickle can run any code while it
loads. These are read with `RestrictedUnpickler`, which builds numpy arrays, dtypes and
builtin containers and refuses every other global. Never use it for models' weights:
those are safetensors.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

from ..errors import UDEError

MAX_PICKLE_BYTES = 256 * 1024 * 1024

_ALLOWED = {
    ("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "int", "float", "complex",
                              "str", "bytes", "bytearray", "bool", "slice")
} | {
    (mod, n) for mod in ("numpy.core.multiarray", "numpy._core.multiarray") for n in ("_reconstruct", "scalar")
} | {
    (mod, "_frombuffer") for mod in ("numpy.core.numeric", "numpy._core.numeric")
} | {("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"),
     ("_codecs", "encode")}  # protocol 2 writes bytes as _codecs.encode(text, "latin1")


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickles only numpy arrays, dtypes, numpy scalars and builtin containers; any
    other global (a function, a class with side effects) raises UnpicklingError."""

    def find_class(self, module, name):
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed in a data pickle")


def restricted_load(path: str | Path):
    """Load a trusted public dataset pickle (AIST++ motions) without running code."""
    path = Path(path)
    if not path.is_file():
        raise UDEError(f"{path}: no such file")
    if path.stat().st_size > MAX_PICKLE_BYTES:
        raise UDEError(f"{path}: larger than {MAX_PICKLE_BYTES} bytes; not an AIST++ motion file")
    try:
        with open(path, "rb") as f:
            return RestrictedUnpickler(io.BytesIO(f.read())).load()
    except pickle.UnpicklingError as e:
        raise UDEError(f"{path}: refused: {e}") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, ImportError) as e:
        raise UDEError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from None

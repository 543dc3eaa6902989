"""The one place the add-on finds the engine.

Inside the built extension `ude_core` is a sub-package at the add-on's root
(tools/build_extension.py); in development and tests it is a top-level package beside
`ude_blender`. Every other module
imports the engine from here. Nothing here imports bpy or torch.
"""

from __future__ import annotations

import contextlib
import importlib
import sys
import threading

_BUNDLED = f"{__package__.rpartition('.')[0]}.ude_core"  # i.e. from .. import ude_core
try:
    core = importlib.import_module(_BUNDLED)
except ModuleNotFoundError as e:
    # Only the absence of the bundled copy means "development layout"; a bundled copy
    # that fails to import (say, numpy missing) must keep its own error.
    if e.name != _BUNDLED:
        raise
    import ude_core as core


def module(name: str):
    """An engine sub-module by name, e.g. module("inference.pipeline")."""
    return importlib.import_module(f"{core.__name__}.{name}")


errors = module("errors")
rotations = module("motion.rotations")
skeleton = module("motion.skeleton")
motion = module("motion.motion")
job = module("inference.job")

UDEError = errors.UDEError
Motion = motion.Motion
Segment = job.Segment
Options = job.Options
MODEL_FPS = 20.0


class _TorchWithoutTriton:
    """A meta-path finder that answers "not installed" to torch, and only to torch, when it
    looks for triton: `import triton` or importlib.util.find_spec("triton") whose first
    caller outside importlib is a torch module. Everyone else finds triton as usual."""

    def find_spec(self, name, path=None, target=None):
        if name != "triton" or "triton" in sys.modules:
            return None
        frame = sys._getframe(1)
        while frame is not None:
            caller = frame.f_globals.get("__name__", "")
            if not (caller.startswith(("importlib", "_frozen_importlib")) or caller == __name__):
                break
            frame = frame.f_back
        if frame is not None and (caller == "torch" or caller.startswith("torch.")):
            raise ModuleNotFoundError("No module named 'triton' (kept out of Blender by UDE)", name="triton")
        return None


_NO_TRITON = _TorchWithoutTriton()
_no_triton_users = 0
_no_triton_lock = threading.Lock()


@contextlib.contextmanager
def keep_triton_out():
    """While inside, torch cannot import triton (inside Blender only).

    triton's extension bundles its own LLVM; loaded into a process that already holds
    Mesa's LLVM (Blender's OpenGL on software or AMD drivers, and any render in the bpy
    module) it crashes the process. torch imports it only to ask whether it is there
    (torch._dynamo.utils calls has_triton_package() at import, and open_clip imports
    torchvision, which imports torch._dynamo.utils); the engine never compiles kernels, so
    "not installed" is the right answer for torch. Unlike hiding triton from the whole
    process (sys.modules["triton"] = None), other add-ons still import triton themselves,
    and the finder is on sys.meta_path only while the engine loads or generates.
    """
    global _no_triton_users
    if "bpy" not in sys.modules:
        yield
        return
    with _no_triton_lock:
        if _no_triton_users == 0 and _NO_TRITON not in sys.meta_path:
            sys.meta_path.insert(0, _NO_TRITON)
        _no_triton_users += 1
    try:
        yield
    finally:
        with _no_triton_lock:
            _no_triton_users -= 1
            if _no_triton_users == 0:
                try:
                    sys.meta_path.remove(_NO_TRITON)
                except ValueError:
                    pass


def load_pipeline(model_dir: str | None = None):
    """The engine's UDEPipeline (imports torch; call it off the main thread)."""
    with keep_triton_out():
        try:
            pipeline = module("inference.pipeline")
        except ModuleNotFoundError as e:
            raise UDEError(f"the engine cannot be loaded: Python package {e.name!r} is missing "
                           "(install the dependencies from the add-on's preferences)") from None
        return pipeline.UDEPipeline.load(model_dir=model_dir or None)


_pipelines: dict[str, object] = {}
_pipelines_lock = threading.Lock()


def pipeline(model_dir: str | None = None):
    """A loaded pipeline, kept for the next Generate (loading a model takes seconds)."""
    key = model_dir or ""
    with _pipelines_lock:
        if key not in _pipelines:
            _pipelines[key] = load_pipeline(model_dir)
        return _pipelines[key]


def forget_pipelines() -> None:
    with _pipelines_lock:
        _pipelines.clear()


def is_cancelled_error(exc: BaseException) -> bool:
    """True for the engine's Cancelled, which the pipeline and the diffusion samplers raise
    when their cancel hook says stop. The class is the one of the engine found above (the
    bundled copy inside the extension), so a look-alike of the same name does not count."""
    return isinstance(exc, errors.Cancelled)

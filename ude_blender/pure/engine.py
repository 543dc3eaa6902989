"""The one place the add-on finds the engine.

Inside the built extension `ude_core` is a sub-package at the add-on's root
(tools/build_extension.py); in development and tests it is a top-level package beside
`ude_blender`. Every other module
imports the engine from here. Nothing here imports bpy or torch.
"""

from __future__ import annotations

import importlib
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


def keep_triton_out() -> None:
    """Stop torch from importing triton inside Blender.

    triton's extension bundles its own LLVM; loaded into a process that already holds
    Mesa's LLVM (Blender's OpenGL on software or AMD drivers, and any render in the bpy
    module) it crashes the process. torch imports it only to ask whether it is there
    (torch._dynamo, pulled in by meta-device construction); the engine never compiles
    kernels, so "not installed" is the right answer.
    """
    import sys

    if "bpy" in sys.modules and "triton" not in sys.modules:
        sys.modules["triton"] = None


def load_pipeline(model_dir: str | None = None):
    """The engine's UDEPipeline (imports torch; call it off the main thread)."""
    keep_triton_out()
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

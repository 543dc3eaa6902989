"""Any motion file as an SMPL-24 Motion: what `ude convert` reads and the add-on applies.

- `.npz`: a motion written by `ude generate` or `Motion.save`, with its provenance.
- `.bvh`: any humanoid BVH, retargeted onto SMPL-24 by `bvh_to_smpl` (CMU, Bandai Namco,
  Mixamo exports, Blender's own BVH exporter: Z up, its bone names, six channels on every
  unconnected bone; any rest pose and unit).

The Motion's provenance gains `source` (the file's name, absolute path, format, frame rate
and frames), so that whatever is applied from a file says where it came from.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import UDEError
from ..motion.motion import Motion

FORMATS = (".npz", ".bvh")


def load_motion_file(path, fps: float | None = None, source_fps: float | None = None) -> Motion:
    """The file as a Motion, resampled to `fps` if given (the engine's own is 20), else at the
    file's frame rate; `source_fps` overrides the rate a BVH states (some CMU conversions
    state the wrong one)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise UDEError(f"{path}: unknown motion format {suffix or '(no suffix)'!r} (use .bvh or .npz)")
    if not path.is_file():
        raise UDEError(f"{path}: no such file")
    if suffix == ".npz":
        motion = Motion.load(path)
    else:
        from .bvh import read_bvh
        from .bvh_to_smpl import bvh_to_motion

        motion = bvh_to_motion(read_bvh(path), fps=source_fps)
    source = {"file": path.name, "path": str(path.resolve()), "format": suffix[1:],
              "fps": motion.fps, "frames": motion.num_frames}
    motion.provenance = dict(motion.provenance or {}, source=source)
    if fps is not None and abs(fps - motion.fps) > 1e-9:
        motion = motion.resample(fps)
    return motion

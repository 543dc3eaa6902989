"""The skinned SMPL body from the user's own model files, through smplx. No bpy.

SMPL's body model is licensed separately and cannot ship with the add-on; when the user
points the preferences at their SMPL_NEUTRAL.pkl (or a folder holding it), the SMPL
armature gets the real mesh, its joints regressed from the template and its skinning
weights, instead of the stand-in.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .engine import UDEError
from .retarget import Y_UP_TO_Z_UP

_FILE_NAMES = ("SMPL_NEUTRAL.pkl", "smpl/SMPL_NEUTRAL.pkl", "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl",
               "SMPL_NEUTRAL.npz", "smpl/SMPL_NEUTRAL.npz")


@dataclass
class SMPLBody:
    vertices: np.ndarray  # (V, 3) Blender axes
    faces: list
    weights: np.ndarray  # (V, 24) skinning weights
    joints: np.ndarray  # (24, 3) rest joints, SMPL's Y-up axes (for the armature)


def find_model_file(path: str | Path) -> Path:
    if not str(path).strip():
        raise UDEError("no SMPL model file set (add-on preferences: SMPL Model)")
    path = Path(path).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        for name in _FILE_NAMES:
            if (path / name).is_file():
                return path / name
        raise UDEError(f"{path}: no SMPL model file in it (looked for {', '.join(_FILE_NAMES[:3])})")
    raise UDEError(f"{path}: no such SMPL model file or folder")


def load(path: str | Path) -> SMPLBody:
    file = find_model_file(path)
    from .engine import keep_triton_out

    keep_triton_out()  # smplx brings torch in (see engine.keep_triton_out)
    try:
        import smplx
        from smplx.utils import Struct
    except ImportError:
        raise UDEError("the skinned SMPL body needs the smplx package (install the dependencies "
                       "from the add-on's preferences)") from None
    try:
        if file.suffix == ".npz":
            with np.load(file, allow_pickle=True) as z:
                model = smplx.SMPL(model_path=str(file), data_struct=Struct(**dict(z)))
        else:
            model = smplx.SMPL(model_path=str(file))
    except Exception as e:  # noqa: BLE001 - a broken or chumpy-era file is the user's input
        raise UDEError(f"{file}: cannot read the SMPL model ({type(e).__name__}: {e}); files that "
                       "need chumpy must be converted first (smplx's tools/clean_ch.py)") from None
    template = model.v_template.detach().cpu().numpy().astype(np.float64)
    regressor = model.J_regressor.detach().cpu().numpy().astype(np.float64)
    weights = model.lbs_weights.detach().cpu().numpy().astype(np.float64)
    if regressor.shape[0] < 24 or weights.shape[1] < 24:
        raise UDEError(f"{file}: not an SMPL body model (it has {weights.shape[1]} joints)")
    joints = regressor[:24] @ template
    faces = [tuple(int(i) for i in f) for f in np.asarray(model.faces)]
    return SMPLBody(template @ Y_UP_TO_Z_UP.T, faces, weights[:, :24], joints)

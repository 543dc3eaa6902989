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
from .rig_retarget import Y_UP_TO_Z_UP

# The SMPL model pickles hold numpy arrays and one scipy sparse matrix (J_regressor); they
# are read with an unpickler that builds nothing else, so a file cannot run code.
_SPARSE = {("scipy.sparse._csc", "csc_matrix"), ("scipy.sparse.csc", "csc_matrix"),
           ("copyreg", "_reconstructor"), ("builtins", "object")}
MAX_MODEL_BYTES = 1 << 30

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


def read_model_file(file: Path) -> dict:
    """The arrays of an SMPL model file (.pkl or .npz), without running any code in it."""
    import io
    import pickle

    from .engine import module

    if file.stat().st_size > MAX_MODEL_BYTES:
        raise UDEError(f"{file}: larger than {MAX_MODEL_BYTES >> 20} MB; not an SMPL model file")
    if file.suffix == ".npz":
        try:
            with np.load(file, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except ValueError as e:  # object arrays need pickle
            raise UDEError(f"{file}: holds pickled objects, which are not loaded ({e}); save it with "
                           "plain arrays") from None
        except (OSError, EOFError) as e:
            raise UDEError(f"{file}: not a readable .npz file ({e})") from None
    restricted = module("io.safe_pickle").RestrictedUnpickler

    class Unpickler(restricted):
        def find_class(self, mod, name):
            if (mod, name) in _SPARSE:
                return pickle.Unpickler.find_class(self, mod, name)
            return super().find_class(mod, name)

    try:
        data = Unpickler(io.BytesIO(file.read_bytes()), encoding="latin1").load()
    except pickle.UnpicklingError as e:
        raise UDEError(f"{file}: refused ({e}); files that need chumpy must be converted first "
                       "(smplx's tools/clean_ch.py)") from None
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file is the user's input
        raise UDEError(f"{file}: not a readable SMPL model pickle ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise UDEError(f"{file}: not an SMPL model (it holds a {type(data).__name__})")
    return data


def load(path: str | Path) -> SMPLBody:
    file = find_model_file(path)
    from .engine import keep_triton_out

    with keep_triton_out():  # smplx brings torch in (see engine.keep_triton_out)
        try:
            import smplx
            from smplx.utils import Struct
        except ImportError:
            raise UDEError("the skinned SMPL body needs the smplx package (install the dependencies "
                           "from the add-on's preferences)") from None
        data = read_model_file(file)
        try:
            model = smplx.SMPL(model_path=str(file), data_struct=Struct(**data))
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

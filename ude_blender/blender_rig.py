"""Armatures in Blender: read a rig's rest pose, build the SMPL-24 armature and its body.

The thin bpy side of pure/rig_retarget.py and pure/smpl_rig.py: everything numeric happens there.
"""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from .pure import smpl_rig
from .pure.engine import UDEError
from .pure.rig_retarget import JOINTS, Rig

SMPL_NAME = "SMPL"


def rig_from_object(obj: bpy.types.Object) -> Rig:
    if obj is None or obj.type != "ARMATURE":
        raise UDEError("the target is not an armature")
    bones = obj.data.bones
    n = len(bones)
    if n == 0:
        raise UDEError(f"armature {obj.name!r} has no bones")
    names = tuple(b.name for b in bones)
    index = {name: i for i, name in enumerate(names)}
    rest = np.empty(n * 16, dtype=np.float32)
    bones.foreach_get("matrix_local", rest)
    # foreach_get flattens each 4x4 matrix column by column.
    rest = rest.reshape(n, 4, 4).transpose(0, 2, 1).astype(np.float64)
    tails = np.empty(n * 3, dtype=np.float32)
    bones.foreach_get("tail_local", tails)
    parents = tuple(index[b.parent.name] if b.parent else -1 for b in bones)
    modes = tuple(obj.pose.bones[name].rotation_mode for name in names)
    connected = tuple(bool(b.use_connect) for b in bones)
    return Rig(names, parents, rest, tails.reshape(n, 3).astype(np.float64), modes, connected)


def _object_mode():
    if bpy.context.mode != "OBJECT" and bpy.context.view_layer.objects.active is not None:
        bpy.ops.object.mode_set(mode="OBJECT")


def build_armature(name: str, heads: np.ndarray, tails: np.ndarray, bone_names, parents,
                   collection: bpy.types.Collection, rolls=None) -> bpy.types.Object:
    """An armature object from bone heads/tails in armature space (edit mode, briefly)."""
    data = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, data)
    collection.objects.link(obj)
    view_layer = bpy.context.view_layer
    view_layer.update()  # the new object joins view_layer.objects only once the layer is synced
    if view_layer.objects.get(obj.name) is None:
        raise UDEError(f"collection {collection.name!r} is not in the active view layer")
    _object_mode()
    previous = view_layer.objects.active
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        edit = []
        for i, bone_name in enumerate(bone_names):
            eb = data.edit_bones.new(bone_name)
            eb.head, eb.tail = heads[i].tolist(), tails[i].tolist()
            if rolls is not None:
                eb.roll = float(rolls[i])
            edit.append(eb)
        for i, p in enumerate(parents):
            if p >= 0:
                edit[i].parent = edit[p]
                edit[i].use_connect = False
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = previous if previous is not None else obj
    for pb in obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    return obj


def create_smpl_armature(collection: bpy.types.Collection, name: str = SMPL_NAME,
                         body: str = "STAND_IN", smpl_model: str = "") -> bpy.types.Object:
    """The SMPL-24 armature, feet on the floor, facing -Y, with a body.

    body: "STAND_IN" (tubes over the bones), "SMPL" (the skinned SMPL mesh from the user's
    model files through smplx; falls back to the stand-in with a UDEError if unavailable
    is the caller's choice), or "NONE".
    """
    from .pure.engine import skeleton as sk

    mesh_data = None
    if body == "SMPL":
        from .pure import smpl_body

        mesh_data = smpl_body.load(smpl_model)
        heads, tails = smpl_rig.bone_layout(mesh_data.joints)
    else:
        heads, tails = smpl_rig.bone_layout()
    if body == "STAND_IN":
        stand_in = smpl_rig.stand_in_body(heads, tails)
        lift = -stand_in.vertices[:, 2].min()
        heads, tails = heads + (0, 0, lift), tails + (0, 0, lift)
        mesh_data = smpl_rig.stand_in_body(heads, tails)
    elif mesh_data is not None:
        lift = -mesh_data.vertices[:, 2].min()
        heads, tails = heads + (0, 0, lift), tails + (0, 0, lift)
        mesh_data.vertices = mesh_data.vertices + (0, 0, lift)
    obj = build_armature(name, heads, tails, JOINTS, sk.PARENTS, collection)
    obj.data.display_type = "STICK" if mesh_data is not None else "OCTAHEDRAL"
    obj.show_in_front = True
    if mesh_data is not None:
        _skin(obj, f"{name}_body", mesh_data, collection)
    return obj


def _skin(arm: bpy.types.Object, name: str, body, collection) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(body.vertices.tolist(), [], [tuple(f) for f in body.faces])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    weights = getattr(body, "weights", None)
    for j, joint in enumerate(JOINTS):
        group = obj.vertex_groups.new(name=joint)
        if weights is None:
            idx = np.flatnonzero(body.joint == j)
            if len(idx):
                group.add(idx.tolist(), 1.0, "REPLACE")
        else:
            nz = np.flatnonzero(weights[:, j] > 1e-4)
            for w in np.unique(np.round(weights[nz, j], 3)):
                sel = nz[np.round(weights[nz, j], 3) == w]
                group.add(sel.tolist(), float(w), "REPLACE")
    obj.parent = arm
    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    mat = bpy.data.materials.get("UDE stand-in") or bpy.data.materials.new("UDE stand-in")
    mat.diffuse_color = (0.62, 0.66, 0.72, 1.0)
    mesh.materials.append(mat)
    return obj


def probe_follows(obj: bpy.types.Object, rig: Rig, bones: dict[str, str], root: str = "",
                  properties: dict[str, dict[str, float]] | None = None,
                  view_layer=None) -> dict[str, str | None]:
    """Measure whose rotation each mapped bone inherits, for rigs driven by constraints.

    Each mapped bone is given a random rotation and the rig is evaluated; a bone follows
    mapped bone q when its rest frame lands where q's pose carries it, and follows nothing
    when it stays at rest. Two trials rule out coincidences. The pose is restored.
    """
    view_layer = view_layer or bpy.context.view_layer
    pose = obj.pose.bones
    mapped = [b for b in bones.values() if b in pose]
    hold = set()
    for name in mapped + ([root] if root in pose else []):
        p = pose[name].parent
        while p is not None:
            hold.add(p.name)
            p = p.parent
    touched = list(dict.fromkeys(mapped + list(hold) + ([root] if root in pose else [])))
    saved = {n: pose[n].matrix_basis.copy() for n in touched}
    saved_props = {}
    for bone, props in (properties or {}).items():
        if bone in pose:
            for k, v in props.items():
                saved_props[(bone, k)] = pose[bone].get(k)
                pose[bone][k] = float(v)
    R = rig.rotations
    idx = {n: rig.index(n) for n in mapped}
    rng = np.random.default_rng(7)
    errors = {n: {} for n in mapped}
    from .pure.engine import rotations as rot
    try:
        for _ in range(2):
            basis = {}
            for n in touched:
                pose[n].matrix_basis.identity()
            for n in mapped:
                m = rot.axis_angle_to_matrix(rng.normal(size=3) * 0.6)
                basis[n] = m
                mat = np.eye(4)
                mat[:3, :3] = m
                pose[n].matrix_basis = Matrix(mat.tolist())
            view_layer.update()
            M = {n: np.array(pose[n].matrix)[:3, :3] for n in mapped}
            M = {n: m / np.linalg.norm(m, axis=0, keepdims=True) for n, m in M.items()}
            for n in mapped:
                b = idx[n]
                E = M[n] @ basis[n].T
                cands = {None: R[b]}
                for q in mapped:
                    if q != n:
                        cands[q] = M[q] @ R[idx[q]].T @ R[b]
                for q, c in cands.items():
                    err = float(np.abs(E - c).max())
                    errors[n][q] = max(errors[n].get(q, 0.0), err)
    finally:
        for n, m in saved.items():
            pose[n].matrix_basis = m
        for (bone, k), v in saved_props.items():
            if v is None:
                del pose[bone][k]
            else:
                pose[bone][k] = v
        view_layer.update()
    follows = {}
    for n in mapped:
        q, err = min(errors[n].items(), key=lambda kv: kv[1])
        if err > 1e-3:
            raise UDEError(f"bone {n!r} does not follow any mapped bone rigidly (is it driven by IK "
                           "or a partial constraint?); map a different control")
        follows[n] = q
    return follows


def has_constraints(obj: bpy.types.Object, bones: dict[str, str]) -> bool:
    """Whether the mapped bones or their ancestors are constrained (then probe_follows)."""
    pose = obj.pose.bones
    for name in bones.values():
        pb = pose.get(name)
        while pb is not None:
            if len(pb.constraints):
                return True
            pb = pb.parent
    return False

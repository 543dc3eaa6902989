"""The SMPL-24 armature and its stand-in body, as arrays (no bpy).

Bones are named after SMPL's joints and laid out in Blender's axes (Z up, facing -Y) with
the feet on the floor. The stand-in body is a tapered tube per limb and a ball for the
head, each part bound rigidly to its bone: enough for the viewport and a preview render to
show a figure without SMPL's licensed body model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .engine import skeleton as sk
from .rig_retarget import JOINTS, Y_UP_TO_Z_UP, main_child

_LEAF_TAIL = {15: (0, 0.2, 0), 10: (0, 0, 0.08), 11: (0, 0, 0.08), 22: (0.08, 0, 0), 23: (-0.08, 0, 0)}  # SMPL axes


def rest_joints(skeleton: sk.Skeleton | None = None) -> np.ndarray:
    """SMPL joint positions (24,3) at rest, Y up, feet on the floor."""
    skeleton = skeleton or sk.Skeleton()
    return skeleton.rest_positions() + skeleton.offsets[0]


def bone_layout(joints_y_up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Heads and tails (24,3) in Blender axes for joints given Y up (default: mean SMPL)."""
    joints = rest_joints() if joints_y_up is None else np.asarray(joints_y_up, dtype=np.float64)
    tails = np.empty_like(joints)
    for j in range(len(JOINTS)):
        c = main_child(j)
        tails[j] = joints[c] if c is not None else joints[j] + _LEAF_TAIL[j]
    return joints @ Y_UP_TO_Z_UP.T, tails @ Y_UP_TO_Z_UP.T


@dataclass
class BodyMesh:
    vertices: np.ndarray  # (V, 3) Blender axes
    faces: list[tuple[int, ...]]
    joint: np.ndarray  # (V,) the joint each vertex is bound to


# (head radius, tail radius) per limb, metres; torso parts are widened across the body.
_RADII = {0: (0.11, 0.11), 1: (0.075, 0.05), 2: (0.075, 0.05), 3: (0.11, 0.12), 4: (0.05, 0.038),
          5: (0.05, 0.038), 6: (0.12, 0.125), 7: (0.036, 0.03), 8: (0.036, 0.03), 9: (0.125, 0.12),
          10: (0.03, 0.025), 11: (0.03, 0.025), 12: (0.045, 0.045), 13: (0.045, 0.045),
          14: (0.045, 0.045), 16: (0.045, 0.036), 17: (0.045, 0.036), 18: (0.035, 0.028),
          19: (0.035, 0.028), 20: (0.028, 0.024), 21: (0.028, 0.024), 22: (0.024, 0.02),
          23: (0.024, 0.02)}
_TORSO = {0, 3, 6, 9}


def _tube(a, b, ra, rb, sides, widen):
    axis = b - a
    length = np.linalg.norm(axis)
    d = axis / length
    # Keep the ellipse's long side across the body (Blender X) for the torso.
    across = np.array([1.0, 0, 0]) - d[0] * d
    if np.linalg.norm(across) < 1e-6:
        across = np.array([0, 0, 1.0]) - d[2] * d
    u = across / np.linalg.norm(across)
    v = np.cross(d, u)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(ang)[:, None] * u * widen + np.sin(ang)[:, None] * v
    # Ends reach a little past the joints so neighbouring parts overlap when bent.
    a0, b0 = a - d * ra * 0.5, b + d * rb * 0.5
    verts = np.concatenate([a0 + ring * ra, b0 + ring * rb, [a0 - d * ra * 0.3, b0 + d * rb * 0.3]])
    faces = [(i, (i + 1) % sides, sides + (i + 1) % sides, sides + i) for i in range(sides)]
    faces += [(2 * sides, (i + 1) % sides, i) for i in range(sides)]
    faces += [(2 * sides + 1, sides + i, sides + (i + 1) % sides) for i in range(sides)]
    return verts, faces


def _ball(center, radius, segments=10, rings=7):
    verts = [center + (0, 0, radius), center - (0, 0, radius)]
    for r in range(1, rings):
        phi = np.pi * r / rings
        for s in range(segments):
            th = 2 * np.pi * s / segments
            verts.append(center + radius * np.array([np.sin(phi) * np.cos(th), np.sin(phi) * np.sin(th) * 1.1,
                                                    np.cos(phi) * 1.15]))
    idx = lambda r, s: 2 + (r - 1) * segments + s % segments  # noqa: E731
    faces = [(0, idx(1, s), idx(1, s + 1)) for s in range(segments)]
    for r in range(1, rings - 1):
        faces += [(idx(r, s), idx(r + 1, s), idx(r + 1, s + 1), idx(r, s + 1)) for s in range(segments)]
    faces += [(1, idx(rings - 1, s + 1), idx(rings - 1, s)) for s in range(segments)]
    return np.array(verts), faces


def stand_in_body(heads: np.ndarray, tails: np.ndarray, sides: int = 8) -> BodyMesh:
    """A simple closed figure over the bones (Blender axes), one part per bone."""
    verts, faces, joint = [], [], []
    count = 0
    for j in range(len(JOINTS)):
        if j == 15:
            height = np.linalg.norm(tails[j] - heads[j])
            v, f = _ball(heads[j] + (tails[j] - heads[j]) * 0.45, 0.5 * height)
        else:
            ra, rb = _RADII[j]
            v, f = _tube(heads[j], tails[j], ra, rb, sides, 1.35 if j in _TORSO else 1.0)
        verts.append(v)
        faces += [tuple(i + count for i in face) for face in f]
        joint.append(np.full(len(v), j))
        count += len(v)
    return BodyMesh(np.concatenate(verts), faces, np.concatenate(joint))

"""Batched rotation conversions that work on numpy arrays and torch tensors alike.

Conventions used across the project:
- quaternions are (w, x, y, z), unit length;
- rotation matrices act on column vectors (v' = R @ v);
- axis-angle is a 3-vector whose direction is the axis and whose length is the angle;
- the continuous 6D form (Zhou et al. 2019) is the first two columns of R, column 0 then 1.

Every function takes arrays of shape (..., k) and keeps the leading shape. The same
code runs on both libraries because it uses only operations they share; `_xp` picks
the module for the input.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-8


def _xp(x):
    if isinstance(x, np.ndarray):
        return np
    import torch

    if isinstance(x, torch.Tensor):
        return torch
    return np


def _stack(xp, items, axis=-1):
    return xp.stack(items, axis) if xp is np else xp.stack(items, dim=axis)


def _norm(x):
    return ((x * x).sum(-1)) ** 0.5


def axis_angle_to_quat(aa):
    xp = _xp(aa)
    sq = (aa * aa).sum(-1)
    # Below this the Taylor series of sin(a/2)/a and cos(a/2) is exact in float64, and
    # taking sqrt only where it is safe keeps gradients finite at the zero rotation.
    big = sq > 1e-8
    angle = xp.sqrt(xp.where(big, sq, xp.ones_like(sq)))
    k = xp.where(big, xp.sin(angle * 0.5) / angle, 0.5 - sq / 48.0)
    w = xp.where(big, xp.cos(angle * 0.5), 1.0 - sq / 8.0)
    return _stack(xp, [w, aa[..., 0] * k, aa[..., 1] * k, aa[..., 2] * k])


def quat_to_axis_angle(q):
    xp = _xp(q)
    # q and -q are the same rotation; take w >= 0 so the angle lies in [0, pi].
    sign = xp.where(q[..., :1] < 0, -xp.ones_like(q[..., :1]), xp.ones_like(q[..., :1]))
    q = q * sign
    v = q[..., 1:]
    s = _norm(v)
    angle = 2.0 * xp.arctan2(s, q[..., 0])
    big = s > 1e-6
    safe = xp.where(big, s, xp.ones_like(s))
    w = q[..., 0]
    factor = xp.where(big, angle / safe, 2.0 / xp.where(w > _EPS, w, xp.ones_like(w)))
    return v * factor[..., None]


def quat_normalize(q):
    xp = _xp(q)
    return q / xp.clip(_norm(q), 1e-12, None)[..., None]


def quat_mul(a, b):
    xp = _xp(a)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return _stack(xp, [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_conj(q):
    return _stack(_xp(q), [q[..., 0], -q[..., 1], -q[..., 2], -q[..., 3]])


def quat_to_matrix(q):
    xp = _xp(q)
    q = quat_normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    m = _stack(xp, rows)
    return m.reshape(tuple(q.shape[:-1]) + (3, 3))


def matrix_to_quat(m):
    """Shepperd's method: build all four candidates, keep the best conditioned one."""
    xp = _xp(m)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    four = _stack(xp, [1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                       1 - m00 + m11 - m22, 1 - m00 - m11 + m22])
    r = xp.sqrt(xp.clip(four, 1e-12, None))
    cands = _stack(xp, [
        _stack(xp, [r[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01]),
        _stack(xp, [m21 - m12, r[..., 1] ** 2, m10 + m01, m02 + m20]),
        _stack(xp, [m02 - m20, m10 + m01, r[..., 2] ** 2, m21 + m12]),
        _stack(xp, [m10 - m01, m20 + m02, m21 + m12, r[..., 3] ** 2]),
    ], axis=-2) / (2.0 * r[..., :, None])
    best = four.argmax(-1)
    idx = xp.arange(4) if xp is np else xp.arange(4, device=m.device)
    onehot = (best[..., None] == idx)
    onehot = onehot.astype(m.dtype) if xp is np else onehot.to(m.dtype)
    q = (cands * onehot[..., None]).sum(-2)
    q = quat_normalize(q)
    return q * xp.where(q[..., :1] < 0, -xp.ones_like(q[..., :1]), xp.ones_like(q[..., :1]))


def axis_angle_to_matrix(aa):
    return quat_to_matrix(axis_angle_to_quat(aa))


def matrix_to_axis_angle(m):
    return quat_to_axis_angle(matrix_to_quat(m))


def matrix_to_6d(m):
    xp = _xp(m)
    return xp.concatenate([m[..., :, 0], m[..., :, 1]], -1) if xp is np else \
        xp.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def sixd_to_matrix(d6):
    """Gram-Schmidt on the two stored columns; any 6 numbers give a valid rotation."""
    xp = _xp(d6)
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / (_norm(a1)[..., None] + _EPS)
    b2 = a2 - (b1 * a2).sum(-1)[..., None] * b1
    b2 = b2 / (_norm(b2)[..., None] + _EPS)
    b3 = _cross(xp, b1, b2)
    return _stack(xp, [b1, b2, b3], axis=-1)


def _cross(xp, a, b):
    return _stack(xp, [
        a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
        a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
        a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
    ])


def sixd_to_axis_angle(d6):
    return matrix_to_axis_angle(sixd_to_matrix(d6))


def quat_slerp(a: np.ndarray, b: np.ndarray, t) -> np.ndarray:
    """Spherical interpolation between unit quaternions a and b (numpy), t in [0, 1]."""
    t = np.asarray(t, dtype=a.dtype)[..., None]
    dot = (a * b).sum(-1, keepdims=True)
    b = np.where(dot < 0, -b, b)  # take the short way round
    dot = np.abs(dot).clip(-1.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    near = sin < 1e-6
    safe = np.where(near, 1.0, sin)
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(near, t, np.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)


_AXES = {"X": 0, "Y": 1, "Z": 2}


def euler_to_matrix(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic rotations in `order` (e.g. "ZXY": R = Rz @ Rx @ Ry), angles in degrees.

    This is the BVH convention: channels listed left to right multiply left to right.
    """
    rad = np.deg2rad(angles_deg)
    out = np.broadcast_to(np.eye(3, dtype=rad.dtype), rad.shape[:-1] + (3, 3)).copy()
    for i, axis in enumerate(order):
        aa = np.zeros(rad.shape[:-1] + (3,), dtype=rad.dtype)
        aa[..., _AXES[axis]] = rad[..., i]
        out = out @ axis_angle_to_matrix(aa)
    return out


def matrix_to_euler(m: np.ndarray, order: str) -> np.ndarray:
    """Inverse of `euler_to_matrix` for any of the six Tait-Bryan orders, in degrees."""
    i, j, k = (_AXES[a] for a in order)
    # Parity of the permutation decides the signs of the off-diagonal terms.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    sy = np.clip(sign * m[..., i, k], -1.0, 1.0)
    b = np.arcsin(sy)
    cos_b = np.cos(b)
    gimbal = np.abs(cos_b) < 1e-6
    a = np.where(gimbal, np.arctan2(sign * m[..., k, j], m[..., j, j]),
                 np.arctan2(-sign * m[..., j, k], m[..., k, k]))
    c = np.where(gimbal, 0.0, np.arctan2(-sign * m[..., i, j], m[..., i, i]))
    return np.rad2deg(np.stack([a, b, c], -1))

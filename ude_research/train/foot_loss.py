"""Foot losses for a decoder: planted feet stay put, and feet move as the real ones do.

A decoder that reconstructs every channel well can still slide its feet: the root's
velocity and the legs' rotations are separate channels, and small errors in each add up at
the foot, which the eye reads as skating. So the decoded windows are turned into joints
(differentiable forward kinematics on the mean SMPL skeleton) and two terms are added,
both in metres per second:

- `foot_contact`: on the frames where the real foot is planted (near its lowest height in
  the window and slow over the floor), the decoded foot's speed, squared (MDM's foot
  contact loss, with contacts taken from the real motion);
- `foot_vel`: the decoded feet's velocity against the real feet's, squared, on every frame.

Only the rot6d layout is supported (pelvis height, floor velocity in the heading frame,
24 6D rotations; `ude_core.motion.features`).
"""

from __future__ import annotations

import numpy as np

from ude_core.errors import UDEError

FOOT_JOINTS = (7, 10, 8, 11)  # SMPL ankles and toes, as the skating ratio measures them
CONTACT_HEIGHT = 0.05  # m above the joint's lowest point in the window
CONTACT_SPEED = 0.3  # m/s over the floor; a planted real foot moves far less


def motion_norm(run):
    """The dataset's motion mean and std as (147,) tensors on the run's device: what the
    losses here and in beat_loss.py need to turn normalised windows back into joints."""
    import torch

    return tuple(torch.from_numpy(np.asarray(run.ds.stats[k], np.float32)).to(run.dist.device)
                 for k in ("motion_mean", "motion_std"))


def joints_from_features(feats, skeleton=None):
    """rot6d features (B, T, 147), not normalised -> world joints (B, T, 24, 3), torch.
    The same path as `features.decode`: floor velocities turned by each frame's heading and
    summed, the pelvis height taken as it is."""
    import torch

    from ude_core.motion import rotations as rot
    from ude_core.motion.skeleton import Skeleton, forward_kinematics

    skeleton = skeleton or Skeleton()
    b, t, d = feats.shape
    if d != 147:
        raise UDEError(f"foot losses need the rot6d layout (147 channels), got {d}")
    mats = rot.sixd_to_matrix(feats[..., 3:].reshape(b, t, 24, 6))
    forward = mats[:, :, 0, :, 2]  # the root's local +Z in world axes
    yaw = torch.atan2(forward[..., 0], forward[..., 2])
    c, s = torch.cos(yaw), torch.sin(yaw)
    lx, lz = feats[..., 1], feats[..., 2]
    vx, vz = c * lx + s * lz, -s * lx + c * lz
    trans = torch.stack([torch.cumsum(vx, 1), feats[..., 0], torch.cumsum(vz, 1)], -1)
    pos, _ = forward_kinematics(mats, trans, np.asarray(skeleton.offsets, np.float32), skeleton.parents)
    return pos


def foot_losses(recon, target, mean, std, fps: float, mask=None) -> dict:
    """recon, target: normalised windows (B, T, 147); mean, std: the dataset's (147,)
    tensors; mask (B, T) True on the frames that count (None: all).
    -> {"foot_contact", "foot_vel", "contact_share"} (scalars, torch)."""
    import torch

    if recon.shape[1] < 2:
        zero = recon.new_zeros(())
        return {"foot_contact": zero, "foot_vel": zero, "contact_share": zero}
    feet = list(FOOT_JOINTS)
    pred = joints_from_features(recon * std + mean)[:, :, feet]
    with torch.no_grad():
        valid = torch.ones(recon.shape[:2], dtype=torch.bool, device=recon.device) if mask is None else mask.bool()
        real = joints_from_features(target * std + mean)[:, :, feet]
        real_v = (real[:, 1:] - real[:, :-1]) * fps
        y = real[..., 1].masked_fill(~valid[..., None], float("inf"))
        height = real[..., 1] - y.amin(1, keepdim=True)
        step = (valid[:, 1:] & valid[:, :-1])[..., None].expand(-1, -1, len(feet))
        planted = step & (height[:, 1:] < CONTACT_HEIGHT) & (height[:, :-1] < CONTACT_HEIGHT) \
            & (real_v[..., [0, 2]].norm(dim=-1) < CONTACT_SPEED)
    pred_v = (pred[:, 1:] - pred[:, :-1]) * fps
    m, s = planted.to(pred_v.dtype), step.to(pred_v.dtype)
    contact = ((pred_v[..., [0, 2]] ** 2).sum(-1) * m).sum() / m.sum().clamp_min(1.0)
    vel = (((pred_v - real_v) ** 2).sum(-1) * s).sum() / s.sum().clamp_min(1.0)
    return {"foot_contact": contact, "foot_vel": vel, "contact_share": m.sum() / s.sum().clamp_min(1.0)}


def foot_loss(recon, target, mean, std, fps: float, weight: float, mask=None):
    """The weighted sum a trainer adds, and the terms for its log. The velocities are in
    m/s, their squares around 0.1-0.5 for a decoder that slides; a tenth of them sits beside
    the normalised reconstruction terms (about 0.1-0.4) at weight 1."""
    terms = foot_losses(recon, target, mean, std, fps, mask)
    return weight * 0.1 * (terms["foot_contact"] + 0.5 * terms["foot_vel"]), terms

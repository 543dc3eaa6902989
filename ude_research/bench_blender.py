"""The Blender half of `ude bench` (ude_research.bench runs it in a child process with bpy,
so the engine itself never imports bpy): writing keys and retargeting onto a rig."""

from __future__ import annotations

import json
import time

import numpy as np

from ude_research.bench import peak_mb


def blender_child(frames: int, rigify: bool) -> None:
    """In a child process with bpy: keys for `frames` x 24 bones on the SMPL armature, and
    the same motion retargeted onto a generated Rigify rig."""
    import bpy

    from ude_blender import apply as ap, blender_rig, keys
    from ude_blender.pure import mapping as mp, rig_retarget as retarget

    rng = np.random.default_rng(0)
    t = np.arange(frames)[:, None, None] / 20.0
    poses = 0.35 * np.sin(2 * np.pi * rng.uniform(0.2, 1.2, (1, 24, 3)) * t + rng.uniform(0, 6.3, (1, 24, 3)))
    trans = np.stack([np.zeros(frames), 0.9 + 0.03 * np.sin(np.arange(frames) / 5.0), np.arange(frames) * 0.02], 1)
    at = np.arange(1, frames + 1)
    out = {"frames": frames, "blender": bpy.app.version_string}

    bpy.ops.wm.read_factory_settings(use_empty=True)
    arm = blender_rig.create_smpl_armature(bpy.context.scene.collection, body="NONE")
    m = ap.smpl_mapping(arm.data.bones.keys())
    p = ap.prepare(arm, m)
    t0 = time.perf_counter()
    channels = retarget.channels(p, retarget.solve(p, poses, trans))
    out["smpl_retarget"] = round(time.perf_counter() - t0, 4)
    spent = []
    for attempt in range(3):
        writer = keys.ActionWriter(arm, f"bench {attempt}")
        t0 = time.perf_counter()
        out["keys"] = writer.write(channels, at)
        spent.append(time.perf_counter() - t0)
    out["keys_write"] = round(min(spent), 4)

    if rigify:
        bpy.ops.preferences.addon_enable(module="rigify")
        bpy.ops.object.armature_human_metarig_add()
        bpy.ops.pose.rigify_generate()
        rig = bpy.data.objects["rig"]
        m = mp.detect(rig.data.bones.keys(), mp.load_presets(mp.bundled_dir()), "rig")
        t0 = time.perf_counter()
        p = ap.prepare(rig, m)  # measures what follows what through the rig's constraints
        t1 = time.perf_counter()
        channels = retarget.channels(p, retarget.solve(p, poses, trans), m.properties)
        t2 = time.perf_counter()
        writer = keys.ActionWriter(rig, "bench rigify")
        out["rigify_keys"] = writer.write(channels, at)
        t3 = time.perf_counter()
        out.update(rigify_prepare=round(t1 - t0, 4), rigify_retarget=round(t2 - t1, 4),
                   rigify_keys_write=round(t3 - t2, 4), rigify_total=round(t3 - t0, 4))
    out["peak_memory_mb"] = peak_mb()
    print(json.dumps(out))

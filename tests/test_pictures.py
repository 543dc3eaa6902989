"""The README's pictures: a strip of frames rendered headless on the stand-in body.

The render runs in its own process, as the demo runs it (a render loads Mesa's LLVM, and a
later import of triton by torch would crash this test process).
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

from ude_core.motion.motion import KIND_AUDIO, KIND_TEXT, Motion
from ude_core.motion.skeleton import pelvis_height
from ude_research import pictures

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None,
                               reason="the pictures are rendered with the bpy module, which is not installed")


def test_tiles_sit_under_their_time_and_move_to_beats_in_music_only():
    times, on_beat = pictures.tile_times(4.0, 4, beats=[0.4, 2.4, 3.2], music_spans=[(2.0, 4.0)])
    # 0.5 is in text (its beat at 0.4 is ignored); 2.5 and 3.5 snap to the music's beats.
    assert times.tolist() == [0.5, 1.5, 2.4, 3.2] and on_beat.tolist() == [False, False, True, True]
    row = pictures.timeline(100, 4.0, [(0.0, 2.0, "text"), (2.0, 4.0, "audio")], [2.4], times)
    assert row.shape == (pictures.TIMELINE_PX, 100, 3)
    mid = pictures.TIMELINE_PX // 2
    assert tuple(row[mid, 10]) == pictures.TEXT_COLOUR and tuple(row[mid, 80]) == pictures.MUSIC_COLOUR
    assert tuple(row[mid, 59]) == pictures.BEAT_COLOUR  # 2.4 s of 4 s across 100 px


@needs_bpy
def test_a_two_frame_strip_shows_the_body_on_a_beat(tmp_path):
    frames = 8
    trans = np.zeros((frames, 3))
    trans[:, 1] = pelvis_height()
    poses = np.zeros((frames, 24, 3))
    poses[:, 16, 2] = np.linspace(0, -1.2, frames)  # the left shoulder raises the arm
    motion = Motion(20.0, trans, poses, segments=np.array([[0, 4, KIND_TEXT], [4, 8, KIND_AUDIO]]))
    path = tmp_path / "m.npz"
    motion.save(path)
    out = tmp_path / "strip.png"
    pictures.render(path, out, beats=[0.3], tiles=2, size=(120, 90))
    assert out.stat().st_size < 30_000

    import bpy

    img = bpy.data.images.load(str(out))
    try:
        assert tuple(img.size) == (120, 90)
        px = np.empty(120 * 90 * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(img)
    rgb = px.reshape(90, 120, 4)[::-1, :, :3]  # top row first
    tile_h = 90 - pictures.TIMELINE_PX
    left, right = rgb[:tile_h, 0:58], rgb[3:tile_h - 3, 63:115]  # inside the second tile's frame
    # The body (the add-on's stand-in grey-blue) stands out from the floor in each tile:
    # there are pixels much darker than the floor's usual shade.
    for tile in (left, right):
        floor = np.median(tile.mean(axis=2))
        assert (tile.mean(axis=2) < floor - 0.15).sum() > 40
    # The second tile's moment (0.3 s, in music) is on the beat: its frame is orange.
    assert np.allclose(rgb[1, 60:120:10], pictures.BEAT_COLOUR, atol=0.02)
    assert not np.allclose(rgb[1, 0:58:10], pictures.BEAT_COLOUR, atol=0.02)


@needs_bpy
def test_the_command_says_what_is_wrong(tmp_path):
    import subprocess
    import sys

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "ude_research.pictures", str(tmp_path / "none.npz"),
                        str(tmp_path / "x.png")], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("pictures: error:")

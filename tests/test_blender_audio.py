"""Sequencer audio: the exact part of the file a strip plays, motion placed where it plays.

Blender's own mixdown is the referee: a click at a known second of the file must sound
at the scene frame our arithmetic says.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

import ude_blender  # noqa: E402
from ude_blender import keys, sequencer


from test_blender_support import addon, fake  # noqa: E402,F401  (shared fixtures)

pytestmark = tb.needs_sound


@pytest.fixture(scope="module")
def song(tmp_path_factory):
    return tb.make_wav(tmp_path_factory.mktemp("audio") / "song.wav", 10.0, clicks=[3.0])


def click_frame(scene, path):
    """Scene frame at which the mixdown's loud click sounds."""
    import soundfile

    bpy.ops.sound.mixdown(filepath=str(path), container="WAV", codec="PCM", format="S16")
    y, sr = soundfile.read(str(path))
    y = y if y.ndim == 1 else y[:, 0]
    return scene.frame_start + np.argmax(np.abs(y) > 0.5) / sr * sequencer.fps_of(scene)


def add_strip(scene, song, frame_start=100, final_start=None, final_end=None, offset=0.0):
    ed = scene.sequence_editor_create()
    strip = tb.strips(ed).new_sound("song", song, 1, frame_start)
    if final_start is not None:
        setattr(strip, sequencer.strip_attr(strip, "frame_final_start"), final_start)
    if final_end is not None:
        setattr(strip, sequencer.strip_attr(strip, "frame_final_end"), final_end)
    strip.sound_offset = offset
    return strip


def test_strips_are_read_and_made_by_this_blenders_names(fake, song):
    # 5.1 deprecated the old range names (6.0 removes them): neither reading a strip nor
    # adding one may touch them where the new names exist.
    import warnings

    scene = bpy.context.scene
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        strip = sequencer.add_sound_strip(scene, song, 1.0, 4.0, 30.0, name="named")
        seg, frame = sequencer.strip_segment(scene, "named")
    assert strip.name == "named"
    assert (seg.start, seg.end, frame) == (pytest.approx(1.0), pytest.approx(4.0, abs=0.05), 30)


@pytest.mark.parametrize("fps,fps_base,final_start,offset", [(24, 1.0, 124, 0.0), (30, 1.001, 110, 0.25),
                                                               (25, 1.0, 100, -0.4)])
def test_strip_range_agrees_with_blenders_mixdown(fake, song, tmp_path, fps, fps_base, final_start, offset):
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = fps, fps_base
    scene.frame_start, scene.frame_end = 1, 600
    add_strip(scene, song, 100, final_start, None, offset)
    seg, frame = sequencer.strip_segment(scene, "song")
    # file second 3.0 (the click) sounds `3.0 - start` seconds after the strip's audible start
    expected = frame + (3.0 - seg.start) * sequencer.fps_of(scene)
    assert click_frame(scene, tmp_path / "mix.wav") == pytest.approx(expected, abs=0.05)


def test_a_strip_we_add_plays_exactly_the_part(fake, song, tmp_path):
    scene = bpy.context.scene
    scene.render.fps = 24
    scene.frame_start, scene.frame_end = 1, 400
    strip = sequencer.add_sound_strip(scene, song, 2.2, 6.0, 37.4)
    seg, frame = sequencer.strip_segment(scene, strip.name)
    assert (seg.start, frame) == pytest.approx((2.2 + (38 - 37.4) / 24, 38), abs=1e-6)
    assert seg.end == pytest.approx(6.0, abs=0.5 / 24)  # the end handle sits on a whole frame
    # the file's second 3.0 lands (3.0 - 2.2) s after frame 37.4
    assert click_frame(scene, tmp_path / "mix.wav") == pytest.approx(37.4 + 0.8 * 24, abs=0.05)


def test_trimmed_strip_drives_the_motion_where_it_plays(fake, song):
    scene = bpy.context.scene
    scene.render.fps = 24
    add_strip(scene, song, 100, 124, 292)  # plays seconds 1..8 of the file from frame 124
    item = scene.ude.segments.add()
    item.kind, item.source, item.strip = "AUDIO", "STRIP", "song"
    bpy.ops.ude.generate()
    (seg,), _ = fake.calls[-1]
    assert (seg.path, seg.start, seg.end) == (os.path.normpath(song), pytest.approx(1.0), pytest.approx(8.0))
    action = scene.ude.target.animation_data.action
    fc = keys.action_fcurves(action)[0]
    assert fc.keyframe_points[0].co[0] == 124
    assert fc.keyframe_points[-1].co[0] == 124 + 7 * 24 - 1  # 7 s = 140 motion frames
    assert (scene.frame_start, scene.frame_end) == (124, 291)


def test_text_then_audio_chain_lands_on_the_timeline(fake, song):
    scene = bpy.context.scene
    scene.render.fps = 24
    add_strip(scene, song, 200, 224, 272)  # seconds 1..3 from frame 224
    text = scene.ude.segments.add()
    text.kind, text.prompt, text.seconds = "TEXT", "a person bows", 2.0
    audio = scene.ude.segments.add()
    audio.kind, audio.source, audio.strip = "AUDIO", "STRIP", "song"
    scene.ude.nla = True
    bpy.ops.ude.generate()
    segs, _ = fake.calls[-1]
    assert [s.kind for s in segs] == ["text", "audio"]
    track = scene.ude.target.animation_data.nla_tracks["UDE segments"]
    spans = [(s.frame_start, s.frame_end) for s in track.strips]
    assert spans == [(176, 224), (224, 272)]  # the text ends where the music starts
    assert (scene.frame_start, scene.frame_end) == (176, 271)
    assert not bpy.context.window_manager.ude_status.info.count("|")  # no misalignment warning


def test_audio_then_text_keeps_the_audio_in_place(fake, song):
    scene = bpy.context.scene
    scene.render.fps = 30
    add_strip(scene, song, 50)  # the whole 10 s file from frame 50
    audio = scene.ude.segments.add()
    audio.kind, audio.source, audio.strip = "AUDIO", "STRIP", "song"
    text = scene.ude.segments.add()
    text.kind, text.prompt, text.seconds = "TEXT", "a person sits down", 1.0
    bpy.ops.ude.generate()
    fc = keys.action_fcurves(scene.ude.target.animation_data.action)[0]
    assert fc.keyframe_points[0].co[0] == 50 and fc.keyframe_points[-1].co[0] == 50 + 11 * 30 - 1


@pytest.mark.parametrize("problem,match", [("packed", "packed into the .blend"), ("missing", "not found"),
                                           ("relative", "not saved yet"), ("not_sound", "not a sound strip"),
                                           ("no_strip", "no strip named")])
def test_bad_strips_get_a_clear_error(fake, song, tmp_path, problem, match):
    scene = bpy.context.scene
    strip = add_strip(scene, song)
    if problem == "packed":
        strip.sound.pack()
    elif problem == "missing":
        strip.sound.filepath = str(tmp_path / "gone.wav")
    elif problem == "relative":
        strip.sound.filepath = "//song.wav"
    elif problem == "not_sound":
        new_effect = tb.strips(scene.sequence_editor).new_effect
        try:  # 5.0 takes a length; 4.2-4.5 a frame_end
            new_effect("color", "COLOR", 2, frame_start=1, length=10)
        except TypeError:
            new_effect("color", "COLOR", 2, frame_start=1, frame_end=11)
    item = scene.ude.segments.add()
    item.kind, item.source = "AUDIO", "STRIP"
    item.strip = {"not_sound": "color", "no_strip": "nope"}.get(problem, "song")
    with pytest.raises(RuntimeError, match=match):
        bpy.ops.ude.generate()
    assert not fake.calls and "\n" not in bpy.context.window_manager.ude_status.error


def test_relative_path_of_a_saved_file(fake, song, tmp_path):
    import shutil

    shutil.copy(song, tmp_path / "song.wav")
    scene = bpy.context.scene
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    scene = bpy.context.scene
    add_strip(scene, str(tmp_path / "song.wav")).sound.filepath = "//song.wav"
    seg, frame = sequencer.strip_segment(scene, "song")
    assert seg.path == os.path.normpath(str(tmp_path / "song.wav")) and frame == 100

"""The headless batch: .blend files that reopen with their animation and their music,
exports through Blender's bundled exporters, job lists split into shards, one-line errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

from ude_blender import batch, keys, sequencer
from ude_core.io.bvh import read_bvh

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def fake(monkeypatch):
    return tb.use_fake_pipeline(monkeypatch)


@pytest.fixture(scope="module")
def song(tmp_path_factory):
    return tb.make_wav(tmp_path_factory.mktemp("batch") / "song.wav", 6.0)


def reopen(path):
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    return bpy.context.scene


@tb.needs_sound
def test_text_then_audio_to_blend_reopens_with_animation_and_music(fake, song, tmp_path, capsys):
    out = tmp_path / "wave.blend"
    rc = batch.main(["--text", "a person waves", "--seconds", "1", "--audio", song, "--start", "1.5",
                     "--end", "3.0", "--fps", "25", "--out", str(out), "--seed", "3"])
    assert rc == 0, capsys.readouterr().err
    (segs, options), = fake.calls
    assert [s.kind for s in segs] == ["text", "audio"] and options.seed == 3
    scene = reopen(out)
    arm = bpy.data.objects["SMPL"]
    action = arm.animation_data.action
    frames = [k.co[0] for k in keys.action_fcurves(action)[0].keyframe_points]
    # 1 s of text + 1.5 s of audio (rounded down to 4 motion frames: 1.4 s) at 25 fps
    assert (frames[0], frames[-1]) == (1, 60) and (scene.frame_start, scene.frame_end) == (1, 60)
    (strip,) = [s for s in tb.strips_all(scene.sequence_editor) if s.type == "SOUND"]
    start, end, content = (getattr(strip, sequencer.strip_attr(strip, k))
                           for k in ("frame_final_start", "frame_final_end", "frame_start"))
    assert start == 26 and end == 26 + 35  # where the audio part is
    assert (start - content) / 25 - strip.sound_offset == pytest.approx(1.5)
    assert os.path.samefile(bpy.path.abspath(strip.sound.filepath), song)
    assert "wave.blend" in capsys.readouterr().out


def _bone_heads(arm, scene, frames) -> np.ndarray:
    """(frames, bones, 3): each pose bone's head in world space, bones in name order."""
    bones = sorted(arm.pose.bones, key=lambda b: b.name)
    out = []
    for f in frames:
        scene.frame_set(int(f))
        mw = np.array(arm.matrix_world)
        out.append([(mw @ np.r_[np.array(b.head), 1.0])[:3] for b in bones])
    return np.array(out)


def _import_back(path: Path, fps: int):
    """Import an exported file into an empty scene; its one armature, its action, the scene."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = fps  # glTF keeps seconds: frames come back at the scene's rate
    if path.suffix == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path), anim_offset=0.0)  # (by default it shifts keys by +1)
    else:
        bpy.ops.import_scene.gltf(filepath=str(path))
    (arm,) = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert arm.animation_data is not None and arm.animation_data.action is not None, f"{path.name}: no animation"
    return arm, arm.animation_data.action, scene


@tb.needs_sound
def test_exports_through_blenders_exporters(fake, song, tmp_path):
    outs = [tmp_path / n for n in ("m.fbx", "m.glb", "m.bvh")]
    args = ["--text", "a person jumps", "--seconds", "0.4", "--audio", song, "--end", "0.4", "--fps", "20"]
    for o in outs:
        args += ["--export", str(o)]
    assert batch.main(args) == 0
    for o in outs:
        assert o.stat().st_size > 1000, o
    assert outs[0].read_bytes()[:18] == b"Kaydara FBX Binary"
    assert outs[1].read_bytes()[:4] == b"glTF"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ude-")]  # no temporary leftovers
    # 0.4 s of text + 0.4 s of audio at 20 fps: frames 1-16; the stand-in walks 0.02 m a frame.
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (1, 16)
    frames = range(1, 17)
    want = _bone_heads(bpy.data.objects["SMPL"], scene, frames)
    assert np.ptp(want, axis=0).max() > 0.25  # the motion the exports must carry
    for path, tol in ((outs[0], 0.01), (outs[1], 1e-3)):
        arm, action, scene = _import_back(path, 20)
        assert len(arm.data.bones) == 24 and "Pelvis" in arm.data.bones, path.name
        assert tuple(action.frame_range) == pytest.approx((1, 16)), f"{path.name}: frames {tuple(action.frame_range)}"
        curves = {(f.data_path, f.array_index): f for f in keys.action_fcurves(action)}
        pelvis = [curves[('pose.bones["Pelvis"].location', i)] for i in range(3)]
        assert max(np.ptp([k.co[1] for k in c.keyframe_points]) for c in pelvis) > 0.25, f"{path.name}: hips stay"
        knee = [curves[('pose.bones["L_Knee"].rotation_quaternion', i)] for i in range(4)]
        assert max(np.ptp([k.co[1] for k in c.keyframe_points]) for c in knee) > 0.05, f"{path.name}: knee stays"
        got = _bone_heads(arm, scene, frames)
        assert got.shape == want.shape
        err = np.abs(got - want).max()
        assert err < tol, f"{path.name}: bones {err:.4f} m from the exported motion"
    bvh = read_bvh(outs[2])  # Blender's own BVH exporter, read by ours
    assert bvh.num_frames == 16 and bvh.frame_time == pytest.approx(0.05) and bvh.num_joints == 24
    pos, _ = bvh.fk()
    assert np.ptp(pos[:, bvh.names.index("Pelvis")], axis=0).max() > 0.25


def test_rig_from_a_blend_file(fake, tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    tb.mixamo_apose(name="Hero")
    tb.mixamo_apose(name="Extra", seed=5)
    rig_file = tmp_path / "rigs.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(rig_file))
    out = tmp_path / "hero.blend"
    assert batch.main(["--text", "a person walks", "--seconds", "1", "--rig", f"{rig_file}:Hero",
                       "--out", str(out)]) == 0
    reopen(out)
    hero = bpy.data.objects["Hero"]
    assert hero.animation_data.action is not None and bpy.data.objects["Extra"].animation_data is None
    paths = {f.data_path for f in keys.action_fcurves(hero.animation_data.action)}
    assert 'pose.bones["mixamorig:LeftArm"].rotation_quaternion' in paths
    # two armatures and no :OBJECT -> a one-line error naming them
    r = batch.main(["--text", "x", "--rig", str(rig_file), "--out", str(tmp_path / "no.blend")])
    assert r == batch.EXIT_USER_ERROR and not (tmp_path / "no.blend").exists()


@tb.needs_sound
def test_job_file_in_shards(fake, song, tmp_path):
    (tmp_path / "jobs.toml").write_text(f"""
seed = 7
[[jobs]]
out = "a.blend"
[[jobs.segments]]
kind = "text"
prompt = "a person waves"
seconds = 1
[[jobs]]
out = "b.blend"
export = "b.bvh"
in_place = true
[[jobs.segments]]
kind = "audio"
path = "{song}"
end = 1.0
[[jobs]]
out = "c.npz"
[[jobs.segments]]
kind = "text"
prompt = "a person sits"
seconds = 0.6
""")
    job = str(tmp_path / "jobs.toml")
    assert batch.main(["--job", job, "--shard", "1/2"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == ["b.blend", "b.bvh", "jobs.toml"]
    assert batch.main(["--job", job, "--shard", "0/2"]) == 0
    assert (tmp_path / "a.blend").is_file() and (tmp_path / "c.npz").is_file()
    assert all(options.seed == 7 for _, options in fake.calls) and len(fake.calls) == 3
    scene = reopen(tmp_path / "b.blend")
    assert len([s for s in tb.strips_all(scene.sequence_editor) if s.type == "SOUND"]) == 1


@pytest.mark.parametrize("args,match", [
    (["--text", "x"], "nothing to write"),
    (["--text", "x", "--out", "/nonexistent/dir/a.blend"], "does not exist"),
    (["--audio", "/nonexistent.wav", "--out", "a.blend"], "not found"),
    (["--text", "x", "--out", "a.txt"], "output must be"),
    (["--text", "x", "--out", "a.blend", "--shard", "0/2"], "--shard needs --job"),
    (["--text", "x", "--out", "a.blend", "--render-size", "big"], "--render-size"),
    (["--text", "x", "--seconds", "-1", "--out", "a.blend"], "seconds must be positive"),
])
def test_user_errors_are_one_line_exit_2(fake, tmp_path, capsys, args, match, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert batch.main(args) == batch.EXIT_USER_ERROR
    err = capsys.readouterr().err.strip()
    assert err.startswith("ude_blender.batch: error:") and match in err and "\n" not in err
    assert not fake.calls


def test_bad_shard_and_unknown_job_keys(fake, tmp_path, capsys):
    (tmp_path / "j.toml").write_text('[[jobs]]\nout = "a.blend"\ncolour = "red"\n[[jobs.segments]]\n'
                                     'kind = "text"\nprompt = "x"\nseconds = 1\n')
    assert batch.main(["--job", str(tmp_path / "j.toml")]) == 2
    assert "unknown key(s) colour" in capsys.readouterr().err
    assert batch.main(["--job", str(tmp_path / "j.toml"), "--shard", "2/2"]) == 2
    assert "0 <= I < N" in capsys.readouterr().err


class _Strip42:
    """A sound strip as 4.2 has it: the old range names and no sound_offset (its wheel has no
    Audaspace, so a real one cannot be made here)."""
    __slots__ = ("name", "channel", "frame_start", "frame_final_start", "frame_final_end")


def test_a_strip_we_add_on_42_plays_the_part_to_half_a_frame():
    class Strips:
        def new_sound(self, name, path, channel, frame_start):
            strip = _Strip42()
            strip.name, strip.channel, strip.frame_start = name, channel, frame_start
            return strip

    class Scene:
        render = type("Render", (), {"fps": 24, "fps_base": 1.0})()
        sequence_editor = type("Editor", (), {"strips": Strips(), "strips_all": []})()

    strip = sequencer.add_sound_strip(Scene(), "song.wav", 2.23, 6.0, 37.4)
    # file time at frame f: (f - frame_start) / fps; the part starts at the first whole frame, 38
    assert strip.frame_final_start == 38
    assert (38 - strip.frame_start) / 24 == pytest.approx(2.23 + 0.6 / 24, abs=0.5 / 24)
    assert (strip.frame_final_end - strip.frame_start) / 24 == pytest.approx(6.0, abs=0.5 / 24)


def test_module_runs_headless_as_a_command(tmp_path):
    """python -m ude_blender.batch, in its own process: bad input gets one line and exit 2."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "ude_blender.batch", "--text", "x", "--out", str(tmp_path / "a.txt")],
                       capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("ude_blender.batch: error:")
    r = subprocess.run([sys.executable, "-m", "ude_blender.batch", "--help"], capture_output=True, text=True,
                       timeout=120, env=env)
    assert r.returncode == 0 and "--shard" in r.stdout and "--rig" in r.stdout


def test_real_engine_end_to_end_with_a_preview_render(tmp_path, song):
    """A real (untrained) model bundle, text then audio, a .blend and a preview movie (text
    alone where this bpy module cannot make sound strips: the 4.2 one).

    In its own process: a render loads Mesa's LLVM, after which a later import of triton
    (torch pulls it in for meta-device construction) would crash this test process.
    """
    pytest.importorskip("torch", reason="the real engine needs torch")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    model = tmp_path / "model"
    r = subprocess.run([sys.executable, "-m", "ude_core.cli", "init", str(model)], capture_output=True,
                       text=True, timeout=300, env=env)
    assert r.returncode == 0, f"ude init failed: {r.stderr.strip()[-300:]}"
    out, movie = tmp_path / "real.blend", tmp_path / "real.mp4"
    segments = ["--seconds", "1", "--audio", song, "--start", "2", "--end", "2.8"] if tb.SOUND else ["--seconds", "1.8"]
    r = subprocess.run([sys.executable, "-m", "ude_blender.batch", "--text", "a person waves", *segments,
                        "--model", str(model), "--fps", "20",
                        "--out", str(out), "--render", str(movie), "--render-size", "64x48"],
                       capture_output=True, text=True, timeout=400, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    scene = reopen(out)
    fc = keys.action_fcurves(bpy.data.objects["SMPL"].animation_data.action)[0]
    frames = np.array([k.co[0] for k in fc.keyframe_points])
    assert frames[0] == 1 and frames[-1] == 36 and scene.frame_end == 36  # 1 s text + 0.8 s audio at 20 fps
    data = movie.read_bytes()
    assert b"avc1" in data  # H.264 video
    if tb.SOUND:
        (strip,) = [s for s in tb.strips_all(scene.sequence_editor) if s.type == "SOUND"]
        assert tuple(getattr(strip, sequencer.strip_attr(strip, k))
                     for k in ("frame_final_start", "frame_final_end")) == (21, 37)
        assert b"mp4a" in data  # with the AAC soundtrack

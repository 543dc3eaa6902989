"""`make demo`: the main job on the built-in model, start to finish.

Generates motion from a prompt, from a song (synthesised here, so the demo needs no
files), and from the two chained; writes .npz and .bvh files into `demo_out/`, and, when
the bpy module is installed, a .blend with the animated SMPL rig and a picture of each
motion (demo_*.png, ude_research.pictures; `--pictures docs/images` writes the README's).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from ude_core.errors import UDEError

PROMPT = "an old man waves with his left hand"


def _song(folder: Path, seconds: float = 12.0, bpm: float = 120.0) -> Path:
    import soundfile as sf

    from ude_research.data.music_synth import synthesize

    music = synthesize(seconds, bpm=bpm, genre=None, seed=7)
    path = folder / f"demo_song_{bpm:g}bpm.wav"
    sf.write(path, music.samples, music.sample_rate)
    return path


def _model(model: str | None, scratch: Path) -> tuple[str, bool]:
    from ude_core.inference.pipeline import default_model_dir

    if model:
        return model, True
    found = default_model_dir()
    if found is not None:
        return str(found), True
    from ude_core.models.bundle import init_bundle
    from ude_core.models.config import default_config

    print("no trained model in assets/ yet: using a randomly initialised one "
          "(the motion will be noise-like, but every stage runs)")
    path = scratch / "random-model"
    init_bundle(path, default_config(), seed=0)
    return str(path), False


def run(out: Path, model: str | None = None, pictures: Path | None = None) -> list[Path]:
    from ude_core.io.bvh import write_bvh
    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import UDEPipeline
    from ude_core.io.bvh_to_smpl import motion_to_bvh

    out.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="ude-demo-"))
    model_dir, trained = _model(model, scratch)
    song = _song(out)
    pipe = UDEPipeline.load(model_dir)
    jobs = {
        "text": [Segment("text", prompt=PROMPT, seconds=6.0)],
        "music": [Segment("audio", path=str(song), start=0.0, end=10.0)],
        "text_then_music": [Segment("text", prompt="a person walks forward", seconds=4.0),
                            Segment("audio", path=str(song), start=2.0, end=10.0)],
    }
    written, motions = [], {}
    for name, segments in jobs.items():
        t = time.perf_counter()
        (motion,) = pipe.generate(segments, Options(seed=0))
        took = time.perf_counter() - t
        npz, bvh = out / f"{name}.npz", out / f"{name}.bvh"
        motion.save(npz)
        write_bvh(bvh, motion_to_bvh(motion))
        written += [npz, bvh]
        motions[name] = motion
        print(f"{name}: {motion.seconds:.1f} s of motion in {took:.2f} s -> {npz.name}, {bvh.name}")
    blend = _blend(out, jobs["text_then_music"], model_dir)
    if blend:
        written.append(blend)
        written += _pictures(pictures or out, jobs, motions, out)  # bpy is there too
    if not trained:
        print("note: train a model (docs/training.md) or install one to get real motion")
    return written


def _blend(out: Path, segments, model_dir: str) -> Path | None:
    """The chained job through the add-on's headless batch, when bpy is importable."""
    import importlib.util

    if importlib.util.find_spec("bpy") is None or importlib.util.find_spec("ude_blender") is None:
        return None
    try:
        from ude_blender import batch
    except ImportError:
        return None
    path = out / "text_then_music.blend"
    args = ["--model", model_dir, "--out", str(path), "--text", segments[0].prompt,
            "--seconds", str(segments[0].seconds), "--audio", segments[1].path,
            "--start", str(segments[1].start), "--end", str(segments[1].end)]
    if batch.main(args) != 0:
        raise UDEError("the headless Blender batch failed (see the message above)")
    print(f"blender: {path.name} (SMPL rig, one action, the song in the sequencer)")
    return path


def _pictures(folder: Path, jobs, motions, out: Path) -> list[Path]:
    """A strip of frames of each motion (only called where bpy is importable)."""
    from ude_research import pictures

    t = time.perf_counter()
    paths = []
    for name, segments in jobs.items():
        path = folder / f"demo_{name}.png"
        pictures.render(out / f"{name}.npz", path, pictures.beat_times(motions[name], segments))
        paths.append(path)
    sizes = ", ".join(f"{p.name} {p.stat().st_size // 1024} KB" for p in paths)
    print(f"pictures in {time.perf_counter() - t:.1f} s: {sizes} in {folder}")
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="demo_out")
    p.add_argument("--model")
    p.add_argument("--pictures", help="folder for the pictures (default: --out)")
    a = p.parse_args(argv)
    try:
        run(Path(a.out), a.model, Path(a.pictures) if a.pictures else None)
    except UDEError as e:
        print(f"demo: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

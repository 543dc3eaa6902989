"""The `ude` command line.

Every subcommand is a small function over the library; user errors (UDEError) become
one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from .errors import UDEError, unknown_keys

EXIT_USER_ERROR = 2


def cmd_convert(a) -> int:
    src, dst = Path(a.input), Path(a.output)
    if dst.suffix.lower() not in (".bvh", ".npz"):
        raise UDEError(f"{dst}: unknown output format {dst.suffix!r} (use .bvh or .npz)")
    from .io.motion_file import load_motion_file

    motion = load_motion_file(src, fps=a.fps or None, source_fps=a.source_fps)
    if a.canonicalize:
        motion = motion.canonicalize()
    if dst.suffix.lower() == ".npz":
        motion.save(dst)
    else:
        from .io.bvh import write_bvh
        from .io.bvh_to_smpl import motion_to_bvh

        write_bvh(dst, motion_to_bvh(motion))
    print(f"{dst}: {motion.num_frames} frames at {motion.fps:g} fps ({motion.seconds:.2f} s)")
    return 0


def _describe_motion_file(path: Path) -> dict:
    if path.suffix.lower() == ".bvh":
        from .io.bvh import read_bvh
        from .io.bvh_to_smpl import detect_mapping

        bvh = read_bvh(path)
        try:
            mapping = {smpl: bvh.names[j] for smpl, j in detect_mapping(bvh.names, bvh.parents, bvh.offsets).items()}
        except UDEError as e:
            mapping = f"none ({e})"
        return {"file": str(path), "format": "bvh", "joints": len(bvh.names),
                "channels": int(sum(len(c) for c in bvh.channels)), "frames": bvh.num_frames,
                "fps": round(1.0 / bvh.frame_time, 4), "seconds": round(bvh.num_frames * bvh.frame_time, 3),
                "smpl_mapping": mapping}
    from .motion.motion import Motion

    if path.suffix.lower() != ".npz":
        raise UDEError(f"{path}: unknown motion format {path.suffix!r} (use .bvh or .npz)")
    motion = Motion.load(path)
    info = {"file": str(path), "format": "npz", "frames": motion.num_frames, "fps": motion.fps,
            "seconds": round(motion.seconds, 3)}
    if motion.tokens is not None:
        info["tokens"] = int(len(motion.tokens))
    if motion.segments is not None:
        info["segments"] = motion.segments.tolist()
    if motion.texts:
        info["texts"] = motion.texts
    if motion.provenance:
        info["provenance"] = motion.provenance
    return info


def _describe_model(model: str | None, config_name: str | None) -> dict:
    if model:
        from .models.bundle import load_bundle

        bundle = load_bundle(model)
        config, modules = bundle.config, bundle.modules
    else:
        from .models.bundle import build_modules
        from .models.config import config_by_name

        config = config_by_name(config_name)
        modules = build_modules(config)
    from .models.bundle import count_parameters

    params = {name: count_parameters(m) for name, m in modules.items()}
    return {"model": model or config_name, "config": config.to_dict(), "parameters": params,
            "parameters_total": sum(params.values())}


def cmd_info(a) -> int:
    if a.model or a.config:
        info = _describe_model(a.model, a.config)
    elif a.file:
        info = _describe_motion_file(Path(a.file))
    else:
        raise UDEError("info needs a motion file, --model DIR or --config NAME")
    if a.json:
        print(json.dumps(info, indent=2))
    else:
        for key, value in info.items():
            print(f"{key}: {value}")
    return 0


def _write_motions(motions, out: Path) -> list[Path]:
    """Write each sample; several samples get -1, -2, ... before the suffix."""
    paths = [out] if len(motions) == 1 else [out.with_name(f"{out.stem}-{i + 1}{out.suffix}")
                                             for i in range(len(motions))]
    for motion, path in zip(motions, paths):
        if path.suffix.lower() == ".bvh":
            from .inference.provenance import write_sidecar
            from .io.bvh import write_bvh
            from .io.bvh_to_smpl import motion_to_bvh

            write_bvh(path, motion_to_bvh(motion))
            if motion.provenance:  # a BVH has no room for it: NAME.json beside it
                write_sidecar(path, motion.provenance)
        else:
            motion.save(path)  # the provenance goes inside
    return paths


def add_generate_arguments(g) -> None:
    """The options of `ude generate` (also taken by the add-on's headless batch)."""
    from .inference.job import MAX_BEAT_ACCENT, MAX_PROMPT_WEIGHT, Options

    g.add_argument("--text", help="a prompt, e.g. 'a person waves with the left hand'")
    g.add_argument("--seconds", type=float, default=4.0, help="length of the text segment (default 4)")
    g.add_argument("--audio", help="a music file (wav, ogg, flac); after the text segment if both are given")
    g.add_argument("--start", type=float, help="seconds into the audio file to start (default 0)")
    g.add_argument("--end", type=float, help="seconds into the audio file to end (default: its end)")
    g.add_argument("--audio-prompt", metavar="TEXT",
                   help="steer the music's motion with a prompt, e.g. 'a robot dances stiffly' or 'walks to the beat'")
    g.add_argument("--prompt-weight", type=float, metavar="W",
                   help=f"how strongly --audio-prompt steers, 0 (not at all) to {MAX_PROMPT_WEIGHT:g} "
                        f"(default {Options.prompt_weight:g})")
    g.add_argument("--job", help="a TOML job file with any list of segments")
    g.add_argument("--seed", type=int, help="random seed (default 0; overrides a job file's)")
    g.add_argument("--samples", type=int, help="number of different motions (default 1)")
    g.add_argument("--decoder", choices=("vq", "dmd"), help="vq: fast (default); dmd: the diffusion decoder, slower")
    g.add_argument("--audio-hop", type=int, metavar="TOKENS",
                   help="tokens the music window slides per step (default: the model's; 1 = the "
                        "paper's token-by-token window, slowest)")
    g.add_argument("--steps", type=int,
                   help="diffusion steps for --decoder dmd (default: the model's; 1000 = full DDPM)")
    g.add_argument("--temperature", type=float, help="token sampling temperature (default 1)")
    g.add_argument("--top-k", type=int, help="sample among the k likeliest tokens (default: the model's; 0: all)")
    g.add_argument("--top-p", type=float, help="nucleus sampling: the likeliest tokens up to this mass (default: off)")
    g.add_argument("--drafts", type=int, metavar="N",
                   help="text: draw N drafts per take and keep the one moving most like the training "
                        "clips retrieved for the prompt (default: the model's)")
    g.add_argument("--music-drafts", type=int, metavar="N",
                   help="music: draw N drafts per take and keep the one whose motion keeps the beat best "
                        "(default: the model's)")
    g.add_argument("--no-cleanup", dest="cleanup", action="store_false", default=None,
                   help="keep the decoded motion as it is: no foot locking, leg IK or grounding")
    g.add_argument("--no-beat-sync", dest="beat_sync", action="store_false", default=None,
                   help="music: keep the model's own pace and timing instead of the music's tempo and beats")
    g.add_argument("--no-beat-joins", dest="beat_joins", action="store_false", default=None,
                   help="leave the joins between text and music where the lengths put them, "
                        "not on the nearest beat of the music")
    g.add_argument("--beat-accent", type=float, metavar="DEPTH",
                   help=f"music, with beat sync: how much the motion eases into each beat, 0 (not at all) "
                        f"to {MAX_BEAT_ACCENT} (default {Options.beat_accent})")
    g.add_argument("--model", help="model bundle folder (default: the model shipped in assets/)")
    g.add_argument("--text-weights", help="CLIP ViT-B/32 weights, for a model trained with CLIP")


def options_from_args(a, base=None):
    """`base` (default Options()) with the sampling options given on the command line."""
    from .inference.job import Options

    given = {"seed": a.seed, "samples": a.samples, "decoder": a.decoder, "steps": a.steps,
             "temperature": a.temperature, "top_k": a.top_k, "top_p": a.top_p,
             "cleanup": getattr(a, "cleanup", None), "audio_hop": getattr(a, "audio_hop", None),
             "beat_sync": getattr(a, "beat_sync", None), "beat_accent": getattr(a, "beat_accent", None),
             "prompt_weight": getattr(a, "prompt_weight", None), "beat_joins": getattr(a, "beat_joins", None),
             "drafts": getattr(a, "drafts", None), "music_drafts": getattr(a, "music_drafts", None)}
    return replace(base or Options(), **{k: v for k, v in given.items() if v is not None}).validate()


def segments_from_args(a) -> tuple:
    """--text and/or --audio as segments (text first); () when neither is given."""
    import os

    from .inference.job import Segment

    if a.job and (a.text is not None or a.audio is not None):
        raise UDEError("give either --job or --text/--audio, not both")
    segments = []
    if a.text is not None:
        segments.append(Segment("text", prompt=a.text, seconds=a.seconds))
    if getattr(a, "audio_prompt", None) is not None and a.audio is None:
        raise UDEError("--audio-prompt steers a music segment: give --audio too")
    if a.audio is not None:
        segments.append(Segment("audio", prompt=getattr(a, "audio_prompt", None) or "",
                                path=os.path.abspath(a.audio), start=a.start, end=a.end))
    if not segments and not a.job:
        raise UDEError("nothing to generate: give --text, --audio or --job")
    return tuple(segments)


_SAMPLING_ARGS = ("samples", "decoder", "steps", "temperature", "top_k", "top_p", "cleanup", "audio_hop",
                  "beat_sync", "beat_accent", "prompt_weight", "beat_joins", "drafts", "music_drafts")


def _regenerate_job(a):
    """`--from FILE --regenerate N`: segment N of the motion in FILE drawn again."""
    from .inference.job import Job, Regenerate

    if a.previous is None or a.regenerate is None:
        raise UDEError("--from (the earlier motion) and --regenerate (its segment, from 1) go together")
    if a.job or a.text is not None or a.audio is not None:
        raise UDEError("--from takes the earlier motion's segments: give no --text, --audio or --job "
                       "(edit segments in a job file with `from` and `regenerate`)")
    given = [name for name in _SAMPLING_ARGS if getattr(a, name, None) is not None]
    if given:
        raise UDEError(f"--from keeps the earlier motion's options; only --seed (the segment's new seed) "
                       f"may be given, not --{given[0].replace('_', '-')}")
    if a.regenerate < 1:
        raise UDEError(f"--regenerate counts segments from 1, got {a.regenerate}")
    return Job((), out=a.out or "motion.npz", regenerate=Regenerate(a.previous, a.regenerate - 1, a.seed))


def _jobs_from_args(a):
    from .inference.job import Job, load_job_file

    if getattr(a, "previous", None) is not None or getattr(a, "regenerate", None) is not None:
        return [_regenerate_job(a)]
    segments = segments_from_args(a)
    if a.job:
        jobs = [Job(j.segments, options_from_args(a, j.options), j.out, j.extra,
                    j.regenerate and replace(j.regenerate, seed=j.regenerate.seed if a.seed is None else a.seed))
                for j in load_job_file(a.job)]
        for i, job in enumerate(jobs):
            if job.extra:
                raise unknown_keys(f"{a.job}: jobs[{i}]", job.extra)
        if a.out:
            if len(jobs) > 1:
                raise UDEError("--out names one file but the job file has several jobs (give each an `out`)")
            jobs = [replace(jobs[0], out=a.out)]
        for i, job in enumerate(jobs):
            if not job.out:
                raise UDEError(f"{a.job}: jobs[{i}] has no `out` and no --out was given")
        return jobs
    return [Job(segments, options_from_args(a), a.out or "motion.npz")]


def cmd_generate(a) -> int:
    from .inference.pipeline import UDEPipeline

    jobs = _jobs_from_args(a)
    for job in jobs:
        if Path(job.out).suffix.lower() not in (".npz", ".bvh"):
            raise UDEError(f"{job.out}: output must be .npz or .bvh")
        for seg in job.segments:
            seg.validate()
            if seg.kind == "audio" and not Path(seg.path).exists():  # before any job runs
                raise UDEError(f"audio file not found: {seg.path}")
    pipe = UDEPipeline.load(a.model, text_weights=a.text_weights)
    with _progress_bar() as progress:
        for job in jobs:
            if job.regenerate is not None:
                motions = [_regenerate(pipe, job, progress)]
            else:
                motions = pipe.generate(job.segments, job.options, progress=progress)
            for path in _write_motions(motions, Path(job.out)):
                print(f"{path}: {motions[0].num_frames} frames at {motions[0].fps:g} fps")
    return 0


def _regenerate(pipe, job, progress):
    """A job's Regenerate: the earlier .npz gives the tokens, frames and provenance (its
    segments, seeds and options); the job's own segments, if any, are the edited chain."""
    from .inference.provenance import segments_from_provenance
    from .motion.motion import Motion

    r = job.regenerate
    if Path(r.previous).suffix.lower() != ".npz":
        raise UDEError(f"{r.previous}: regenerating needs the .npz that `ude generate` wrote (its tokens)")
    previous = Motion.load(r.previous)
    if previous.tokens is None or not previous.provenance or "segments" not in previous.provenance:
        raise UDEError(f"{r.previous}: holds no tokens and provenance to regenerate from "
                       "(written by an older ude, or converted)")
    segments, options, take = segments_from_provenance(previous.provenance, r.previous)
    made_by, this = previous.provenance.get("model", {}).get("version"), pipe.model_info["version"]
    if made_by != this:
        raise UDEError(f"{r.previous} was made by model {made_by}, not by this one ({this}): give its --model")
    chain = list(job.segments) or segments
    if r.index >= len(chain):  # the engine counts from 0; what the user typed counts from 1
        raise UDEError(f"no segment {r.index + 1} to regenerate: the chain has segments 1 to {len(chain)}")
    return pipe.regenerate(previous.tokens, chain, r.index, options, seed=r.seed,
                           progress=progress, previous_segments=segments, take=take, previous_motion=previous)


class _progress_bar:
    """A tqdm bar on stderr naming the stage (silent when stderr is not a terminal)."""

    def __enter__(self):
        from tqdm import tqdm

        self.bar = tqdm(total=100, file=sys.stderr, disable=None, leave=False,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}")
        return self

    def __call__(self, stage: str, fraction: float) -> None:
        self.bar.set_description_str(stage, refresh=False)
        self.bar.n = int(100 * min(max(fraction, 0.0), 1.0))
        self.bar.refresh()

    def __exit__(self, *exc):
        self.bar.close()


def cmd_init(a) -> int:
    from .models.bundle import init_bundle
    from .models.config import config_by_name

    if Path(a.out).exists() and not a.force:
        raise UDEError(f"{a.out} already exists; refusing to replace it with random weights (use --force)")
    init_bundle(a.out, config_by_name(a.config), seed=a.seed)
    print(f"{a.out}: randomly initialised '{a.config}' model")
    return 0


COMMANDS_GROUP = "ude.commands"


def add_installed_commands(sub) -> None:
    """The subcommands other installed packages register under the entry-point group
    "ude.commands" (the research tools add data, train, eval and bench), so the engine
    never imports them and runs without them (inside Blender, for one)."""
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group=COMMANDS_GROUP), key=lambda e: e.name):
        try:
            add_parser = ep.load()
        except ImportError as e:
            print(f"ude: warning: command {ep.name!r} is unavailable ({e})", file=sys.stderr)
            continue
        add_parser(sub)


ENGINE_COMMANDS = ("convert", "info", "generate", "init")


def build_parser(installed: bool = True) -> argparse.ArgumentParser:
    """The `ude` parser; `installed=False` leaves out the installed commands (and their imports)."""
    p = argparse.ArgumentParser(prog="ude", description="UDE: text and music drive human motion.")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("convert", help="convert motion between .bvh and .npz")
    c.add_argument("input")
    c.add_argument("output")
    c.add_argument("--fps", type=float, help="resample to this frame rate")
    c.add_argument("--source-fps", type=float, help="override the frame rate a BVH claims")
    c.add_argument("--canonicalize", action="store_true", help="face +Z, start at the origin, feet on the floor")
    c.set_defaults(func=cmd_convert)

    i = sub.add_parser("info", help="describe a motion file or a model")
    i.add_argument("file", nargs="?")
    i.add_argument("--model", help="a model bundle folder")
    i.add_argument("--config", help="a configuration name (default, paper)")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=cmd_info)

    g = sub.add_parser("generate", help="generate motion from text, audio or a job file")
    add_generate_arguments(g)
    g.add_argument("--out", help="output .npz or .bvh (default motion.npz)")
    g.add_argument("--from", dest="previous", metavar="FILE.npz",
                   help="with --regenerate: a motion that `ude generate` wrote, to draw one of its segments again")
    g.add_argument("--regenerate", type=int, metavar="N",
                   help="draw segment N (from 1) of --from again, with --seed (default: its own seed); "
                        "the segments before it keep their motion exactly")
    g.set_defaults(func=cmd_generate)

    n = sub.add_parser("init", help="write a randomly initialised model bundle")
    n.add_argument("out")
    n.add_argument("--config", default="default", help="default or paper")
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--force", action="store_true", help="replace an existing bundle folder")
    n.set_defaults(func=cmd_init)

    if installed:
        add_installed_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    from .errors import user_warnings

    args = sys.argv[1:] if argv is None else argv
    # an engine command needs none of the installed ones: skip finding and importing them
    parser = build_parser(installed=not (args and args[0] in ENGINE_COMMANDS))
    a = parser.parse_args(args)
    # the user's warnings (a prompt cut short) are one line, like errors
    with user_warnings(lambda line: print(f"ude: warning: {line}", file=sys.stderr)):
        try:
            return a.func(a)
        except UDEError as e:
            print(f"ude: error: {e}", file=sys.stderr)
            return EXIT_USER_ERROR
        except KeyboardInterrupt:
            print("ude: interrupted", file=sys.stderr)
            return 130


if __name__ == "__main__":
    sys.exit(main())

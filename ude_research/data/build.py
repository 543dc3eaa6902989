"""`ude data build`: the processed training set from the Bandai Namco and CMU BVH archives.

Sources (shared/data/README.md): Bandai Namco Research Motion Dataset 1 and 2
(CC BY-NC 4.0) and a CMU Graphics Lab subset in two conversions, `przestr/` (Daz and
ASF-named skeletons) and `iclone/` (Character Creator, a T-pose prepended as frame 0).
Either the `.tar.xz` archives or their extracted folders are accepted.

Each clip is retargeted onto SMPL-24 (`ude_core.io.bvh_to_smpl.bvh_to_motion`, at CMU's true capture
rate from `CMU data.csv`), its root translation scaled from the source body's leg
length to SMPL's (otherwise a tall source body slides its SMPL feet), glitch frames at
its ends trimmed, resampled to 20 fps, canonicalised, and mirrored for augmentation.
Texts are built from the labels (several phrasings, a few held out of training), from
CMU's descriptions, from natural descriptions of each kind and from the motion itself
(describe.py). Clips are split 85/7.5/7.5 by clip, stratified by content,
deterministic by seed; a mirror (and any music pairing) stays in its original's split,
and a rebuild keeps an existing `splits.json`. Dance and rhythmic clips are paired with
synthetic music by `music_pairs.pair_with_music`. Every clip that fails is reported in
`report.json` and on stdout.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError, atomic_output
from ude_core.motion.motion import swap_left_right
from ude_research.data.card import data_card
from ude_research.data.convert import TARGET_FPS, convert_worker, one_line, smpl_leg_length
from ude_research.data.dataset import is_dance
from ude_research.data.describe import add_texts_parser, clip_rng, describe_clip, mirrored_texts
from ude_research.data.sources import BANDAI_LICENCE, CMU_LICENCE, SourceClip, list_clips, locate_sources
from ude_research.data.splits import FRACTIONS, assign_splits, read_existing_splits, stratum
from ude_research.data.texts import (CMU_TEMPLATES, HELD_OUT_CMU, HELD_OUT_TEMPLATES, TEMPLATES, evaluation_prompts,
                                     music_pair_texts, split_texts)


@dataclass
class BuildConfig:
    source: Path
    out: Path
    scratch: Path | None = None
    limit: int | None = None
    seed: int = 0
    workers: int = 2
    music: bool = True
    music_tempos: int = 8  # pairings per dance clip (and per mirror)
    music_rhythmic: int = 700  # rhythmic clips (walks, runs) paired once each, at most
    music_spread: float = 0.3  # tempo up to +-30 % off the motion's own (music_pairs.pair_with_music)
    music_texts: bool = False  # pairings also described with the music named and dances in moods (texts.music_pair_texts)
    music_upper_body: int = 0  # of a train dance clip's pairings, this many again on held legs (music_pairs.hold_legs)
    frame_repr: str = "rot6d"


def _pool_map(fn, items, workers):
    if workers <= 1 or len(items) <= 1:
        yield from map(fn, items)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # Not multiprocessing.Pool: when a worker dies (a crash in a native library), its task
    # is lost and Pool waits for it forever; the executor says so instead. Spawned, not
    # forked: a forked child that calls into torch's or numba's native thread pools set up
    # by the parent can crash.
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        try:
            yield from pool.map(fn, items, chunksize=4)
        except BrokenProcessPool:
            raise UDEError("a worker process of the build died (a crash in a native library; run again, "
                           "or with --workers 1 to see it)") from None


def _pair_worker(args):
    from ude_research.data.music_pairs import pair_with_music

    name, motion, seed, spread = args
    try:
        return name, pair_with_music(motion, seed, spread=spread), None
    except UDEError as e:
        return name, None, one_line(str(e))
    except Exception as e:
        return name, None, one_line(f"{type(e).__name__}: {e}")


def _is_dance(spec: SourceClip) -> bool:
    if spec.source == "bandai":
        return spec.labels["content"].startswith("dance")
    return stratum(spec) == "cmu:dance"


def _is_rhythmic(spec: SourceClip) -> bool:
    if spec.source == "bandai":
        return spec.labels["content"] in ("walk", "run", "dash", "walk-left", "walk-right", "walk-back")
    return stratum(spec) in ("cmu:walk", "cmu:run")


def build_dataset(cfg: BuildConfig, log=print) -> dict:
    """Build the dataset folder `cfg.out`; returns the report (also in report.json)."""
    t_start = time.time()
    out = Path(cfg.out)
    own_scratch = cfg.scratch is None
    scratch = Path(tempfile.mkdtemp(prefix="ude-data-")) if own_scratch else Path(cfg.scratch)
    try:
        found = locate_sources(Path(cfg.source), scratch, log)
        specs, notes = list_clips(found)
    except BaseException:
        if own_scratch:
            shutil.rmtree(scratch, ignore_errors=True)
        raise
    try:
        return _build(cfg, out, specs, notes, t_start, log)
    finally:
        if own_scratch:
            shutil.rmtree(scratch, ignore_errors=True)


def _build(cfg, out, specs, notes, t_start, log):
    from ude_core.motion.features import encode
    from ude_research.data.dataset import Clip, MotionDataset
    from ude_research.data.music_pairs import hold_legs

    if cfg.limit is not None:
        if cfg.limit <= 0:
            raise UDEError("--limit must be a positive number of clips")
        rng = np.random.default_rng(cfg.seed)
        keep = sorted(rng.permutation(len(specs))[:cfg.limit])
        specs = [specs[i] for i in keep]
    log(f"{len(specs)} BVH files to convert "
        f"({sum(s.source == 'bandai' for s in specs)} Bandai Namco, {sum(s.source == 'cmu' for s in specs)} CMU)")
    existing = read_existing_splits(out)
    smpl_leg = smpl_leg_length()

    # 1. Convert every file.
    failures, converted = [], {}
    for i, (name, kind, motion, info, error) in enumerate(
            _pool_map(convert_worker, [(s, smpl_leg) for s in specs], cfg.workers)):
        spec = specs[i]
        if error:
            failures.append({"name": name, "file": spec.path, "conversion": kind, "reason": error})
            log(f"FAILED {name} ({Path(spec.path).name}): {error}")
        else:
            converted[(name, kind)] = (spec, motion, info)
        if (i + 1) % 250 == 0:
            log(f"  converted {i + 1}/{len(specs)} ({time.time() - t_start:.0f} s)")

    # 2. One version per CMU trial: iclone (converted straight from CMU's AMC files),
    # przestr where iclone failed or lacks the trial.
    chosen: dict[str, tuple] = {}
    duplicates = []
    for (name, kind), item in sorted(converted.items(), key=lambda kv: kv[0][1] != "iclone"):
        if name in chosen:
            duplicates.append({"trial": name, "kept": chosen[name][0].labels.get("conversion", "bandai"),
                               "dropped": kind})
            continue
        chosen[name] = item
    for f in failures:  # a failure that the other conversion covers is noted, not lost
        f["covered_by_other_conversion"] = f["name"] in chosen
    log(f"{len(chosen)} clips converted, {len(failures)} failures, {len(duplicates)} CMU trials in both "
        f"conversions (kept iclone)")
    if not chosen:
        raise UDEError("no clip could be converted; see the failures above")

    # 3. Splits by original clip, stratified by content.
    names = sorted(chosen)
    splits = assign_splits({n: stratum(chosen[n][0]) for n in names}, cfg.seed, existing)

    # 4. Texts, mirrors, features.
    clips, rows, motions_for_music = [], [], []
    offset = 0
    for name in names:
        spec, motion, info = chosen[name]
        split = splits[name]
        original_texts = describe_clip(spec.source, spec.labels, motion, clip_rng(cfg.seed, name))
        if spec.source == "bandai":
            labels = {"content": spec.labels["content"], "style": spec.labels["style"], "set": spec.labels["set"]}
        else:
            labels = {"description": spec.labels.get("description") or "", "subject": spec.labels["subject"],
                      "trial": spec.labels["trial"], "conversion": spec.labels["conversion"]}
        for mirrored in (False, True):
            m = motion.mirror() if mirrored else motion
            by_template, lab = original_texts, dict(labels)
            if mirrored:  # the body's sides swap, and so do the words and the labels
                by_template = mirrored_texts(original_texts)
                for key in ("content", "description"):
                    if key in lab:
                        lab[key] = swap_left_right(lab[key])
            texts, held = split_texts(by_template, split)
            feats = encode(m, cfg.frame_repr)
            clip_name = name + ("_mirror" if mirrored else "")
            tags = dict(lab, mirrored=mirrored, original=name, stratum=stratum(spec), **info)
            if held:
                tags["heldout_texts"] = held
            clips.append(Clip(clip_name, spec.source, split, texts, offset, len(feats), tags=tags))
            rows.append(feats)
            offset += len(feats)
            if cfg.music and (_is_dance(spec) or _is_rhythmic(spec)):
                motions_for_music.append((clip_name, m, _is_dance(spec), len(clips) - 1))

    # 5. Music pairing: every dance clip several times, a seeded choice of rhythmic ones once.
    audio_rows, music_report = [], {"pairs": 0}
    if cfg.music and motions_for_music:
        jobs = []
        for clip_name, m, dance, idx in motions_for_music:
            if dance:
                jobs += [(clip_name, m, v, idx) for v in range(cfg.music_tempos)]
        rhythmic = [x for x in motions_for_music if not x[2] and x[1].seconds >= 2.5]
        rng = np.random.default_rng([cfg.seed, 7])
        picks = sorted(rng.permutation(len(rhythmic))[:cfg.music_rhythmic])
        jobs += [(rhythmic[i][0], rhythmic[i][1], 0, rhythmic[i][3]) for i in picks]
        log(f"pairing {len(jobs)} motions with synthetic music ...")
        args = [(f"{n}_music{v}", m, (cfg.seed * 1_000_003 + zlib.crc32(f"{n}/{v}".encode())) % 2 ** 31,
                 cfg.music_spread) for n, m, v, _ in jobs]
        audio_offset = 0
        avoid = evaluation_prompts() if cfg.music_texts or cfg.music_upper_body else frozenset()
        stats = {"before": [], "uniform": [], "after": [], "tracked": []}
        by_kind = {"dance": [], "rhythmic": []}
        warp_kinds = {}
        for k, (pname, pair, error) in enumerate(_pool_map(_pair_worker, args, cfg.workers)):
            base = clips[jobs[k][3]]
            if error:
                failures.append({"name": pname, "file": base.tags.get("original"), "conversion": "music",
                                 "reason": error})
                log(f"FAILED music pairing {pname}: {error}")
                continue
            feats = encode(pair.motion, cfg.frame_repr)
            tags = dict(base.tags, music=dict(pair.info, bas_before=round(pair.bas_before, 4),
                                               bas_uniform=round(pair.bas_uniform, 4),
                                               bas_after=round(pair.bas_after, 4),
                                               bas_after_tracked=round(pair.bas_after_tracked, 4),
                                               natural_bpm=round(pair.natural_bpm, 2), ratio=pair.ratio),
                        paired_from=base.name)
            texts = music_pair_texts(base.texts, is_dance(base), pname, avoid) if cfg.music_texts else list(base.texts)
            clips.append(Clip(pname, base.source, base.split, texts, offset, len(feats),
                              audio_start=audio_offset, bpm=float(pair.music.bpm), tags=tags))
            rows.append(feats)
            offset += len(feats)
            # Train clips only, so the checks' test clips stay what was captured. The same
            # music rows serve both clips.
            if is_dance(base) and base.split == "train" and jobs[k][2] < cfg.music_upper_body:
                held = encode(hold_legs(pair.motion), cfg.frame_repr)
                texts = music_pair_texts(base.texts, True, pname + "_legs_held", avoid, legs_held=True)
                clips.append(Clip(pname + "_legs_held", base.source, base.split, texts, offset, len(held),
                                  audio_start=audio_offset, bpm=float(pair.music.bpm),
                                  tags=dict(tags, legs_held=True)))
                rows.append(held)
                offset += len(held)
            audio_rows.append(pair.audio)
            audio_offset += len(pair.audio)
            for key, v in (("before", pair.bas_before), ("uniform", pair.bas_uniform),
                           ("after", pair.bas_after), ("tracked", pair.bas_after_tracked)):
                stats[key].append(v)
            by_kind["dance" if is_dance(base) else "rhythmic"].append(
                (pair.bas_before, pair.bas_uniform, pair.bas_after))
            warp_kinds[pair.info["warp"]] = warp_kinds.get(pair.info["warp"], 0) + 1
            if (k + 1) % 50 == 0:
                log(f"  paired {k + 1}/{len(args)} ({time.time() - t_start:.0f} s)")
        music_report = {
            "pairs": len(audio_rows),
            "tempo_spread": cfg.music_spread,
            "seconds": round(sum(len(a) for a in audio_rows) / 60.0, 1),
            "bas_before_mean": _mean(stats["before"]), "bas_tempo_only_mean": _mean(stats["uniform"]),
            "bas_after_mean": _mean(stats["after"]), "bas_after_tracked_beats_mean": _mean(stats["tracked"]),
            "by_kind": {k: {"pairs": len(v), "bas_before_mean": _mean([x[0] for x in v]),
                            "bas_tempo_only_mean": _mean([x[1] for x in v]),
                            "bas_after_mean": _mean([x[2] for x in v])} for k, v in by_kind.items() if v},
            "kept_version": warp_kinds,
            "legs_held": sum(bool(c.tags.get("legs_held")) for c in clips),
            "music_texts": cfg.music_texts,
        }

    # 6. Save.
    motion = np.concatenate(rows).astype(np.float32)
    audio = np.concatenate(audio_rows).astype(np.float32) if audio_rows else None
    report = _report(cfg, specs, notes, failures, duplicates, clips, music_report, t_start)
    info = _info(cfg, report)
    MotionDataset.save(out, clips, motion, audio, cfg.frame_repr, info)
    report["build_seconds"] = round(time.time() - t_start, 1)
    with atomic_output(out / "report.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1))
    with atomic_output(out / "MODEL_CARD_DATA.md") as tmp:
        tmp.write_text(data_card(report))
    log(_summary(report))
    return report


def _mean(xs):
    return round(float(np.mean(xs)), 4) if xs else None


def _report(cfg, specs, notes, failures, duplicates, clips, music, t_start) -> dict:
    counts: dict = {}
    for c in clips:
        kind = "music" if c.has_audio else ("mirror" if c.tags.get("mirrored") else "original")
        d = counts.setdefault(c.source, {}).setdefault(c.split, {"original": 0, "mirror": 0, "music": 0,
                                                                  "frames": 0})
        d[kind] += 1
        d["frames"] += c.length
    hours = {src: round(sum(c.length for c in clips if c.source == src and not c.tags.get("mirrored")
                            and not c.has_audio) / TARGET_FPS / 3600, 3) for src in counts}
    return {
        "source": str(cfg.source), "seed": cfg.seed, "limit": cfg.limit,
        "files": {"bandai": sum(s.source == "bandai" for s in specs),
                  "cmu_przestr": sum(s.labels.get("conversion") == "przestr" for s in specs),
                  "cmu_iclone": sum(s.labels.get("conversion") == "iclone" for s in specs)},
        "clips": counts, "hours_original": hours,
        "hours_all": round(sum(c.length for c in clips) / TARGET_FPS / 3600, 3),
        "failures": failures, "skipped_files": notes, "duplicates": duplicates,
        "dedup_policy": "CMU trials present in both conversions: the iclone version is kept (converted straight "
                        "from CMU's AMC files); przestr is used for trials iclone lacks or fails on",
        "music": music,
        "conversion_seconds": round(time.time() - t_start, 1),
    }


def _info(cfg, report) -> dict:
    from ude_research.data.music_synth import GENRES

    return {
        "fps": TARGET_FPS, "frame_repr": cfg.frame_repr, "seed": cfg.seed,
        "sources": [dict(BANDAI_LICENCE, files=report["files"]["bandai"]),
                    dict(CMU_LICENCE, files=report["files"]["cmu_przestr"] + report["files"]["cmu_iclone"])],
        "licence_note": "Models trained on this set inherit CC BY-NC 4.0 (non-commercial) from the Bandai Namco data.",
        "splits": FRACTIONS, "split_unit": "clip (a mirror and its music pairings stay with the original)",
        "text_templates": {**TEMPLATES, **CMU_TEMPLATES},
        "held_out_templates": {k: ({**TEMPLATES, **CMU_TEMPLATES})[k] for k in HELD_OUT_TEMPLATES + HELD_OUT_CMU},
        "held_out_note": "held-out phrasings appear only in val/test clips (tags.heldout_texts)",
        "processing": ["retarget to SMPL-24 (bvh_to_smpl.bvh_to_motion)",
                       "CMU: true frame rate from CMU data.csv; the T-pose frame 0 of both CMU conversions dropped",
                       "root translation scaled by SMPL leg length / source leg length",
                       "root-teleport frames at clip ends trimmed", "resampled to 20 fps",
                       "canonicalised (first frame faces +Z over the origin, lowest foot on the floor)",
                       "mirrored copy of every clip (left/right swapped in its texts)"],
        "music": {"synthesizer": "ude_research.data.music_synth.synthesize (numpy; drums, bass, chords, melody)",
                  "genres": sorted(GENRES),
                  "bpm_range": [70, 180], "pairs": report["music"].get("pairs", 0),
                  "pairing": "motion time-warped so its kinematic beats land on the music's beats "
                             "(music_pairs.pair_with_music)",
                  "music_texts": cfg.music_texts, "upper_body": cfg.music_upper_body},
        "dedup_policy": report["dedup_policy"],
    }


def _summary(r: dict) -> str:
    lines = ["", "dataset summary"]
    for src, by in sorted(r["clips"].items()):
        for split in ("train", "val", "test"):
            d = by.get(split)
            if d:
                lines.append(f"  {src:7s} {split:5s} {d['original']:5d} clips + {d['mirror']:5d} mirrors + "
                             f"{d['music']:4d} music pairs, {d['frames'] / TARGET_FPS / 3600:.2f} h")
    lines.append(f"  hours of original motion: {r['hours_original']}; with mirrors and music pairs: {r['hours_all']}")
    lost = [f for f in r["failures"] if not f.get("covered_by_other_conversion")]
    lines.append(f"  failures: {len(r['failures'])} ({len(lost)} not covered by another conversion)")
    for f in r["failures"]:
        lines.append(f"    {f['name']} [{f['conversion']}]: {f['reason']}")
    m = r["music"]
    if m.get("pairs"):
        lines.append(f"  music: {m['pairs']} pairs, {m['seconds'] / 60:.1f} min; Beat Align Score before "
                     f"{m['bas_before_mean']}, tempo only {m['bas_tempo_only_mean']}, after {m['bas_after_mean']} "
                     f"(after, against librosa-tracked beats: {m['bas_after_tracked_beats_mean']})")
        for kind, d in m["by_kind"].items():
            lines.append(f"    {kind}: {d['pairs']} pairs, BAS before {d['bas_before_mean']}, tempo only "
                         f"{d['bas_tempo_only_mean']}, after {d['bas_after_mean']}")
    if "build_seconds" in r:
        lines.append(f"  build time: {r['build_seconds']:.0f} s")
    return "\n".join(lines)


# --- command line -----------------------------------------------------------------------

def add_data_parser(subparsers) -> None:
    """Register `ude data build|humanml3d|aistpp` on the `ude` command's subparsers."""
    data = subparsers.add_parser("data", help="build the processed training set")
    sub = data.add_subparsers(dest="data_command", required=True)
    b = sub.add_parser("build", help="convert the Bandai Namco / CMU archives into a dataset folder")
    b.add_argument("--source", required=True,
                   help="folder with bandai-namco-motion.tar.xz / cmu-mocap-subset.tar.xz or their extracted contents")
    b.add_argument("--out", required=True, help="dataset folder to write (an existing splits.json there is kept)")
    b.add_argument("--scratch", help="where archives are extracted (default: a temporary folder, removed after)")
    b.add_argument("--limit", type=int, help="convert only this many BVH files (a seeded choice), for quick runs")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    b.add_argument("--music-tempos", type=int, default=8, help="music pairings per dance clip (default 8)")
    b.add_argument("--music-rhythmic", type=int, default=700,
                   help="walk/run clips paired with music once each, at most (default 700)")
    b.add_argument("--music-spread", type=float, default=0.3,
                   help="how far a paired tempo may lie from the motion's own, as a fraction (default 0.3)")
    b.add_argument("--music-texts", action="store_true",
                   help="describe each pairing also with the music named, and dances in moods")
    b.add_argument("--music-upper-body", type=int, default=0, metavar="N",
                   help="of each train dance clip's pairings, N also on held legs: an upper-body dance (default 0)")
    b.add_argument("--no-music", action="store_true", help="skip the music pairing")
    b.set_defaults(func=cmd_data_build)
    add_texts_parser(sub)
    from ude_research.data.humanml3d_aistpp import add_parsers

    add_parsers(sub)


def cmd_data_build(a) -> int:
    if a.workers < 1:
        raise UDEError("--workers must be at least 1")
    if not 0 <= a.music_spread < 0.9:
        raise UDEError(f"--music-spread must be in 0..0.9, got {a.music_spread}")
    if not 0 <= a.music_upper_body <= a.music_tempos:
        raise UDEError(f"--music-upper-body must be in 0..--music-tempos ({a.music_tempos}), got {a.music_upper_body}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = BuildConfig(Path(a.source), out, Path(a.scratch) if a.scratch else None, a.limit, a.seed,
                      a.workers, not a.no_music, a.music_tempos, a.music_rhythmic, a.music_spread,
                      music_texts=a.music_texts, music_upper_body=a.music_upper_body)

    def log(msg):
        print(msg, flush=True)

    report = build_dataset(cfg, log)
    print(f"{out}: {sum(sum(d['original'] + d['mirror'] + d['music'] for d in by.values()) for by in report['clips'].values())} "
          f"clips; report in {out / 'report.json'}", file=sys.stderr)
    return 0

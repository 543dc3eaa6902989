"""Does music make dance, on the beat, on songs the model never heard?

    python -m ude_research.eval.music_check [--model DIR] [--songs 12] [--seconds 12] [--samples 2]
        [--evaluator assets/evaluator] [--data DATASET] [--prompts] [--music-drafts N] [--json OUT]

Songs. `song_plan` spreads `--songs` songs evenly over 70-170 BPM and deals the
synthesizer's genres (`music_synth.GENRES`, sorted) round robin; each is rendered with a
seed from this check's own seed space (`SEED_BASE` + song index, all >= 2**31) and
written as a wav to a temporary folder. The data build can never draw such a seed: its
pair seeds are `(seed * 1_000_003 + crc32(name/v)) % 2**31` and `pair_with_music`
renders the music with `rng.integers(2**31)`, both below 2**31 (`BUILD_SEED_BOUND`). The
build draws every genre (`pair_with_music` picks `sorted(GENRES)[rng.integers(5)]`) at
70-180 BPM, so the novelty here is in the seed (melody, key, sounds) and the exact
tempo, not in the genre; with --data the genres, tempos and seeds the data holds are
counted and checked.

Per generated sample (every sample counts; the JSON holds each one's record), in two
modes, `beat_sync` (the pipeline as shipped) and `model_alone` (`beat_sync=False`):
- pace: 60 / the median interval between kinematic beats (behaviour_check's measure,
  `natural_tempo(motion_beat_times(m))`), and `on_tempo`: within PACE_TOLERANCE (10 %)
  of the song's tempo, its half or its double (behaviour_check.RATIOS). Judged against
  the tempo the song was rendered at; `on_tempo_tracked` against the tempo the music
  beat tracker reports (the beats the pipeline and the BAS see).
- BAS (the AIST++/Bailando Beat Align Score against the tracked music beats) and two
  controls: the same motion against as many beats at uniformly random times
  (`random_beat_bas`: mean over CONTROL_DRAWS draws, seeded by CONTROL_SEED and the song),
  and against the beats of a different song (the next one in the plan: another tempo).
- beat dip (`beats.beat_dip`), a measure apart from the BAS's smoothed speed minima: the
  raw mean joint speed on the motion frames nearest the music beats over that on the
  frames within 0.15 s of them, under 1 when the body slows on the beats; and the same
  motion against as many random beats.
- travel (`travel`): the pelvis's horizontal distance start -> end and its horizontal
  path length, both per 12 s (TRAVEL_SECONDS); with --data set against the real dance
  clips of the test and val splits (Bandai content "dance-*" or stratum "cmu:dance",
  originals only, cut to the same seconds, decoded the way behaviour_check and follow_check
  decode them): the real dance's max and 95th percentile, and the share of samples
  within the real dance's max.
- read-back: the evaluator's reading of the motion (behaviour_check.run_paraphrases'
  reading over every content label, follow_check.evaluator_reader: each label's
  prototype is the mean embedding of its training texts). Without --data the prototypes
  are built from the build's own text generator (`template_reader`: texts.bandai_texts
  in the training templates, every style, 40 per label) - the same labels, approximately
  the same texts. Share read as a dance (dance-long / dance-short) and
  what the others are read as.
- whole-body movement (`body_speed`): mean joint speed relative to the pelvis (m/s) of
  the arm joints, the leg joints and all joints, with --data against real dance.

The yardstick (with --data, `real_pairs`): the data's own music pairs of every split
(originals, the dance apart from the time-warped walks and runs), each measured against
its own music with the same pace, BAS and controls: what the motion the model learns
from scores on these measures.

With --prompts the same songs are generated with prompts on the music segment, each with
a property it should hold (`PROMPTS`), in the shipped mode; a model trained without
`utt.audio_prompt` refuses them, and the report then says
`"prompts": "unsupported by this model"`.

Targets (the issue's), printed beside the figures: pace on tempo in >= 90 % of the
samples; the network alone's BAS >= 1.5 x its random-beat control; music alone read back
as dance in >= 80 %, and travel within real dance's (read here as >= 80 % of the samples
within the real dance's max); with a prompt, the property holds in >= 80 % and the
motion stays on the beat (pace on tempo >= 90 %).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from ude_core.motion.beats import (BAS_FPS, beat_align_score, motion_beats, natural_tempo,
                                   resample_joints)
from ude_research.data.dataset import is_dance
from ude_research.eval.behaviour_check import RATIOS
from ude_research.eval.prompt_set import L_ANKLE, PELVIS, R_ANKLE, root_speed

DEFAULT_EVALUATOR = Path(__file__).resolve().parents[2] / "assets" / "evaluator"

# --- constants --------------------------------------------------------------------------

# The data build's music seeds are all below 2**31: the pair seed is taken % 2**31 and
# pair_with_music renders its music with rng.integers(2**31). This check's songs use
# SEED_BASE + index, SEED_BASE >= 2**31, so no song here can be one the build rendered.
BUILD_SEED_BOUND = 2 ** 31
SEED_BASE = BUILD_SEED_BOUND + 0x6D75_0000  # "mu": this check's own seed space
BPM_SPAN = (70.0, 170.0)
PACE_TOLERANCE = 0.10  # relative pace error still on the tempo (or its half or double)
CONTROL_DRAWS = 16  # random beat sets per sample for the random-beat control
CONTROL_SEED = 31337
TRAVEL_SECONDS = 12.0  # travel is reported per this many seconds
SAMPLE_SEED = 0  # Options.seed of every generation; the samples are its draws
MODES = {"beat_sync": {}, "model_alone": {"beat_sync": False}}
DANCE_LABELS = ("dance-long", "dance-short")
ARM_JOINTS = (16, 17, 18, 19, 20, 21, 22, 23)  # shoulders, elbows, wrists, hands
LEG_JOINTS = (4, 5, 7, 8, 10, 11)  # knees, ankles, feet
REAL_MIN_SECONDS = 4.0  # real dance clips shorter than this are left out

# property thresholds for the prompts
TRAVEL_MIN_SPEED = 0.6  # m/s of mean horizontal pelvis speed: travelling
STAY_MAX_TRAVEL = 1.5  # m start -> end per 12 s: dancing in place
FEET_MAX_PATH = 1.0  # m of horizontal path per 12 s, each ankle: the feet stay

TARGETS = {
    "pace_on_tempo": 0.90,  # share of samples (70-170 BPM)
    "bas_over_random": 1.5,  # network alone: mean BAS / mean random-beat control
    "read_as_dance": 0.80,  # music alone
    "within_real_travel": 0.80,  # share of samples within real dance's max travel
    "prompt_property": 0.80,
}


def _travels(r):
    return r["root_speed"] > TRAVEL_MIN_SPEED


def _stays(r):
    return r["travel"]["displacement_per_12s"] < STAY_MAX_TRAVEL


def _feet_stay(r):
    return max(r["ankle_path_per_12s"]) < FEET_MAX_PATH


def _read_dance(r):
    return None if r.get("read") is None else r["read"] in DANCE_LABELS


PROPERTIES = {
    "travels": (_travels, f"mean horizontal pelvis speed > {TRAVEL_MIN_SPEED} m/s"),
    "stays": (_stays, f"pelvis start->end < {STAY_MAX_TRAVEL} m per 12 s"),
    "feet_stay": (_feet_stay, f"each ankle's horizontal path < {FEET_MAX_PATH} m per 12 s"),
    "read_as_dance": (_read_dance, "the evaluator reads dance-long or dance-short"),
}
PROMPTS = {
    "a person walks to the beat": "travels",
    "someone jogs to the music": "travels",
    "a person dances in place": "stays",
    "a person dances with the arms only": "feet_stay",
    "someone moves only the arms to the music": "feet_stay",
    "a happy person dances": "read_as_dance",
    "a robot dances stiffly": "read_as_dance",
}
UNSUPPORTED = "cannot take a prompt on a music segment"


def _say(msg: str) -> None:
    print(f"[music_check] {msg}", file=sys.stderr, flush=True)


# --- songs ------------------------------------------------------------------------------

def song_plan(n: int, seconds: float = TRAVEL_SECONDS, bpm_span=BPM_SPAN) -> list[dict]:
    """`n` songs: tempos evenly over `bpm_span`, genres round robin (sorted), seeds
    SEED_BASE + index. Pure: nothing is rendered."""
    from ude_research.data.music_synth import GENRES

    if n < 1:
        raise ValueError("need at least one song")
    genres = sorted(GENRES)
    tempos = np.linspace(*bpm_span, n) if n > 1 else [float(np.mean(bpm_span))]
    return [{"index": i, "seed": SEED_BASE + i, "bpm": round(float(b), 3), "genre": genres[i % len(genres)],
             "seconds": float(seconds)} for i, b in enumerate(tempos)]


def write_songs(plan: list[dict], folder, detect: bool = True) -> list[dict]:
    """Render each planned song, write it as a wav in `folder`; adds `path`, `key`,
    `meter`, the rendered beat times (`true_beats`, seconds) and, with `detect`, the
    beats the tracker finds (`beats`, 60 fps frames as audio.music_beats gives them) and
    the tempo they imply (`tracked_bpm`)."""
    import soundfile as sf

    from ude_research.data.music_synth import synthesize

    out = []
    for s in plan:
        song = synthesize(s["seconds"], bpm=s["bpm"], genre=s["genre"], seed=s["seed"])
        path = Path(folder) / f"song{s['index']:02d}_{s['genre']}_{s['bpm']:g}bpm.wav"
        sf.write(path, song.samples, song.sample_rate)
        row = dict(s, path=str(path), key=song.key, meter=song.meter, true_beats=song.beats.tolist())
        if detect:
            from ude_core.conditions.audio import features_from_file, music_beats

            beats = music_beats(features_from_file(path))
            row["beats"] = beats.tolist()
            row["tracked_bpm"] = round(float(natural_tempo(beats / BAS_FPS) or 0.0), 2)
        out.append(row)
    return out


def build_music_genres(ds) -> dict:
    """What music the dataset holds: pairs per genre, tempo range, and whether any of its
    music seeds falls in this check's seed space."""
    music = [c.tags.get("music", {}) for c in ds.clips if c.has_audio]
    seeds = [int(m["music_seed"]) for m in music if "music_seed" in m]
    bpms = [float(m["bpm"]) for m in music if "bpm" in m]
    return {"pairs": len(music), "genres": dict(sorted(Counter(m.get("genre") for m in music).items())),
            "bpm_range": [round(min(bpms), 1), round(max(bpms), 1)] if bpms else None,
            "max_music_seed": max(seeds) if seeds else None,
            "seeds_in_check_space": sum(s >= BUILD_SEED_BOUND for s in seeds)}


# --- measures ---------------------------------------------------------------------------

def on_tempo(pace: float | None, bpm: float, tolerance: float = PACE_TOLERANCE) -> bool:
    """Whether `pace` (BPM) is within `tolerance` (relative, in log terms) of `bpm`, its
    half or its double (behaviour_check.RATIOS: the octave a dancer may choose)."""
    if pace is None or not np.isfinite(pace) or pace <= 0 or bpm <= 0:
        return False
    return min(abs(np.log(pace / (bpm * r))) for r in RATIOS) < np.log1p(tolerance)


def kinematic_beat_frames(joints, fps: float) -> np.ndarray:
    """Kinematic beats on 60 fps joints (the BAS protocol), as 60 fps frame indices."""
    return motion_beats(resample_joints(joints, fps, BAS_FPS))


def bas_frames(motion_beat_frames, music_beat_frames, frames: int) -> float | None:
    """Beat Align Score of motion beats against music beats (both 60 fps frames), music
    beats outside the motion's `frames` (60 fps) left out, as music_beat_align_score does."""
    music = np.asarray(music_beat_frames, dtype=np.float64).reshape(-1)
    music = music[(music >= 0) & (music <= frames - 1)]
    return beat_align_score(music, motion_beat_frames)


def random_beat_bas(joints, fps: float, n_beats: int, draws: int = CONTROL_DRAWS,
                    seed=CONTROL_SEED) -> float | None:
    """The random-beat control: the motion's BAS against `n_beats` music beats at
    uniformly random times within it, averaged over `draws` draws of a generator seeded
    with `seed`. None when `n_beats` is 0."""
    if n_beats <= 0:
        return None
    mb = kinematic_beat_frames(joints, fps)
    frames = len(resample_joints(joints, fps, BAS_FPS))
    rng = np.random.default_rng(seed)
    scores = [bas_frames(mb, np.sort(rng.uniform(0, frames - 1, n_beats)), frames) for _ in range(draws)]
    return float(np.mean(scores))


def beat_dip(joints, fps: float, music_beat_frames, seed=CONTROL_SEED) -> tuple[float | None, float | None]:
    """(beats.beat_dip against the music beats (60 fps frames), the same against as many
    random beats, mean of CONTROL_DRAWS sets seeded by `seed`), None where fewer than two
    beats fall within the motion."""
    from ude_core.motion.beats import beat_dip as dip, random_beat_dip

    on = dip(joints, fps, music_beat_frames)
    if on is None:
        return None, None
    chance = random_beat_dip(joints, fps, music_beat_frames, np.random.default_rng(seed), CONTROL_DRAWS)
    return round(on, 4), round(chance, 4)


def travel(path, fps: float, per_seconds: float = TRAVEL_SECONDS) -> dict:
    """Horizontal travel of a root path, (T, 3) world positions with Y up or (T, 2) floor
    positions (x, z): distance start -> end and path length in metres, and both scaled to
    `per_seconds` of motion."""
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3) or len(p) < 1:
        raise ValueError(f"path must be (T, 2) or (T, 3), got {p.shape}")
    xz = p[:, [0, 2]] if p.shape[1] == 3 else p
    disp = float(np.linalg.norm(xz[-1] - xz[0]))
    length = float(np.linalg.norm(np.diff(xz, axis=0), axis=1).sum())
    seconds = max(len(p) - 1, 1) / fps
    k = per_seconds / seconds
    return {"displacement": round(disp, 4), "path": round(length, 4), "seconds": round(seconds, 3),
            "displacement_per_12s": round(disp * k, 4), "path_per_12s": round(length * k, 4)}


def body_speed(joints, fps: float) -> dict:
    """Mean speed (m/s) of the arm joints, the leg joints and all joints relative to the pelvis."""
    j = np.asarray(joints, dtype=np.float64)
    if len(j) < 2:
        return {"arms": 0.0, "legs": 0.0, "all": 0.0}
    v = np.linalg.norm(np.diff(j - j[:, PELVIS:PELVIS + 1], axis=0), axis=2) * fps  # (T-1, 24)
    return {"arms": round(float(v[:, list(ARM_JOINTS)].mean()), 4),
            "legs": round(float(v[:, list(LEG_JOINTS)].mean()), 4),
            "all": round(float(v.mean()), 4)}


def measure(joints, fps: float, song: dict, other: dict | None = None) -> dict:
    """The per-sample record of a motion (world joints (T, 24, 3) at `fps`) made to
    `song` (a write_songs row); `other`: the song whose beats are the second control."""
    j = np.asarray(joints, dtype=np.float64)
    mb = kinematic_beat_frames(j, fps)
    frames = len(resample_joints(j, fps, BAS_FPS))
    pace = natural_tempo(mb / BAS_FPS)
    beats = np.asarray(song["beats"], dtype=np.float64)
    n_beats = int(((beats >= 0) & (beats <= frames - 1)).sum())
    bas = bas_frames(mb, beats, frames)
    rec = {"pace_bpm": None if pace is None else round(pace, 2),
           "on_tempo": bool(on_tempo(pace, song["bpm"])),
           "on_tempo_tracked": bool(on_tempo(pace, song.get("tracked_bpm") or 0.0)),
           "bas": None if bas is None else round(bas, 4),
           "bas_random": random_beat_bas(j, fps, n_beats, seed=[CONTROL_SEED, song["index"]]),
           "bas_other_song": None, "travel": travel(j[:, PELVIS], fps),
           "root_speed": round(root_speed(j, fps), 4),
           "ankle_path_per_12s": [travel(j[:, a], fps)["path_per_12s"] for a in (L_ANKLE, R_ANKLE)],
           "body_speed": body_speed(j, fps)}
    rec["beat_dip"], rec["beat_dip_random"] = beat_dip(j, fps, beats, seed=[CONTROL_SEED, song["index"]])
    if rec["bas_random"] is not None:
        rec["bas_random"] = round(rec["bas_random"], 4)
    if other is not None:
        ob = bas_frames(mb, other["beats"], frames)
        rec["bas_other_song"] = None if ob is None else round(ob, 4)
    return rec


# --- the evaluator's reading -------------------------------------------------------------

def template_texts(per_label: int = 40, seed: int = 0) -> dict[str, list[str]]:
    """Content label -> up to `per_label` texts (a seeded choice) of those the build's
    generator writes for it in the training templates (texts.bandai_texts without the
    held-out templates), over every style: the prototypes' texts when no dataset is given.
    (phrasings.natural_texts is left out, to keep the encoding short.)"""
    from ude_research.data.texts import BANDAI_CONTENT, BANDAI_STYLE, HELD_OUT_TEMPLATES, bandai_texts

    rng = np.random.default_rng(seed)
    out = {}
    for content in sorted(BANDAI_CONTENT):
        texts = set()
        for style in sorted(BANDAI_STYLE):
            texts.update(t for k, t in bandai_texts(content, style, rng).items() if k not in HELD_OUT_TEMPLATES)
        texts = sorted(texts)
        if len(texts) > per_label:
            texts = [texts[i] for i in sorted(rng.choice(len(texts), per_label, replace=False))]
        out[content] = texts
    return out


def template_reader(evaluator_dir):
    """follow_check's reading with prototypes from `template_texts`."""
    from ude_research.eval.follow_check import prototype_reader

    return prototype_reader(evaluator_dir, template_texts())


def make_reader(evaluator_dir, ds):
    if ds is not None:
        from ude_research.eval.follow_check import evaluator_reader

        read = evaluator_reader(evaluator_dir, ds)
        read.source = "the dataset's training texts"
    else:
        read = template_reader(evaluator_dir)
        read.source = "the build's text generators (no --data)"
    return read


# --- real dance --------------------------------------------------------------------------

def real_dance(ds, seconds: float) -> list[dict]:
    """Records (travel, root speed, ankle paths, body speed) of the real dance clips of the
    test and val splits: originals (no music pairing, no mirror) of at least
    REAL_MIN_SECONDS, cut to `seconds`, turned to face +Z, at 20 fps."""
    from ude_research.eval.retrieval_model import EVAL_FPS, dataset_joints

    out = []
    for split in ("test", "val"):
        for c in ds.split(split, audio=False):
            if not is_dance(c) or c.tags.get("mirrored") or c.length < REAL_MIN_SECONDS * EVAL_FPS:
                continue
            j = dataset_joints(ds, c)[:int(round(seconds * EVAL_FPS))]
            out.append({"clip": c.name, "split": split, "content": c.tags.get("content") or c.tags.get("stratum"),
                        "joints": j, "fps": float(EVAL_FPS), "travel": travel(j[:, PELVIS], EVAL_FPS),
                        "root_speed": round(root_speed(j, EVAL_FPS), 4),
                        "ankle_path_per_12s": [travel(j[:, a], EVAL_FPS)["path_per_12s"] for a in (L_ANKLE, R_ANKLE)],
                        "body_speed": body_speed(j, EVAL_FPS)})
    return out


def real_summary(rows: list[dict]) -> dict:
    if not rows:
        return {"clips": 0}
    disp = np.array([r["travel"]["displacement_per_12s"] for r in rows])
    path = np.array([r["travel"]["path_per_12s"] for r in rows])
    out = {"clips": len(rows), "seconds_median": round(float(np.median([r["travel"]["seconds"] for r in rows])), 2),
           "displacement_per_12s": {"max": round(float(disp.max()), 3), "p95": round(float(np.percentile(disp, 95)), 3),
                                    "median": round(float(np.median(disp)), 3)},
           "path_per_12s": {"max": round(float(path.max()), 3), "p95": round(float(np.percentile(path, 95)), 3),
                            "median": round(float(np.median(path)), 3)},
           "body_speed": {}}
    for part in ("arms", "legs", "all"):
        v = np.array([r["body_speed"][part] for r in rows])
        out["body_speed"][part] = {"mean": round(float(v.mean()), 3), "p5": round(float(np.percentile(v, 5)), 3),
                                   "p95": round(float(np.percentile(v, 95)), 3)}
    if any("read" in r for r in rows):
        reads = [r.get("read") for r in rows]
        out["read_as_dance"] = round(float(np.mean([x in DANCE_LABELS for x in reads])), 3)
        out["reads"] = dict(Counter(reads).most_common())
    return out


def real_pairs(ds, seconds: float) -> dict[str, list[dict]]:
    """The data's own music pairs of every split (originals of at least REAL_MIN_SECONDS,
    cut to `seconds`), each measured against its own music as a sample is against its
    song: what the pairs the model learns from score on pace and BAS. Keyed "dance" and
    "walk_run" (the time-warped walks and runs). The test and val splits alone hold only
    two dances, so the train split is in."""
    from ude_core.conditions.audio import music_beats
    from ude_research.eval.retrieval_model import EVAL_FPS, dataset_joints

    pairs = [c for split in ("train", "val", "test") for c in ds.split(split, audio=True)
             if not c.tags.get("mirrored") and c.length >= REAL_MIN_SECONDS * EVAL_FPS]
    songs = []
    for k, c in enumerate(pairs):
        beats = music_beats(ds.clip_audio(c))
        tracked = natural_tempo(beats / BAS_FPS) or 0.0
        songs.append({"index": k, "bpm": float(c.tags.get("music", {}).get("bpm", tracked)),
                      "tracked_bpm": round(float(tracked), 2), "beats": beats})
    out = {"dance": [], "walk_run": []}
    for k, c in enumerate(pairs):
        j = dataset_joints(ds, c)[:int(round(seconds * EVAL_FPS))]
        other = songs[(k + 1) % len(songs)] if len(songs) > 1 else None
        out["dance" if is_dance(c) else "walk_run"].append(
            {"clip": c.name, "song": k, "bpm": songs[k]["bpm"], "tracked_bpm": songs[k]["tracked_bpm"],
             "sample": 0, **measure(j, EVAL_FPS, songs[k], other)})
    return out


# --- generation ----------------------------------------------------------------------------

def generate(pipe, songs: list[dict], samples: int, mode: str, prompt: str = "", drafts: int | None = None
             ) -> list[dict]:
    """One record per sample of each song in `mode` (with `prompt` on the music segment,
    `drafts` music drafts: None, the model's)."""
    from ude_core.inference.job import Options, Segment

    rows = []
    for i, song in enumerate(songs):
        other = songs[(i + 1) % len(songs)] if len(songs) > 1 else None
        motions = pipe.generate([Segment("audio", path=song["path"], prompt=prompt)],
                                Options(seed=SAMPLE_SEED, samples=samples, music_drafts=drafts, **MODES[mode]))
        for s, m in enumerate(motions):
            j = m.joints().astype(np.float64)
            rec = {"song": song["index"], "genre": song["genre"], "bpm": song["bpm"],
                   "tracked_bpm": song.get("tracked_bpm"), "mode": mode, "prompt": prompt, "sample": s,
                   **measure(j, m.fps, song, other)}
            rec["joints"], rec["fps"] = j, float(m.fps)
            rows.append(rec)
    return rows


def add_reads(rows: list[dict], read) -> None:
    if not rows or read is None:
        return
    fps = rows[0]["fps"]
    for r, label in zip(rows, read([r["joints"] for r in rows], fps)):
        r["read"] = label


# --- summaries -----------------------------------------------------------------------------

def _share(values) -> float | None:
    v = [bool(x) for x in values if x is not None]
    return round(float(np.mean(v)), 3) if v else None


def _mean(values) -> float | None:
    v = [x for x in values if x is not None]
    return round(float(np.mean(v)), 4) if v else None


def summarise(rows: list[dict], real: dict | None = None) -> dict:
    """Shares and full lists over the samples of one mode (or one prompt)."""
    bas, rnd, oth = (_mean(r[k] for r in rows) for k in ("bas", "bas_random", "bas_other_song"))
    out = {"samples": len(rows),
           "pace_bpm": [r["pace_bpm"] for r in rows],
           "pace_on_tempo": _share(r["on_tempo"] for r in rows),
           "pace_on_tempo_tracked": _share(r["on_tempo_tracked"] for r in rows),
           "off_tempo": [{"song": r["song"], "bpm": r["bpm"], "pace": r["pace_bpm"], "sample": r["sample"]}
                         for r in rows if not r["on_tempo"]],
           "bas": bas, "bas_random": rnd, "bas_other_song": oth,
           "bas_over_random": None if not (bas and rnd) else round(bas / rnd, 3),
           "bas_over_other_song": None if not (bas and oth) else round(bas / oth, 3),
           "share_bas_over_1.5x_random": _share(
               None if r["bas"] is None or r["bas_random"] is None else r["bas"] >= 1.5 * r["bas_random"]
               for r in rows),
           "beat_dip": _mean(r["beat_dip"] for r in rows), "beat_dip_random": _mean(r["beat_dip_random"] for r in rows),
           "bas_list": [r["bas"] for r in rows], "bas_random_list": [r["bas_random"] for r in rows],
           "displacement_per_12s": [r["travel"]["displacement_per_12s"] for r in rows],
           "path_per_12s": [r["travel"]["path_per_12s"] for r in rows],
           "root_speed": [r["root_speed"] for r in rows],
           "body_speed": {p: _mean(r["body_speed"][p] for r in rows) for p in ("arms", "legs", "all")}}
    if any(r.get("read") is not None for r in rows):
        reads = [r.get("read") for r in rows]
        out["read_as_dance"] = _share(x in DANCE_LABELS for x in reads)
        out["reads"] = dict(Counter(reads).most_common())
        out["read_other"] = dict(Counter(x for x in reads if x not in DANCE_LABELS).most_common())
    if real and real.get("clips"):
        dmax, pmax = real["displacement_per_12s"]["max"], real["path_per_12s"]["max"]
        out["within_real_displacement_max"] = _share(v <= dmax for v in out["displacement_per_12s"])
        out["within_real_path_max"] = _share(v <= pmax for v in out["path_per_12s"])
        out["within_real_travel"] = _share(d <= dmax and p <= pmax for d, p in
                                           zip(out["displacement_per_12s"], out["path_per_12s"]))
        lo, hi = real["body_speed"]["all"]["p5"], real["body_speed"]["all"]["p95"]
        out["body_speed_within_real_p5_p95"] = _share(lo <= r["body_speed"]["all"] <= hi for r in rows)
    return out


def summarise_prompt(rows: list[dict], prop: str) -> dict:
    check, what = PROPERTIES[prop]
    held = [check(r) for r in rows]
    out = {"property": prop, "test": what, "holds": _share(held), "held_list": held}
    out.update(summarise(rows))
    return out


def _met(value, target) -> str:
    if value is None:
        return "n/a"
    return "yes" if value >= target else "NO"


def targets(result: dict) -> list[dict]:
    """The issue's targets beside the figures."""
    m = result["modes"]
    t = []
    for mode in MODES:
        t.append({"figure": f"pace on tempo ({mode})", "value": m[mode]["pace_on_tempo"],
                  "target": f">= {TARGETS['pace_on_tempo']:.0%}",
                  "met": _met(m[mode]["pace_on_tempo"], TARGETS["pace_on_tempo"])})
    t.append({"figure": "BAS / random-beat control (model_alone)", "value": m["model_alone"]["bas_over_random"],
              "target": f">= {TARGETS['bas_over_random']}",
              "met": _met(m["model_alone"]["bas_over_random"], TARGETS["bas_over_random"])})
    for mode in MODES:
        v = m[mode].get("read_as_dance")
        t.append({"figure": f"read back as dance ({mode})", "value": v,
                  "target": f">= {TARGETS['read_as_dance']:.0%}", "met": _met(v, TARGETS["read_as_dance"])})
    for mode in MODES:
        v = m[mode].get("within_real_travel")
        t.append({"figure": f"travel within real dance's max ({mode})", "value": v,
                  "target": f">= {TARGETS['within_real_travel']:.0%}" + ("" if v is not None else " (needs --data)"),
                  "met": _met(v, TARGETS["within_real_travel"])})
    if isinstance(result.get("prompts"), dict):
        for prompt, p in result["prompts"].items():
            t.append({"figure": f"prompt holds: {prompt!r} ({p['property']})", "value": p["holds"],
                      "target": f">= {TARGETS['prompt_property']:.0%}",
                      "met": _met(p["holds"], TARGETS["prompt_property"])})
            t.append({"figure": f"prompt on the beat: {prompt!r}", "value": p["pace_on_tempo"],
                      "target": f">= {TARGETS['pace_on_tempo']:.0%}",
                      "met": _met(p["pace_on_tempo"], TARGETS["pace_on_tempo"])})
    return t


def _f(v, w=8, d=3) -> str:
    return f"{'-':>{w}}" if v is None else f"{v:>{w}.{d}f}"


def table(result: dict) -> str:
    lines = [f"music_check: {len(result['songs'])} songs x {result['samples_per_song']} samples, "
             f"{result['seconds']:g} s, tempos {result['songs'][0]['bpm']:g}-{result['songs'][-1]['bpm']:g} BPM, "
             f"seeds {result['songs'][0]['seed']}.. (>= 2**31, outside the build's)"]
    lines.append("songs: " + ", ".join(f"{s['genre']}@{s['bpm']:g}(tracked {s.get('tracked_bpm')})"
                                       for s in result["songs"]))
    head = (f"{'mode':<15}{'n':>4}{'onTempo':>8}{'trackd':>8}{'BAS':>8}{'random':>8}{'ratio':>7}"
            f"{'other':>8}{'>1.5x':>7}{'disp/12s':>9}{'path/12s':>9}{'dance':>7}{'arms':>7}{'legs':>7}")
    lines += [head, "-" * len(head)]
    rows = [*result["modes"].items(), *((f"pairs {k}", v) for k, v in result.get("real_pairs", {}).items())]
    for name, s in rows:
        lines.append(f"{name:<15}{s['samples']:>4}{_f(s['pace_on_tempo'])}{_f(s['pace_on_tempo_tracked'])}"
                     f"{_f(s['bas'])}{_f(s['bas_random'])}{_f(s['bas_over_random'], 7, 2)}{_f(s['bas_other_song'])}"
                     f"{_f(s['share_bas_over_1.5x_random'], 7, 2)}"
                     f"{_f(float(np.median(s['displacement_per_12s'])), 9, 2)}"
                     f"{_f(float(np.median(s['path_per_12s'])), 9, 2)}{_f(s.get('read_as_dance'), 7, 2)}"
                     f"{_f(s['body_speed']['arms'], 7, 2)}{_f(s['body_speed']['legs'], 7, 2)}")
    real = result.get("real_dance")
    if real and real.get("clips"):
        lines.append(f"{'real dance':<15}{real['clips']:>4}{'':>54}"
                     f"{_f(real['displacement_per_12s']['median'], 9, 2)}{_f(real['path_per_12s']['median'], 9, 2)}"
                     f"{_f(real.get('read_as_dance'), 7, 2)}{_f(real['body_speed']['arms']['mean'], 7, 2)}"
                     f"{_f(real['body_speed']['legs']['mean'], 7, 2)}")
        lines.append(f"real dance travel per 12 s: start->end max {real['displacement_per_12s']['max']} "
                     f"p95 {real['displacement_per_12s']['p95']}; path max {real['path_per_12s']['max']} "
                     f"p95 {real['path_per_12s']['p95']} m")
    lines.append("(disp/path: medians in m per 12 s; onTempo vs the rendered tempo, trackd vs the tracked one; "
                 "BAS vs tracked beats; random: same motion vs as many random beats; other: vs another song's beats;"
                 " pairs: the data's own music pairs, each against its own music)")
    lines.append("beat dip (speed on the beats / near them; random beats): " + ", ".join(
        f"{name} {_f(s['beat_dip'], 0)} ({_f(s['beat_dip_random'], 0)})" for name, s in rows))
    for mode, s in result["modes"].items():
        lines.append(f"{mode}: paces {s['pace_bpm']}")
        lines.append(f"{mode}: off tempo " + (", ".join(f"song {o['song']} ({o['bpm']:g} BPM) sample {o['sample']}: "
                                                        f"{o['pace']}" for o in s["off_tempo"]) or "none"))
        lines.append(f"{mode}: start->end per 12 s {s['displacement_per_12s']}; path {s['path_per_12s']}")
        if "reads" in s:
            lines.append(f"{mode}: read as {s['reads']}")
    if isinstance(result.get("prompts"), dict):
        lines.append(f"{'prompt':<44}{'prop':>14}{'holds':>7}{'onTempo':>8}{'dance':>7}")
        for prompt, p in result["prompts"].items():
            lines.append(f"{prompt:<44}{p['property']:>14}{_f(p['holds'], 7, 2)}{_f(p['pace_on_tempo'])}"
                         f"{_f(p.get('read_as_dance'), 7, 2)}")
    else:
        lines.append(f"prompts: {result.get('prompts', 'not asked for (--prompts)')}")
    lines.append("targets:")
    for t in result["targets"]:
        v = "-" if t["value"] is None else f"{t['value']:.3g}"
        lines.append(f"  {t['figure']:<58}{v:>8}  target {t['target']:<26} met: {t['met']}")
    tm = result["timing"]
    lines.append(f"wall time {tm['total_s']} s (songs {tm['songs_s']} s, generation {tm['generation_s']} s, "
                 f"read-back {tm['read_s']} s)")
    lines += [f"note: {n}" for n in result["notes"]]
    return "\n".join(lines)


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "joints"} for r in rows]


def run(model=None, songs: int = 12, seconds: float = TRAVEL_SECONDS, samples: int = 2, evaluator=None,
        data=None, prompts: bool = False, drafts: int | None = None) -> dict:
    from ude_core.errors import UDEError
    from ude_core.inference.pipeline import UDEPipeline

    t0 = time.monotonic()
    notes = [f"samples are draws 0..{samples - 1} of one batched call per song with Options(seed={SAMPLE_SEED})",
             f"song seeds {SEED_BASE}+index, >= 2**31: the data build's music seeds are all < 2**31"]
    pipe = UDEPipeline.load(model)
    ds = None
    if data:
        from ude_research.data.dataset import MotionDataset

        ds = MotionDataset.load(data)
    if drafts is not None:
        notes.append(f"{drafts} music drafts per take (Options.music_drafts)")
    result = {"model": str(model or "built-in"), "seconds": seconds, "samples_per_song": samples,
              "seed_space": {"base": SEED_BASE, "build_bound": BUILD_SEED_BOUND}}
    if ds is not None:
        result["data_music"] = build_music_genres(ds)
        notes.append(f"the data's music: genres {result['data_music']['genres']}, "
                     f"tempos {result['data_music']['bpm_range']}, largest music seed "
                     f"{result['data_music']['max_music_seed']}, seeds in this check's space: "
                     f"{result['data_music']['seeds_in_check_space']}")
    else:
        from ude_research.data.music_synth import GENRES
        notes.append(f"the build draws every genre ({', '.join(sorted(GENRES))}) at 70-180 BPM: the "
                     "novelty is in seed (melody, key, sounds) and exact tempo only")
    gen_s = read_s = 0.0
    with tempfile.TemporaryDirectory(prefix="music_check_") as tmp:
        t = time.monotonic()
        song_rows = write_songs(song_plan(songs, seconds), tmp)
        songs_s = time.monotonic() - t
        result["songs"] = [{k: v for k, v in s.items() if k not in ("path", "beats", "true_beats")}
                           | {"detected_beats": len(s["beats"]), "rendered_beats": len(s["true_beats"])}
                           for s in song_rows]
        rows = {}
        for mode in MODES:
            t = time.monotonic()
            rows[mode] = generate(pipe, song_rows, samples, mode, drafts=drafts)
            gen_s += time.monotonic() - t
            _say(f"{mode}: {len(rows[mode])} samples")
        prompt_rows = {}
        if prompts:
            try:
                for prompt in PROMPTS:
                    t = time.monotonic()
                    prompt_rows[prompt] = generate(pipe, song_rows, samples, "beat_sync", prompt, drafts)
                    gen_s += time.monotonic() - t
                    _say(f"prompt {prompt!r}: {len(prompt_rows[prompt])} samples")
            except UDEError as e:
                if UNSUPPORTED not in str(e):
                    raise
                prompt_rows = None
                notes.append(f"prompts: {e}")
    real_rows = real_dance(ds, seconds) if ds is not None else []
    read = None
    if evaluator is not False:
        t = time.monotonic()
        read = make_reader(evaluator or DEFAULT_EVALUATOR, ds)
        for rs in [*rows.values(), *(prompt_rows or {}).values(), real_rows]:
            add_reads(rs, read)
        read_s = time.monotonic() - t
        notes.append(f"read-back among {len(read.labels)} content labels, prototypes from {read.source}")
    real = real_summary(real_rows) if ds is not None else None
    if real is not None:
        result["real_dance"] = real
        if not real.get("clips"):
            notes.append("the dataset has no real dance clip in test/val")
    else:
        notes.append("no --data: no real dance to compare travel and body speed with")
    result["modes"] = {mode: summarise(rs, real) for mode, rs in rows.items()}
    pairs = real_pairs(ds, seconds) if ds is not None else {}
    result["real_pairs"] = {kind: summarise(rs) for kind, rs in pairs.items() if rs}  # real pairs: no travel test
    if prompts:
        result["prompts"] = ("unsupported by this model" if prompt_rows is None else
                             {p: summarise_prompt(rs, PROMPTS[p]) for p, rs in prompt_rows.items()})
    result["targets"] = targets(result)
    result["timing"] = {"total_s": round(time.monotonic() - t0, 1), "songs_s": round(songs_s, 1),
                        "generation_s": round(gen_s, 1), "read_s": round(read_s, 1)}
    result["notes"] = notes
    result["samples"] = _strip([r for rs in rows.values() for r in rs])
    if prompt_rows:
        result["prompt_samples"] = _strip([r for rs in prompt_rows.values() for r in rs])
    if real_rows:
        result["real_dance_clips"] = _strip(real_rows)
    if pairs:
        result["real_pair_clips"] = [r for rs in pairs.values() for r in rs]
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", help="model folder (default: the built-in model)")
    p.add_argument("--songs", type=int, default=12)
    p.add_argument("--seconds", type=float, default=TRAVEL_SECONDS)
    p.add_argument("--samples", type=int, default=2, help="samples per song and mode")
    p.add_argument("--evaluator", help=f"evaluator folder for the read-back (default {DEFAULT_EVALUATOR})")
    p.add_argument("--no-read", action="store_true", help="skip the evaluator's read-back")
    p.add_argument("--data", help="dataset folder: real dance to compare with, and the read-back's prototypes")
    p.add_argument("--prompts", action="store_true", help="also the songs with prompts (PROMPTS)")
    p.add_argument("--music-drafts", type=int, metavar="N", help="music drafts per take (default: the model's)")
    p.add_argument("--json", help="write the result (with every sample's record) here")
    a = p.parse_args(argv)
    if not 1 <= a.samples <= 64:
        raise SystemExit("music_check: --samples must be between 1 and 64")
    if a.songs < 1:
        raise SystemExit("music_check: --songs must be at least 1")
    if not 2.0 <= a.seconds <= 600:
        raise SystemExit("music_check: --seconds must be between 2 and 600")
    result = run(a.model, a.songs, a.seconds, a.samples, False if a.no_read else a.evaluator, a.data, a.prompts,
                 a.music_drafts)
    from ude_research.eval.evaluate import report

    return report(result, table(result), a.json)


if __name__ == "__main__":
    sys.exit(main())

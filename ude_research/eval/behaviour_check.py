"""Does the model follow the prompt and the music? Figures on inputs it never saw.

    python -m ude_research.eval.behaviour_check [--model DIR] [--samples 8] [--json OUT] [--music-only]
                                    [--text-only] [--decoder vq|dmd] [--data DATASET]

Each check contrasts two prompts written in phrasings outside the training templates
and measures one physical quantity on the generated motion (several seeds each):
limb (which wrist rises), direction (forward vs backward travel, and the share of the
backward prompt's samples that travel backwards), speed (run vs walk), style (energy of
an energetic vs a tired person); direction_seen repeats direction in a training
phrasing. For music it renders two songs, each at three tempos, with seeds not used in
training, and measures the motion's pace, joint speed and Beat Align Score with the
pipeline's beat sync (with and without its accent) and without it, and how pace and
speed scale with the tempo. With --data it also sends real walking, running and walking
backwards through the VQ alone (can the tokens hold the direction?), scores the data's
own music pairs with the pace test (what a motion that follows the tempo reaches), and
generates two unseen paraphrases of each of ten kinds of motion and lets the evaluator
(assets/evaluator) say which of the ten kinds each motion is, with the same reading of the
real test clips of those kinds as its yardstick.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from ude_core.motion.beats import motion_beats, music_beat_align_score, resample_joints
from ude_research.eval import metrics
from ude_core.inference.job import Options, Segment
from ude_core.inference.pipeline import UDEPipeline

L_WRIST, R_WRIST = 20, 21

CONTRASTS = {
    "limb": ("somebody lifts their left arm high above the head", "somebody lifts their right arm high above the head"),
    "limb_wave": ("an old man greets a friend by waving his left hand", "an old man greets a friend by waving his right hand"),
    "direction": ("a woman steps forwards across the room", "a woman steps backwards across the room"),
    "speed": ("a man sprints as fast as he can", "a man strolls along slowly"),
    "style": ("an excited, energetic kid walks around", "an exhausted, sleepy man walks around"),
    # the one pair in a training phrasing: can the model walk backwards at all?
    "direction_seen": ("a person walks forward", "a person walks backwards"),
}
BACKWARDS = -0.3  # metres of forward travel in 4 s below which a sample walked backwards
# Bandai kinds, each with two phrasings that the training texts do not use
PARAPHRASES = {
    "walk": ("someone strolls across the floor", "a man ambles along at an easy pace"),
    "run": ("a woman hurries along at a jog", "someone races ahead as fast as possible"),
    "walk-back": ("the person moves back a few steps", "someone retreats slowly"),
    "bow": ("a man bends at the waist to greet someone", "someone gives a respectful bow"),
    "bye": ("a girl says farewell with her hand", "someone bids goodbye with a wave"),
    "punch": ("a boxer jabs at the air", "someone hits out with his fists"),
    "kick": ("a fighter strikes out with his foot", "someone swings a leg to hit something"),
    "raise-up-both-hands": ("someone holds both arms over the head", "a person stretches both hands up high"),
    "dance-short": ("someone grooves to a beat", "a woman moves her body to the rhythm"),
    "slash": ("a knight swings his blade", "someone cuts at the air with a katana"),
}


def wrist_rise(m) -> tuple[float, float]:
    j = m.joints()
    rise = j[:, [L_WRIST, R_WRIST], 1] - j[:1, [L_WRIST, R_WRIST], 1]
    return float(rise[:, 0].max()), float(rise[:, 1].max())


def forward_travel(m) -> float:
    """Pelvis travel along the body's initial facing (+Z after canonical start)."""
    return float(m.trans[-1, 2] - m.trans[0, 2])


def root_speed(m) -> float:
    return float(np.linalg.norm(np.diff(m.trans[:, [0, 2]], axis=0), axis=1).mean() * m.fps)


def energy(m) -> float:
    j = m.joints() - m.trans[:, None]
    return float(np.linalg.norm(np.diff(j, axis=0), axis=2).mean() * m.fps)


def run_text(pipe, samples: int, seconds: float = 4.0, decoder: str = "vq", sampling=None) -> dict:
    out = {}
    for name, (a, b) in CONTRASTS.items():
        opts = Options(seed=11, samples=samples, decoder=decoder, **(sampling or {}))
        ma = pipe.generate([Segment("text", prompt=a, seconds=seconds)], opts)
        mb = pipe.generate([Segment("text", prompt=b, seconds=seconds)], opts)
        if name.startswith("limb"):
            # left arm up: left wrist rises more than the right
            ok_a = [l > r for l, r in map(wrist_rise, ma)]
            ok_b = [r > l for l, r in map(wrist_rise, mb)]
            out[name] = {"prompts": [a, b], "correct_side": (sum(ok_a) + sum(ok_b)) / (2 * samples),
                         "left_prompt_rise_lr": np.mean([wrist_rise(m) for m in ma], 0).round(3).tolist(),
                         "right_prompt_rise_lr": np.mean([wrist_rise(m) for m in mb], 0).round(3).tolist()}
        else:
            f = {"direction": forward_travel, "speed": root_speed, "style": energy}[name.split("_")[0]]
            va, vb = [f(m) for m in ma], [f(m) for m in mb]
            out[name] = {"prompts": [a, b], "measure": f.__name__, "first": round(float(np.mean(va)), 3),
                         "second": round(float(np.mean(vb)), 3),
                         "pairs_ordered": float(np.mean([x > y for x in va for y in vb]))}
            if f is forward_travel:
                out[name]["second_backwards"] = float(np.mean([v < BACKWARDS for v in vb]))
    return out


SWEEP_GENRES = ("backbeat_rock", "swing")
SWEEP_BPM = (84.0, 112.0, 140.0)
# the pipeline as shipped, its beat sync without the accent, and the network alone
MUSIC_MODES = {"beat_sync": {}, "no_accent": {"beat_accent": 0.0}, "model_alone": {"beat_sync": False}}


def tempo_slope(tempos, values) -> float:
    """Least-squares slope of log(value) on log(tempo): 1 when the value grows in
    proportion to the tempo, 0 when it ignores it."""
    x, y = np.log(np.asarray(tempos, float)), np.log(np.maximum(np.asarray(values, float), 1e-9))
    return float(np.polyfit(x, y, 1)[0])


ON_TEMPO = 0.08  # relative pace error still called on the tempo
RATIOS = (0.5, 1.0, 2.0)  # motion beats per music beat a dancer may choose


def on_tempo(pace: float | None, bpm: float) -> bool:
    """Whether a pace is within ON_TEMPO of the music's tempo, its half or its double."""
    return pace is not None and min(abs(np.log(pace / (bpm * r))) for r in RATIOS) < np.log1p(ON_TEMPO)


def reference_on_tempo(ds, clips: int = 300, seconds: float = 12.0) -> dict:
    """`on_tempo` on the data's real music pairs (train split): the share a motion that
    follows the tempo reaches with this beat detector, and the share for the same motion
    against another pair's tempo (chance)."""
    from ude_core.motion.features import decode
    from ude_core.motion.beats import motion_beat_times, natural_tempo

    pairs = ds.split("train", audio=True)
    rng = np.random.default_rng(0)
    picks = [pairs[i] for i in rng.choice(len(pairs), min(clips, len(pairs)), replace=False)]
    wrong = np.roll([c.bpm for c in picks], 1)
    paces = [natural_tempo(motion_beat_times(decode(ds.clip_features(c)[:int(seconds * 20)], ds.frame_repr)))
             for c in picks]
    return {"pairs": len(picks),
            "ground_truth": round(float(np.mean([on_tempo(p, c.bpm) for p, c in zip(paces, picks)])), 3),
            "wrong_music": round(float(np.mean([on_tempo(p, b) for p, b in zip(paces, wrong)])), 3)}


def run_round_trip(pipe, ds, kinds=("walk-back", "walk", "run"), seconds: float = 4.0) -> dict:
    """Can the tokens hold a direction at all? Real windows of each kind of travel (first
    `seconds` of each clip, turned to face +Z) through the VQ's encoder and decoder:
    mean forward travel of the real and the reconstructed motion, per split."""
    import torch

    from ude_research.data.dataset import face_forward
    from ude_core.motion.features import decode

    mean = pipe._stat("motion_mean", ds.motion.shape[1]).numpy()
    std = pipe._stat("motion_std", ds.motion.shape[1]).numpy()
    n = int(seconds * pipe.config.fps) // pipe.config.downsample * pipe.config.downsample
    out = {}
    for kind in kinds:
        for split in ("train", "test"):
            windows = [face_forward(ds.clip_features(c)[:n], ds.frame_repr) for c in ds.split(split)
                       if c.tags.get("content") == kind and c.length >= n]
            if not windows:
                continue
            x = torch.from_numpy((np.stack(windows) - mean) / std).float()
            with torch.no_grad():
                rec = pipe.bundle.vq.decode(pipe.bundle.vq.encode(x)).numpy() * std + mean
            travel = [forward_travel(decode(w, ds.frame_repr)) for w in (*windows, *rec)]
            out[f"{kind}/{split}"] = {"windows": len(windows),
                                      "real_m": round(float(np.mean(travel[:len(windows)])), 2),
                                      "vq_m": round(float(np.mean(travel[len(windows):])), 2)}
    return out


def run_paraphrases(pipe, ds, samples: int, seconds: float = 4.0, sampling=None, evaluator=None) -> dict:
    """Share of the motions made from PARAPHRASES that the evaluator reads as the kind asked
    for: each kind's prototype is the mean of its training texts' embeddings, and a motion
    is the kind whose prototype is nearest. `real_test` is that reading on real test clips
    (not their time-warped music pairs)."""
    from ude_research.eval.retrieval_model import dataset_joints, load_evaluator

    ev = load_evaluator(evaluator or Path(__file__).resolve().parents[2] / "assets" / "evaluator")
    kinds = list(PARAPHRASES)
    protos = []
    for kind in kinds:
        texts = sorted({t for c in ds.split("train") if c.tags.get("content") == kind for t in c.texts})
        if not texts:
            raise SystemExit(f"behaviour_check: dataset {ds.root} has no training clip of kind {kind!r}")
        e = ev.encode_texts(texts).mean(0)
        protos.append(e / np.linalg.norm(e))
    protos = np.stack(protos)

    def read(joints):
        emb = ev.encode_motions([metrics.canonical_joints(j) for j in joints], pipe.config.fps)
        return (emb @ protos.T).argmax(1)

    real = [(dataset_joints(ds, c)[:int(seconds * pipe.config.fps)], kinds.index(c.tags["content"]))
            for c in ds.split("test", audio=False) if c.tags.get("content") in PARAPHRASES]
    out = {"samples_per_prompt": samples,
           "real_test": round(float(np.mean(read([j for j, _ in real]) == [k for _, k in real])), 3)}
    hits = {}
    for i, kind in enumerate(kinds):
        opts = Options(seed=5, samples=samples, **(sampling or {}))
        motions = [m for prompt in PARAPHRASES[kind]
                   for m in pipe.generate([Segment("text", prompt=prompt, seconds=seconds)], opts)]
        hits[kind] = round(float(np.mean(read([m.joints() for m in motions]) == i)), 3)
    out["kinds"] = hits
    out["share"] = round(float(np.mean(list(hits.values()))), 3)
    return out


def run_music(pipe, samples: int, seconds: float = 12.0, sampling=None) -> dict:
    """One song per genre rendered at three tempos with the same seed (so only the tempo
    changes), all outside the data build's seeds. Per song: the Beat Align Score (and
    against as many beats at random times), the motion's pace (60 / the median interval
    between its kinematic beats), whether that pace is on the tempo (`on_tempo`: within 8 %
    of the tempo, its half or its double) and its mean joint speed, in each of MUSIC_MODES.
    Per genre and mode: how pace and joint speed scale with the tempo
    (`tempo_slope`). And the model's own pace over all songs, the figure `beat_sync_bpm`
    in a model's config should hold; and the pace slope the beat detector reports when the
    model's own motion is only played faster or slower (`detector_slope`), the yardstick
    for the pace slopes: the detector smooths over a fixed time, so it merges fast beats."""
    import soundfile as sf

    from ude_core.conditions.audio import features_from_file, music_beats
    from ude_core.motion.beats import motion_beat_times, natural_tempo
    from ude_research.data.music_synth import synthesize

    out, own, alone = {}, [], []
    with tempfile.TemporaryDirectory() as tmp:
        for gi, genre in enumerate(SWEEP_GENRES):
            rows = {}
            for bpm in SWEEP_BPM:
                song = synthesize(seconds, bpm=bpm, genre=genre, seed=90210 + gi)  # seeds outside the build's
                path = Path(tmp) / f"{genre}{bpm:g}.wav"
                sf.write(path, song.samples, song.sample_rate)
                beats = music_beats(features_from_file(path))
                rand_beats = np.sort(np.random.default_rng(1).uniform(0, seconds * 60, len(beats)))
                row = {"music_beats": int(len(beats)),
                       "tracked_bpm": round(float(natural_tempo(beats / 60.0) or 0.0), 1)}
                for name, mode in MUSIC_MODES.items():
                    motions = pipe.generate([Segment("audio", path=str(path))],
                                            Options(seed=5, samples=samples, **mode, **(sampling or {})))
                    bas, control, pace, speed = [], [], [], []
                    for m in motions:
                        j = m.joints()
                        bas.append(music_beat_align_score(j, m.fps, beats))
                        control.append(music_beat_align_score(j, m.fps, rand_beats))
                        pace.append(natural_tempo(motion_beat_times(m)) or 0.0)
                        speed.append(np.linalg.norm(np.diff(j, axis=0), axis=-1).mean() * m.fps)
                    if not mode.get("beat_sync", True):
                        own += pace
                        alone += motions
                    row[name] = {"bas": round(float(np.mean(bas)), 4),
                                 "bas_random_beats": round(float(np.mean(control)), 4),
                                 "pace_bpm": round(float(np.mean(pace)), 1),
                                 "on_tempo": round(float(np.mean([on_tempo(p or None, row["tracked_bpm"])
                                                                  for p in pace])), 3),
                                 "joint_speed": round(float(np.mean(speed)), 3)}
                rows[f"{bpm:g}bpm"] = row
            tempos = [r["tracked_bpm"] for r in rows.values()]
            rows["tempo_slope"] = {
                name: {k: round(tempo_slope(tempos, [r[name][k] for r in rows.values()]), 2)
                       for k in ("pace_bpm", "joint_speed")}
                for name in MUSIC_MODES}
            out[genre] = rows
    out["model_pace_bpm"] = round(float(np.median(own)), 1)
    out["detector_slope"] = round(detector_slope(alone), 2)
    return out


def detector_slope(motions, factors=(0.75, 1.0, 1.33)) -> float:
    """tempo_slope of the detected pace when the motions are only played back faster or
    slower by `factors` (1 would be a detector that sees every beat at any speed)."""
    from ude_core.motion.beats import BAS_FPS as EVAL_FPS, natural_tempo

    paces = [np.mean([natural_tempo(motion_beats(
        resample_joints(m.joints(), m.fps * f, EVAL_FPS)) / EVAL_FPS) or 0.0 for m in motions])
        for f in factors]
    return tempo_slope(factors, paces)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--json")
    p.add_argument("--music-only", action="store_true", help="skip the text checks")
    p.add_argument("--text-only", action="store_true", help="skip the music checks")
    p.add_argument("--decoder", choices=("vq", "dmd"), default="vq", help="decoder for the text checks")
    p.add_argument("--data", help="dataset folder: also the VQ round trip of real travel and on_tempo "
                                  "on its real music pairs")
    p.add_argument("--temperature", type=float, default=Options.temperature, help="the UTT's sampling")
    p.add_argument("--top-k", type=int, help="default: the model's")
    p.add_argument("--top-p", type=float)
    p.add_argument("--drafts", type=int, help="text: drafts per sample, the best kept (default: the model's)")
    a = p.parse_args(argv)
    sampling = {"temperature": a.temperature, "top_k": a.top_k, "top_p": a.top_p, "drafts": a.drafts}
    pipe = UDEPipeline.load(a.model)
    ds = None
    if a.data:
        from ude_research.data.dataset import MotionDataset
        ds = MotionDataset.load(a.data)
    result = {"sampling": sampling}
    if not a.music_only:
        result["text"] = run_text(pipe, a.samples, decoder=a.decoder, sampling=sampling)
        if ds is not None:
            result["text"]["vq_round_trip"] = run_round_trip(pipe, ds)
            result["text"]["paraphrases"] = run_paraphrases(pipe, ds, a.samples, sampling=sampling)
    if not a.text_only:
        result["music"] = run_music(pipe, a.samples, sampling=sampling)
        if ds is not None:
            result["music"]["on_tempo_reference"] = reference_on_tempo(ds)
    text = json.dumps(result, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

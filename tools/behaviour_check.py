"""Does the model follow the prompt and the music? Figures on inputs it never saw.

    python tools/behaviour_check.py [--model DIR] [--samples 8] [--json OUT]

Each check contrasts two prompts written in phrasings outside the training templates
and measures one physical quantity on the generated motion (several seeds each):
limb (which wrist rises), direction (forward vs backward travel), speed (run vs walk),
style (energy of an energetic vs a tired person). For music it renders songs at tempos
and seeds not used in training and measures the motion's beat rate and Beat Align Score.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ude_core import metrics  # noqa: E402
from ude_core.job import Options, Segment  # noqa: E402
from ude_core.pipeline import UDEPipeline  # noqa: E402

L_WRIST, R_WRIST = 20, 21

CONTRASTS = {
    "limb": ("somebody lifts their left arm high above the head", "somebody lifts their right arm high above the head"),
    "limb_wave": ("an old man greets a friend by waving his left hand", "an old man greets a friend by waving his right hand"),
    "direction": ("a woman steps forwards across the room", "a woman steps backwards across the room"),
    "speed": ("a man sprints as fast as he can", "a man strolls along slowly"),
    "style": ("an excited, energetic kid walks around", "an exhausted, sleepy man walks around"),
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


def run_text(pipe, samples: int, seconds: float = 4.0) -> dict:
    out = {}
    for name, (a, b) in CONTRASTS.items():
        ma = pipe.generate([Segment("text", prompt=a, seconds=seconds)], Options(seed=11, samples=samples))
        mb = pipe.generate([Segment("text", prompt=b, seconds=seconds)], Options(seed=11, samples=samples))
        if name.startswith("limb"):
            # left arm up: left wrist rises more than the right
            ok_a = [l > r for l, r in map(wrist_rise, ma)]
            ok_b = [r > l for l, r in map(wrist_rise, mb)]
            out[name] = {"prompts": [a, b], "correct_side": (sum(ok_a) + sum(ok_b)) / (2 * samples),
                         "left_prompt_rise_lr": np.mean([wrist_rise(m) for m in ma], 0).round(3).tolist(),
                         "right_prompt_rise_lr": np.mean([wrist_rise(m) for m in mb], 0).round(3).tolist()}
        else:
            f = {"direction": forward_travel, "speed": root_speed, "style": energy}[name]
            va, vb = [f(m) for m in ma], [f(m) for m in mb]
            out[name] = {"prompts": [a, b], "measure": f.__name__, "first": round(float(np.mean(va)), 3),
                         "second": round(float(np.mean(vb)), 3),
                         "pairs_ordered": float(np.mean([x > y for x in va for y in vb]))}
    return out


def run_music(pipe, samples: int, seconds: float = 12.0) -> dict:
    import soundfile as sf

    from ude_core.audio import features_from_file, music_beats
    from ude_core.music import synthesize

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for bpm in (84.0, 112.0, 140.0, 168.0):
            song = synthesize(seconds, bpm=bpm, seed=90210 + int(bpm))  # seeds outside the data build's
            path = Path(tmp) / f"song{bpm:g}.wav"
            sf.write(path, song.samples, song.sample_rate)
            beats = music_beats(features_from_file(path))
            motions = pipe.generate([Segment("audio", path=str(path))], Options(seed=5, samples=samples))
            bas, rate = [], []
            for m in motions:
                j = m.joints()
                bas.append(metrics.music_beat_align_score(j, m.fps, beats))
                mb = metrics.motion_beats(metrics.resample_joints(j, m.fps, 60.0))
                rate.append(len(mb) / m.seconds * 60.0)  # motion beats per minute
            # a control: as many beats at random times
            rand_beats = np.sort(np.random.default_rng(1).uniform(0, seconds * 60, len(beats)))
            control = [metrics.music_beat_align_score(m.joints(), m.fps, rand_beats) for m in motions]
            out[f"{bpm:g}bpm"] = {"genre": song.genre, "bas": round(float(np.mean(bas)), 4),
                                  "bas_random_beats": round(float(np.mean(control)), 4),
                                  "motion_beats_per_minute": round(float(np.mean(rate)), 1),
                                  "music_beats": int(len(beats))}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--json")
    a = p.parse_args(argv)
    pipe = UDEPipeline.load(a.model)
    result = {"text": run_text(pipe, a.samples), "music": run_music(pipe, a.samples)}
    text = json.dumps(result, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

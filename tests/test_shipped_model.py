"""The shipped model (assets/ude-default) follows prompts and music, by physical measures.

A smoke test, not an evaluation (that is ude_research/eval/behaviour_check.py): two prompts
and a synthesized song, a few samples each, thresholds loose enough for the shipped model
on any machine and tight enough that an untrained model (`ude init`) fails them; the test
checks both. SMPL joints: 0 pelvis, 16/17 left/right shoulder, 20/21 left/right wrist;
Y up, metres, the motion starts facing +Z.

Measured on the shipped model (4 s, 12 samples of each): a walk travels 1.09-1.39 m/s
forwards; a right-hand wave holds the right wrist over the shoulder in 84-90 % of the
frames and the pelvis within 0.05 m; a song moves the joints about the pelvis at
0.24-0.93 m/s.
The untrained model slides at ~12 m/s with the pelvis 0.2 m above the floor and the body
frozen (0.02 m/s about the pelvis).
"""

from __future__ import annotations

import numpy as np
import pytest

from ude_core.inference.job import Options, Segment
from ude_core.inference.pipeline import MODEL_ENV, UDEPipeline, default_model_dir

PELVIS, L_SHOULDER, R_SHOULDER, L_WRIST, R_WRIST = 0, 16, 17, 20, 21
SAMPLES = 3


def _joints(m) -> np.ndarray:
    return m.joints().astype(np.float64)


def _horizontal_speed(j, fps) -> float:
    """Straight-line pelvis travel on the floor, per second."""
    return float(np.linalg.norm(j[-1, PELVIS, [0, 2]] - j[0, PELVIS, [0, 2]]) * fps / (len(j) - 1))


def _sane(m, name, seconds) -> list[str]:
    j = _joints(m)
    if not np.isfinite(j).all() or not np.isfinite(m.trans).all() or not np.isfinite(m.poses).all():
        return [f"{name}: non-finite values"]
    bad = []
    if m.fps != 20 or abs(m.num_frames / m.fps - seconds) > 0.25:
        bad.append(f"{name}: {m.num_frames} frames at {m.fps} fps for {seconds} s")
    height = j[:, PELVIS, 1]
    if not (0.5 < height.min() and height.max() < 1.3):
        bad.append(f"{name}: pelvis {height.min():.2f}-{height.max():.2f} m above the floor")
    return bad


def judge(pipe, wav) -> list[str]:
    """What the model gets wrong, as one line each (an empty list: it passes)."""
    bad = []
    walks = pipe.generate([Segment("text", prompt="a person walks forward", seconds=4.0)],
                          Options(seed=0, samples=SAMPLES))
    speeds = []
    for i, m in enumerate(walks):
        name = f"walk {i}"
        bad += _sane(m, name, 4.0)
        j = _joints(m)
        speeds.append(_horizontal_speed(j, m.fps))
        forward, side = j[-1, PELVIS, 2] - j[0, PELVIS, 2], j[-1, PELVIS, 0] - j[0, PELVIS, 0]
        if not (forward > 0.8 and forward > 2 * abs(side)):
            bad.append(f"{name}: travels {forward:.2f} m forwards and {side:.2f} m sideways")
    if not 0.4 <= np.median(speeds) <= 2.5:
        bad.append(f"walk: median speed {np.median(speeds):.2f} m/s (speeds {np.round(speeds, 2)})")

    waves = pipe.generate([Segment("text", prompt="a person waves with the right hand", seconds=4.0)],
                          Options(seed=0, samples=SAMPLES))
    for i, m in enumerate(waves):
        name = f"wave {i}"
        bad += _sane(m, name, 4.0)
        j = _joints(m)
        raised = (j[:, R_WRIST, 1] > j[:, R_SHOULDER, 1] + 0.05).mean()
        raised_left = (j[:, L_WRIST, 1] > j[:, L_SHOULDER, 1] + 0.05).mean()
        if not (raised > 0.25 and raised > raised_left):
            bad.append(f"{name}: right wrist over the shoulder in {raised:.0%} of frames (left {raised_left:.0%})")
        drift = np.linalg.norm(j[:, PELVIS, [0, 2]] - j[:1, PELVIS, [0, 2]], axis=-1).max()
        if drift > 1.0:
            bad.append(f"{name}: the pelvis wanders {drift:.2f} m")

    songs = pipe.generate([Segment("audio", path=str(wav))], Options(seed=0, samples=2))
    for i, m in enumerate(songs):
        name = f"song {i}"
        bad += _sane(m, name, 4.0)
        j = _joints(m)
        local = j - j[:, :1]  # about the pelvis: the body moves, not only slides
        body_speed = np.linalg.norm(np.diff(local, axis=0), axis=-1).mean() * m.fps
        if body_speed < 0.1:
            bad.append(f"{name}: joints move {body_speed:.3f} m/s about the pelvis")
        if _horizontal_speed(j, m.fps) > 5.0:
            bad.append(f"{name}: travels {_horizontal_speed(j, m.fps):.1f} m/s")
    return bad


@pytest.fixture(scope="module")
def song(tmp_path_factory):
    import soundfile

    from ude_research.data.music_synth import synthesize

    music = synthesize(4.0, seed=1)
    path = tmp_path_factory.mktemp("song") / "song.wav"
    soundfile.write(str(path), music.samples, music.sample_rate)
    return path


def test_shipped_model_follows_prompts_and_music(song, monkeypatch):
    monkeypatch.delenv(MODEL_ENV, raising=False)
    shipped = default_model_dir()
    assert shipped is not None and shipped.name == "ude-default", "no shipped model in assets/"
    pipe = UDEPipeline.load()  # no argument: the shipped model
    assert judge(pipe, song) == []


def test_the_checks_fail_an_untrained_model(song, tmp_path):
    from ude_core.models.bundle import init_bundle
    from ude_core.models.config import default_config

    init_bundle(tmp_path / "random", default_config())
    bad = judge(UDEPipeline.load(tmp_path / "random"), song)
    # each of the three inputs catches it on its own
    assert {line.split()[0] for line in bad} >= {"walk", "wave", "song"}, bad

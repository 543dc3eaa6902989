"""The tempo the music's beats are tracked at: librosa's choice, checked against its
2:3, 3:4, 4:3 and 3:2 relatives (conditions.audio.metrical_tempo)."""

import numpy as np
import pytest

from ude_core.conditions import audio_dsp as dsp
from ude_core.conditions.audio import (HOP_LENGTH, ONSET_COLUMN, SAMPLE_RATE, TEMPO_WIN, audio_features,
                                       metrical_tempo, music_beats, tempogram)
from ude_core.motion.beats import natural_tempo
from ude_research.data.music_synth import synthesize


def octave_error(bpm, true_bpm):
    """How far (log ratio) a tempo lies from the true one, its half or its double."""
    return min(abs(np.log(bpm / (true_bpm * r))) for r in (0.5, 1.0, 2.0))


def tempos(genre, bpm, seed):
    f = audio_features(synthesize(12.0, bpm=bpm, genre=genre, seed=seed).samples)
    tg = tempogram(f[:, ONSET_COLUMN], TEMPO_WIN).mean(axis=0, dtype=np.float64)
    librosa_bpm = dsp.tempo(tg.astype(np.float32), SAMPLE_RATE, HOP_LENGTH)
    return librosa_bpm, metrical_tempo(tg, librosa_bpm), natural_tempo(music_beats(f) / 60.0)


@pytest.mark.parametrize("bpm, seed", [(93.6, 2**31 + 50_000_042), (92.222, 3983867906)])
def test_a_half_time_groove_is_tracked_at_its_beat_not_three_quarters_of_it(bpm, seed):
    librosa_bpm, fixed, tracked = tempos("half_time", bpm, seed)
    assert abs(np.log(librosa_bpm / (bpm * 4 / 3))) < 0.05  # the prior's pick: no beat of the song
    assert octave_error(fixed, bpm) < 0.05
    assert octave_error(tracked, bpm) < 0.05  # the beat column follows it


@pytest.mark.parametrize("genre, bpm, seed", [("swing", 98.6, 2**31 + 50_000_003), ("waltz", 75.4, 2**31 + 50_000_004),
                                              ("backbeat_rock", 150.5, 2**31 + 50_000_000)])
def test_a_tempo_librosa_gets_right_is_kept(genre, bpm, seed):
    librosa_bpm, fixed, _ = tempos(genre, bpm, seed)
    assert octave_error(librosa_bpm, bpm) < 0.05 and fixed == librosa_bpm


def test_no_tempo_stays_no_tempo():
    assert metrical_tempo(np.zeros(384), 0.0) == 0.0

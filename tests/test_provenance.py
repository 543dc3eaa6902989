"""Provenance: every generated Motion says what made it, and the record reads back."""

import json
from pathlib import Path

import numpy as np
import pytest

import ude_core
from ude_core.errors import UDEError
from ude_core.inference.job import Options, Segment, segment_seed
from ude_core.inference.pipeline import UDEPipeline
from ude_core.inference.provenance import (UNKNOWN_LICENCE, model_licence, segments_from_provenance,
                                           write_sidecar)
from ude_core.models.bundle import init_bundle
from ude_core.models.config import default_config
from ude_core.motion.motion import Motion

CARD = Path(__file__).resolve().parents[1] / "assets" / "ude-default" / "MODEL_CARD.md"


@pytest.fixture(scope="module")
def pipe(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "tiny"
    init_bundle(path, default_config(), seed=0, card="# Tiny\n\n**Licence of the weights: CC BY 4.0** — use it.\n")
    return UDEPipeline.load(path)


@pytest.fixture(scope="module")
def song(pulse_song):
    return pulse_song(6.0)


def test_the_builtin_models_licence_is_read_from_its_card():
    assert model_licence(CARD.read_text(encoding="utf-8")) == "CC BY-NC 4.0"
    assert model_licence("weights under CC0 1.0, do as you wish") == "CC0 1.0"
    assert model_licence("# a model card that says nothing") == UNKNOWN_LICENCE


def test_every_take_carries_its_record(pipe, song):
    segments = [Segment("text", prompt="a person waves", seconds=2.0),
                Segment("audio", path=str(song), start=0.5, end=3.5, prompt=""),
                Segment("text", prompt="someone bows", seconds=1.0, seed=42)]
    options = Options(seed=5, samples=2, temperature=0.9, top_p=0.95)
    takes = pipe.generate(segments, options)
    for k, m in enumerate(takes):
        record = json.loads(json.dumps(m.provenance))  # plain JSON
        assert record == m.provenance and record["take"] == k
        assert record["engine"] == {"name": "ude_core", "version": ude_core.__version__}
        model = record["model"]
        assert model["name"] == "tiny" and model["config"] == "default" and model["licence"] == "CC BY 4.0"
        assert model["version"].startswith("sha256:") and len(model["version"]) == 7 + 16
        assert record["options"]["temperature"] == 0.9 and record["options"]["samples"] == 2
        assert "steps" not in record["options"] and record["resolved"]["audio_hop"] >= 1  # no nulls
        text, audio, last = record["segments"]
        assert text["prompt"] == "a person waves" and text["asked_seconds"] == 2.0
        assert [s["seed"] for s in record["segments"]] == [segment_seed(5, 0), segment_seed(5, 1), 42]
        assert audio["file"] == "song.wav" and audio["path"] == str(song.resolve())
        assert audio["asked_start"] == 0.5 and abs(audio["start"] - 0.5) <= 0.26
        assert [s["frames"] for s in record["segments"]] == [r[:2] for r in m.segments.tolist()]
        assert sum(s["tokens"] for s in record["segments"]) == len(m.tokens)
        assert record["created"].endswith("+00:00")
    assert takes[0].provenance["model"]["version"] == UDEPipeline.load(pipe.bundle.path).model_info["version"]


def test_the_record_survives_the_npz_and_gives_the_chain_back(pipe, song, tmp_path):
    segments = [Segment("text", prompt="a person waves", seconds=2.0), Segment("audio", path=str(song), end=3.0)]
    (m,) = pipe.generate(segments, Options(seed=2, decoder="dmd", steps=2))
    m.save(tmp_path / "m.npz")
    loaded = Motion.load(tmp_path / "m.npz")
    assert loaded.provenance == m.provenance
    back, options, take = segments_from_provenance(loaded.provenance)
    assert options == Options(seed=2, decoder="dmd", steps=2) and take == 0
    assert back[0].prompt == "a person waves" and back[1].path == str(song.resolve()) and back[1].end == 3.0
    (again,) = pipe.generate(back, options)  # the seeds it records draw the same take
    np.testing.assert_array_equal(again.tokens, m.tokens)
    np.testing.assert_array_equal(again.poses, m.poses)
    out = write_sidecar(tmp_path / "m.bvh", m.provenance)
    assert out == tmp_path / "m.json" and json.loads(out.read_text()) == m.provenance


@pytest.mark.parametrize("change, message", [
    (lambda r: r.update(format="other"), "not a UDE provenance"),
    (lambda r: r.update(format_version=9), "version 9"),
    (lambda r: r.update(segments=[]), "no segments"),
    (lambda r: r["segments"][0].update(kind="dance"), "kind must be"),
    (lambda r: r["options"].update(decoder="gan"), "decoder"),
    (lambda r: r.update(take=3), "take 3"),
])
def test_bad_records_are_one_line_errors(pipe, change, message):
    (m,) = pipe.generate([Segment("text", prompt="walk", seconds=1.0)])
    record = json.loads(json.dumps(m.provenance))
    change(record)
    with pytest.raises(UDEError, match=message) as e:
        segments_from_provenance(record)
    assert "\n" not in str(e.value)


def test_a_damaged_record_in_an_npz(tmp_path):
    Motion(20.0, np.zeros((4, 3)), np.zeros((4, 24, 3)), provenance={"a": 1}).save(tmp_path / "m.npz")
    data = dict(np.load(tmp_path / "m.npz"))
    data["provenance"] = np.array("{not json")
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(UDEError, match="provenance is not valid JSON"):
        Motion.load(tmp_path / "bad.npz")

"""Property-based fuzzing of the two parsers that read users' files: BVH and TOML job files.

Each property runs a few hundred generated inputs (a few seconds) so it stays in the suite:
every input either parses into something the rest of the engine can trust (finite numbers,
consistent shapes, validated values) or raises a one-line UDEError naming the file.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from ude_core.io.bvh import CHANNEL_NAMES, parse_bvh, read_bvh
from ude_core.errors import UDEError
from ude_core.inference.job import MAX_SECONDS, Options, load_job_file, parse_job_text

FUZZ = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- BVH -----------------------------------------------------------------------------------

NUMBERS = st.one_of(st.floats(-1e3, 1e3, allow_nan=False), st.integers(-1000, 1000))
DAMAGE = st.sampled_from(["nan", "inf", "-inf", "1e400", "-1e999", "NaN", "", "{", "}", "}}", "{{", "ROOT",
                          "JOINT", "End", "Site", "OFFSET", "CHANNELS", "MOTION", "Frames:", "Frame", "Time:",
                          "-1", "0", "99999999999", "1e308", "0x10", "1,5", "\x00", "\xff", "é", "\t", "\r",
                          "\n", "Xrotation", "Wrotation", "3", "7", "-0", ".", "e", "1e", "--1"])


@st.composite
def bvh_files(draw):
    """A well-formed BVH (a random joint tree, channels, frames) and the same text damaged."""
    n = draw(st.integers(1, 6))
    parents = [-1] + [draw(st.integers(0, j - 1)) for j in range(1, n)]
    channels = []
    for j in range(n):
        k = draw(st.sampled_from([0, 3, 6])) if j else 6
        channels.append(draw(st.permutations(CHANNEL_NAMES))[:k] if k != 6 else list(CHANNEL_NAMES))
    children = {j: [c for c in range(n) if parents[c] == j] for j in range(n)}

    def block(j, depth):
        pad = "  " * depth
        head = f"{pad}{'ROOT' if j == 0 else 'JOINT'} j{j}\n{pad}{{\n"
        off = " ".join(f"{draw(NUMBERS):g}" for _ in range(3))
        body = f"{pad}  OFFSET {off}\n{pad}  CHANNELS {len(channels[j])} {' '.join(channels[j])}\n"
        kids = "".join(block(c, depth + 1) for c in children[j]) or \
            f"{pad}  End Site\n{pad}  {{\n{pad}    OFFSET 0 1 0\n{pad}  }}\n"
        return head + body + kids + f"{pad}}}\n"

    frames = draw(st.integers(0, 4))
    width = sum(len(c) for c in channels)
    rows = [" ".join(f"{draw(NUMBERS):g}" for _ in range(width)) for _ in range(frames)]
    frame_time = draw(st.sampled_from(["0.033333", "0.0083333", "1", "0.1"]))
    text = "HIERARCHY\n" + block(0, 0) + f"MOTION\nFrames: {frames}\nFrame Time: {frame_time}\n" + \
        "".join(r + "\n" for r in rows)
    # damage: replace, insert or delete tokens at random places
    tokens = text.replace("\n", " \n ").split(" ")
    for _ in range(draw(st.integers(0, 4))):
        i = draw(st.integers(0, len(tokens) - 1))
        op = draw(st.sampled_from(["replace", "insert", "delete"]))
        if op == "replace":
            tokens[i] = draw(DAMAGE)
        elif op == "insert":
            tokens.insert(i, draw(DAMAGE))
        elif len(tokens) > 1:
            del tokens[i]
    damaged = " ".join(tokens).replace(" \n ", "\n")
    return text, damaged, (n, width, frames)


@FUZZ
@given(bvh_files())
def test_bvh_reader_on_generated_and_damaged_files(case):
    text, damaged, (joints, width, frames) = case
    good = parse_bvh(text, "gen.bvh")
    assert (good.num_joints, good.motion.shape) == (joints, (frames, width))
    try:
        bvh = parse_bvh(damaged.encode("utf-8", "surrogateescape"), "fuzz.bvh")
    except UDEError as e:
        assert str(e).startswith("fuzz.bvh") and "\n" not in str(e), str(e)
        return
    assert bvh.num_joints >= 1 and bvh.motion.shape[1] == sum(len(c) for c in bvh.channels)
    assert np.isfinite(bvh.motion).all() and np.isfinite(bvh.offsets).all()
    assert np.isfinite(bvh.frame_time) and bvh.frame_time > 0
    assert all(-1 <= p < j for j, p in enumerate(bvh.parents))
    bvh.fk()  # and the result is usable


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=600))
def test_bvh_reader_on_random_bytes(data):
    for blob in (data, b"HIERARCHY\nROOT a\n{\n" + data, b"HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 "
                 b"Xrotation Yrotation Zrotation\nEnd Site\n{\nOFFSET 0 1 0\n}\n}\nMOTION\n" + data):
        try:
            bvh = parse_bvh(blob, "raw.bvh")
        except UDEError as e:
            assert str(e).startswith("raw.bvh") and "\n" not in str(e)
        else:
            assert np.isfinite(bvh.motion).all()


def test_bvh_size_limit_is_checked_before_reading(tmp_path):
    path = tmp_path / "big.bvh"
    path.write_bytes(b"HIERARCHY\n" + b" " * 5000)
    with pytest.raises(UDEError, match="big.bvh: 5010 bytes is more than the limit of 1000"):
        read_bvh(path, max_bytes=1000)


# --- job files -----------------------------------------------------------------------------

def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string, near enough (a raw DEL is a TOML error)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_value(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


SCALARS = st.one_of(
    st.integers(-2 ** 70, 2 ** 70), st.sampled_from([0, 1, 2, 4, 64, 65, 1000, 1001, -1]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-300, 0.2, 4.0, 1800.0, 1800.1]),
    st.booleans(), st.text(max_size=12), st.sampled_from(["text", "audio", "vq", "dmd", "", " ", "a.wav"]))
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=2),
                   st.dictionaries(st.text(max_size=4), SCALARS, max_size=2))
SEGMENT_KEYS = st.sampled_from(["kind", "prompt", "seconds", "path", "start", "end", "colour"])
OPTION_KEYS = st.sampled_from(["seed", "samples", "decoder", "steps", "temperature", "top_k", "top_p",
                               "cleanup"])


VALID_SEGMENTS = st.one_of(
    st.builds(lambda p, s: {"kind": "text", "prompt": p, "seconds": s},
              st.text(min_size=1, max_size=12).filter(str.strip), st.floats(0.05, MAX_SECONDS)),
    st.builds(lambda s, d: {"kind": "audio", "path": "a.wav", "start": s, "end": s + d},
              st.floats(0, 600), st.floats(0.1, 600)))


def sometimes(draw, one_in: int = 3) -> bool:
    return draw(st.integers(1, one_in)) == 2  # (not an end of the range: hypothesis favours those)


@st.composite
def segments(draw):
    if not sometimes(draw):  # mostly a valid segment, so that whole documents parse now and then
        return draw(VALID_SEGMENTS)
    seg = draw(st.dictionaries(SEGMENT_KEYS, VALUES, max_size=5))
    if draw(st.booleans()):  # often a plausible segment, so validation gets past the kind
        seg["kind"] = draw(st.sampled_from(["text", "audio"]))
    return seg


@st.composite
def job_docs(draw):
    options = st.dictionaries(OPTION_KEYS, VALUES, max_size=3)
    doc = draw(options) if sometimes(draw) else {}
    jobs = [dict(draw(options) if sometimes(draw) else {},
                 segments=draw(VALUES) if sometimes(draw, 4) else draw(st.lists(segments(), min_size=1, max_size=3)),
                 **({"out": draw(VALUES)} if draw(st.booleans()) else {}))
            for _ in range(draw(st.integers(0, 2)))]
    if draw(st.booleans()) and jobs:
        doc.update(jobs[0])  # the single-job form, at the top level
    else:
        doc["jobs"] = jobs
    return "\n".join(f"{toml_value(k)} = {toml_value(v)}" for k, v in doc.items()) + "\n"


def check_jobs(jobs):
    assert jobs
    for job in jobs:
        assert job.segments and isinstance(job.options, Options) and isinstance(job.out, str)
        job.options.validate()
        for seg in job.segments:
            assert seg.kind in ("text", "audio")
            if seg.kind == "text":
                assert seg.prompt.strip() and math.isfinite(seg.seconds) and 0 < seg.seconds <= MAX_SECONDS
            else:
                assert seg.path
                for v in (seg.start, seg.end):
                    assert v is None or (math.isfinite(v) and v >= 0)
                assert seg.start is None or seg.end is None or seg.end > seg.start


def test_job_parser_on_generated_documents():
    seen = Counter()

    @FUZZ
    @given(job_docs())
    def parse(text):
        try:
            jobs = parse_job_text(text, Path("/jobs"), "fuzz.toml")
        except UDEError as e:
            assert str(e).startswith("fuzz.toml") and "\n" not in str(e), str(e)
            seen["refused"] += 1
            return
        check_jobs(jobs)
        seen["parsed"] += 1

    parse()
    assert seen["parsed"] >= 5 and seen["refused"] >= 50, seen  # both outcomes get checked


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_job_files_of_random_bytes(tmp_path_factory, data):
    path = tmp_path_factory.getbasetemp() / "fuzz_job.toml"
    path.write_bytes(data)
    try:
        check_jobs(load_job_file(path))
    except UDEError as e:
        assert "\n" not in str(e)

import math
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from ude_core.errors import UDEError
from ude_core.inference.job import MAX_SECONDS, MAX_SEGMENTS, Job, Options, Segment, load_job_file, parse_job_text
from test_fuzz import toml_value  # the fuzzers share one TOML writer


def test_single_job_at_top_level(tmp_path):
    jobs = parse_job_text('''
seed = 3
decoder = "dmd"
out = "o.npz"
[[segments]]
kind = "text"
prompt = "a person waves"
seconds = 4
[[segments]]
kind = "audio"
path = "song.wav"
start = 1
end = 9.5
''', tmp_path)
    (job,) = jobs
    assert job.options == Options(seed=3, decoder="dmd")
    assert job.segments[0] == Segment("text", prompt="a person waves", seconds=4.0)
    assert job.segments[1].path == str(tmp_path / "song.wav") and job.segments[1].end == 9.5
    assert job.out == str(tmp_path / "o.npz")


def test_many_jobs_inherit_defaults(tmp_path):
    jobs = parse_job_text('''
samples = 2
[[jobs]]
out = "a.npz"
[[jobs.segments]]
kind = "text"
prompt = "walk"
seconds = 2
[[jobs]]
samples = 1
rig = "hero.blend"
[[jobs.segments]]
kind = "text"
prompt = "run"
seconds = 3
''', tmp_path)
    assert [j.options.samples for j in jobs] == [2, 1]
    assert jobs[1].extra == {"rig": "hero.blend"}


@pytest.mark.parametrize("text, message", [
    ("[[segments]]\nkind = 'text'\nprompt = ' '\nseconds = 2", "empty prompt"),
    ("[[segments]]\nkind = 'text'\nprompt = 'x'\nseconds = 0", "positive"),
    ("[[segments]]\nkind = 'text'\nprompt = 'x'\nseconds = -1", "positive"),
    ("[[segments]]\nkind = 'text'\nprompt = 'x'\nseconds = 1e9", "limit"),
    ("[[segments]]\nkind = 'text'\nprompt = 'x'\nseconds = nan", "positive"),
    ("[[segments]]\nkind = 'text'\nprompt = 'x'", "seconds must be a number"),
    ("[[segments]]\nkind = 'audio'\npath = 'a.wav'\nstart = 5\nend = 2", "after start"),
    ("[[segments]]\nkind = 'dance'", "kind must be"),
    ("[[segments]]\nkind = 'text'\nprompt = 'x'\nseconds = 2\ncolour = 1", "unknown key"),
    ("[[segments]]\nkind = 'text'\nprompt = 3\nseconds = 2", "must be str"),
    ("decoder = 'gan'\n[[segments]]\nkind = 'text'\nprompt = 'x'\nseconds = 2", "decoder"),
    ("segments = 'x'", "at least one"),
    ("this is = not toml [", "not valid TOML"),
])
def test_bad_jobs_give_one_line_errors(tmp_path, text, message):
    with pytest.raises(UDEError, match=message) as e:
        parse_job_text(text, tmp_path, "job.toml")
    assert "\n" not in str(e.value)


def test_missing_and_binary_job_files(tmp_path):
    with pytest.raises(UDEError, match="no such job file"):
        load_job_file(tmp_path / "none.toml")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(UDEError, match="bin.toml"):
        load_job_file(tmp_path / "bin.toml")


# --- fuzzing: any text either parses into well-formed jobs or gives a one-line UDEError ---

def _toml_table(header: str, table: dict) -> str:
    return "".join([f"{header}\n"] + [f"{toml_value(k)} = {toml_value(v)}\n" for k, v in table.items()])


_scalar = st.one_of(st.booleans(), st.integers(-2 ** 70, 2 ** 70), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=12))
_any = st.recursive(_scalar, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                     st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                    max_leaves=6)
# Keys without control characters: see test_unknown_key_with_a_newline_is_one_line (a known bug).
_key = st.text(st.characters(blacklist_categories=("Cs",)), min_size=1, max_size=8)
_seconds = st.one_of(st.floats(0.1, 60.0), st.integers(-3, 40), st.sampled_from([0.0, 1e9, math.inf, math.nan]))
_OPTION_VALUES = {  # mostly valid values, and the edges around them
    "seed": st.one_of(st.integers(0, 2 ** 63 - 1), st.integers(-5, 2 ** 64), st.booleans()),
    "samples": st.one_of(st.integers(1, 64), st.integers(-1, 70)),
    "decoder": st.sampled_from(["vq", "dmd", "vq", "dmd", "gan", ""]),
    "steps": st.integers(-1, 1200),
    "temperature": st.one_of(st.floats(0.1, 3.0), st.floats(allow_nan=True), st.integers(-1, 3)),
    "top_k": st.integers(-2, 600),
    "top_p": st.floats(-0.5, 1.5),
    "cleanup": st.one_of(st.booleans(), st.integers(0, 1)),
    "audio_hop": st.integers(-1, 50),
    "beat_sync": st.booleans(),
    "beat_accent": st.floats(-0.2, 1.0),
}
_SEGMENT_VALUES = {
    "kind": st.sampled_from(["text", "audio", "dance", ""]),
    "prompt": st.text(max_size=20),
    "seconds": _seconds,
    "path": st.one_of(st.sampled_from(["song.wav", "/abs/song.ogg", "../up.flac", ""]), st.text(max_size=10)),
    "start": _seconds,
    "end": _seconds,
}


def _mostly(usual, rare, one_in: int = 6):
    return st.integers(1, one_in).flatmap(lambda i: rare if i == 2 else usual)  # (not an end: hypothesis favours those)


def _table(fields: dict, extra_keys: bool, most: int = 3):
    """Up to `most` of `fields`, each with its plausible values or, now and then, any value
    at all; and now and then a key of no table's."""
    chosen = st.lists(st.sampled_from(sorted(fields)), max_size=most, unique=True)
    values = chosen.flatmap(lambda keys: st.fixed_dictionaries({k: _mostly(fields[k], _any) for k in keys}))
    if not extra_keys:
        return values
    junk = _mostly(st.just({}), st.dictionaries(_key, _any, min_size=1, max_size=1))
    return st.tuples(values, junk).map(lambda t: {**t[1], **t[0]})


_segment_table = st.one_of(
    st.builds(lambda p, s: {"kind": "text", "prompt": p, "seconds": s}, st.text(min_size=1, max_size=20),
              st.floats(0.2, 30.0)),  # valid, so that the parser's success path is well covered
    st.builds(lambda s, e: {"kind": "audio", "path": "song.wav", "start": s, "end": s + e},
              st.floats(0, 100), st.floats(0.5, 100)),
    _table(_SEGMENT_VALUES, extra_keys=True, most=6))
_job_table = st.tuples(_table({**_OPTION_VALUES, "out": st.sampled_from(["a.npz", "/abs/b.bvh", ""])},
                              extra_keys=True),
                       _mostly(st.lists(_segment_table, min_size=1, max_size=3), st.just([])))


@st.composite
def job_documents(draw) -> str:
    """TOML text shaped like a job file: options, then [[segments]] or [[jobs]] with their segments."""
    text = _toml_table("", draw(_table(_OPTION_VALUES, extra_keys=False)))
    if draw(st.booleans()):
        for seg in draw(_mostly(st.lists(_segment_table, min_size=1, max_size=3), st.just([]))):
            text += _toml_table("[[segments]]", seg)
    else:
        for job, segs in draw(_mostly(st.lists(_job_table, min_size=1, max_size=3), st.just([]))):
            text += _toml_table("[[jobs]]", job)
            for seg in segs:
                text += _toml_table("[[jobs.segments]]", seg)
    if draw(st.integers(0, 9)) == 0:  # now and then, a damaged file
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.text(max_size=5)) + text[i + draw(st.integers(0, 5)):]
    return text


def _is_number(v) -> bool:
    return isinstance(v, float) and math.isfinite(v)


def _check_job(job: Job) -> None:
    assert isinstance(job, Job)
    assert isinstance(job.segments, tuple) and 1 <= len(job.segments) <= MAX_SEGMENTS
    for seg in job.segments:
        assert isinstance(seg, Segment) and seg.kind in ("text", "audio")
        assert all(isinstance(getattr(seg, k), str) for k in ("kind", "prompt", "path"))
        if seg.kind == "text":
            assert seg.prompt.strip() and _is_number(seg.seconds) and 0 < seg.seconds <= MAX_SECONDS
        else:
            assert seg.path and Path(seg.path).is_absolute()  # relative paths resolved against the job file
            for t in (seg.start, seg.end):
                assert t is None or (_is_number(t) and t >= 0)
            assert seg.start is None or seg.end is None or seg.end > seg.start
    o = job.options
    assert isinstance(o, Options) and o.validate() is o
    for name, kind in (("seed", int), ("samples", int), ("decoder", str), ("temperature", float),
                       ("cleanup", bool), ("beat_sync", bool), ("beat_accent", float)):
        value = getattr(o, name)
        assert isinstance(value, kind) and (kind is bool or not isinstance(value, bool)), (name, value)
    for name, kind in (("steps", int), ("top_k", int), ("audio_hop", int), ("top_p", float)):
        value = getattr(o, name)
        assert value is None or (isinstance(value, kind) and not isinstance(value, bool)), (name, value)
    assert isinstance(job.out, str) and (job.out == "" or Path(job.out).is_absolute())
    assert isinstance(job.extra, dict) and not set(job.extra) & {"segments", "out"}


def test_job_parser_never_crashes():
    """Any text (random, or shaped like a job file): well-formed jobs or a one-line UDEError."""
    base, seen = Path("/jobs"), Counter()

    @settings(max_examples=300, deadline=None)
    @given(st.one_of(st.text(max_size=300), job_documents(), job_documents()))
    def parse(text):
        try:
            jobs = parse_job_text(text, base, "fuzz.toml")
        except UDEError as e:
            message = str(e)
            assert message.startswith("fuzz.toml") and "\n" not in message and "\r" not in message, repr(message)
            seen["not TOML" if "not valid TOML" in message else "refused"] += 1
            return
        assert isinstance(jobs, list) and jobs
        for job in jobs:
            _check_job(job)
        seen["jobs"] += len(jobs)

    parse()
    # the fuzzer reaches past the TOML reader: jobs parse, and the checks refuse others
    assert seen["jobs"] >= 10 and seen["refused"] >= 50 and seen["not TOML"] >= 20, seen


def test_unknown_key_with_a_newline_is_one_line(tmp_path):
    with pytest.raises(UDEError, match="unknown key") as e:
        parse_job_text('[[segments]]\nkind = "text"\nprompt = "x"\nseconds = 2\n"col\\nour" = 1\n', tmp_path)
    assert "\n" not in str(e.value) and "'col\\nour'" in str(e.value)


def test_keys_beside_jobs_that_would_be_ignored_are_refused(tmp_path):
    job = '[[jobs]]\n[[jobs.segments]]\nkind = "text"\nprompt = "x"\nseconds = 2\n'
    assert parse_job_text("seed = 3\n" + job, tmp_path)[0].options.seed == 3  # a default for every job
    for stray in ('rig = "smpl"\n', 'out = "a.npz"\n', '[[segments]]\nkind = "text"\n'):
        with pytest.raises(UDEError, match="unknown key") as e:
            parse_job_text(stray + job if not stray.startswith("[[") else job + stray, tmp_path)
        assert "\n" not in str(e.value)

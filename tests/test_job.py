import pytest
from hypothesis import given, settings, strategies as st

from ude_core.errors import UDEError
from ude_core.inference.job import Options, Segment, load_job_file, parse_job_text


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


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=300))
def test_job_parser_never_crashes(text):
    try:
        parse_job_text(text, __import__("pathlib").Path("."), "fuzz.toml")
    except UDEError:
        pass

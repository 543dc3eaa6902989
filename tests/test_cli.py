"""The `ude` command: exit codes, one-line errors, no partial output."""

import json
import subprocess
import sys

import numpy as np
import pytest

from ude_core.cli import main
from ude_core.io.bvh import read_bvh
from ude_core.motion.motion import Motion
from ude_core.motion.skeleton import JOINT_NAMES


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "bundle"
    assert main(["init", str(path)]) == 0
    return path


def test_init_and_info_model(model, capsys):
    code, out, _ = run(capsys, "info", "--model", model, "--json")
    info = json.loads(out)
    assert code == 0 and info["config"]["name"] == "default"
    assert set(info["parameters"]) >= {"vq", "mate", "utt", "dmd"} and info["parameters_total"] > 1e6


def test_info_paper_config_counts(capsys):
    code, out, _ = run(capsys, "info", "--config", "paper", "--json")
    params = json.loads(out)["parameters"]
    assert code == 0 and 25e6 < params["utt"] < 31e6


def test_generate_text_writes_npz_and_bvh(model, tmp_path, capsys):
    code, out, err = run(capsys, "generate", "--model", model, "--text", "a person jumps", "--seconds", 2,
                         "--out", tmp_path / "j.npz", "--samples", 2)
    assert code == 0, err
    a, b = Motion.load(tmp_path / "j-1.npz"), Motion.load(tmp_path / "j-2.npz")
    assert a.num_frames == 40 and not np.array_equal(a.tokens, b.tokens)
    # The same job to .bvh: each file holds its sample, the SMPL skeleton with the same motion.
    code, out, err = run(capsys, "generate", "--model", model, "--text", "a person jumps", "--seconds", 2,
                         "--out", tmp_path / "j.bvh", "--samples", 2)
    assert code == 0, err
    assert "j-1.bvh: 40 frames at 20 fps" in out and "j-2.bvh: 40 frames at 20 fps" in out
    read = {}
    for i, npz in ((1, a), (2, b)):
        bvh = read_bvh(tmp_path / f"j-{i}.bvh")
        assert bvh.num_frames == 40 and bvh.frame_time == pytest.approx(0.05) and bvh.num_joints == 24
        assert sorted(bvh.names) == sorted(JOINT_NAMES) and bvh.parents[bvh.names.index("Pelvis")] < 0
        assert sum(len(c) for c in bvh.channels) == 3 + 24 * 3  # root position, three rotations per joint
        pos, _ = bvh.fk()  # metres, Y up, as the npz
        read[i] = pos = pos[:, [bvh.names.index(n) for n in JOINT_NAMES]]
        assert np.abs(pos - npz.joints()).max() < 1e-4, f"j-{i}.bvh is not j-{i}.npz's motion"
        assert np.abs(pos[:, 0] - npz.trans).max() < 1e-4  # the root trajectory
        assert np.ptp(pos[:, 0], axis=0).max() > 0.05  # (and there is one)
    assert np.abs(read[2] - a.joints()).max() > 1e-2  # two samples, two motions


def test_generate_job_file(model, tmp_path, capsys):
    (tmp_path / "job.toml").write_text('''
seed = 4
[[jobs]]
out = "one.npz"
[[jobs.segments]]
kind = "text"
prompt = "walk forward"
seconds = 1.2
[[jobs.segments]]
kind = "text"
prompt = "turn around"
seconds = 0.8
''')
    code, _, err = run(capsys, "generate", "--model", model, "--job", tmp_path / "job.toml")
    assert code == 0, err
    m = Motion.load(tmp_path / "one.npz")
    assert m.segments.tolist() == [[0, 24, 0], [24, 40, 0]]


@pytest.mark.parametrize("args, message", [
    (["generate", "--text", "   ", "--seconds", "2"], "empty prompt"),
    (["generate", "--text", "x", "--seconds", "-3"], "positive"),
    (["generate", "--text", "x", "--seconds", "0"], "positive"),
    (["generate", "--audio", "/no/such.wav"], "such.wav"),
    (["generate", "--job", "/no/job.toml"], "job.toml"),
    (["generate"], "nothing to generate"),
    (["generate", "--text", "x", "--out", "x.txt"], "x.txt"),
    (["convert", "/no/file.bvh", "x.npz"], "file.bvh"),
    (["convert", "a.npz", "b.obj"], "b.obj"),
    (["info", "/no/file.npz"], "file.npz"),
    (["generate", "--model", "/no/model", "--text", "x"], "/no/model"),
])
def test_bad_input_is_one_line_exit_2(model, args, message, capsys, tmp_path):
    if "--model" not in args:
        args = args[:1] + ["--model", str(model)] + args[1:] if args[0] == "generate" else args
    code, out, err = run(capsys, *args)
    assert code == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_failed_generate_leaves_no_partial_file(model, tmp_path, capsys):
    out = tmp_path / "keep.npz"
    out.write_bytes(b"old")
    code, _, _ = run(capsys, "generate", "--model", model, "--audio", tmp_path / "missing.wav", "--out", out)
    assert code == 2 and out.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["keep.npz"]


def test_npz_convert_resamples(tmp_path, capsys):
    Motion(20, np.zeros((20, 3)), np.zeros((20, 24, 3))).save(tmp_path / "a.npz")  # 1 s
    code, _, _ = run(capsys, "convert", tmp_path / "a.npz", tmp_path / "b.npz", "--fps", 30)
    assert code == 0 and Motion.load(tmp_path / "b.npz").num_frames == 30


def test_console_script_runs_without_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ude_core.cli", "info", str(tmp_path / "none.npz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("ude: error:") and "Traceback" not in r.stderr


def test_init_never_replaces_an_existing_model(model, capsys):
    before = (model / "utt.safetensors").read_bytes()
    code, _, err = run(capsys, "init", model)
    assert code == 2 and "already exists" in err
    assert (model / "utt.safetensors").read_bytes() == before


def test_command_line_options_override_the_job_file(model, tmp_path, capsys):
    (tmp_path / "job.toml").write_text('seed = 1\nsamples = 1\nout = "o.npz"\n'
                                       '[[segments]]\nkind = "text"\nprompt = "walk"\nseconds = 1\n')
    code, _, err = run(capsys, "generate", "--model", model, "--job", tmp_path / "job.toml", "--samples", 2)
    assert code == 0, err
    assert (tmp_path / "o-1.npz").is_file() and (tmp_path / "o-2.npz").is_file()


def test_absurd_seed_is_a_clear_error(model, capsys):
    code, _, err = run(capsys, "generate", "--model", model, "--text", "x", "--seed", str(2 ** 70))
    assert code == 2 and "seed" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def song(pulse_song):
    return pulse_song(6.0)


def test_generate_records_provenance_in_the_npz_and_beside_a_bvh(model, song, tmp_path, capsys):
    code, _, err = run(capsys, "generate", "--model", model, "--text", "a person waves", "--seconds", 2,
                       "--audio", song, "--start", 0.6, "--end", 4, "--seed", 3, "--out", tmp_path / "c.npz")
    assert code == 0, err
    record = Motion.load(tmp_path / "c.npz").provenance
    assert record["options"]["seed"] == 3 and [s["kind"] for s in record["segments"]] == ["text", "audio"]
    assert record["segments"][1]["path"] == str(song.resolve()) and record["engine"]["version"]
    code, _, err = run(capsys, "generate", "--model", model, "--text", "a person waves", "--seconds", 2,
                       "--audio", song, "--start", 0.6, "--end", 4, "--seed", 3, "--out", tmp_path / "c.bvh")
    assert code == 0, err
    sidecar = json.loads((tmp_path / "c.json").read_text())
    assert sidecar["segments"] == record["segments"] and sidecar["model"] == record["model"]
    code, out, _ = run(capsys, "info", tmp_path / "c.npz", "--json")
    assert json.loads(out)["provenance"]["segments"] == record["segments"]


def test_regenerate_a_segment_from_the_command_line(model, song, tmp_path, capsys):
    chain = ["--text", "a person waves", "--seconds", 2, "--audio", song, "--start", 0.6, "--end", 4]
    assert run(capsys, "generate", "--model", model, *chain, "--seed", 3, "--out", tmp_path / "c.npz")[0] == 0
    code, _, err = run(capsys, "generate", "--model", model, "--from", tmp_path / "c.npz", "--regenerate", 2,
                       "--seed", 9, "--out", tmp_path / "c2.npz")
    assert code == 0, err
    old, new = Motion.load(tmp_path / "c.npz"), Motion.load(tmp_path / "c2.npz")
    b = int(old.segments[1][0])
    np.testing.assert_array_equal(new.poses[:b], old.poses[:b])
    assert not np.array_equal(new.poses[b:], old.poses[b:])
    assert new.provenance["segments"][1]["seed"] == 9 and new.provenance["regenerated"] == 1
    code, _, err = run(capsys, "generate", "--model", model, "--from", tmp_path / "c.npz", "--regenerate", 3)
    assert code == 2 and "no segment 3 to regenerate: the chain has segments 1 to 2" in err and err.count("\n") == 1
    # the same from a job file, from the regenerated take: its first segment again
    (tmp_path / "again.toml").write_text('from = "c2.npz"\nregenerate = 1\nseed = 4\nout = "c3.npz"\n')
    code, _, err = run(capsys, "generate", "--model", model, "--job", tmp_path / "again.toml")
    assert code == 0, err
    assert Motion.load(tmp_path / "c3.npz").provenance["segments"][0]["seed"] == 4


@pytest.mark.parametrize("args, message", [
    (["--regenerate", 1], "go together"),
    (["--from", "x.npz", "--regenerate", 1, "--temperature", 2], "not --temperature"),
    (["--from", "x.npz", "--regenerate", 1, "--text", "walk"], "no --text"),
    (["--from", "x.npz", "--regenerate", 0], "from 1"),
    (["--from", "x.bvh", "--regenerate", 1], "needs the .npz"),
])
def test_bad_regenerate_requests(model, args, message, capsys):
    code, _, err = run(capsys, "generate", "--model", model, *args)
    assert code == 2 and message in err and err.count("\n") == 1


def test_regenerate_needs_a_file_with_provenance(model, tmp_path, capsys):
    Motion(20.0, np.zeros((8, 3)), np.zeros((8, 24, 3))).save(tmp_path / "plain.npz")
    code, _, err = run(capsys, "generate", "--model", model, "--from", tmp_path / "plain.npz", "--regenerate", 1)
    assert code == 2 and "no tokens and provenance" in err


def test_no_beat_joins_flag(model, song, tmp_path, capsys):
    chain = ["--text", "a person waves", "--seconds", 2, "--audio", song, "--start", 0.6, "--end", 4]
    assert run(capsys, "generate", "--model", model, *chain, "--no-beat-joins", "--out", tmp_path / "n.npz")[0] == 0
    m = Motion.load(tmp_path / "n.npz")
    assert m.segments[0].tolist() == [0, 40, 0] and m.provenance["options"]["beat_joins"] is False

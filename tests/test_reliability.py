"""Reliability and security of the engine and the `ude` command: untrusted files, odd but
valid input, bad input as one line with exit status 2, nothing lost on failure.

A tiny random model keeps every generation here well under a second; its text encoder is
a stand-in with the real prompt cleaning (the real encoders are tested in test_text.py)."""

from __future__ import annotations

import os
import pickle
import warnings

import numpy as np
import pytest
import soundfile as sf
import torch

from ude_core.conditions import text as T
from ude_core.conditions.audio import SAMPLE_RATE, features_from_file, load_audio
from ude_core.models.bundle import init_bundle
from ude_core.cli import main
from ude_core.models.config import DMDConfig, MATEConfig, UDEConfig, UTTConfig, VQConfig
from ude_core.errors import UDEError, UDEWarning, atomic_output, user_warnings
from ude_core.motion.motion import Motion

ENCODER = "test-words"


def tiny_config() -> UDEConfig:
    """The smallest model the pipeline runs: 75-number frames, 16-token (3.2 s) windows."""
    return UDEConfig(
        name="tiny", frame_dim=75, text_dim=8, text_encoder=ENCODER, window_frames=64,
        vq=VQConfig(codebook_size=16, code_dim=8, width=16, depth=1, dec_layers=1, dec_heads=2, dec_ff=32,
                    restart_pool=64),
        mate=MATEConfig(width=16, heads=2, ff=32, layers=1, max_len=200),
        utt=UTTConfig(width=16, heads=2, layers=1, block_size=24, max_cond_len=200, noise_dim=4,
                      disc_width=16, disc_heads=2, disc_layers=1),
        dmd=DMDConfig(width=16, heads=2, ff=32, enc_layers=1, dec_layers=1, num_steps=20, sample_steps=2))


class WordEncoder(T.TextEncoder):
    """A stand-in text encoder: one random vector per word, cut at 16 words like the real
    encoders cut at 77 tokens (with the same warning), after the real prompt cleaning."""

    id, dim, max_tokens = ENCODER, 8, 16

    def encode(self, texts):
        texts = T.clean_prompts(texts)
        rows = []
        for text in texts:
            words = text.split()
            if len(words) > self.max_tokens:
                self._warn_truncated(text, len(words))
            rows.append([hash(w) % 1000 for w in words[:self.max_tokens]])
        n = max(len(r) for r in rows)
        g = torch.Generator().manual_seed(0)
        table = torch.randn(1000, self.dim, generator=g)
        hidden = torch.zeros(len(rows), n, self.dim)
        mask = torch.zeros(len(rows), n, dtype=torch.bool)
        for i, r in enumerate(rows):
            hidden[i, :len(r)], mask[i, :len(r)] = table[r], True
        return hidden, mask


def make_tiny_bundle(path):
    init_bundle(path, tiny_config(), seed=0)
    return path


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return make_tiny_bundle(tmp_path_factory.mktemp("tiny") / "bundle")


@pytest.fixture
def words(monkeypatch):
    monkeypatch.setattr(T, "load_text_encoder", lambda encoder_id, weights=None: WordEncoder())


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def tone(seconds, sr, channels=1, amplitude=0.5, freq=440.0):
    t = np.arange(int(round(seconds * sr))) / sr
    y = amplitude * np.sin(2 * np.pi * freq * t) * (0.6 + 0.4 * np.sign(np.sin(2 * np.pi * 2 * t)))
    return np.stack([y] * channels, 1) if channels > 1 else y


def one_line_exit_2(code, err, message):
    assert code == 2, err
    assert message in err and err.count("\n") == 1 and err.startswith("ude: error:") and "Traceback" not in err


# --- untrusted files ---------------------------------------------------------------------

class _Exploit:
    """Unpickling this object creates a marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_the_exploit_really_fires_when_unpickled(tmp_path):
    marker = tmp_path / "FIRED"
    pickle.loads(pickle.dumps(_Exploit(marker))).close()
    assert marker.exists()  # so its absence below means: never unpickled


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".pkl", ".ckpt"])
def test_pickle_models_are_refused_by_the_cli_unopened(tmp_path, capsys, suffix):
    marker = tmp_path / "PWNED"
    evil = tmp_path / f"model{suffix}"
    evil.write_bytes(pickle.dumps(_Exploit(marker)))
    folder = tmp_path / "only_pickles"
    folder.mkdir()
    (folder / f"utt{suffix}").write_bytes(evil.read_bytes())
    for model in (evil, folder):
        code, _, err = run(capsys, "generate", "--model", model, "--text", "walk", "--out", tmp_path / "o.npz")
        one_line_exit_2(code, err, "refusing to load pickle")
        code, _, err = run(capsys, "info", "--model", model)
        one_line_exit_2(code, err, "refusing to load pickle")
    assert not marker.exists() and not (tmp_path / "o.npz").exists()


def test_a_bundle_with_a_pickle_in_place_of_a_module_is_refused(model, tmp_path, capsys, words):
    import shutil

    marker = tmp_path / "PWNED"
    bad = tmp_path / "bad"
    shutil.copytree(model, bad)
    (bad / "utt.safetensors").unlink()
    (bad / "utt.pt").write_bytes(pickle.dumps(_Exploit(marker)))
    code, _, err = run(capsys, "generate", "--model", bad, "--text", "walk", "--out", tmp_path / "o.npz")
    one_line_exit_2(code, err, "refusing to load pickle")
    assert not marker.exists()


def test_npz_motion_with_pickled_objects_is_refused(tmp_path, capsys):
    marker = tmp_path / "PWNED"
    path = tmp_path / "evil.npz"
    np.savez(path, fps=np.array(20.0), trans=np.zeros((4, 3)), poses=np.zeros((4, 24, 3)),
             texts=np.array([_Exploit(marker)], dtype=object))
    code, _, err = run(capsys, "info", path)
    assert code == 2 and "Traceback" not in err
    assert not marker.exists()


# --- durations ---------------------------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["--text", "walk", "--seconds", "0"], "positive"),
    (["--text", "walk", "--seconds", "-2"], "positive"),
    (["--text", "walk", "--seconds", "nan"], "nan"),
    (["--text", "walk", "--seconds", "inf"], "inf"),
    (["--text", "walk", "--seconds=-inf"], "-inf"),
    (["--text", "walk", "--seconds", "1e12"], "limit"),
    (["--text", "walk", "--seconds", "1e400"], "inf"),
    (["--audio", "a.wav", "--start", "nan"], "start"),
    (["--audio", "a.wav", "--start", "-1"], "start"),
    (["--audio", "a.wav", "--end", "inf"], "end"),
    (["--audio", "a.wav", "--start", "5", "--end", "2"], "after start"),
])
def test_bad_durations_are_one_line_exit_2(tmp_path, capsys, args, message):
    code, _, err = run(capsys, "generate", "--model", tmp_path / "never_loaded", *args,
                       "--out", tmp_path / "o.npz")
    one_line_exit_2(code, err, message)


@pytest.mark.parametrize("value, message", [("0", "positive"), ("-1", "positive"), ("nan", "positive"),
                                            ("inf", "positive"), ("1e9", "limit"), ('"4"', "must be float")])
def test_bad_durations_in_job_files(tmp_path, capsys, value, message):
    job = tmp_path / "job.toml"
    job.write_text(f'out = "o.npz"\n[[segments]]\nkind = "text"\nprompt = "walk"\nseconds = {value}\n')
    code, _, err = run(capsys, "generate", "--job", job)
    one_line_exit_2(code, err, message)


# --- text --------------------------------------------------------------------------------

ODD_PROMPTS = ["🕺💃 dance", "一个人在跳舞", "شخص يمشي إلى الأمام", "e\u0301\u0302\u0303 combining", "\u0301\u0301",
               "zero\u200bwidth\u200d", "\u200b\u200b", "nul\x00in\x00it", "\x1b[31mred\x1b[0m", "bell\x07",
               "\ufeff\u202eright-to-left", "\U0010ffff", "lone \ud800 surrogate", "argv byte \udcff",
               "🏳️‍🌈" * 50]


@pytest.mark.parametrize("prompt", ODD_PROMPTS)
def test_odd_prompts_are_cleaned_not_crashed_on(prompt):
    (clean,) = T.clean_prompts([prompt])
    clean.encode("utf-8")  # no lone surrogates left for the tokenizers
    assert clean == clean.strip() and "\x00" not in clean and "\n" not in clean


@pytest.mark.parametrize("prompt", ["", " ", "\x00\x00", "\t\n\r", "\ud800", "\x1b"])
def test_prompts_of_nothing_are_a_clear_error(prompt):
    with pytest.raises(UDEError, match="empty"):
        T.clean_prompts([prompt])


def test_odd_prompts_through_the_minilm_tokenizer():
    """The real tokenizer on every odd prompt (the tokenizer alone: the model is slow to load)."""
    path = T.minilm_model_dir()  # a dependency: its absence is a failure, not a skip
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    for prompt in ODD_PROMPTS:
        ids = tok(T.clean_prompts([prompt]), truncation=True, max_length=77)["input_ids"][0]
        assert 2 <= len(ids) <= 77
    with pytest.raises(TypeError):
        tok(["lone \ud800 surrogate"])  # what clean_prompts protects against


def test_a_pasted_novel_is_cut_with_a_warning():
    novel = "the person walks in a circle and waves " * 2000
    with pytest.warns(T.PromptTruncatedWarning, match="characters"):
        (clean,) = T.clean_prompts([novel])
    assert len(clean) <= T.MAX_PROMPT_CHARS and issubclass(T.PromptTruncatedWarning, UDEWarning)


def test_the_cli_prints_the_truncation_warning_as_one_line(model, tmp_path, capsys, words):
    long = " ".join(["walk"] * 40)
    code, out, err = run(capsys, "generate", "--model", model, "--text", long, "--seconds", 1,
                         "--out", tmp_path / "w.npz")
    assert code == 0, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines == [f"ude: warning: prompt '{long[:40]}...' has 40 tokens; {ENCODER} keeps the first 16"]
    assert Motion.load(tmp_path / "w.npz").num_frames == 20


@pytest.mark.parametrize("prompt", ["🕺💃", "一个人在跳舞", "nul\x00in\x00it", "argv byte \udcff"])
def test_odd_prompts_generate_through_the_cli(model, tmp_path, capsys, words, prompt):
    code, _, err = run(capsys, "generate", "--model", model, "--text", prompt, "--seconds", 0.4,
                       "--out", tmp_path / "p.npz")
    assert code == 0 and "Traceback" not in err, err
    m = Motion.load(tmp_path / "p.npz")  # and a motion came out
    assert m.num_frames == 8 and np.isfinite(m.joints()).all()


def test_user_warnings_pass_other_warnings_on():
    seen = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with user_warnings(seen.append):
            warnings.warn("a prompt\nwas cut", UDEWarning)
            warnings.warn("torch says", DeprecationWarning)
    assert seen == ["a prompt was cut"] and [str(w.message) for w in caught] == ["torch says"]


# --- audio -------------------------------------------------------------------------------

@pytest.mark.parametrize("rate", [8000, 11025, 22050, 44100, 48000, 96000])
@pytest.mark.parametrize("channels", [1, 2])
def test_every_rate_mono_and_stereo(tmp_path, rate, channels):
    path = tmp_path / f"t{rate}_{channels}.wav"
    sf.write(path, tone(1.0, rate, channels, freq=330.0), rate, subtype="PCM_16")
    y = load_audio(path)
    assert abs(len(y) - SAMPLE_RATE) <= 2 and np.isfinite(y).all()
    spectrum = np.abs(np.fft.rfft(y[:SAMPLE_RATE // 2]))  # 2 Hz bins
    assert abs(2 * int(np.argmax(spectrum)) - 330) <= 2


@pytest.mark.parametrize("fmt", ["wav", "ogg", "flac"])
@pytest.mark.parametrize("rate", [8000, 44100, 96000])
def test_formats_at_low_and_high_rates(tmp_path, fmt, rate):
    if fmt == "ogg" and rate == 96000:
        rate = 48000  # Vorbis tops out there
    path = tmp_path / f"s.{fmt}"
    sf.write(path, tone(1.0, rate, 2), rate)
    y = load_audio(path)
    assert abs(len(y) - SAMPLE_RATE) < 0.02 * SAMPLE_RATE and np.isfinite(y).all() and np.abs(y).max() > 0.1


@pytest.mark.parametrize("fmt", ["wav", "ogg", "flac"])
def test_clipped_audio_gives_finite_features(tmp_path, fmt):
    y = np.clip(4.0 * tone(1.0, 22050), -1.0, 1.0)  # hard clipped at full scale
    path = tmp_path / f"clip.{fmt}"
    sf.write(path, np.stack([y, y], 1), 22050)
    f = features_from_file(path)
    assert f.shape[1] == 438 and np.isfinite(f).all()


def test_silent_audio_is_refused_by_the_pipeline_not_by_the_feature_code(model, tmp_path, capsys):
    silent = tmp_path / "silence.wav"
    sf.write(silent, np.zeros((2 * 22050, 2)), 22050)
    assert np.isfinite(features_from_file(silent)).all()  # the features themselves are fine
    with pytest.raises(UDEError, match="silent"):
        features_from_file(silent, refuse_silence=True)
    code, _, err = run(capsys, "generate", "--model", model, "--audio", silent, "--out", tmp_path / "s.npz")
    one_line_exit_2(code, err, "silence.wav is silent")
    # a quiet range inside a song is judged on its own
    song = tmp_path / "gap.wav"
    y = tone(3.0, 22050)
    y[22050:2 * 22050] = 0.0
    sf.write(song, y, 22050)
    code, _, err = run(capsys, "generate", "--model", model, "--audio", song, "--start", 1.05, "--end", 1.95,
                       "--out", tmp_path / "g.npz")
    one_line_exit_2(code, err, "silent from 1.05 s to 1.95 s")
    code, _, err = run(capsys, "generate", "--model", model, "--audio", song, "--out", tmp_path / "g.npz")
    assert code == 0, err
    assert Motion.load(tmp_path / "g.npz").num_frames == 60


def test_audio_generates_at_odd_rates(model, tmp_path, capsys):
    for rate, channels in ((8000, 1), (96000, 2)):
        path = tmp_path / f"m{rate}.flac"
        sf.write(path, tone(1.0, rate, channels), rate)
        code, _, err = run(capsys, "generate", "--model", model, "--audio", path, "--out", tmp_path / "m.npz")
        assert code == 0, err
        assert Motion.load(tmp_path / "m.npz").num_frames == 20


def test_bad_audio_is_one_line_exit_2(model, tmp_path, capsys):
    good = tmp_path / "good.wav"
    sf.write(good, tone(2.0, 22050), 22050)
    empty = tmp_path / "empty.wav"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.ogg"
    junk.write_bytes(b"OggS" + np.random.default_rng(0).bytes(4000))
    header_only = tmp_path / "header.wav"
    header_only.write_bytes(good.read_bytes()[:44])
    short = tmp_path / "short.wav"
    sf.write(short, tone(0.15, 22050), 22050)
    cases = [
        ([tmp_path / "missing.wav"], "not found"),
        ([tmp_path], "folder"),
        ([empty], "is empty"),
        ([junk], "cannot read audio file"),
        ([header_only], "no samples"),
        ([short], "shorter than one motion token"),
        ([good, "--start", 5], "past the end"),
        ([good, "--end", 9], "past the end"),
        ([good, "--start", 1.0, "--end", 1.1], "shorter than one motion token"),
    ]
    out = tmp_path / "keep.npz"
    out.write_bytes(b"old")
    for args, message in cases:
        code, _, err = run(capsys, "generate", "--model", model, "--audio", *args, "--out", out)
        one_line_exit_2(code, err, message)
    assert out.read_bytes() == b"old"


def test_missing_or_corrupt_job_files(tmp_path, capsys):
    cases = {"none.toml": None, "binary.toml": b"\xff\xfe\x00\x01", "bad.toml": b"[[segments]\nkind = ",
             "empty.toml": b"", "huge.toml": b"#" * (2 << 20)}
    for name, data in cases.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        code, _, err = run(capsys, "generate", "--job", tmp_path / name)
        one_line_exit_2(code, err, name)


# --- nothing lost ------------------------------------------------------------------------

def test_a_write_that_fails_half_way_leaves_the_old_file(tmp_path, monkeypatch):
    out = tmp_path / "motion.npz"
    out.write_bytes(b"old")
    m = Motion(20.0, np.zeros((8, 3)), np.zeros((8, 24, 3)))

    def dies_half_way(file, **arrays):
        file.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", dies_half_way)
    monkeypatch.setattr(np, "savez_compressed", dies_half_way)
    with pytest.raises(OSError):
        m.save(out)
    assert out.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["motion.npz"]
    with pytest.raises(RuntimeError):
        with atomic_output(out) as tmp:
            tmp.write_bytes(b"new")
            raise RuntimeError("interrupted")
    assert out.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["motion.npz"]


def test_atomic_output_gives_the_permissions_open_would(tmp_path):
    """Not mkstemp's 0600: a new file gets 0666 less the umask, a replaced one keeps its own."""
    umask = os.umask(0o027)
    try:
        with atomic_output(tmp_path / "new.npz") as tmp:
            tmp.write_bytes(b"x")
    finally:
        os.umask(umask)
    assert (tmp_path / "new.npz").stat().st_mode & 0o777 == 0o640
    old = tmp_path / "old.npz"
    old.write_bytes(b"old")
    old.chmod(0o604)
    with atomic_output(old) as tmp:
        tmp.write_bytes(b"new")
    assert old.read_bytes() == b"new" and old.stat().st_mode & 0o777 == 0o604



def test_atomic_output_keeps_the_mode_when_the_writer_replaces_the_file(tmp_path):
    """safetensors' save_file writes a private 0600 file of its own over the temporary one."""
    from safetensors.numpy import save_file

    with atomic_output(tmp_path / "w.safetensors") as tmp:
        save_file({"x": np.zeros(3, np.float32)}, str(tmp))
    (tmp_path / "plain").write_bytes(b"")
    assert (tmp_path / "w.safetensors").stat().st_mode & 0o777 == (tmp_path / "plain").stat().st_mode & 0o777


def test_a_failing_second_job_keeps_the_first_jobs_file_and_the_old_second(model, tmp_path, capsys, words):
    (tmp_path / "second.npz").write_bytes(b"old")
    (tmp_path / "job.toml").write_text(
        '[[jobs]]\nout = "first.npz"\n[[jobs.segments]]\nkind = "text"\nprompt = "walk"\nseconds = 1\n'
        '[[jobs]]\nout = "second.npz"\n[[jobs.segments]]\nkind = "audio"\npath = "missing.wav"\n')
    code, _, err = run(capsys, "generate", "--model", model, "--job", tmp_path / "job.toml")
    one_line_exit_2(code, err, "missing.wav")
    assert (tmp_path / "second.npz").read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.toml", "second.npz"]  # checked before any work


# --- the user's SMPL model file (the add-on's skinned body) ---------------------------------

def smpl_arrays(sparse: bool):
    import scipy.sparse

    from ude_core.motion.skeleton import PARENTS

    v = 30
    rng = np.random.default_rng(0)
    regressor = np.zeros((24, v))
    regressor[np.arange(24), np.arange(24)] = 1.0
    return {"v_template": rng.normal(size=(v, 3)), "shapedirs": np.zeros((v, 3, 10)),
            "posedirs": np.zeros((v, 3, 207)), "weights": np.eye(v, 24),
            "J_regressor": scipy.sparse.csc_matrix(regressor) if sparse else regressor,
            "kintree_table": np.array([[-1] + list(PARENTS[1:]), list(range(24))]),
            "f": rng.integers(0, v, size=(20, 3)).astype(np.uint32)}


def test_smpl_model_pickles_load_without_running_code(tmp_path):
    pytest.importorskip("smplx")
    from ude_blender.pure import smpl_body

    good = tmp_path / "SMPL_NEUTRAL.pkl"
    good.write_bytes(pickle.dumps(smpl_arrays(sparse=True), protocol=2))
    body = smpl_body.load(tmp_path)
    assert body.joints.shape == (24, 3) and body.weights.shape == (30, 24) and len(body.faces) == 20

    marker = tmp_path / "PWNED"
    evil = tmp_path / "evil" / "SMPL_NEUTRAL.pkl"
    evil.parent.mkdir()
    evil.write_bytes(pickle.dumps({"v_template": _Exploit(marker)}))
    with pytest.raises(UDEError, match="refused.*not allowed"):
        smpl_body.load(evil)
    assert not marker.exists()

    objects = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(objects, **{**smpl_arrays(sparse=False), "extra": np.array([_Exploit(marker)], dtype=object)})
    with pytest.raises(UDEError, match="pickled objects"):
        smpl_body.load(objects)
    assert not marker.exists()
    np.savez(objects, **smpl_arrays(sparse=False))
    assert smpl_body.load(objects).joints.shape == (24, 3)
    (tmp_path / "cut.pkl").write_bytes(good.read_bytes()[:500])
    with pytest.raises(UDEError, match="cut.pkl"):
        smpl_body.load(tmp_path / "cut.pkl")


def test_audio_ranges_over_the_length_limit_are_refused_before_reading(tmp_path):
    from ude_core.conditions import audio as A

    path = tmp_path / "long.wav"
    rate = 8000
    with sf.SoundFile(path, "w", rate, 1, "PCM_U8") as f:  # 30 min + 2 s, 14 MB
        block = tone(60.0, rate)
        for _ in range(30):
            f.write(block)
        f.write(block[:2 * rate])
    with pytest.raises(UDEError, match=r"long.wav: the range 0-1802 s is 1802 s, more than the limit of 1800 s"):
        load_audio(path)
    assert abs(len(load_audio(path, start=1790.0)) - 12 * SAMPLE_RATE) <= 2  # a part of it is fine
    assert A.MAX_SECONDS == __import__("ude_core.inference.job", fromlist=["x"]).MAX_SECONDS

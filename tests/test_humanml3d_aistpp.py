"""HumanML3D and AIST++ loaders, on tiny files made here in their published layouts."""

import os
import pickle

import numpy as np
import pytest

from ude_research.data import humanml3d_aistpp as P
from ude_research.data.dataset import AUDIO_PER_FRAME, MotionDataset
from ude_core.errors import UDEError


# --- the restricted unpickler -------------------------------------------------------------

def test_restricted_load_reads_numpy_dicts(tmp_path):
    data = {"smpl_poses": np.random.rand(5, 72).astype(np.float32), "smpl_trans": np.zeros((5, 3)),
            "smpl_scaling": np.array([93.5]), "name": "x", "n": 3, "shape": (1, 2)}
    for protocol in (2, 4, 5):
        path = tmp_path / f"p{protocol}.pkl"
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        back = P.restricted_load(path)
        assert np.array_equal(back["smpl_poses"], data["smpl_poses"]) and back["shape"] == (1, 2)


class _Evil:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.mkdir, (self.target,))


def test_restricted_load_refuses_code(tmp_path):
    target = str(tmp_path / "pwned")
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"smpl_poses": _Evil(target)}))
    with pytest.raises(UDEError, match="not allowed"):
        P.restricted_load(path)
    assert not os.path.exists(target)
    path.write_bytes(b"not a pickle at all")
    with pytest.raises(UDEError):
        P.restricted_load(path)


# --- SMPL conversions -------------------------------------------------------------------

def test_amass_npz_z_up_to_y_up(tmp_path):
    t = 30
    poses = np.zeros((t, 156))
    poses[:, 0] = np.pi / 2  # AMASS stands its bodies up with +90 degrees about X
    trans = np.stack([np.zeros(t), np.linspace(0, 1, t), np.full(t, 0.9)], 1)  # Z up: height in z
    np.savez(tmp_path / "a.npz", poses=poses, trans=trans, mocap_framerate=60.0, betas=np.zeros(16))
    m = P.read_amass_npz(tmp_path / "a.npz")
    assert m.fps == 60.0 and m.num_frames == t
    assert np.allclose(m.poses[:, 0], 0, atol=1e-6)  # upright in Y-up
    assert np.allclose(m.trans[:, 1], 0.9) and np.allclose(m.trans[:, 2], -np.linspace(0, 1, t))
    with pytest.raises(UDEError, match="poses"):
        P.smpl_motion(np.zeros((4, 10)), np.zeros((4, 3)), 30)
    np.savez(tmp_path / "b.npz", poses=poses)
    with pytest.raises(UDEError, match="missing trans"):
        P.read_amass_npz(tmp_path / "b.npz")


def _smpl_walk(t, fps):
    poses = np.zeros((t, 72))
    phase = 2 * np.pi * np.arange(t) / fps
    poses[:, 3] = 0.4 * np.sin(phase)  # left hip
    poses[:, 6] = -0.4 * np.sin(phase)
    return poses


def test_humanml3d_loader(tmp_path):
    root = tmp_path / "HumanML3D"
    for d in ("texts", "new_joints", "smpl"):
        (root / d).mkdir(parents=True)
    t60 = 180  # 3 s at 60 fps -> 60 frames at 20 fps
    poses = np.zeros((t60, 156))
    poses[:, :72] = _smpl_walk(t60, 60)
    poses[:, 0] = np.pi / 2
    trans = np.stack([np.zeros(t60), np.linspace(0, 3, t60), np.full(t60, 0.9)], 1)
    np.savez(root / "smpl" / "000001.npz", poses=poses, trans=trans, mocap_framerate=60.0)
    np.save(root / "new_joints" / "000001.npy", np.zeros((60, 22, 3), np.float32))
    np.save(root / "new_joints" / "M000001.npy", np.zeros((60, 22, 3), np.float32))
    (root / "texts" / "000001.txt").write_text(
        "a person walks forward.#a/DET person/NOUN walk/VERB forward/ADV#0.0#0.0\n"
        "someone strides ahead with the left foot first.#someone/PRON stride/VERB#0.0#0.0\n"
        "the person takes a step.#the/DET person/NOUN take/VERB a/DET step/NOUN#1.0#2.0\n")
    (root / "texts" / "M000001.txt").write_text(
        "someone strides ahead with the right foot first.#someone/PRON#0.0#0.0\n")
    (root / "texts" / "000002.txt").write_text("no motion for this one#x#0.0#0.0\n")
    (root / "train.txt").write_text("000001\n")
    ds, skipped = P.load_humanml3d(root, tmp_path / "out", smpl_dir=root / "smpl", log=lambda m: None)
    names = {c.name: c for c in ds.clips}
    assert set(names) == {"000001", "000001_1-2", "M000001"}
    from ude_core import cli  # the same through `ude data humanml3d`

    assert cli.main(["data", "humanml3d", "--root", str(root), "--smpl-dir", str(root / "smpl"),
                     "--out", str(tmp_path / "cli")]) == 0
    assert sorted(c.name for c in MotionDataset.load(tmp_path / "cli").clips) == sorted(names)
    assert names["000001"].length == 60 and names["000001_1-2"].length == 20
    assert names["000001"].texts == ["a person walks forward.", "someone strides ahead with the left foot first."]
    assert all(c.split == "train" for c in ds.clips)  # the mirror follows its original in train.txt
    assert names["M000001"].tags["mirrored"] and names["M000001"].texts[0].endswith("right foot first.")
    assert [s[0] for s in skipped] == ["000002"] and "no SMPL poses" in skipped[0][1]
    # The mirror is the original reflected: its rot6d rows differ, but both are finite.
    a, b = ds.clip_features(names["000001"]), ds.clip_features(names["M000001"])
    assert np.isfinite(a).all() and not np.allclose(a, b)


def test_humanml3d_length_mismatch_is_skipped(tmp_path):
    root = tmp_path / "h"
    for d in ("texts", "new_joints", "smpl"):
        (root / d).mkdir(parents=True)
    np.savez(root / "smpl" / "a.npz", poses=_smpl_walk(60, 20), trans=np.zeros((60, 3)), mocap_framerate=20.0)
    np.save(root / "new_joints" / "a.npy", np.zeros((30, 22, 3)))
    (root / "texts" / "a.txt").write_text("a person walks#x#0.0#0.0\n")
    np.savez(root / "smpl" / "b.npz", poses=_smpl_walk(60, 20), trans=np.zeros((60, 3)), mocap_framerate=20.0)
    (root / "texts" / "b.txt").write_text("a person walks#x#0.0#0.0\n")
    ds, skipped = P.load_humanml3d(root, tmp_path / "out", smpl_dir=root / "smpl", log=lambda m: None)
    assert [c.name for c in ds.clips] == ["b"] and skipped[0][0] == "a" and "new_joints" in skipped[0][1]


# --- AIST++ -----------------------------------------------------------------------------

def test_music_id():
    assert P.music_id("gBR_sBM_cAll_d04_mBR0_ch01") == "mBR0"
    assert P.music_id("gJB_sFM_cAll_d09_mJB5_ch10") == "mJB5"
    with pytest.raises(UDEError):
        P.music_id("nothing_here")


def test_aistpp_loader(tmp_path):
    import soundfile as sf

    from ude_research.data.music_synth import synthesize

    root = tmp_path / "aist"
    (root / "motions").mkdir(parents=True)
    (root / "wav").mkdir()
    (root / "splits").mkdir()
    t = 240  # 4 s at 60 fps
    scaling = 93.0
    trans = np.stack([np.linspace(0, 1, t), np.full(t, 0.95), np.zeros(t)], 1) * scaling
    for name in ("gBR_sBM_cAll_d04_mBR0_ch01", "gPO_sBM_cAll_d10_mPO1_ch02", "gLO_sBM_cAll_d13_mLO9_ch01"):
        with open(root / "motions" / f"{name}.pkl", "wb") as f:
            pickle.dump({"smpl_poses": _smpl_walk(t, 60), "smpl_trans": trans,
                         "smpl_scaling": np.array([scaling]), "smpl_loss": 0.1}, f)
    for mid, seconds in (("mBR0", 5.0), ("mPO1", 2.0)):  # mPO1 is shorter than its dance
        sf.write(root / "wav" / f"{mid}.wav", synthesize(seconds, bpm=120, seed=1).samples, 30720)
    (root / "splits" / "crossmodal_test.txt").write_text("gPO_sBM_cAll_d10_mPO1_ch02\n")
    motion = P.read_aistpp_motion(root / "motions" / "gBR_sBM_cAll_d04_mBR0_ch01.pkl")
    assert motion.fps == 60.0 and np.allclose(motion.trans[-1], [1.0, 0.95, 0.0], atol=1e-6)
    ds, skipped = P.load_aistpp(root, tmp_path / "out", log=lambda m: None)
    names = {c.name: c for c in ds.clips}
    assert set(names) == {"gBR_sBM_cAll_d04_mBR0_ch01", "gPO_sBM_cAll_d10_mPO1_ch02"}
    assert skipped == [("gLO_sBM_cAll_d13_mLO9_ch01", "music mLO9.wav not found")]
    br, po = names["gBR_sBM_cAll_d04_mBR0_ch01"], names["gPO_sBM_cAll_d10_mPO1_ch02"]
    assert br.length == 80 and po.length == 40  # every 3rd frame; cut to the music's length
    assert po.split == "test" and br.has_audio and "break" in br.texts[0]
    assert ds.clip_audio(br).shape == (80 * AUDIO_PER_FRAME, 438)
    assert MotionDataset.load(tmp_path / "out").audio is not None


def test_aistpp_refuses_a_malicious_pickle(tmp_path):
    root = tmp_path / "aist"
    (root / "motions").mkdir(parents=True)
    (root / "wav").mkdir()
    import soundfile as sf

    sf.write(root / "wav" / "mBR0.wav", np.zeros(44100, np.float32), 44100)
    target = str(tmp_path / "pwned")
    (root / "motions" / "gBR_sBM_cAll_d04_mBR0_ch01.pkl").write_bytes(pickle.dumps(_Evil(target)))
    with pytest.raises(UDEError, match="no clip"):
        P.load_aistpp(root, tmp_path / "out", log=lambda m: None)
    assert not os.path.exists(target)
    from ude_core import cli  # `ude data aistpp` says so in one line

    assert cli.main(["data", "aistpp", "--root", str(root), "--out", str(tmp_path / "cli")]) == 2
    assert not os.path.exists(target)

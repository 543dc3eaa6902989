"""`ude data build`: texts, splits, CMU frame rates, and a whole build on a tiny BVH tree."""

import argparse
import json
import re

import numpy as np
import pytest

from ude_research.data import build as D
from ude_research.data import convert, sources, splits
from ude_research.data import texts as TX
from ude_core.errors import UDEError
from ude_core.motion.motion import Motion, swap_left_right

SET1_CONTENTS = ("walk run dash walk-back walk-left walk-right bow bye guide byebye respond call punch kick "
                 "slash dance-long dance-short").split()
SET1_STYLES = ("normal happy sad angry proud not-confident masculinity feminine childish old tired active "
               "musical giant chimpira").split()
SET2_CONTENTS = ("walk walk-turn-left walk-turn-right run wave-both-hands wave-left-hand wave-right-hand "
                 "raise-up-both-hands raise-up-left-hand raise-up-right-hand").split()
SET2_STYLES = "active elderly exhausted feminine masculine normal youthful".split()


# --- texts ------------------------------------------------------------------------------

@pytest.mark.parametrize("contents,styles", [(SET1_CONTENTS, SET1_STYLES), (SET2_CONTENTS, SET2_STYLES)])
def test_every_bandai_label_maps_to_english(contents, styles):
    rng = np.random.default_rng(0)
    for content in contents:
        for style in styles:
            texts = TX.bandai_texts(content, style, rng)
            assert set(texts) == set(TX.TEMPLATES)
            for t in texts.values():
                assert t and t == t.strip() and "  " not in t and "{" not in t
                # No raw label spellings leak into the English.
                assert not re.search(r"chimpira|not-confident|masculinity|childish energy-|[a-z]+-[a-z]+-", t), t
                assert "-" not in t.replace("self-assured", "").replace("musical-theatre", "") \
                    .replace("worn-out", "").replace("cartwheel", ""), t
    giant = " ".join(TX.bandai_texts("walk", "giant", rng).values())
    thug = " ".join(TX.bandai_texts("walk", "chimpira", rng).values())
    assert "heavy giant" in giant or "lumbering giant" in giant
    assert "thug" in thug or "punk" in thug


def test_style_and_content_words_appear():
    rng = np.random.default_rng(1)
    texts = TX.bandai_texts("wave-right-hand", "elderly", rng)
    assert all("right hand" in t or "right arm" in t for t in texts.values())
    assert any(w in texts["people_verb"] for w in ("elderly", "old"))
    texts = TX.bandai_texts("walk-back", "tired", rng)
    assert all("backwards" in t or "backs away" in t for t in texts.values())


def test_side_words_only_where_the_motion_has_a_side():
    rng = np.random.default_rng(2)
    for content in set(SET1_CONTENTS + SET2_CONTENTS):
        if "left" in content or "right" in content:
            continue
        for style in ("normal", "happy"):
            for t in TX.bandai_texts(content, style, rng).values():
                assert not re.search(r"\b(left|right)\b", t), (content, t)
    with_side = TX.bandai_texts("bye", "normal", rng, side="left")
    assert any("left hand" in t for t in with_side.values())
    with pytest.raises(UDEError):
        TX.bandai_texts("moonwalk", "normal", rng)


@pytest.mark.parametrize("desc,expected", [
    ("dance - sideways arabesque, turn step, folding arms",
     "dances: a sideways arabesque, a turn step, then folds their arms"),
    ("playground - forward jumps, turn around", "plays on a playground: forward jumps, then turns around"),
    ("jump, balance", "jumps, then balances"),
    ("punch/strike", "punches or strikes"),
    ("bend over, scoop up, rise, lift arm", "bends over, scoops up, rises, then lifts their arm"),
    ("wash self", "washes themselves"),
    ("slow walk", "walks slowly"),
    ("run/jog", "runs or jogs"),
    ("walk", "walks"),
    ("basketball - forward dribble, 90-degree left turns",
     "plays basketball: a forward dribble, then 90-degree left turns"),
    ("jump up to grab, reach for, tiptoe", "jumps up to grab, reaches for, then tiptoes"),
    ("dance - expressive arms, pirouette", "dances: expressive arms, then a pirouette"),
    ("walk on uneven terrain", "walks on uneven terrain"),
    ("elephant (human subject)", "moves like an elephant"),
    ("swordplay", "does swordplay"),
])
def test_cmu_descriptions_become_sentences(desc, expected):
    assert TX.cmu_sentence(desc) == expected


def test_cmu_texts_and_held_out_phrasings():
    texts = TX.cmu_texts("dance - sideways arabesque, turn step, folding arms")
    assert texts["cmu_person"] == "a person dances: a sideways arabesque, a turn step, then folds their arms"
    train, held = TX.split_texts(texts, "train")
    assert held == [] and not any(t.startswith("the subject") for t in train)
    val, held = TX.split_texts(texts, "val")
    assert held and all(h in val for h in held) and set(train) < set(val)
    b = TX.bandai_texts("walk", "sad", np.random.default_rng(0))
    train, _ = TX.split_texts(b, "train")
    assert not any(t.startswith(("a clip of", "in this clip")) for t in train)


def test_cmu_sentence_never_fails_on_odd_input():
    for d in ("", "  ", "Punch_Sequence001", "a pulls b; b resists (2 subjects)", "walk, , run", "X - "):
        assert isinstance(TX.cmu_sentence(d), str) and TX.cmu_sentence(d)


# --- frame rates, glitches, splits ------------------------------------------------------

def test_cmu_frame_rate_rule():
    row = {"framerate": 120.0, "frames60": 171.0}
    assert sources.cmu_fps(row, 171, 60.0) == 60.0  # iclone: resampled to 60 fps
    assert sources.cmu_fps(row, 344, 120.0) == 120.0  # przestr: the capture rate
    assert sources.cmu_fps({"framerate": 120.0, "frames60": None}, 322, 30.0) == 120.0  # file claims 30
    assert sources.cmu_fps(None, 100, 30.0) == 30.0


def test_trim_glitches_cuts_ends_and_rejects_middle():
    t = np.arange(100) / 30.0
    trans = np.stack([np.zeros(100), np.ones(100), 1.2 * t], 1)
    poses = np.zeros((100, 24, 3))
    bad = trans.copy()
    bad[0] += [2.5, 0, 0]  # a teleporting first frame
    m, head, tail = convert.trim_glitches(Motion(30, bad, poses))
    assert (head, tail) == (1, 0) and m.num_frames == 99
    mid = trans.copy()
    mid[50:] += [2.5, 0, 0]
    with pytest.raises(UDEError, match="root jumps"):
        convert.trim_glitches(Motion(30, mid, poses))
    m, head, tail = convert.trim_glitches(Motion(30, trans, poses))
    assert (head, tail) == (0, 0)


def test_trim_glitches_cuts_the_calibration_t_pose_blend():
    # arms out in a T-pose, blended into arms down over 4 frames at 120 fps (as przestr's
    # CMU conversions start), then a calm capture: the blend is cut, the capture kept
    n = 240
    trans = np.stack([np.zeros(n), np.ones(n), np.linspace(0, 1, n)], 1)
    poses = np.zeros((n, 24, 3))
    down = np.linspace(1.3, 1.3, n)
    down[:5] = np.linspace(0.0, 1.3, 5)
    poses[:, 16, 2], poses[:, 17, 2] = -down, down  # shoulders lower the arms
    m, head, tail = convert.trim_glitches(Motion(120, trans, poses))
    assert head == 4 and tail == 0 and m.num_frames == n - 4
    # the same arm movement over half a second is a person moving, not a glitch
    slow = np.linspace(1.3, 1.3, n)
    slow[:60] = np.linspace(0.0, 1.3, 60)
    poses[:, 16, 2], poses[:, 17, 2] = -slow, slow
    assert convert.trim_glitches(Motion(120, trans, poses))[1:] == (0, 0)


def test_split_is_stratified_deterministic_and_kept():
    strata = {f"a{i:03d}": "walk" for i in range(200)} | {f"b{i:02d}": "bow" for i in range(15)} | {"c0": "kick"}
    s1 = splits.assign_splits(strata, seed=3)
    assert s1 == splits.assign_splits(strata, seed=3)
    assert s1 != splits.assign_splits(strata, seed=4)
    walk = [s1[n] for n in strata if strata[n] == "walk"]
    assert walk.count("val") == 15 and walk.count("test") == 15
    bow = [s1[n] for n in strata if strata[n] == "bow"]
    assert bow.count("val") == 1 and bow.count("test") == 1
    assert s1["c0"] == "train"  # a stratum too small to split stays in train
    moved = {"a000": "test" if s1["a000"] != "test" else "val"}
    s2 = splits.assign_splits(strata, seed=3, existing=moved)
    assert s2["a000"] == moved["a000"] and all(s2[n] == s1[n] for n in strata if n != "a000")


# --- a whole build on a tiny synthetic tree ---------------------------------------------

def _walk(fps, seconds, speed=1.2, seed=0, arm=0.0):
    """A crude walk: pelvis forward at `speed`, legs and arms swinging at the step rate."""
    rng = np.random.default_rng(seed)
    n = int(seconds * fps)
    t = np.arange(n) / fps
    phase = 2 * np.pi * 0.9 * t + rng.uniform(0, 1)
    poses = np.zeros((n, 24, 3))
    poses[:, 1, 0] = 0.4 * np.sin(phase)  # hips about X
    poses[:, 2, 0] = -0.4 * np.sin(phase)
    poses[:, 4, 0] = 0.5 * (1 + np.sin(phase + 1.2))  # knees
    poses[:, 5, 0] = 0.5 * (1 - np.sin(phase + 1.2))
    poses[:, 16, 2] = -1.2 + 0.2 * np.sin(phase)  # arms down, swinging
    poses[:, 17, 2] = 1.2 + 0.2 * np.sin(phase)
    poses[:, 18, 1] = arm * np.sin(4 * phase)  # one forearm waving, for side detection
    trans = np.stack([np.zeros(n), 0.93 + 0.03 * np.cos(2 * phase), speed * t], 1)
    return Motion(fps, trans, poses)


def _write(motion, path):
    from ude_core.io.bvh_to_smpl import save_bvh_motion

    path.parent.mkdir(parents=True, exist_ok=True)
    save_bvh_motion(motion, path, unit="cm")


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("src")
    b1 = root / "dataset" / "Bandai-Namco-Research-Motiondataset-1" / "data"
    b2 = root / "dataset" / "Bandai-Namco-Research-Motiondataset-2" / "data"
    for i, style in enumerate(("normal", "happy", "sad", "old", "giant", "chimpira")):
        _write(_walk(30, 3.0, seed=i), b1 / f"dataset-1_walk_{style}_001.bvh")
    _write(_walk(30, 4.0, speed=0.0, seed=9), b1 / "dataset-1_dance-short_normal_001.bvh")
    for i in range(6):
        _write(_walk(30, 2.0, speed=0.0, seed=20 + i, arm=1.0), b2 / f"dataset-2_wave-left-hand_normal_{i + 1:03d}.bvh")
    broken = b2 / "dataset-2_run_active_001.bvh"
    _write(_walk(30, 2.0, seed=5), broken)
    text = broken.read_text().splitlines()
    broken.write_text("\n".join(text[:-20]) + "\n")  # truncated: 20 frames missing
    # CMU: the same trial in both conversions, iclone with a T-pose first frame far away.
    dance = _walk(120, 3.0, speed=0.3, seed=30)
    _write(dance, root / "przestr" / "data" / "05" / "05_02.bvh")
    ic = dance.resample(60)
    ic = Motion(60, np.concatenate([[[3.0, 0.93, 3.0]], ic.trans]), np.concatenate([np.zeros((1, 24, 3)), ic.poses]))
    _write(ic, root / "iclone" / "All_BVH" / "subjects" / "005" / "005_02.bvh")
    _write(_walk(30, 2.5, seed=31), root / "przestr" / "data" / "16" / "16_01.bvh")  # claims 30 fps
    (root / "iclone" / "CMU data.csv").write_text(
        '"Subject","Trial #","Motion Description","framerate","Frames 60fps"\n'
        f'5,2,"dance - expressive arms, pirouette",120,{ic.num_frames}\n'
        '16,1,"walk, veer left",120,\n')
    return root


@pytest.fixture(scope="module")
def built(tree, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "ds"
    cfg = D.BuildConfig(tree, out, tmp_path_factory.mktemp("scratch"), seed=0, workers=1,
                        music_tempos=1, music_rhythmic=1, music_upper_body=1)
    logs = []
    report = D.build_dataset(cfg, logs.append)
    return out, report, logs


def test_build_reports_the_broken_file(built):
    out, report, logs = built
    failed = {f["name"]: f for f in report["failures"]}
    assert "bandai2_run_active_001" in failed
    assert "truncated" in failed["bandai2_run_active_001"]["reason"] or "frames" in failed["bandai2_run_active_001"]["reason"]
    assert any("FAILED bandai2_run_active_001" in line for line in logs)
    assert json.loads((out / "report.json").read_text())["failures"][0]["name"] == "bandai2_run_active_001"


def test_build_clips_mirrors_splits(built):
    from ude_research.data.dataset import MotionDataset

    out, report, _ = built
    ds = MotionDataset.load(out)
    names = {c.name: c for c in ds.clips}
    originals = [c for c in ds.clips if not c.tags["mirrored"] and not c.has_audio]
    assert len(originals) == 6 + 1 + 6 + 2  # bandai walks, dance, waves; CMU 05_02 (deduplicated) and 16_01
    for c in ds.clips:
        assert c.split == names[c.tags["original"]].split  # mirrors and music pairs stay with the original
        assert c.texts and len(ds.clip_features(c)) == c.length
    assert report["duplicates"] == [{"trial": "cmu_05_02", "kept": "iclone", "dropped": "przestr"}]
    cmu = names["cmu_05_02"]
    assert cmu.tags["conversion"] == "iclone" and cmu.tags["source_fps"] == 60.0
    assert abs(cmu.length - 60) <= 2  # 3 s at 20 fps: the T-pose frame dropped, the true rate used
    assert names["cmu_16_01"].tags["source_fps"] == 120.0  # the CSV's rate, not the file's 30
    assert "pirouette" in cmu.texts[0]
    split = json.loads((out / "splits.json").read_text())
    assert set(split) == {"train", "val", "test"}
    info = json.loads((out / "clips.json").read_text())["info"]
    assert "CC BY-NC 4.0" in json.dumps(info) and "NSF EIA-0196217" in json.dumps(info)
    assert "clip_of_people_gerund" in info["held_out_templates"]
    assert (out / "MODEL_CARD_DATA.md").read_text().count("CC BY-NC") >= 1


def test_build_mirror_swaps_sides(built):
    from ude_research.data.dataset import MotionDataset

    ds = MotionDataset.load(built[0])
    names = {c.name: c for c in ds.clips}
    orig, mirror = names["bandai2_wave-left-hand_normal_001"], names["bandai2_wave-left-hand_normal_001_mirror"]
    assert not any(re.search(r"\bright\b", t) for t in orig.texts)
    assert not any(re.search(r"\bleft\b", t) for t in mirror.texts)
    assert sum(bool(re.search(r"\bleft\b", t)) for t in orig.texts) >= len(orig.texts) // 2
    assert [swap_left_right(t) for t in orig.texts] == mirror.texts
    assert mirror.tags["content"] == "wave-right-hand" and orig.tags["content"] == "wave-left-hand"
    cmu = names["cmu_16_01_mirror"]
    assert any("veers right" in t for t in cmu.texts)


def test_build_music_pairs(built):
    from ude_core.motion.features import decode
    from ude_research.data.dataset import AUDIO_PER_FRAME, MotionDataset, is_dance

    out, report, _ = built
    ds = MotionDataset.load(out)
    music = [c for c in ds.clips if c.has_audio and not c.tags.get("legs_held")]
    assert music and report["music"]["pairs"] == len(music)
    for c in music:
        assert 70 <= c.bpm <= 180
        assert ds.clip_audio(c).shape == (c.length * AUDIO_PER_FRAME, 438)
        assert c.tags["paired_from"] in {x.name for x in ds.clips}
    assert {"dance", "rhythmic"} & set(report["music"]["by_kind"])
    # Each train dance pairing again on held legs, on the same music, told as an upper-body dance.
    held = [c for c in ds.clips if c.tags.get("legs_held")]
    names = {c.name: c for c in ds.clips}
    dances = [c for c in music if is_dance(c) and c.split == "train"]
    assert dances and report["music"]["legs_held"] == len(held) == len(dances)
    for c in held:
        pair = names[c.name.removesuffix("_legs_held")]
        assert c.split == "train" and c.length == pair.length and np.array_equal(ds.clip_audio(c), ds.clip_audio(pair))
        assert not set(c.texts) & set(pair.texts) and len(c.texts) >= 8
        ankles = decode(ds.clip_features(c), ds.frame_repr).joints()[:, [7, 8]]
        assert np.abs(ankles - ankles[:1]).max() < 1e-3
    assert "held still" in (out / "MODEL_CARD_DATA.md").read_text()


def test_the_data_card_says_the_music_texts_option(built):
    from ude_research.data.card import data_card

    report = built[1]
    assert report["music"]["music_texts"] is False and "music named" not in data_card(report)
    named = data_card({**report, "music": {**report["music"], "music_texts": True}})
    assert "described with the music named" in named and "in a mood" in named


def test_texts_come_from_labels_kinds_and_the_motion(built):
    from ude_research.data.dataset import MotionDataset

    ds = MotionDataset.load(built[0])
    walk = next(c for c in ds.clips if c.name == "bandai1_walk_old_001")
    assert len(walk.texts) >= 12  # label templates, natural phrasings, the motion's own
    assert any(w in t for t in walk.texts for w in ("old", "elderly", "aged"))
    cmu = next(c for c in ds.clips if c.name == "cmu_16_01")
    assert len(cmu.texts) >= 4  # CMU's description and sentences from the motion


def test_ude_data_texts_rewrites_the_texts_in_place(built, tmp_path):
    import shutil

    from ude_research.data.describe import retext_dataset
    from ude_research.data.dataset import MotionDataset

    copy = tmp_path / "ds"
    shutil.copytree(built[0], copy)
    meta = json.loads((copy / "clips.json").read_text())
    for c in meta["clips"]:
        c["texts"] = ["stale"]
    (copy / "clips.json").write_text(json.dumps(meta))
    counts = retext_dataset(copy, seed=0, log=lambda *_: None)
    ds, fresh = MotionDataset.load(copy), MotionDataset.load(built[0])
    assert counts["changed"] == len(ds.clips)
    assert all(c.texts != ["stale"] for c in ds.clips)
    same = sum(a.texts == b.texts for a, b in zip(ds.clips, fresh.clips))
    assert same >= 0.8 * len(ds.clips)  # as the build wrote them (decoded motion may cross a threshold)
    music = next(c for c in ds.clips if c.has_audio and not c.tags.get("legs_held"))
    assert music.texts == next(c for c in ds.clips if c.name == music.tags["paired_from"]).texts
    held = next(c for c in ds.clips if c.tags.get("legs_held"))
    assert held.texts == next(c for c in fresh.clips if c.name == held.name).texts  # not its clip's
    meta = json.loads((copy / "clips.json").read_text())
    meta["info"]["music"]["music_texts"] = True  # as `ude data build --music-texts` writes it
    (copy / "clips.json").write_text(json.dumps(meta))
    retext_dataset(copy, seed=0, log=lambda *_: None)
    named = next(c for c in MotionDataset.load(copy).clips if c.name == music.name)
    assert named.texts[:len(music.texts)] == music.texts and len(named.texts) > len(music.texts)


def test_rebuild_keeps_existing_split(built, tree, tmp_path):
    out, _, _ = built
    splits = json.loads((out / "splits.json").read_text())
    target = tmp_path / "ds"
    target.mkdir()
    # Move one original (and its mirror) to another split; a rebuild must keep that.
    name = "bandai1_walk_sad_001"
    new = "test" if name in splits["train"] else "train"
    for s in splits:
        splits[s] = [n for n in splits[s] if n not in (name, name + "_mirror")]
    splits[new] += [name, name + "_mirror"]
    (target / "splits.json").write_text(json.dumps(splits))
    D.build_dataset(D.BuildConfig(tree, target, tmp_path / "scratch", workers=1, music=False), lambda m: None)
    again = json.loads((target / "splits.json").read_text())
    assert name in again[new] and name + "_mirror" in again[new]


def test_cli_parser_and_errors(tmp_path):
    p = argparse.ArgumentParser(prog="ude")
    D.add_data_parser(p.add_subparsers(dest="command"))
    a = p.parse_args(["data", "build", "--source", str(tmp_path), "--out", str(tmp_path / "o"), "--limit", "3"])
    assert a.limit == 3 and a.func is D.cmd_data_build
    with pytest.raises(UDEError, match="no Bandai Namco or CMU data"):
        a.func(a)
    a = p.parse_args(["data", "build", "--source", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    with pytest.raises(UDEError, match="does not exist"):
        a.func(a)
    a = p.parse_args(["data", "build", "--source", str(tmp_path), "--out", str(tmp_path / "o"),
                      "--music-tempos", "2", "--music-upper-body", "3"])
    with pytest.raises(UDEError, match="--music-upper-body must be in 0..--music-tempos"):
        a.func(a)


def test_real_cmu_archive_builds(tmp_path, shared_data):
    # Only the small CMU archive: extraction plus a handful of clips, no music.
    import shutil

    (archive,) = shared_data("cmu-mocap-subset.tar.xz")
    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(archive, src)
    report = D.build_dataset(D.BuildConfig(src, tmp_path / "out", tmp_path / "scratch", limit=6, seed=1,
                                           workers=1, music=False), lambda m: None)
    # Six real clips (three of each CMU conversion), every one converted, each with its mirror.
    assert report["failures"] == [] and report["skipped_files"] == [], report["failures"]
    assert report["files"]["cmu_przestr"] + report["files"]["cmu_iclone"] == 6
    counts = report["clips"]["cmu"]
    assert sum(d["original"] for d in counts.values()) == 6 and sum(d["mirror"] for d in counts.values()) == 6
    from ude_core.motion.features import decode
    from ude_research.data.dataset import MotionDataset

    ds = MotionDataset.load(tmp_path / "out")
    assert len(ds.clips) == 12 and sum(c.length for c in ds.clips) == sum(d["frames"] for d in counts.values())
    names = {c.name: c for c in ds.clips}
    for c in ds.clips:
        x = ds.clip_features(c)
        assert c.texts and all(t.strip() for t in c.texts) and len(x) == c.length > 20 and np.isfinite(x).all()
        assert names[c.tags["original"]].length == c.length
        j = decode(x, "rot6d").joints()  # a person (one bends over): mostly head up, feet near the floor
        assert (j[:, 15, 1] > j[:, 0, 1] + 0.3).mean() > 0.6 and j[:, 0, 1].max() > 0.8, c.name
        assert np.median(j[:, [7, 8, 10, 11], 1].min(1)) < 0.2, c.name

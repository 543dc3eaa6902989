"""BVH reader, writer and forward kinematics."""

import time

import numpy as np
import pytest

from ude_core.motion import rotations as rot
from ude_core.io.bvh import BVH, bvh_to_text, dfs_order, parse_bvh, read_bvh, write_bvh
from ude_core.errors import UDEError

POS = ("Xposition", "Yposition", "Zposition")


def random_bvh(rng, num_joints=12, frames=7):
    """A random tree with every kind of channel list: orders, subsets, positions anywhere."""
    parents = [-1] + [int(rng.integers(0, j)) for j in range(1, num_joints)]
    choices = [
        POS + ("Zrotation", "Xrotation", "Yrotation"),
        ("Xrotation", "Yrotation", "Zrotation"),
        ("Yrotation", "Xposition", "Zrotation", "Yposition", "Xrotation", "Zposition"),
        ("Zrotation",),
        ("Xrotation", "Zrotation"),
        (),
        ("Yposition",),
        ("Zrotation", "Yrotation", "Xrotation"),
    ]
    channels = [POS + ("Zrotation", "Yrotation", "Xrotation")] + [
        choices[int(rng.integers(len(choices)))] for _ in range(1, num_joints)]
    offsets = rng.normal(scale=10.0, size=(num_joints, 3))
    num_ch = sum(len(c) for c in channels)
    motion = rng.uniform(-170, 170, size=(frames, num_ch))
    leaves = [j for j in range(num_joints) if j not in parents]
    ends = [(j, rng.normal(size=3)) for j in leaves]
    return BVH([f"joint {j}" if j % 3 == 0 else f"j{j}" for j in range(num_joints)], parents, offsets,
               channels, 1 / 120, motion, ends)


def reference_fk(bvh):
    """Forward kinematics written plainly, one frame and one joint at a time."""
    out = np.zeros((bvh.num_frames, bvh.num_joints, 3))
    starts = bvh.channel_start()
    for t in range(bvh.num_frames):
        world = []
        for j in range(bvh.num_joints):
            local_r, local_t = np.eye(3), bvh.offsets[j].copy()
            for k, name in enumerate(bvh.channels[j]):
                v = bvh.motion[t, starts[j] + k]
                axis = "XYZ".index(name[0])
                if name.endswith("position"):
                    local_t[axis] = v
                else:
                    aa = np.zeros(3)
                    aa[axis] = np.deg2rad(v)
                    c, s = np.cos(aa[axis]), np.sin(aa[axis])
                    r = np.eye(3)
                    i1, i2 = [(1, 2), (2, 0), (0, 1)][axis]
                    r[i1, i1], r[i1, i2], r[i2, i1], r[i2, i2] = c, -s, s, c
                    local_r = local_r @ r
            p = bvh.parents[j]
            if p < 0:
                world.append((local_r, local_t))
            else:
                pr, pt = world[p]
                world.append((pr @ local_r, pt + pr @ local_t))
            out[t, j] = world[j][1]
    return out


def test_fk_matches_a_plain_implementation():
    bvh = random_bvh(np.random.default_rng(0))
    pos, _ = bvh.fk()
    np.testing.assert_allclose(pos, reference_fk(bvh), atol=1e-9)


def test_fk_subset_and_end_sites():
    bvh = random_bvh(np.random.default_rng(1))
    pos, rots = bvh.fk()
    sub_p, sub_r = bvh.fk(joints=[5, 2])
    np.testing.assert_allclose(sub_p, pos[:, [5, 2]])
    np.testing.assert_allclose(sub_r, rots[:, [5, 2]])
    ends = bvh.end_site_positions()
    for e, (j, off) in enumerate(bvh.end_sites):
        np.testing.assert_allclose(ends[:, e], pos[:, j] + rots[:, j] @ off)


def test_known_pose_by_hand():
    text = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Arm
  {
    OFFSET 1 0 0
    CHANNELS 1 Zrotation
    End Site
    {
      OFFSET 0 2 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.5
1 2 3 90 0 0 90
"""
    bvh = parse_bvh(text, "hand.bvh")
    pos, _ = bvh.fk()
    # Root at (1,2,3) turned 90 degrees about Z: the arm's offset +X becomes +Y.
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [1, 3, 3]], atol=1e-12)
    # The arm turns another 90 degrees, so its end site's local +Y points along world -Y.
    np.testing.assert_allclose(bvh.end_site_positions()[0, 0], [1, 1, 3], atol=1e-12)
    assert bvh.fps == 2.0 and bvh.source == "hand.bvh"


def test_position_channels_replace_offsets():
    # Bandai-Namco style: every joint has 6 channels, the positions equal the offsets.
    text = """HIERARCHY
ROOT a
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT b
\t{
\t\tOFFSET 5 0 0
\t\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 1 0 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.033333
0 0 0 0 0 0 5 0 0 0 0 0
0 0 0 0 0 0 7 1 0 0 0 0
"""
    pos, _ = parse_bvh(text).fk()
    np.testing.assert_allclose(pos[:, 1], [[5, 0, 0], [7, 1, 0]])


def test_write_read_round_trip(tmp_path):
    bvh = random_bvh(np.random.default_rng(2), num_joints=30, frames=11)
    path = tmp_path / "walk.bvh"
    write_bvh(path, bvh)
    back = read_bvh(path)
    order = dfs_order(bvh.parents)  # the file lists joints depth first
    assert back.names == [bvh.names[j] for j in order]
    assert back.channels == [bvh.channels[j] for j in order]
    np.testing.assert_allclose(back.offsets, bvh.offsets[order], atol=5e-7)
    np.testing.assert_allclose(back.frame_time, bvh.frame_time, rtol=1e-9)
    p0, _ = bvh.fk()
    p1, _ = back.fk()
    np.testing.assert_allclose(p1, p0[:, order], atol=1e-4)
    # Writing what was read gives the same text again.
    path2 = tmp_path / "again.bvh"
    write_bvh(path2, back)
    assert path2.read_text() == path.read_text()
    # Channel values survive exactly up to the printed precision.
    again = read_bvh(path2)
    np.testing.assert_allclose(again.motion, back.motion, atol=0, rtol=0)
    starts = bvh.channel_start()
    cols = [c for j in order for c in range(starts[j], starts[j] + len(bvh.channels[j]))]
    np.testing.assert_allclose(back.motion, bvh.motion[:, cols], atol=5e-7)


def test_messy_but_valid_file():
    # CRLF, tabs, braces on the joint line, names with spaces, lower-case channels,
    # CHANNELS 0, two roots, blank lines and a trailing blank line.
    text = ("HIERARCHY\r\nROOT Bip01 Pelvis {\r\n\tOFFSET 0 90.5 0\r\n"
            "\tCHANNELS 6 Xposition Yposition Zposition zrotation xrotation yrotation\r\n"
            "\tJOINT Bip01 L Thigh { OFFSET 10 -5 0 CHANNELS 3 Xrotation Yrotation Zrotation\r\n"
            "\t\tEnd Site { OFFSET 0 -40 0 }\r\n\t}\r\n"
            "\tJOINT dummy\r\n\t{\r\n\t\tOFFSET 0 1 0\r\n\t\tCHANNELS 0\r\n\t}\r\n}\r\n"
            "ROOT prop\r\n{\r\n\tOFFSET 1 2 3\r\n\tCHANNELS 3 Xposition Yposition Zposition\r\n}\r\n"
            "MOTION\r\nFrames:\t2\r\n\r\nFrame Time:\t0.0083333\r\n"
            "1 2 3 4 5 6 7 8 9 0.1 0.2 0.3\r\n1e1 -2.5 .5 0 0 0 0 0 0 1 1 1\r\n\r\n")
    bvh = parse_bvh(text, "messy.bvh")
    assert bvh.names == ["Bip01 Pelvis", "Bip01 L Thigh", "dummy", "prop"]
    assert bvh.parents == [-1, 0, 0, -1]
    assert bvh.channels[2] == () and bvh.channels[0][3] == "Zrotation"
    assert bvh.motion.shape == (2, 12) and bvh.motion[1, 0] == 10.0
    assert len(bvh.end_sites) == 1 and bvh.end_sites[0][0] == 1
    assert abs(bvh.fps - 120.0) < 0.01


def test_writer_is_atomic(tmp_path):
    bvh = random_bvh(np.random.default_rng(3))
    with pytest.raises(UDEError):
        write_bvh(tmp_path / "missing" / "x.bvh", bvh)
    path = tmp_path / "keep.bvh"
    path.write_text("old")
    bvh.motion[0, 0] = np.nan
    with pytest.raises(UDEError, match="NaN"):
        write_bvh(path, bvh)
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.bvh"]


GOOD = """HIERARCHY
ROOT hip
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.033333
0 90 0 0 0 0 10 20 30
0 90 0 0 0 0 10 20 30
0 90 0 0 0 0 10 20 30
"""


def test_good_file_parses():
    assert parse_bvh(GOOD).motion.shape == (3, 9)


def _lines(text):
    return text.split("\n")


def _replace_line(text, lineno, new):
    lines = _lines(text)
    lines[lineno - 1] = new
    return "\n".join(lines)


@pytest.mark.parametrize("text, message", [
    (_replace_line(GOOD, 20, "0 90 0 0 0 0 10 20"), r"walk\.bvh:20: expected 9 numbers, found 8"),
    (_replace_line(GOOD, 21, "0 90 0 0 0 0 10 20 30 40"), r"walk\.bvh:21: expected 9 numbers, found 10"),
    (_replace_line(GOOD, 19, "0 90 0 0 nan 0 10 20 30"), r"walk\.bvh:19: NaN or infinite"),
    (_replace_line(GOOD, 20, "0 90 0 0 0 inf 10 20 30"), r"walk\.bvh:20: NaN or infinite"),
    (_replace_line(GOOD, 20, "0 90 0 0 0 1e999 10 20 30"), r"walk\.bvh:20: NaN or infinite"),
    (_replace_line(GOOD, 21, "0 90 0 0 0 abc 10 20 30"), r"walk\.bvh:21: 'abc' is not a number"),
    (_replace_line(GOOD, 21, "0 90 0 0 0 1,5 10 20 30"), r"walk\.bvh:21: '1,5' is not a number"),
    ("\n".join(_lines(GOOD)[:20]), r"walk\.bvh:21: file ends after 2 of 3 frames"),
    (GOOD + "1 2 3 4 5 6 7 8 9\n", r"walk\.bvh:22: more frame lines than the 3 declared"),
    ("\n".join(_lines(GOOD)[:9]), r"walk\.bvh:9: file ends inside joint 'knee'"),
    ("\n".join(_lines(GOOD)[:10]), r"walk\.bvh:10: file ends where '\{' was expected"),
    ("\n".join(_lines(GOOD)[:15]), r"walk\.bvh:15: no MOTION section"),
    ("\n".join(_lines(GOOD)[:16]), r"walk\.bvh:1[67]: file ends where 'Frames:' was expected"),
    (GOOD.replace("Frames: 3", "Frames: 99999999999"), r"walk\.bvh:17: 99999999999 frames is more than"),
    (GOOD.replace("Frames: 3", "Frames: " + "9" * 5000), r"walk\.bvh:17: 9+ frames is more than"),
    (GOOD.replace("Frames: 3", "Frames: \u00b3"), r"walk\.bvh:17: frame count must be a whole number"),
    (GOOD.replace("CHANNELS 3", "CHANNELS " + "3" * 5000), r"walk\.bvh:9: channel count must be 0 to 6"),
    (GOOD.replace("Frames: 3", "Frames: -3"), r"walk\.bvh:17: frame count must be a whole number"),
    (GOOD.replace("Frames: 3", "Frames 3.5"), r"walk\.bvh:17: frame count must be a whole number"),
    (GOOD.replace("Frames: 3", "Frame: 3"), r"walk\.bvh:17: expected 'Frames: <number>'"),
    (GOOD.replace("Frame Time: 0.033333", "Frame Time: 0"), r"walk\.bvh:18: frame time must be a positive"),
    (GOOD.replace("Frame Time: 0.033333", "Frame Time: nan"), r"walk\.bvh:18: frame time must be a positive"),
    (GOOD.replace("OFFSET 0 -40 0\n    CHANNELS", "OFFSET 0 -40\n    CHANNELS"),
     r"walk\.bvh:9: expected an OFFSET number, found 'CHANNELS'"),
    (GOOD.replace("OFFSET 0 0 0", "OFFSET 0 zero 0"), r"walk\.bvh:4: expected an OFFSET number, found 'zero'"),
    (GOOD.replace("OFFSET 0 0 0", "OFFSET 0 nan 0"), r"walk\.bvh:4: an OFFSET number is not finite"),
    (GOOD.replace("Zrotation Xrotation Yrotation\n  JOINT", "Zrotation Xrotation Wrotation\n  JOINT"),
     r"walk\.bvh:5: unknown channel 'Wrotation'"),
    (GOOD.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Zrotation Yrotation"),
     r"walk\.bvh:9: channel 'Zrotation' listed twice"),
    (GOOD.replace("CHANNELS 3", "CHANNELS 9"), r"walk\.bvh:9: channel count must be 0 to 6"),
    (GOOD.replace("ROOT hip", "JOINT hip"), r"walk\.bvh:2: JOINT outside any ROOT"),
    (GOOD.replace("HIERARCHY", "HIERARCHIES"), r"walk\.bvh:1: not a BVH file"),
    ("HIERARCHY\nMOTION\nFrames: 0\nFrame Time: 0.1\n", r"walk\.bvh:1: the HIERARCHY has no joints"),
    ("", r"walk\.bvh:1: file ends where 'HIERARCHY' was expected"),
    ("\x00\x01\x02garbage", r"walk\.bvh:1: not a BVH file"),
    (GOOD.replace("  }\n}\nMOTION", "  }\n}\n}\nMOTION"), r"walk\.bvh:16: '}' without a matching '{'"),
])
def test_malformed_files_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "walk.bvh"
    path.write_bytes(text.encode("utf-8"))
    with pytest.raises(UDEError, match=message):
        read_bvh(path)


def test_limits(tmp_path):
    path = tmp_path / "walk.bvh"
    path.write_text(GOOD)
    with pytest.raises(UDEError, match="more than the limit of 100 for a BVH file"):
        read_bvh(path, max_bytes=100)
    with pytest.raises(UDEError, match=r"walk\.bvh:6: more than 1 joints"):
        read_bvh(path, max_joints=1)
    with pytest.raises(UDEError, match=r"walk\.bvh:17: 3 frames is more than the limit of 2"):
        read_bvh(path, max_frames=2)
    with pytest.raises(UDEError, match="no such file"):
        read_bvh(tmp_path / "absent.bvh")
    with pytest.raises(UDEError, match="no such file"):
        read_bvh(tmp_path)


def test_byte_order_mark_and_huge_header(tmp_path):
    assert parse_bvh(b"\xef\xbb\xbf" + GOOD.encode()).num_joints == 2
    path = tmp_path / "big.bvh"
    path.write_bytes(b"HIERARCHY\n" + b"x" * (9 * 1024 * 1024))
    with pytest.raises(UDEError, match=r"big\.bvh: no MOTION section in the first 8 MB"):
        read_bvh(path)


def test_crlf_and_cr_only_line_ends():
    for sep in ("\r\n", "\r"):
        bvh = parse_bvh(GOOD.replace("\n", sep).encode(), "x.bvh")
        assert bvh.motion.shape == (3, 9)
    bad = _replace_line(GOOD, 20, "0 90 0 0 0 0 10 20").replace("\n", "\r\n")
    with pytest.raises(UDEError, match=r"x\.bvh:20: expected 9 numbers, found 8"):
        parse_bvh(bad, "x.bvh")


def test_zero_frames_and_text_round_trip():
    text = GOOD.split("MOTION")[0] + "MOTION\nFrames: 0\nFrame Time: 0.05\n"
    bvh = parse_bvh(text)
    assert bvh.num_frames == 0 and bvh.motion.shape == (0, 9)
    assert parse_bvh(bvh_to_text(bvh)).names == ["hip", "knee"]


def test_parse_speed(tmp_path):
    # 20,000 frames of a 24-joint skeleton: the motion block is parsed by numpy.
    rng = np.random.default_rng(4)
    parents = [-1] + [int(rng.integers(0, j)) for j in range(1, 24)]
    channels = [POS + ("Zrotation", "Xrotation", "Yrotation")] + [("Zrotation", "Xrotation", "Yrotation")] * 23
    bvh = BVH([f"j{j}" for j in range(24)], parents, rng.normal(size=(24, 3)), channels, 1 / 30,
              rng.uniform(-90, 90, size=(20_000, 75)))
    path = tmp_path / "long.bvh"
    write_bvh(path, bvh)
    t = time.perf_counter()
    back = read_bvh(path)
    elapsed = time.perf_counter() - t
    assert back.num_frames == 20_000
    assert elapsed < 5.0, f"parsing 20k frames took {elapsed:.1f} s"


def test_euler_channels_agree_with_rotations_module():
    rng = np.random.default_rng(5)
    ang = rng.uniform(-80, 80, size=(4, 3))
    root_order = "Zrotation Xrotation Yrotation\n  JOINT"
    text = GOOD.split("MOTION")[0].replace(root_order, "Yrotation Xrotation Zrotation\n  JOINT")
    rows = "\n".join(" ".join(["0"] * 3 + [f"{a:.9f}" for a in row] + ["0"] * 3) for row in ang)
    bvh = parse_bvh(text + f"MOTION\nFrames: 4\nFrame Time: 0.1\n{rows}\n")
    _, rots = bvh.fk()
    np.testing.assert_allclose(rots[:, 0], rot.euler_to_matrix(ang, "YXZ"), atol=1e-9)


def test_every_truncation_and_random_damage_gives_udeerror_or_a_bvh():
    data = GOOD.encode()
    rng = np.random.default_rng(6)
    damaged = [data[:n] for n in range(len(data))]
    for _ in range(300):
        b = bytearray(data)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
            b[i] = int(rng.choice([0, 9, 10, 13, 32, 45, 46, 48, 101, 123, 125, 255, int(rng.integers(256))]))
        damaged.append(bytes(b))
    for d in damaged:
        try:
            bvh = parse_bvh(d, "d.bvh")
        except UDEError as e:
            assert str(e).startswith("d.bvh:"), str(e)
        else:
            assert np.isfinite(bvh.motion).all() and bvh.num_joints >= 1

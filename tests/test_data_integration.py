"""Real motion capture from <repository>/../shared/data (or $UDE_DATA; see conftest.py):
reader FK against CMU's world positions, and retargeted CMU (Daz and ASF names),
Character Creator and Bandai-Namco clips that must look right.

Skips, with the reason, when the archives are absent (a user's clone; CI has them).
Only the needed members are unpacked; the stream stops once they are found, so this
takes seconds although .tar.xz cannot seek (measured: ~0.1 s for the Bandai walk, which
sits near the start of its archive, ~2 s for the CMU members; the whole Bandai archive
takes ~10 s to decompress). Members deeper than that would be skipped unless
UDE_SLOW_TESTS=1.
"""

import csv
import os
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest

from ude_core.motion import rotations as rot
from ude_core.io.bvh import read_bvh
from ude_core.io.bvh_to_smpl import bvh_to_motion, plan_retarget

CMU_MEMBERS = {
    "asf": "przestr/data/16/16_01.bvh",  # jump, CMU's own ASF names, 30 fps
    "csv": "przestr/data/16/16_01_worldpos.csv",
    "daz": "przestr/data/02/02_01.bvh",  # walk, Daz names, 120 fps
    "cc": "iclone/All_BVH/subjects/002/002_01.bvh",  # walk, Character Creator names, Z-up root
}
BANDAI_MEMBERS = {"bandai": "dataset/Bandai-Namco-Research-Motiondataset-1/data/dataset-1_walk_normal_001.bvh"}
SLOW_SECONDS = 60.0


def _extract(archive: Path, members: dict[str, str], dest: Path) -> tuple[dict[str, Path], float]:
    """Stream the archive, writing only `members`; stop as soon as all are found."""
    t = time.perf_counter()
    wanted = {v: k for k, v in members.items()}
    out = {}
    with tarfile.open(archive, mode="r|xz") as tar:
        for info in tar:
            if info.name in wanted and info.isfile():
                target = dest / Path(info.name).name
                with tar.extractfile(info) as src, open(target, "wb") as dst:
                    dst.write(src.read())
                out[wanted[info.name]] = target
                if len(out) == len(wanted):
                    break
            if time.perf_counter() - t > SLOW_SECONDS and not os.environ.get("UDE_SLOW_TESTS"):
                pytest.skip(f"unpacking {archive.name} takes over {SLOW_SECONDS:.0f} s; set UDE_SLOW_TESTS=1")
    missing = set(members) - set(out)
    if missing:
        pytest.fail(f"{archive.name} lacks {sorted(members[m] for m in missing)}")
    return out, time.perf_counter() - t


@pytest.fixture(scope="session")
def clips(tmp_path_factory, shared_data):
    cmu, bandai = shared_data("cmu-mocap-subset.tar.xz", "bandai-namco-motion.tar.xz")
    dest = tmp_path_factory.mktemp("ude-data")
    files, t_cmu = _extract(cmu, CMU_MEMBERS, dest)
    more, t_bandai = _extract(bandai, BANDAI_MEMBERS, dest)
    files.update(more)
    print(f"\nunpacked CMU members in {t_cmu:.1f} s, the Bandai walk in {t_bandai:.1f} s")
    return files


def test_fk_matches_cmu_world_positions(clips):
    bvh = read_bvh(clips["asf"])
    with open(clips["csv"], newline="") as f:
        rows = list(csv.reader(f))
    header, data = rows[0], np.array(rows[1:], dtype=np.float64)
    assert len(data) == bvh.num_frames
    pos, _ = bvh.fk()
    ends = bvh.end_site_positions()
    end_of = {bvh.names[j]: e for e, (j, _) in enumerate(bvh.end_sites)}
    # One X/Y/Z column triple per BVH joint ("lfemur.X"), "<joint>End" for End Sites;
    # same units (CMU's ASF unit) and axes (Y up) as the BVH file.
    worst, checked = 0.0, 0
    for k, col in enumerate(header):
        if not col.endswith(".X"):
            continue
        name = col[:-2]
        want = data[:, k:k + 3]
        got = pos[:, bvh.names.index(name)] if name in bvh.names else ends[:, end_of[name[:-3]]]
        worst = max(worst, np.abs(got - want).max())
        checked += 1
    assert checked == bvh.num_joints + len(bvh.end_sites)
    print(f"\n16_01: FK vs CSV world positions, max error {worst:.2e} file units "
          f"({worst * plan_retarget(bvh).unit * 1000:.2e} mm)")
    assert worst < 1e-4


def _check_looks_right(motion, name, walk=True):
    """Feet on the floor, head up, facing and knees forward, left on the left."""
    m = motion.canonicalize()
    j = m.joints().astype(np.float64)
    feet = j[:, [7, 8, 10, 11], 1]
    assert abs(feet.min()) < 1e-4, name
    assert np.median(feet.min(1)) < 0.15, f"{name}: feet float (median lowest foot {np.median(feet.min(1)):.2f} m)"
    assert (j[:, 15, 1] > j[:, 0, 1] + 0.3).all(), f"{name}: head not above the pelvis"
    pelvis = rot.axis_angle_to_matrix(m.poses[:, 0].astype(np.float64))
    left, fwd = pelvis[:, :, 0], pelvis[:, :, 2]
    # Left joints at the body's left (+X when it faces +Z), on average over the clip.
    for a, b in ((16, 17), (18, 19), (20, 21), (4, 5), (7, 8)):
        assert (((j[:, a] - j[:, b]) * left).sum(-1) > 0).mean() > 0.9, f"{name}: joint {a} not on the left"
    # Toes in front of the ankles, knees bending forwards (ahead of the hip-ankle line).
    for ankle, toe in ((7, 10), (8, 11)):  # (at push-off in a walk a toe may be behind)
        ahead = ((j[:, toe] - j[:, ankle]) * fwd).sum(-1)
        assert ahead.mean() > 0.05 and (ahead > 0).mean() > 0.75, f"{name}: feet point backwards"
    for hip, knee, ankle in ((1, 4, 7), (2, 5, 8)):
        ahead = ((j[:, knee] - 0.5 * (j[:, hip] + j[:, ankle])) * fwd).sum(-1)
        assert (ahead > -0.01).mean() > 0.95, f"{name}: knee bends backwards"
    # No flipped knees: flexion is a positive turn about the knee's X axis.
    flex = m.poses[:, [4, 5], 0]
    assert (flex > -0.2).all() and flex.mean() > 0.2, f"{name}: knee flexion {flex.mean():.2f}"
    if walk:  # a forward walk moves the way the body faces (+Z after canonicalize)
        step = j[-1, 0] - j[0, 0]
        assert step[2] > 1.0 and abs(step[2]) > abs(step[0]), f"{name}: walks {step}"
    return m


def _bone_lengths_are_human(bvh, name):
    plan = plan_retarget(bvh)
    rest = bvh.rest_positions() * plan.unit  # bone lengths do not depend on the pose
    mp = plan.mapping
    for a, b, lo, hi in (("L_Hip", "L_Knee", 0.3, 0.6), ("L_Knee", "L_Ankle", 0.3, 0.6),
                         ("R_Shoulder", "R_Elbow", 0.2, 0.45), ("R_Elbow", "R_Wrist", 0.18, 0.4)):
        length = np.linalg.norm(rest[mp[a]] - rest[mp[b]])
        assert lo < length < hi, f"{name}: {a}-{b} is {length:.2f} m ({plan.unit_name})"
    return plan


@pytest.mark.parametrize("key, unit, walk", [("daz", "cm", True), ("cc", "cm", True), ("bandai", "cm", True),
                                             ("asf", "cmu", False)])
def test_real_clip_retargets_right(clips, key, unit, walk):
    bvh = read_bvh(clips[key])
    plan = _bone_lengths_are_human(bvh, key)
    assert plan.unit_name == unit
    motion = bvh_to_motion(bvh)
    if key in ("daz", "cc"):  # these conversions put a T-pose, placed elsewhere, in frame 0
        motion = type(motion)(motion.fps, motion.trans[1:], motion.poses[1:])
    _check_looks_right(motion, key, walk)


def test_cmu_frame_rate_override(clips):
    bvh = read_bvh(clips["daz"])
    assert bvh_to_motion(bvh).fps == 120.0
    assert bvh_to_motion(bvh, fps=60.0).resample(20.0).fps == 20.0

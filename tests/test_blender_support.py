"""Shared helpers for the add-on's tests (a stand-in pipeline, test rigs), and their own checks.

The stand-in pipeline keeps the engine's contract (ude_core.inference.pipeline.UDEPipeline.generate
and .regenerate): 20 fps Motions whose segments give [start, end, kind] in motion frames, a
text segment lasting its seconds, an audio segment exactly (end - start) seconds rounded down
to 4 frames, and a provenance record; regenerate keeps the frames before its segment.
"""

from __future__ import annotations

import math
import os
from dataclasses import replace

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
bpy = pytest.importorskip("bpy")

from ude_core.errors import UDEError  # noqa: E402
from ude_core.inference.chain import SegmentPlan  # noqa: E402
from ude_core.inference.job import segment_seed  # noqa: E402
from ude_core.inference.provenance import provenance_record  # noqa: E402
from ude_core.motion.motion import Motion  # noqa: E402
from ude_core.motion.skeleton import JOINT_NAMES, PARENTS, pelvis_height  # noqa: E402

PARENTS_OR_SELF = [p if p >= 0 else 0 for p in PARENTS]

# The bpy module of 4.2 is built without Audaspace (Blender 4.2 itself has it): no sound
# strips can be made there, so the tests that need them skip, saying so.
SOUND = bool(bpy.app.build_options.audaspace)
needs_sound = pytest.mark.skipif(not SOUND, reason=f"this bpy {bpy.app.version_string} module is built "
                                 "without Audaspace: it cannot make sound strips")


def status():
    return bpy.context.window_manager.ude_status


def add_text(scene, prompt="a person waves", seconds=1.0):
    item = scene.ude.segments.add()
    item.kind, item.prompt, item.seconds = "TEXT", prompt, seconds
    return item


def all_keys(action) -> dict:
    """An action's keys, (n, 2) frame and value per F-curve, by (data path, array index)."""
    from ude_blender import keys

    return {(f.data_path, f.array_index): keys.read_keys(f) for f in keys.action_fcurves(action)}


def strips(editor):
    """A sequence editor's top-level strips (4.4 renamed `sequences` to `strips`)."""
    return editor.strips if hasattr(editor, "strips") else editor.sequences


def strips_all(editor):
    return editor.strips_all if hasattr(editor, "strips_all") else editor.sequences_all


@pytest.fixture(scope="module")
def addon():
    """The add-on registered on an empty factory scene (import it into a test module)."""
    import ude_blender

    bpy.ops.wm.read_factory_settings(use_empty=True)
    ude_blender.register()
    yield ude_blender
    ude_blender.unregister()


@pytest.fixture
def fake(addon, monkeypatch):
    """A fresh empty scene whose Generate runs the stand-in pipeline; no job left running after."""
    from ude_blender import ops

    bpy.ops.wm.read_factory_settings(use_empty=True)
    wm = bpy.context.window_manager
    wm.ude_status.error = wm.ude_status.info = ""
    yield use_fake_pipeline(monkeypatch)
    ops.cancel()
    if ops.SESSION.stopping is not None:
        ops.SESSION.stopping.thread.join(5)
    if bpy.app.timers.is_registered(ops._drain):
        bpy.app.timers.unregister(ops._drain)


@pytest.fixture
def relay(addon):
    """The add-on's warnings relay in place for this test, as it is in Blender: pytest puts
    the process's warning hooks and filters back after each test, so a module-scoped
    registration done inside the first test does not last into the next."""
    from ude_blender.pure import worker
    import warnings

    outer, previous, filters = warnings.showwarning, worker.RELAY._previous, warnings.filters[:]
    if outer != worker.RELAY._show:
        worker.RELAY._previous = outer
        warnings.showwarning = worker.RELAY._show
    warnings.filterwarnings("always", category=worker.errors.UDEWarning)
    yield worker.RELAY
    warnings.showwarning, worker.RELAY._previous = outer, previous
    warnings.filters[:] = filters
    warnings._filters_mutated()


def drain(timeout=10.0):
    """Stand in for the add-on's timer (timers never fire in background mode)."""
    import time

    from ude_blender import ops

    end = time.time() + timeout
    while time.time() < end:
        if ops._drain() is None:
            return
        time.sleep(0.02)
    raise AssertionError("the job did not finish")


def run_timer(callback, timeout=30.0) -> list[float]:
    """Run a registered bpy.app.timers callback the way Blender's event loop does (the bpy
    module never fires timers): call it, wait the seconds it returns, until it returns None,
    then unregister it as Blender would. Returns how long each call took on this thread."""
    import time

    ticks = []
    end = time.monotonic() + timeout
    while bpy.app.timers.is_registered(callback):
        if time.monotonic() > end:
            raise AssertionError(f"{callback.__name__} still running after {timeout} s")
        t0 = time.perf_counter()
        interval = callback()
        ticks.append(time.perf_counter() - t0)
        if interval is None:
            bpy.app.timers.unregister(callback)
            break
        time.sleep(interval)
    return ticks


def segment_frames(seg) -> int:
    if seg.kind == "text":
        return max(4, int(round(seg.seconds * 20 / 4)) * 4)
    import soundfile

    end = seg.end if seg.end is not None else soundfile.info(seg.path).duration
    frames = int(math.floor((end - (seg.start or 0.0)) * 20 / 4 + 1e-9)) * 4
    if frames < 4:
        raise UDEError(f"{seg.path}: audio segment shorter than 0.2 s")
    return frames


def smooth_motion(frames: int, seed: int = 0, amplitude: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / 20.0
    freq = rng.uniform(0.2, 1.2, size=(1, 24, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, 24, 3))
    poses = amplitude * np.sin(2 * np.pi * freq * t + phase)
    trans = np.zeros((frames, 3))
    trans[:, 1] = pelvis_height() + 0.03 * np.sin(np.arange(frames) / 5.0)
    trans[:, 2] = np.arange(frames) * 0.02  # walking forward, 0.4 m/s
    return poses, trans


MODEL = {"name": "stand-in", "config": "default", "version": "sha256:0123456789abcdef", "licence": "CC BY-NC 4.0"}


class FakePipeline:
    def __init__(self, delay: float = 0.0):
        self.delay = delay
        self.calls = []
        self.regenerated = []

    def generate(self, segments, options, progress=None, cancel=None):
        import time

        self.calls.append((list(segments), options))
        lengths = [segment_frames(s) for s in segments]
        motions = []
        for k in range(options.samples):
            for step in range(10):
                if cancel is not None and cancel():
                    raise Cancelled()
                if progress is not None:
                    progress("sampling tokens", step / 10)
                end = time.monotonic() + self.delay / 10
                while time.monotonic() < end:  # like the engine: check for Cancel often
                    time.sleep(0.02)
                    if cancel is not None and cancel():
                        raise Cancelled()
            tokens = np.full(sum(lengths) // 4, options.seed + k, dtype=np.int64)
            motions.append(self._motion(segments, lengths, tokens, options, k))
        return motions

    def regenerate(self, previous_tokens, segments, index, options, seed=None, progress=None, cancel=None, *,
                   previous_segments=None, take=0):
        """As the engine's: the tokens before segment `index` kept, the rest drawn anew."""
        self.regenerated.append((list(previous_tokens), list(segments), index, options, seed,
                                 list(previous_segments or segments), take))
        lengths = [segment_frames(s) for s in segments]
        keep = sum(lengths[:index]) // 4
        new_seed = options.seed + 1000 if seed is None else seed
        tokens = np.concatenate([np.asarray(previous_tokens[:keep], dtype=np.int64),
                                 np.full(sum(lengths) // 4 - keep, new_seed, dtype=np.int64)])
        if progress is not None:
            progress("sampling tokens", 0.5)
        if seed is not None:
            segments = list(segments)
            segments[index] = replace(segments[index], seed=seed)
        return self._motion(segments, lengths, tokens, options, take, index)

    @staticmethod
    def _motion(segments, lengths, tokens, options, take=0, regenerated=None):
        """Each token's 4 frames come from the smooth motion of the seed it holds: so a
        chain's frames before a regenerated segment are exactly the earlier take's."""
        poses, trans = np.zeros((sum(lengths), 24, 3)), np.zeros((sum(lengths), 3))
        frame_seed = np.repeat(tokens, 4)
        for seed in np.unique(tokens):
            p, t = smooth_motion(sum(lengths), seed=int(seed))
            poses[frame_seed == seed], trans[frame_seed == seed] = p[frame_seed == seed], t[frame_seed == seed]
        starts = np.cumsum([0] + lengths)
        segs = np.array([[starts[i], starts[i + 1], 0 if s.kind == "text" else 1] for i, s in enumerate(segments)])
        m = Motion(20.0, trans, poses, tokens=tokens, segments=segs, texts=[s.prompt for s in segments])
        plans = [SegmentPlan(s, s.seed if s.seed is not None else segment_seed(options.seed, i), n, n // 4,
                             s.start or 0.0, (s.end or 0.0)) for i, (s, n) in enumerate(zip(segments, lengths))]
        m.provenance = provenance_record(MODEL, plans, options, take, fps=20.0, regenerated=regenerated)
        return m


class Cancelled(UDEError):
    """As the engine's pipeline.Cancelled."""


def use_fake_pipeline(monkeypatch, delay: float = 0.0) -> FakePipeline:
    from ude_blender.pure import engine

    fake = FakePipeline(delay)
    engine.forget_pipelines()
    monkeypatch.setattr(engine, "load_pipeline", lambda model_dir=None: fake)
    return fake


# --- test rigs ------------------------------------------------------------------------

MIXAMO = {"Pelvis": "Hips", "Spine1": "Spine", "Spine2": "Spine1", "Spine3": "Spine2", "Neck": "Neck",
          "Head": "Head", "L_Hip": "LeftUpLeg", "L_Knee": "LeftLeg", "L_Ankle": "LeftFoot",
          "L_Foot": "LeftToeBase", "L_Collar": "LeftShoulder", "L_Shoulder": "LeftArm",
          "L_Elbow": "LeftForeArm", "L_Wrist": "LeftHand"}
MIXAMO.update({k.replace("L_", "R_"): v.replace("Left", "Right") for k, v in list(MIXAMO.items()) if k.startswith("L_")})


def mixamo_apose(prefix: str = "mixamorig:", name: str = "Mixamo", seed: int = 3):
    """A Mixamo-named armature as an FBX import leaves it: Y up inside, centimetres, the
    object turned 90 degrees about X and scaled 0.01; arms in an A-pose (45 degrees down),
    legs slightly apart, longer limbs than SMPL, and random bone rolls."""
    from ude_blender import blender_rig
    from ude_blender.pure import smpl_rig
    from ude_core.motion import rotations as rot
    from ude_core.motion.skeleton import PARENTS

    joints = smpl_rig.rest_joints() * 1.15  # Y up, metres
    down = {"L": rot.axis_angle_to_matrix(np.array([0, 0, -np.pi / 4])),
            "R": rot.axis_angle_to_matrix(np.array([0, 0, np.pi / 4]))}
    for side, chain in (("L", (16, 18, 20, 22)), ("R", (17, 19, 21, 23))):
        pivot = joints[chain[0]].copy()
        for j in chain[1:]:
            joints[j] = pivot + down[side] @ (joints[j] - pivot)
    spread = {"L": rot.axis_angle_to_matrix(np.array([0, 0, 0.08])),
              "R": rot.axis_angle_to_matrix(np.array([0, 0, -0.08]))}
    for side, chain in (("L", (1, 4, 7, 10)), ("R", (2, 5, 8, 11))):
        pivot = joints[chain[0]].copy()
        for j in chain[1:]:
            joints[j] = pivot + spread[side] @ (joints[j] - pivot)
    smpl_names = list(JOINT_NAMES)
    keep = [j for j, n in enumerate(smpl_names) if n in MIXAMO]
    heads = joints * 100.0  # centimetres, Y up: the armature space of an FBX import
    tails = []
    for j in keep:
        kids = [c for c in keep if PARENTS[c] == j]
        c = {0: 3, 9: 12}.get(j, kids[0] if kids else None)
        tails.append(heads[c] if c is not None else heads[j] + {15: (0, 20, 0), 10: (0, 0, 8), 11: (0, 0, 8),
                                                               20: (10, 0, 0), 21: (-10, 0, 0)}[j])
    parents = [keep.index(PARENTS[j]) if PARENTS[j] >= 0 else -1 for j in keep]
    rolls = np.random.default_rng(seed).uniform(-np.pi, np.pi, len(keep))
    names = [prefix + MIXAMO[smpl_names[j]] for j in keep]
    obj = blender_rig.build_armature(name, heads[keep], np.array(tails), names, parents,
                                     bpy.context.scene.collection, rolls=rolls)
    obj.rotation_euler = (np.pi / 2, 0, 0)
    obj.scale = (0.01, 0.01, 0.01)
    obj.location = (1.5, 0.5, 0)
    bpy.context.view_layer.update()
    return obj


def limb_errors(obj, bones: dict[str, str], motion, frames, times, skip=()) -> np.ndarray:
    """Angles (degrees) between each limb's world direction on the rig and on SMPL."""
    from ude_blender.pure import rig_retarget as retarget
    from ude_core.motion import rotations as rot
    from ude_core.motion.skeleton import Skeleton, forward_kinematics

    trans, poses = motion.sample_at(times)
    pos, _ = forward_kinematics(rot.axis_angle_to_matrix(poses), trans, Skeleton().offsets)
    C = retarget.Y_UP_TO_Z_UP
    pairs = []
    for j, name in enumerate(JOINT_NAMES):
        c = retarget.main_child(j)
        if c is not None and name in bones and JOINT_NAMES[c] in bones and name not in skip:
            pairs.append((j, c))
    out = []
    scene = bpy.context.scene
    for k, f in enumerate(frames):
        scene.frame_set(int(f))
        mw = np.array(obj.matrix_world)
        for j, c in pairs:
            hj = mw @ np.r_[np.array(obj.pose.bones[bones[JOINT_NAMES[j]]].head), 1]
            hc = mw @ np.r_[np.array(obj.pose.bones[bones[JOINT_NAMES[c]]].head), 1]
            d = (hc - hj)[:3]
            s = C @ (pos[k, c] - pos[k, j])
            cos = d @ s / np.linalg.norm(d) / np.linalg.norm(s)
            out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.array(out)


def make_wav(path, seconds: float, sr: int = 22050, clicks=()):
    import soundfile

    y = 0.05 * np.sin(2 * np.pi * 220 * np.arange(int(seconds * sr)) / sr).astype(np.float32)
    for t in clicks:
        i = int(t * sr)
        y[i:i + 100] = 0.9
    soundfile.write(str(path), y, sr)
    return str(path)


# --- checks of the helpers themselves ---------------------------------------------------

def test_fake_pipeline_keeps_the_engine_contract(tmp_path):
    from ude_core.inference.job import Options, Segment

    wav = make_wav(tmp_path / "a.wav", 3.3)
    segs = [Segment("text", prompt="wave", seconds=2.0), Segment("audio", path=wav, start=0.5, end=2.95)]
    (m,) = FakePipeline().generate(segs, Options())
    assert m.fps == 20 and m.num_frames == 40 + 48
    assert m.segments.tolist() == [[0, 40, 0], [40, 88, 1]]

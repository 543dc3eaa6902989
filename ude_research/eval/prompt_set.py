"""A held-out prompt set, one physical measure per kind of motion, and the speed order.

The prompts were written apart from the training texts (without reading the data build's
templates or phrasings), the way animators type into a prompt box: bare commands
("bow", "kick!"), third-person sentences with varied subjects, synonyms, body-part
wording, and a few typos. They test whether the model follows wording it never saw.

Each kind has a measure on SMPL-24 world joints (T, 24, 3) in metres at `fps`, Y up,
that returns (passed, value). The measures turn the clip so its first frame faces +Z
and start over the origin on the floor plane (heights are kept), so they also read real
clips that are not canonical.

Sides: in `ude_core.motion.skeleton` the world frame is "+Z forward, +X to the body's
left", and in its rest pose L_Wrist is at x = +0.72 m, R_Wrist at x = -0.72 m (pelvis
x = 0): +X is the body's LEFT. The body's left-right axis is L_Hip - R_Hip, and its
facing is that axis crossed with up: (+X) x (+Y) = +Z. Heading = atan2(facing_x, facing_z)
grows when the facing swings from +Z towards +X, i.e. towards the body's left: a left turn
is a positive rotation about +Y.

Pure numpy functions; nothing here loads a model or data.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np

# --- the prompts ----------------------------------------------------------------------------

PROMPTS: dict[str, tuple[str, ...]] = {
    "walk": (
        "walk", "walk forward", "he walks forward", "a woman walks across the room",
        "my character walks ahead at a normal pace", "an old man walks down the street",
        "a soldier marches forward", "someone takes a few steps forward",
        "she is walking towards the camera", "character walking, normal speed",
        "walk straight ahead", "a girl wlaks forward casually",
        "a man goes for a walk, moving forward steadily",
    ),
    "stroll": (
        "stroll", "she strolls slowly through the park", "a man ambles along", "slow walk",
        "walk very slowly", "an old woman shuffles forward slowly",
        "my character wanders along at a leisurely pace", "a tired man drags himself forward slowly",
        "someone saunters across the street", "he walks slowly, taking his time",
        "a few lazy steps forward, very slow", "stroling slowly forward",
        "a person meanders slowly ahead",
    ),
    "jog": (
        "jog", "he jogs forward", "a woman jogging at an easy pace", "light jog",
        "a runner jogs along the track", "jog forward at a steady pace", "someone trots forward",
        "an athlete warms up with a slow jog", "she is jogging", "a man goes jogging down the road",
        "joging forward", "the soldier jogs ahead", "my character jogs across the yard",
    ),
    "run": (
        "run", "run!", "he runs forward", "a woman runs fast", "my character is running",
        "someone runs across the field", "a kid runs ahead", "running forward",
        "a man runs after a bus", "the soldier runs toward the enemy", "she rusn forward quickly",
        "an athlete runs at full stride",
    ),
    "sprint": (
        "sprint", "sprint!", "he sprints as fast as he can", "a sprinter dashes down the track",
        "dash forward", "my character sprints at top speed", "a woman bolts forward at full speed",
        "someone races forward flat out", "run as fast as possible", "a soldier dashes for cover",
        "sprnt forward at max speed", "the athlete explodes off the line and sprints",
    ),
    "walk_backwards": (
        "walk backwards", "walk back", "he walks backward", "a woman steps back slowly",
        "my character backs away", "someone retreats, walking backwards", "move backwards",
        "a soldier walks backwards while keeping his eyes forward", "she takes several steps back",
        "an old man shuffles backward", "walking backwards carefully", "back up a few steps",
        "walk bakwards",
    ),
    "turn_left": (
        "turn left", "walk and turn left", "he walks forward then turns to the left",
        "a woman walks in a curve to the left", "my character turns left while walking",
        "someone makes a left turn", "walk around a corner to the left", "she walks and veers left",
        "a soldier marches and turns left", "walking, curving towards the left", "take a left turn",
        "an old man walks and trns left",
    ),
    "turn_right": (
        "turn right", "walk and turn right", "he walks a bit then turns right",
        "a woman walks in an arc to the right", "my character turns to the right as he walks",
        "someone makes a right turn", "walk around the corner to the right",
        "she veers right while walking", "the soldier turns right and keeps marching",
        "walking and curving right", "hang a right", "a man walks forward and trun right",
    ),
    "bow": (
        "bow", "bow!", "he bows", "a man bows politely", "she takes a bow", "my character bows deeply",
        "an old man bends his head and upper body forward in a bow", "a butler bows to the guests",
        "a performer bows to the audience", "bend forward at the waist in a bow",
        "someone gives a respectful bow", "the samurai bows", "bwo deeply",
    ),
    "kick": (
        "kick", "kick!", "he kicks", "a fighter kicks forward", "she kicks a ball",
        "my character does a high kick", "a karate kick with the right leg",
        "someone kicks with the left foot", "a soldier kicks the door open", "front kick",
        "a martial artist throws a roundhouse kick", "kick the air with one leg", "kcik hard",
    ),
    "wave_left": (
        "wave with left hand", "wave left hand", "he waves his left hand",
        "a woman waves hello with her left hand", "my character waves goodbye with the left hand",
        "someone raises the left hand and waves", "an old man waves with his left arm",
        "wave your left hand at a friend", "she waves to someone using her left hand",
        "the kid waves his left hand excitedly", "left hand wave", "waves with the lefft hand",
    ),
    "wave_right": (
        "wave with right hand", "wave right hand", "he waves his right hand",
        "a girl waves hi with her right hand", "my character waves bye with the right hand",
        "someone lifts the right hand and waves it", "an old woman waves her right arm",
        "wave the right hand to say goodbye", "he greets a friend, waving with his right hand",
        "the soldier gives a quick wave with his right hand", "right hand wave",
        "wave with the rigth hand",
    ),
    "wave_both": (
        "wave both hands", "wave with both hands", "he waves both arms above his head",
        "a woman waves goodbye with both hands", "my character waves both hands excitedly",
        "someone waves both arms to get attention", "two-handed wave",
        "a child waves with both hands", "she waves both of her hands in the air",
        "a fan waves both arms at the stage", "wave with two hands", "an old man waves both hnads",
    ),
    "raise_left": (
        "raise left hand", "raise your left arm", "he raises his left hand",
        "a student raises her left hand to answer", "my character lifts the left arm up",
        "someone puts the left hand up", "left hand up", "an old man raises his left hand high",
        "she holds her left arm up above her head", "the soldier raises his left hand",
        "lift the left hand over the head", "raise the lfet hand",
    ),
    "raise_right": (
        "raise right hand", "raise your right arm", "she raises her right hand",
        "a boy raises his right hand to ask a question", "my character lifts the right arm up high",
        "someone puts the right hand up", "right hand up", "an old woman raises her right hand",
        "he holds his right arm straight up", "the witness raises his right hand to swear",
        "lift the right hand above the head", "raise the rihgt arm",
    ),
    "raise_both": (
        "raise both hands", "hands up!", "he raises both arms", "a woman lifts both arms above her head",
        "my character puts both hands up", "someone raises both hands in the air", "both arms up",
        "a fan throws both arms up in victory", "surrender with both hands up",
        "an old man raises both hands slowly", "she stretches both arms up high",
        "raise boht hands",
    ),
    "punch": (
        "punch", "punch!", "he punches forward", "a boxer throws a jab",
        "my character punches with the right fist", "someone punches the air",
        "she throws a straight punch", "a soldier punches forward", "a boxer throws a combination of punches",
        "punch straight ahead with the left fist", "an angry man punches at someone", "puch forward hard",
    ),
    "jump": (
        "jump", "jump!", "he jumps", "a kid jumps up and down", "my character jumps in place",
        "someone jumps forward", "she hops on both feet", "a basketball player jumps to shoot",
        "jump as high as you can", "a man leaps into the air", "an athlete does a vertical jump",
        "jupm up",
    ),
    "crouch": (
        "crouch", "crouch down", "squat", "he squats down", "a woman crouches low",
        "my character ducks down", "someone crouches to pick something up",
        "a soldier crouches behind cover", "do a deep squat", "she bends her knees and squats down",
        "an old man slowly squats", "crounch down low",
    ),
    "dance": (
        "dance", "dance!", "he dances", "a woman dances happily", "my character dances to the music",
        "someone dances energetically", "a dancer performs a short routine", "she grooves to the beat",
        "a man does a funky dance", "a girl dances joyfully, moving her arms and hips",
        "do a little dance", "a dancer spins and sways", "dancing wildly", "danse with energy",
    ),
}

# --- thresholds -----------------------------------------------------------------------------
# Speeds: mean horizontal pelvis speed (m/s). Bands from the issue; they overlap on purpose
# (a brisk stroll or a slow jog is still fair), and the speed order below checks the ranking.
WALK_SPEED = (0.8, 1.6)
STROLL_SPEED = (0.3, 1.2)
JOG_SPEED = (1.6, 3.0)
RUN_MIN_SPEED = 2.2
SPRINT_MIN_SPEED = 2.8
BACKWARDS_MAX_TRAVEL = -0.3  # m along the start facing: the same line behaviour_check draws
TURN_MIN_DEG = 45.0  # net heading change in the named direction
TURN_AVERAGE_S = 0.25  # heading averaged over this much at each end: the hips sway ~10 deg a step
BOW_MIN_HEAD_DROP = 0.10  # m the head goes below its start height
BOW_MAX_PELVIS_TRAVEL = 0.5  # m the pelvis may move over the floor (a bow stays in place)
KICK_MIN_ANKLE = 0.5  # m above the floor; a walking ankle stays under ~0.25 m
# A raised wrist must be clearly above its shoulder: in the T-pose the wrist is 3 mm below
# the shoulder, and arms held out sideways must not count as raised.
RAISE_MARGIN = 0.05  # m
JUMP_MIN_FEET = 0.10  # m both feet above their own floor at one frame
JUMP_MIN_PELVIS_RISE = 0.15  # m the pelvis rises above its start
CROUCH_MIN_DROP = 0.25  # m the pelvis drops below its start
PUNCH_MIN_REACH = 0.40  # m a wrist ahead of its shoulder along the body's facing; arm ~0.52 m,
# an arm swinging in a walk reaches ~0.2-0.3 m
DANCE_MAX_TRAVEL_PER_S = 0.75  # 3 m in 4 s, as the farthest the pelvis may get from its start
# Mean joint speed relative to the pelvis (m/s), measured on converted real clips: people
# standing and gesturing (Bandai bow, guide, call, respond, raise-up-*: means 0.05-0.22 a
# clip; waving one hand ~0.2) against real dancing in 4 s windows (Bandai dance-short:
# median 0.86; CMU 05_02 "expressive arms, pirouette": median 0.58). 0.40 lies between the
# two. A walk moves the limbs as much (~0.6) but fails the travel limit above.
DANCE_MIN_LIMB_SPEED = 0.40

# SMPL-24 indices (ude_core.motion.skeleton.JOINT_NAMES; kept here so this module is numpy only)
PELVIS, L_HIP, R_HIP, HEAD = 0, 1, 2, 15
L_ANKLE, R_ANKLE, L_FOOT, R_FOOT = 7, 8, 10, 11
L_SHOULDER, R_SHOULDER, L_WRIST, R_WRIST = 16, 17, 20, 21
FOOT_JOINTS = (L_ANKLE, R_ANKLE, L_FOOT, R_FOOT)

Measure = Callable[[np.ndarray, float], "tuple[bool, float]"]


# --- helpers --------------------------------------------------------------------------------

def _check(joints) -> np.ndarray:
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (24, 3) or len(j) < 1:
        raise ValueError(f"joints must have shape (T, 24, 3), got {j.shape}")
    if not np.isfinite(j).all():
        raise ValueError("joints contain NaN or infinite values")
    return j


def facing(joints) -> np.ndarray:
    """(T, 2) unit facing (x, z) per frame from the hips' left-right axis: across x up."""
    j = np.asarray(joints, dtype=np.float64)
    across = j[:, L_HIP] - j[:, R_HIP]  # towards the body's left (+X at rest)
    f = np.stack([-across[:, 2], across[:, 0]], axis=1)  # (across x up) in the floor plane
    return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-9)


def face_start(joints) -> np.ndarray:
    """Turn about +Y so frame 0 faces +Z and move the pelvis's start over the origin;
    heights are kept (the floor stays where it was)."""
    j = _check(joints)
    fx, fz = facing(j[:1])[0]
    yaw = np.arctan2(fx, fz)  # the start heading; turn by -yaw
    c, s = np.cos(-yaw), np.sin(-yaw)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # rotation about +Y by -yaw
    start = j[0, PELVIS] * np.array([1.0, 0.0, 1.0])
    return (j - start) @ turn.T


def heading(joints) -> np.ndarray:
    """Unwrapped heading per frame in radians; grows with a turn to the body's left."""
    f = facing(joints)
    return np.unwrap(np.arctan2(f[:, 0], f[:, 1]))


def heading_change_deg(joints, fps: float) -> float:
    """Net heading change (degrees, + = left) between the two ends, each averaged over
    TURN_AVERAGE_S so a walk's hip sway does not count."""
    h = heading(_check(joints))
    k = max(1, min(len(h) // 2, int(round(TURN_AVERAGE_S * fps))))
    return float(np.degrees(h[-k:].mean() - h[:k].mean()))


def root_speed(joints, fps: float) -> float:
    """Mean horizontal pelvis speed (m/s), as behaviour_check measures it."""
    p = _check(joints)[:, PELVIS][:, [0, 2]]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).mean() * fps) if len(p) > 1 else 0.0


def limb_speed(joints, fps: float) -> float:
    """Mean joint speed relative to the pelvis (m/s): how much the body moves, not travels."""
    j = _check(joints)
    local = j - j[:, PELVIS:PELVIS + 1]
    return float(np.linalg.norm(np.diff(local, axis=0), axis=2).mean() * fps) if len(j) > 1 else 0.0


def _pelvis_reach(j: np.ndarray) -> float:
    """Farthest horizontal distance of the pelvis from its start (m)."""
    d = j[:, PELVIS, [0, 2]] - j[:1, PELVIS, [0, 2]]
    return float(np.linalg.norm(d, axis=1).max())


def _in(value: float, band: tuple[float, float]) -> bool:
    return band[0] <= value <= band[1]


# --- the measures (joints (T, 24, 3) metres, fps) -> (passed, value) --------------------------

def speed_band(band: tuple[float, float]) -> Measure:
    def measure(joints, fps):
        v = root_speed(joints, fps)
        return _in(v, band), v
    return measure


def speed_above(minimum: float) -> Measure:
    def measure(joints, fps):
        v = root_speed(joints, fps)
        return v > minimum, v
    return measure


def walk_backwards(joints, fps):
    """Net pelvis travel along the start facing (m); negative = backwards."""
    j = face_start(joints)
    v = float(j[-1, PELVIS, 2] - j[0, PELVIS, 2])
    return v < BACKWARDS_MAX_TRAVEL, v


def turn(direction: str) -> Measure:
    sign = {"left": 1.0, "right": -1.0}[direction]

    def measure(joints, fps):
        v = sign * heading_change_deg(joints, fps)  # degrees turned in the named direction
        return v >= TURN_MIN_DEG, v
    return measure


def bow(joints, fps):
    """Head drop below its start (m), with the pelvis staying in place."""
    j = face_start(joints)
    drop = float(j[0, HEAD, 1] - j[:, HEAD, 1].min())
    return drop >= BOW_MIN_HEAD_DROP and _pelvis_reach(j) < BOW_MAX_PELVIS_TRAVEL, drop


def kick(joints, fps):
    """Highest ankle above the floor (m); the floor is the clip's lowest foot joint."""
    j = _check(joints)
    floor = j[:, FOOT_JOINTS, 1].min()
    v = float(j[:, [L_ANKLE, R_ANKLE], 1].max() - floor)
    return v >= KICK_MIN_ANKLE, v


def hand_raised(side: str) -> Measure:
    """Highest wrist over its own shoulder (m) for `side` ("left", "right" or "both": the
    lower of the two wrists at each frame, so both must be up at one frame)."""
    pairs = {"left": [(L_WRIST, L_SHOULDER)], "right": [(R_WRIST, R_SHOULDER)],
             "both": [(L_WRIST, L_SHOULDER), (R_WRIST, R_SHOULDER)]}[side]

    def measure(joints, fps):
        j = _check(joints)
        over = np.min([j[:, w, 1] - j[:, s, 1] for w, s in pairs], axis=0)
        v = float(over.max())
        return v > RAISE_MARGIN, v
    return measure


def jump(joints, fps):
    """Highest clearance of both feet at once (m), each foot over its own floor (its
    lowest point in the clip); also passes when the pelvis rises JUMP_MIN_PELVIS_RISE."""
    j = _check(joints)
    left = j[:, [L_ANKLE, L_FOOT], 1].min(axis=1)
    right = j[:, [R_ANKLE, R_FOOT], 1].min(axis=1)
    both = float(np.minimum(left - left.min(), right - right.min()).max())
    rise = float(j[:, PELVIS, 1].max() - j[0, PELVIS, 1])
    return both >= JUMP_MIN_FEET or rise >= JUMP_MIN_PELVIS_RISE, both


def crouch(joints, fps):
    """Pelvis drop below its start height (m)."""
    j = _check(joints)
    v = float(j[0, PELVIS, 1] - j[:, PELVIS, 1].min())
    return v >= CROUCH_MIN_DROP, v


def punch(joints, fps):
    """Farthest a wrist gets ahead of its shoulder along the body's facing at that frame (m)."""
    j = face_start(joints)
    f = facing(j)  # (T, 2) x, z
    reach = [((j[:, w][:, [0, 2]] - j[:, s][:, [0, 2]]) * f).sum(1)
             for w, s in ((L_WRIST, L_SHOULDER), (R_WRIST, R_SHOULDER))]
    v = float(np.max(reach))
    return v >= PUNCH_MIN_REACH, v


def dance(joints, fps):
    """Mean joint speed relative to the pelvis (m/s), with the pelvis staying within
    DANCE_MAX_TRAVEL_PER_S x duration of its start."""
    j = _check(joints)
    v = limb_speed(j, fps)
    seconds = max(len(j) - 1, 1) / fps
    return v >= DANCE_MIN_LIMB_SPEED and _pelvis_reach(j) < DANCE_MAX_TRAVEL_PER_S * seconds, v


MEASURES: dict[str, Measure] = {
    "walk": speed_band(WALK_SPEED),
    "stroll": speed_band(STROLL_SPEED),
    "jog": speed_band(JOG_SPEED),
    "run": speed_above(RUN_MIN_SPEED),
    "sprint": speed_above(SPRINT_MIN_SPEED),
    "walk_backwards": walk_backwards,
    "turn_left": turn("left"),
    "turn_right": turn("right"),
    "bow": bow,
    "kick": kick,
    "wave_left": hand_raised("left"),
    "wave_right": hand_raised("right"),
    "wave_both": hand_raised("both"),
    "raise_left": hand_raised("left"),
    "raise_right": hand_raised("right"),
    "raise_both": hand_raised("both"),
    "punch": punch,
    "jump": jump,
    "crouch": crouch,
    "dance": dance,
}

# What each measure's value is, for the report
UNITS: dict[str, str] = {
    **{k: "root speed m/s" for k in ("walk", "stroll", "jog", "run", "sprint")},
    "walk_backwards": "forward travel m", "turn_left": "left turn deg", "turn_right": "right turn deg",
    "bow": "head drop m", "kick": "ankle height m",
    **{k: "wrist over shoulder m" for k in ("wave_left", "wave_right", "wave_both",
                                              "raise_left", "raise_right", "raise_both")},
    "punch": "wrist reach m", "jump": "both-feet clearance m", "crouch": "pelvis drop m",
    "dance": "joint speed m/s",
}

# --- the speed order ------------------------------------------------------------------------

SPEED_ORDER = ("stroll", "walk", "jog", "run", "sprint")


def speed_order_share(speeds: Mapping[str, Sequence[float]], order: Sequence[str] = SPEED_ORDER) -> float:
    """Share of (slower-kind sample, faster-kind sample) pairs, over every pair of kinds
    in `order` (not only neighbours), in which the faster kind's sample is faster; a tie
    counts half (the rank statistic behind a ROC AUC). Kinds missing or empty are
    skipped; NaN when no pair is left."""
    kinds = [k for k in order if len(speeds.get(k, ())) > 0]
    wins = total = 0.0
    for i, slow in enumerate(kinds):
        a = np.asarray(speeds[slow], dtype=np.float64)
        for fast in kinds[i + 1:]:
            b = np.asarray(speeds[fast], dtype=np.float64)
            diff = b[None, :] - a[:, None]
            wins += float((diff > 0).sum() + 0.5 * (diff == 0).sum())
            total += diff.size
    return wins / total if total else float("nan")


# --- what the evaluator must read back ------------------------------------------------------
# Bandai content labels that count as the kind (None: no Bandai label for it). "bye",
# "byebye" and "respond" are how Bandai's set 1 waves and raises hands, so they count.
# sprint accepts "run" as well as "dash": the evaluator learnt from texts, and a dash is a
# run in most of them; the speed measure and the speed order are what separate a sprint
# from a run, and a strict "dash" read would mostly test the evaluator, not the model.
EVALUATOR_KIND: dict[str, tuple[str, ...] | None] = {
    "walk": ("walk",),
    "stroll": ("walk",),
    "jog": ("run",),
    "run": ("run",),
    "sprint": ("dash", "run"),
    "walk_backwards": ("walk-back",),
    "turn_left": ("walk-turn-left", "walk-left"),
    "turn_right": ("walk-turn-right", "walk-right"),
    "bow": ("bow",),
    "kick": ("kick",),
    "wave_left": ("wave-left-hand", "bye"),
    "wave_right": ("wave-right-hand", "bye"),
    "wave_both": ("wave-both-hands", "byebye"),
    "raise_left": ("raise-up-left-hand", "respond"),
    "raise_right": ("raise-up-right-hand", "respond"),
    "raise_both": ("raise-up-both-hands", "respond"),
    "punch": ("punch",),
    "dance": ("dance-long", "dance-short"),
    "jump": None,
    "crouch": None,
}

# Real test clips that do the kind, to run the measures on (the yardstick). Narrower than
# EVALUATOR_KIND where a label does not say the thing measured: "bye" does not say which
# hand, "respond" not how many, "walk-left" walks diagonally without turning. Bandai
# labels by "content"; CMU clips have none, so jump and crouch match words of their
# description (`REAL_WORDS`).
REAL_CONTENT: dict[str, tuple[str, ...]] = {
    "walk": ("walk",), "stroll": ("walk",), "jog": ("run",), "run": ("run",), "sprint": ("dash",),
    "walk_backwards": ("walk-back",), "turn_left": ("walk-turn-left",),
    "turn_right": ("walk-turn-right",), "bow": ("bow",), "kick": ("kick",), "punch": ("punch",),
    "wave_left": ("wave-left-hand",), "wave_right": ("wave-right-hand",),
    "wave_both": ("wave-both-hands",), "raise_left": ("raise-up-left-hand",),
    "raise_right": ("raise-up-right-hand",), "raise_both": ("raise-up-both-hands",),
    "dance": ("dance-long", "dance-short"),
}
REAL_WORDS: dict[str, tuple[str, ...]] = {"jump": ("jump", "hop", "leap"), "crouch": ("squat", "crouch")}
# A stroll is a slow walk: only the Bandai walk styles whose walks are slow (median pelvis
# speed of their clips in the build: sad 0.51, old 0.69, proud 0.72, elderly 0.79,
# not-confident 0.93 m/s, against 1.1-1.5 for normal, active, youthful...).
REAL_STYLES: dict[str, tuple[str, ...]] = {"stroll": ("sad", "old", "proud", "elderly", "not-confident")}


def real_kind_matches(kind: str, content: str | None, description: str | None = None,
                      style: str | None = None) -> bool:
    """Whether a real clip with this content label and style (or CMU description) does `kind`."""
    if content and content in REAL_CONTENT.get(kind, ()):
        return kind not in REAL_STYLES or style in REAL_STYLES[kind]
    d = (description or "").lower()
    return bool(d) and any(w in d for w in REAL_WORDS.get(kind, ()))

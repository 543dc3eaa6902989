"""Descriptions computed from what a clip's body actually does.

The labels of a clip ("walk", "kick") say what the actor was asked to do; these texts
say how fast, which way, with which limb and for how long, measured on the motion, so
words such as "slowly", "backwards", "turns left" or "with the right leg" are grounded
in the data. `motion_facts` measures, `describe_facts` / `describe_motion` write.

Conventions (those of `ude_core.motion.skeleton`, checked on real mirrored clips): Y is
up, a canonical clip starts facing +Z, and +X is the body's LEFT: the L_Wrist joint of
the rest skeleton is at x = +0.72 m from the pelvis, and on every converted Bandai/CMU
clip tried the left hip, shoulder and wrist have x > pelvis x in frame 0 (and < after
`Motion.mirror()`, which swaps them). A heading that turns from +Z towards +X is a turn
to the LEFT: a positive rotation about +Y (right-hand rule), counter-clockwise seen
from above; Bandai's walk-turn-left clips measure turn > 0, walk-turn-right < 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ude_core.motion.skeleton import FOOT_JOINTS, MIRROR, Skeleton

PELVIS, L_HIP, R_HIP, NECK, HEAD = 0, 1, 2, 12, 15
L_ANKLE, R_ANKLE, L_SHOULDER, R_SHOULDER, L_WRIST, R_WRIST = 7, 8, 16, 17, 20, 21

SMOOTH_S = 0.25  # root and heading averaged over a quarter second: removes the step-to-step sway
END_S = 0.25  # the heading at each end is the mean over this long (the shoulders swing)
AIR = 0.05  # m: both feet this far above the floor count as off the ground
MAX_FLIGHT_S = 1.0  # a longer spell off the floor is climbing or sitting on something, not a jump

# --- thresholds for the words ------------------------------------------------------------
# Calibrated by measuring 48 Bandai clips (walk, walk-back, walk-left/right, walk-turn-left/
# right, run, dash, bow, bye, guide, punch, kick, slash, dance-short, wave and raise-up hands,
# several styles) and 22 CMU clips (walks, slow / brisk walks, run, jumps, dances, basketball,
# playground), converted by ude_research.data.convert.convert_clip; each comment gives the
# ranges measured on either side. The speed classes follow the brief (slow < 0.8 < walk <
# 1.6 < jog < 2.6 < run); the data agree with the walk / run labels at those bounds.
CREEP = 0.25  # m/s mean root speed; slower, a clip goes nowhere whatever its travel (dances
#   drifting 1.3-1.8 m in 10 s measure 0.19-0.23; the slowest real walk 0.75)
STILL_SPEED = 0.3  # m/s; below, a clip that goes nowhere "stands"; bows, waves, raised hands
#   measure 0.01-0.12, in-place punches / slashes / kicks / dances 0.22-0.46 ("moves around")
STILL_TRAVEL = 0.5  # m start -> end; in-place clips travel <= 0.42, the shortest walk 1.2
SLOW = 0.8  # m/s; Bandai elderly walk 0.75, walk-back musical 0.81, CMU "slow walk" 0.91
WALK = 1.6  # m/s; Bandai / CMU walks 0.9-1.46 (active styles 1.45), CMU brisk walk 1.69
JOG = 2.6  # m/s; Bandai run (several styles) 2.40-2.50, dash proud 2.59, CMU run/jog 2.41
SPRINT = 4.0  # m/s; Bandai run 3.26-3.63, CMU run 3.24, Bandai dash 3.96 (a 0.65 s start)
TURN = 45.0  # degrees net; straight walks / runs / dashes within +-23, walk-turn clips +-100
TURN_AROUND = 150.0  # "turns around"; above 300 "all the way around" (spins measure 330-1450)
CROUCH = 0.25  # m pelvis drop; walks <= 0.07, runs <= 0.14, jumps' take-off 0.19-0.33,
#   bend over / sit / climb 0.46-0.72
JUMP = 0.14  # m feet and pelvis both up; runs' flight <= 0.09, jumps 0.18-0.41, dance jetes 0.22-0.40
LEAN = 15.0  # degrees mean; walks / runs <= 13.4 (elderly 11.8), basketball dribbles 17.9-34,
#   dash start 35, bend over 32.6 (a bow, 15.5, is called a bow instead)
LEAN_BACK = -10.0  # uncalibrated: no clip tried leans back on average (the lowest is -3.8)
BOW = 0.15  # m head drop towards the pelvis; bows 0.17-0.19, kicks 0.13, walks / runs / waves <= 0.07
HAND_UP = 0.0  # m wrist above the head joint; raise / wave clips 0.02-0.41 (the elderly
#   raise-both-hands only -0.05), punches / guide / bye <= 0.04, swords held overhead 0.16-0.27
KICK = 0.45  # m ankle above the other; kicks / raised legs 0.93-1.54, punches / slashes <= 0.15,
#   walks <= 0.17, runs up to 0.53 (so kicks are only told below WALK speed)
ARM_ACTIVE = 0.3  # m/s mean wrist speed (body frame); idle arms in place <= 0.23, used 0.31-1.97
SIDE_RATIO = 1.8  # in place, one arm this many times the other is that arm (punches 2-4x)


@dataclass(frozen=True)
class MotionFacts:
    seconds: float
    speed: float  # mean horizontal root speed (smoothed over SMOOTH_S), m/s
    travel: float  # straight-line horizontal distance start -> end, m
    forward: float  # travel along the initial facing (+Z once canonical), m (negative = backwards)
    sideways: float  # travel along the initial left (+X once canonical), m (positive = to the left)
    turn: float  # net heading change, degrees, positive = turned left (counter-clockwise from above)
    crouch: float  # max drop of the pelvis below its standing height, m
    jump: float  # m: max height of both feet and the pelvis above their ground level, in a
    #   spell off the floor shorter than MAX_FLIGHT_S (a height, not an air time)
    lean: float  # mean forward tilt of pelvis->neck against the rest pose, degrees (positive = forward)
    hand_raise: tuple[float, float]  # (left, right) max wrist height above the head joint, m
    kick: tuple[float, float]  # (left, right) max ankle height above the other ankle, m
    head_drop: float  # max drop of the head relative to the pelvis below its most upright, m (a bow)
    arm_activity: tuple[float, float]  # (left, right) mean wrist speed relative to the pelvis in
    #   the body's heading frame (turning alone does not move the arms), m/s
    leg_activity: float  # mean ankle speed relative to the pelvis, body frame, both legs, m/s
    path_forward: float = 0.0  # travel along the body's own facing frame by frame, m (a curved
    #   walk stays forward: the words' direction comes from these two)
    path_sideways: float = 0.0  # the same along the body's own left, m
    turn_at: float = 0.5  # share of the clip gone when half the net turn is done ("walks, then turns")


def _smooth(x: np.ndarray, seconds: float, fps: float) -> np.ndarray:
    """Centred moving average along axis 0 with edge padding (no shrinking of the ends)."""
    w = int(round(seconds * fps)) // 2
    if w < 1 or len(x) < 3:
        return x
    w = min(w, (len(x) - 1) // 2)
    pad = np.concatenate([np.repeat(x[:1], w, 0), x, np.repeat(x[-1:], w, 0)])
    c = np.cumsum(np.concatenate([np.zeros_like(x[:1]), pad]), axis=0)
    return (c[2 * w + 1:] - c[:-2 * w - 1]) / (2 * w + 1)


def _heading(j: np.ndarray) -> np.ndarray:
    """Yaw (radians) of the body per frame, 0 facing +Z, positive turned towards +X (left),
    unwrapped (a spin keeps counting). `across` points from the right side to the left (as
    in Motion.canonicalize); the facing is across x up = (-az, 0, ax). Frame-to-frame
    steps are signed angles atan2(cross, dot), odd under mirroring bit for bit (np.unwrap's
    modulo is not), so a mirrored clip measures exactly the opposite turn."""
    across = (j[:, L_HIP] - j[:, R_HIP] + j[:, L_SHOULDER] - j[:, R_SHOULDER])[:, [0, 2]]
    a, b = across[:-1], across[1:]
    # a turn to the left (towards +X) carries across from +X towards -Z: cross = ax*bz - az*bx < 0
    step = np.arctan2(-(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), (a * b).sum(axis=1))
    start = np.arctan2(-across[0, 1], across[0, 0])
    return start + np.concatenate([[0.0], np.cumsum(step)])


def _to_body(v: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotate world vectors (T, ..., 3) by -yaw about Y: into the frame facing +Z."""
    c, s = np.cos(yaw), np.sin(yaw)
    while c.ndim < v.ndim - 1:
        c, s = c[..., None], s[..., None]
    x, z = v[..., 0], v[..., 2]
    return np.stack([x * c - z * s, v[..., 1], x * s + z * c], axis=-1)


_SYMMETRIC: list[Skeleton] = []


def symmetric_skeleton() -> Skeleton:
    """The mean SMPL skeleton made exactly left/right symmetric (its sides differ by up to
    1 cm). Measured on it, a mirrored motion gives bit-for-bit mirrored joints, so its facts
    and texts are exactly the mirrored ones even next to a threshold."""
    if not _SYMMETRIC:
        off = Skeleton().offsets.copy()
        flip = np.array([-1.0, 1.0, 1.0])
        off = (off + off[list(MIRROR)] * flip) / 2  # centre joints get x = 0
        _SYMMETRIC.append(Skeleton(offsets=off))
    return _SYMMETRIC[0]


def _rest_tilt() -> float:
    r = symmetric_skeleton().rest_positions()
    spine = r[NECK] - r[PELVIS]
    return float(np.arctan2(spine[2], spine[1]))


def motion_facts(motion) -> MotionFacts:
    """Measure a Motion (any facing; directions are relative to its first frame)."""
    fps = float(motion.fps)
    j = motion.joints(symmetric_skeleton()).astype(np.float64)
    t = len(j)
    seconds = t / fps
    yaw_raw = _heading(j)
    yaw = _smooth(yaw_raw, SMOOTH_S, fps)
    k = max(1, min(int(round(END_S * fps)), t // 2 or 1))
    yaw0 = float(yaw_raw[:k].mean())
    turn = float(np.degrees(yaw_raw[-k:].mean() - yaw0))
    done = (yaw - yaw0) * np.sign(turn) >= abs(np.radians(turn)) / 2
    turn_at = float(np.argmax(done) / max(t - 1, 1)) if abs(turn) > 1e-6 and done.any() else 0.5

    root = j[:, PELVIS][:, [0, 2]]
    sm = _smooth(root, SMOOTH_S, fps)
    step = np.diff(sm, axis=0)
    speed = float(np.linalg.norm(step, axis=1).mean() * fps) if t > 1 else 0.0
    d = root[-1] - root[0]
    fwd0 = np.array([np.sin(yaw0), np.cos(yaw0)])  # (x, z) of the initial facing
    left0 = np.array([np.cos(yaw0), -np.sin(yaw0)])  # and of the initial left
    mid = (yaw[1:] + yaw[:-1]) / 2
    path_f = float((step[:, 0] * np.sin(mid) + step[:, 1] * np.cos(mid)).sum()) if t > 1 else 0.0
    path_s = float((step[:, 0] * np.cos(mid) - step[:, 1] * np.sin(mid)).sum()) if t > 1 else 0.0

    pelvis_y = j[:, PELVIS, 1]
    # standing height: the clip's median, or the rest skeleton's when the clip is mostly crouched
    rest = float(symmetric_skeleton().offsets[0, 1]) + float(j[:, FOOT_JOINTS, 1].min())
    stand = max(float(np.median(pelvis_y)), rest)
    crouch = max(0.0, stand - float(pelvis_y.min()))

    low_foot = j[:, FOOT_JOINTS, 1].min(axis=1)
    floor = float(np.percentile(low_foot, 10))
    lift = np.minimum(low_foot - floor, pelvis_y - float(np.median(pelvis_y)))
    jump = 0.0
    air = np.concatenate([[False], low_foot - floor > AIR, [False]])
    edges = np.flatnonzero(np.diff(air.astype(int)))
    for a, b in zip(edges[::2], edges[1::2]):
        if (b - a) / fps <= MAX_FLIGHT_S:
            jump = max(jump, float(lift[a:b].max()))

    spine = j[:, NECK] - j[:, PELVIS]
    ahead = spine[:, 0] * np.sin(yaw) + spine[:, 2] * np.cos(yaw)
    lean = float(np.degrees(np.mean(np.arctan2(ahead, spine[:, 1]) - _rest_tilt())))

    hand = j[:, [L_WRIST, R_WRIST], 1] - j[:, [HEAD], 1]
    ankles = j[:, [L_ANKLE, R_ANKLE], 1]
    kick = (float((ankles[:, 0] - ankles[:, 1]).max()), float((ankles[:, 1] - ankles[:, 0]).max()))
    hp = j[:, HEAD, 1] - pelvis_y
    head_drop = float(hp.max() - hp.min())

    local = _to_body(j - j[:, PELVIS:PELVIS + 1], yaw_raw)
    vel = np.linalg.norm(np.diff(local, axis=0), axis=2) * fps if t > 1 else np.zeros((1, 24))
    arms = (float(vel[:, L_WRIST].mean()), float(vel[:, R_WRIST].mean()))
    legs = float(vel[:, [L_ANKLE, R_ANKLE]].mean())
    return MotionFacts(
        seconds=seconds, speed=speed, travel=float(np.linalg.norm(d)), forward=float(d @ fwd0),
        sideways=float(d @ left0), turn=turn, crouch=crouch, jump=jump, lean=lean,
        hand_raise=(float(hand[:, 0].max()), float(hand[:, 1].max())), kick=kick,
        head_drop=head_drop, arm_activity=arms, leg_activity=legs, path_forward=path_f,
        path_sideways=path_s, turn_at=turn_at)


# --- words --------------------------------------------------------------------------------
# Every phrase is a (third person, gerund) pair; "{s}" is a side ("left" / "right") so that
# `swap_left_right` of a text is the text of the mirrored motion.
SUBJECTS = ("a person", "someone", "a man", "a woman", "a figure", "a human", "an individual",
            "the person", "a character")
BANNED_STARTS = ("a clip of", "in this clip", "the subject")  # held-out templates elsewhere

_LOCO = {  # speed class -> verbs; "{d}" takes the direction
    "slow": (("walks {d} slowly", "walking {d} slowly"), ("slowly walks {d}", "slowly walking {d}"),
             ("moves {d} slowly", "moving {d} slowly"),
             ("walks {d} at a slow pace", "walking {d} at a slow pace")),
    "walk": (("walks {d}", "walking {d}"), ("walks {d} at a normal pace", "walking {d} at a normal pace"),
             ("walks {d} at a steady pace", "walking {d} at a steady pace"), ("steps {d}", "stepping {d}")),
    "jog": (("jogs {d}", "jogging {d}"), ("jogs {d} at an easy pace", "jogging {d} at an easy pace"),
            ("runs {d} at a gentle pace", "running {d} at a gentle pace")),
    "run": (("runs {d}", "running {d}"), ("runs {d} quickly", "running {d} quickly"),
            ("moves {d} at a run", "moving {d} at a run")),
    "sprint": (("sprints {d}", "sprinting {d}"), ("runs {d} very fast", "running {d} very fast"),
               ("dashes {d}", "dashing {d}")),
}
_DIRS = {
    "forward": ("forward", "forwards", "ahead", "straight ahead"),
    "back": ("backwards", "backward", "in reverse"),
    "side": ("to the {s}", "sideways to the {s}", "towards the {s}"),
    "diag": ("forward and to the {s}", "diagonally to the {s}", "diagonally forward to the {s}"),
    "diag_back": ("backwards and to the {s}", "diagonally backwards to the {s}"),
}
_STILL = (("stands still", "standing still"), ("stands in place", "standing in place"),
          ("stays where they are", "staying where they are"), ("barely moves", "barely moving"))
_IN_PLACE = (("stays in one spot", "staying in one spot"), ("stays in place", "staying in place"))
_STANDS = (("stands in place", "standing in place"),)  # only when the legs do nothing of note
_NOT_STANDING = ("jump", "crouch", "kick", "kicks", "bow")  # "stands in place while jumping" jars
_AROUND = (("moves around on the spot", "moving around on the spot"),
           ("steps around in place", "stepping around in place"),
           ("shifts around without going anywhere", "shifting around without going anywhere"))
_WANDER = (("moves around", "moving around"), ("moves about", "moving about"), ("wanders around", "wandering around"))
_EXTRA = {
    "turn": (("turns {s}", "turning {s}"), ("turns to the {s}", "turning to the {s}"),
             ("makes a {s} turn", "making a {s} turn")),
    "around": (("turns around", "turning around"), ("turns around to the {s}", "turning around to the {s}"),
               ("turns to face the other way", "turning to face the other way")),
    "circle": (("turns all the way around", "turning all the way around"), ("spins around", "spinning around"),
               ("turns in a full circle", "turning in a full circle")),
    "crouch": (("crouches down", "crouching down"), ("squats down", "squatting down"),
               ("sinks into a crouch", "sinking into a crouch")),
    "jump": (("jumps", "jumping"), ("jumps up", "jumping up"), ("leaps into the air", "leaping into the air")),
    "lean": (("leans forward", "leaning forward"), ("bends the upper body forward", "bending the upper body forward")),
    "lean_back": (("leans back", "leaning back"), ("bends backwards", "bending backwards")),
    "bow": (("bows", "bowing"), ("bows down", "bowing down"),
            ("bends forward at the waist", "bending forward at the waist")),
    "hand": (("raises the {s} hand", "raising the {s} hand"), ("lifts the {s} arm up", "lifting the {s} arm up"),
             ("puts the {s} hand up above the head", "putting the {s} hand up above the head")),
    "hands": (("raises both hands", "raising both hands"), ("lifts both arms up", "lifting both arms up"),
              ("puts both hands up above the head", "putting both hands up above the head")),
    "kick": (("kicks with the {s} leg", "kicking with the {s} leg"),
             ("kicks out with the {s} leg", "kicking out with the {s} leg"),
             ("lifts the {s} leg high", "lifting the {s} leg high")),
    "kicks": (("kicks with both legs", "kicking with both legs"),
              ("lifts each leg high in turn", "lifting each leg high in turn")),
    "arm": (("moves the {s} arm", "moving the {s} arm"), ("gestures with the {s} hand", "gesturing with the {s} hand"),
            ("uses the {s} arm", "using the {s} arm")),
    "arms": (("moves both arms", "moving both arms"), ("gestures with both hands", "gesturing with both hands"),
             ("uses both arms", "using both arms")),
}
_NUMBERS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")

FORWARD_CONE = 15.0  # degrees either side of the facing still called "forward": straight walks < 8
BACK_CONE = 20.0  # and of the back for "backwards": Bandai walk-back 176, CMU backward dribble 166
SIDE_CONE = 25.0  # either side of 90 degrees for "to the left / right": CMU sideways dribble 96
WANDER = 0.5  # travel / path below which a clip wanders about rather than goes somewhere
WANDER_PATH = 2.0  # m of path (speed x seconds) for "moves around" rather than "steps around in place"
LOCO_ARM_RATIO = 2.0  # while travelling, arms swing anyway: name one only when it does twice the other
BRIEF = 1.5  # s: "for a moment" below, else the seconds in words ("for about three seconds")
FULL_TURN = 300.0  # degrees: "turns all the way around" / "spins around"


def _side(left: float, right: float, threshold: float, ratio: float | None = None) -> str | None:
    """'left' / 'right' / 'both' / None for a (left, right) pair of measures past `threshold`.
    Heights (no `ratio`): each side is up or not. Speeds (with `ratio`, never negative): a
    side is named only when it also does `ratio` times the other; otherwise both are in use
    (0.40 against 0.28 m/s is two swinging arms, not one)."""
    l_on, r_on = left > threshold, right > threshold
    if not ratio:
        return "both" if l_on and r_on else "left" if l_on else "right" if r_on else None
    if l_on and left >= ratio * right:
        return "left"
    if r_on and right >= ratio * left:
        return "right"
    return "both" if l_on or r_on else None


def _speed_class(speed: float) -> str:
    return ("slow" if speed < SLOW else "walk" if speed < WALK else "jog" if speed < JOG
            else "run" if speed < SPRINT else "sprint")


def _direction(f: MotionFacts) -> tuple[str, str | None]:
    """Direction of travel in the body's own frame: (kind, side)."""
    a = float(np.degrees(np.arctan2(f.path_sideways, f.path_forward)))
    side = "left" if a > 0 else "right"
    a = abs(a)
    if a <= FORWARD_CONE:
        return "forward", None
    if a >= 180 - BACK_CONE:
        return "back", None
    if abs(a - 90) <= SIDE_CONE:
        return "side", side
    return ("diag" if a < 90 else "diag_back"), side


def _duration(seconds: float, rng: np.random.Generator) -> str:
    if seconds < BRIEF:
        return (" for a moment", " for just a moment")[int(rng.integers(2))]
    n = int(round(seconds))
    if n <= 10:
        return (f" for about {_NUMBERS[n]} seconds", f" for roughly {_NUMBERS[n]} seconds")[int(rng.integers(2))]
    return (" for more than ten seconds", " for a long time")[int(rng.integers(2))]


def _actions(f: MotionFacts) -> tuple[str, list[tuple[str, str | None]]]:
    """The main kind of movement and the extra actions, each (key of _EXTRA, side)."""
    path = f.speed * f.seconds
    goes = f.speed >= CREEP and f.travel >= STILL_TRAVEL and f.travel >= WANDER * path
    main = "loco" if goes else "wander" if f.speed >= STILL_SPEED and path >= WANDER_PATH else \
        "around" if f.speed >= STILL_SPEED else "still"
    out: list[tuple[str, str | None]] = []
    turn = abs(f.turn)
    if turn >= TURN:
        out.append(("circle" if turn >= FULL_TURN else "around" if turn >= TURN_AROUND else "turn",
                    "left" if f.turn > 0 else "right"))
    if f.jump >= JUMP:
        out.append(("jump", None))
    if f.crouch >= CROUCH:
        out.append(("crouch", None))
    elif f.head_drop >= BOW and f.jump < JUMP:
        out.append(("bow", None))
    hands = _side(*f.hand_raise, HAND_UP)
    if hands:
        out.append(("hands", None) if hands == "both" else ("hand", hands))
    if f.speed < WALK:  # a jog or a run lifts the heels high anyway
        kick = _side(*f.kick, KICK)
        if kick:
            out.append(("kicks", None) if kick == "both" else ("kick", kick))
    arm = _side(*f.arm_activity, ARM_ACTIVE, LOCO_ARM_RATIO if main == "loco" else SIDE_RATIO)
    if arm and not hands and not (main == "loco" and arm == "both"):
        out.append(("arms", None) if arm == "both" else ("arm", arm))
    if not any(k in ("bow", "crouch") for k, _ in out):
        if f.lean >= LEAN:
            out.append(("lean", None))
        elif f.lean <= LEAN_BACK:
            out.append(("lean_back", None))
    return main, out


def _pick(xs, rng: np.random.Generator):
    return xs[int(rng.integers(len(xs)))]


def _sentence(f: MotionFacts, main: str, extras: list[tuple[str, str | None]], rng: np.random.Generator,
              durations: bool = True) -> str:
    # which extras, in which order: draws depend only on how many there are, never on a side,
    # so a mirrored motion takes the same choices and its text is the swapped text
    order = [extras[i] for i in rng.permutation(len(extras))]
    used = order[:int(rng.integers(1, min(2, len(order)) + 1))] if order else []
    form = _pick(("verb", "verb", "verb", "is", "gerund"), rng)
    lasting = True  # the head is an activity with a duration
    if main == "loco":
        cls = _speed_class(f.speed)
        kind, side = _direction(f)
        v3, ger = _pick(_LOCO[cls], rng)
        d = _pick(_DIRS[kind], rng).format(s=side)
        if d == "straight ahead" and abs(f.turn) >= TURN:
            d = "ahead"
        head = (v3.format(d=d), ger.format(d=d))
    elif main in ("wander", "around"):
        head = _pick(_WANDER if main == "wander" else _AROUND, rng)
    elif used and rng.random() < 0.6:  # in place, and something to tell: that is the sentence
        key, side = used.pop(0)
        head = tuple(x.format(s=side) for x in _pick(_EXTRA[key], rng))
        lasting = False  # "jumps for about four seconds" would tell the wrong thing
    elif used:
        head = _pick(_IN_PLACE + (() if any(k in _NOT_STANDING for k, _ in extras) else _STANDS), rng)
    else:
        head = _pick(_STILL, rng)
    text = head[0] if form == "verb" else head[1]
    if rng.random() < 0.35 and lasting and durations:
        text += _duration(f.seconds, rng)
    if used:
        phrases = [(key, tuple(x.format(s=side) for x in _pick(_EXTRA[key], rng))) for key, side in used]
        turning = phrases[0][0] in ("turn", "around", "circle") and main == "loco" and f.turn_at > 0.3
        joins = [(" and", 0), (" while", 1), (",", 1)] + [(", then", 0)] * turning
        join, tense = _pick(joins, rng)
        if form != "verb":
            tense = 1
        if join == " and" and (len(phrases) > 1 or " and " in text):
            join = ","  # "walks forward, turns left and jumps", not "... and ... and ..."
        text += f"{join} {phrases[0][1][tense]}"
        if len(phrases) > 1:
            text += f" and {phrases[1][1][tense]}"
    if form == "verb":
        return f"{_pick(SUBJECTS, rng)} {text}"
    if form == "is":
        return f"{_pick(SUBJECTS, rng)} is {text}"
    return text


def describe_facts(facts: MotionFacts, rng: np.random.Generator, n: int = 4, durations: bool = True) -> list[str]:
    """1..n different sentences for measured facts, e.g. 'a person walks forward at a normal
    pace, then turns left'; deterministic for a given rng state. durations=False leaves out
    how long it lasts (for a clip that training cuts into shorter windows)."""
    main, extras = _actions(facts)
    texts: list[str] = []
    for _ in range(6 * n):
        t = _sentence(facts, main, extras, rng, durations)
        if t not in texts and not t.startswith(BANNED_STARTS):
            texts.append(t)
        if len(texts) >= n:
            break
    return texts


def describe_motion(motion, rng: np.random.Generator, n: int = 4, durations: bool = True) -> list[str]:
    """Sentences grounded in what `motion` does over its whole length."""
    return describe_facts(motion_facts(motion), rng, n, durations)

"""`ude data build`: the processed training set from the Bandai Namco and CMU BVH archives.

Sources (shared/data/README.md): Bandai Namco Research Motion Dataset 1 and 2
(CC BY-NC 4.0) and a CMU Graphics Lab subset in two conversions, `przestr/` (Daz and
ASF-named skeletons) and `iclone/` (Character Creator, a T-pose prepended as frame 0).
Either the `.tar.xz` archives or their extracted folders are accepted.

Each clip is retargeted onto SMPL-24 (`retarget.bvh_to_motion`, at CMU's true capture
rate from `CMU data.csv`), its root translation scaled from the source body's leg
length to SMPL's (otherwise a tall source body slides its SMPL feet), glitch frames at
its ends trimmed, resampled to 20 fps, canonicalised, and mirrored for augmentation.
Texts are built from the labels (several phrasings, a few held out of training) and
from CMU's descriptions. Clips are split 85/7.5/7.5 by clip, stratified by content,
deterministic by seed; a mirror (and any music pairing) stays in its original's split,
and a rebuild keeps an existing `splits.json`. Dance and rhythmic clips are paired with
synthetic music by `music.pair_with_music`. Every clip that fails is reported in
`report.json` and on stdout.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UDEError, atomic_output
from .motion import Motion, swap_left_right

TARGET_FPS = 20.0
FRACTIONS = {"train": 0.85, "val": 0.075, "test": 0.075}
MIN_FRAMES = 8  # 0.4 s at 20 fps: two motion tokens
BANDAI_ARCHIVE = "bandai-namco-motion.tar.xz"
CMU_ARCHIVE = "cmu-mocap-subset.tar.xz"

BANDAI_LICENCE = {
    "name": "Bandai Namco Research Motion Dataset 1 and 2",
    "licence": "CC BY-NC 4.0",
    "attribution": ("Kobayashi et al., \"Motion Capture Dataset for Practical Use of AI-based Motion "
                    "Editing and Stylization\", arXiv:2306.08861; (c) 2022 Bandai Namco Research Inc."),
    "url": "https://github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset",
}
CMU_LICENCE = {
    "name": "CMU Graphics Lab Motion Capture Database (subset; przestr and iclone BVH conversions)",
    "licence": "free for research and commercial use; the data itself may not be resold",
    "attribution": ("The data used in this project was obtained from mocap.cs.cmu.edu. "
                    "The database was created with funding from NSF EIA-0196217."),
    "url": "http://mocap.cs.cmu.edu",
}

# --- text descriptions ------------------------------------------------------------------

# Each Bandai content: (third person, gerund) phrasings. "{side}" phrasings are used when
# the clip clearly uses one hand or leg (measured on the motion, so mirrors stay true).
BANDAI_CONTENT: dict[str, tuple[tuple[str, str], ...]] = {
    "walk": (("walks forward", "walking forward"), ("walks straight ahead", "walking straight ahead"),
             ("takes a walk", "taking a walk")),
    "run": (("runs forward", "running forward"), ("jogs ahead", "jogging ahead"), ("runs", "running")),
    "dash": (("dashes forward", "dashing forward"), ("sprints ahead", "sprinting ahead"),
             ("breaks into a sprint", "breaking into a sprint")),
    "walk-back": (("walks backwards", "walking backwards"), ("steps backwards", "stepping backwards"),
                  ("backs away", "backing away")),
    "walk-left": (("walks forward and to the left", "walking forward and to the left"),
                  ("walks diagonally to the left", "walking diagonally to the left"),
                  ("walks off towards the left", "walking off towards the left")),
    "walk-right": (("walks forward and to the right", "walking forward and to the right"),
                   ("walks diagonally to the right", "walking diagonally to the right"),
                   ("walks off towards the right", "walking off towards the right")),
    "bow": (("bows", "bowing"), ("bows politely", "bowing politely"), ("takes a bow", "taking a bow")),
    "bye": (("waves goodbye", "waving goodbye"), ("waves a hand to say goodbye", "waving a hand to say goodbye"),
            ("says goodbye with a wave", "saying goodbye with a wave")),
    "byebye": (("waves goodbye with both hands", "waving goodbye with both hands"),
               ("waves both arms to say goodbye", "waving both arms to say goodbye"),
               ("waves a big goodbye", "waving a big goodbye")),
    "guide": (("gestures to show someone the way", "gesturing to show someone the way"),
              ("points the way with an open hand", "pointing the way with an open hand"),
              ("guides someone with a sweep of the arm", "guiding someone with a sweep of the arm")),
    "respond": (("raises a hand to answer", "raising a hand to answer"),
                ("responds by putting a hand up", "responding by putting a hand up"),
                ("puts a hand up to reply", "putting a hand up to reply")),
    "call": (("calls out to someone", "calling out to someone"), ("calls someone over", "calling someone over"),
             ("shouts to someone far away", "shouting to someone far away")),
    "punch": (("throws punches", "throwing punches"), ("punches the air", "punching the air"),
              ("boxes, throwing a series of punches", "boxing, throwing a series of punches")),
    "kick": (("kicks", "kicking"), ("throws kicks", "throwing kicks"), ("kicks the air", "kicking the air")),
    "slash": (("slashes with a sword", "slashing with a sword"), ("swings a sword", "swinging a sword"),
              ("cuts through the air with a blade", "cutting through the air with a blade")),
    "dance-long": (("dances", "dancing"), ("performs a long dance", "performing a long dance"),
                   ("dances to the music", "dancing to the music")),
    "dance-short": (("dances", "dancing"), ("performs a short dance", "performing a short dance"),
                    ("dances to the music", "dancing to the music")),
    "walk-turn-left": (("walks and turns left", "walking and turning left"),
                       ("walks forward, then turns to the left", "walking forward, then turning to the left"),
                       ("turns left while walking", "turning left while walking")),
    "walk-turn-right": (("walks and turns right", "walking and turning right"),
                        ("walks forward, then turns to the right", "walking forward, then turning to the right"),
                        ("turns right while walking", "turning right while walking")),
    "wave-both-hands": (("waves both hands", "waving both hands"), ("waves with both arms", "waving with both arms"),
                        ("waves both hands in the air", "waving both hands in the air")),
    "wave-left-hand": (("waves with the left hand", "waving with the left hand"),
                       ("waves the left hand", "waving the left hand"),
                       ("raises the left hand and waves", "raising the left hand and waving")),
    "wave-right-hand": (("waves with the right hand", "waving with the right hand"),
                        ("waves the right hand", "waving the right hand"),
                        ("raises the right hand and waves", "raising the right hand and waving")),
    "raise-up-both-hands": (("raises both hands", "raising both hands"), ("lifts both arms up", "lifting both arms up"),
                            ("puts both hands up in the air", "putting both hands up in the air")),
    "raise-up-left-hand": (("raises the left hand", "raising the left hand"),
                           ("lifts the left arm up", "lifting the left arm up"),
                           ("puts the left hand up", "putting the left hand up")),
    "raise-up-right-hand": (("raises the right hand", "raising the right hand"),
                            ("lifts the right arm up", "lifting the right arm up"),
                            ("puts the right hand up", "putting the right hand up")),
}

SIDE_CONTENT: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    # content: (limb measured, phrasings with {side})
    "bye": ("hand", (("waves goodbye with the {side} hand", "waving goodbye with the {side} hand"),)),
    "guide": ("hand", (("shows the way with the {side} hand", "showing the way with the {side} hand"),)),
    "respond": ("hand", (("raises the {side} hand to answer", "raising the {side} hand to answer"),)),
    "punch": ("hand", (("throws punches, mostly with the {side} fist", "throwing punches, mostly with the {side} fist"),)),
    "kick": ("leg", (("kicks with the {side} leg", "kicking with the {side} leg"),)),
    "slash": ("hand", (("slashes with a sword in the {side} hand", "slashing with a sword in the {side} hand"),)),
}


@dataclass(frozen=True)
class Style:
    people: tuple[str, ...]  # noun phrases with their article
    manner: tuple[str, ...] = ()  # follows a comma: "someone walks, looking tired"
    adverb: tuple[str, ...] = ()  # follows the verb phrase: "someone walks wearily"


PLAIN = ("a person", "someone", "the person")
_OLD = Style(("an elderly person", "an old person"), ("looking old and frail", "moving like an old person"),
             ("slowly and stiffly, like an old person", "like an elderly person"))
_TIRED = Style(("a tired person", "an exhausted person"), ("looking tired", "worn out"),
               ("wearily", "with heavy, tired movements"))
_ACTIVE = Style(("an energetic person", "a lively person"), ("full of energy", "looking energetic"),
                ("energetically", "with lots of energy"))
_FEMININE = Style(("a person with a feminine manner", "a graceful, feminine person"),
                  ("with feminine grace", "moving in a feminine way"), ("in a feminine way", "femininely"))
_MASCULINE = Style(("a person with a masculine manner", "a manly person"),
                   ("with a masculine bearing", "moving in a manly way"), ("in a masculine way", "in a manly way"))
BANDAI_STYLE: dict[str, Style] = {
    "normal": Style(PLAIN),
    "happy": Style(("a happy person", "a cheerful person"), ("looking happy", "full of joy"),
                   ("happily", "cheerfully")),
    "sad": Style(("a sad person", "an unhappy person"), ("looking sad", "with a heavy heart"),
                 ("sadly", "gloomily")),
    "angry": Style(("an angry person", "a furious person"), ("looking angry", "in a fit of anger"),
                   ("angrily", "furiously")),
    "proud": Style(("a proud person", "a self-assured person"), ("looking proud", "chest out with pride"),
                   ("proudly", "with pride")),
    "not-confident": Style(("an unsure person", "a timid person"), ("looking unsure", "lacking confidence"),
                           ("timidly", "hesitantly")),
    "masculinity": _MASCULINE,
    "masculine": _MASCULINE,
    "feminine": _FEMININE,
    "childish": Style(("a child", "a childlike person"), ("acting like a child", "full of childish energy"),
                      ("childishly", "like a little kid")),
    "old": _OLD,
    "elderly": _OLD,
    "tired": _TIRED,
    "exhausted": Style(("an exhausted person", "a worn-out person"), ("looking exhausted", "completely worn out"),
                       ("wearily", "with exhausted, dragging movements")),
    "active": _ACTIVE,
    "musical": Style(("a musical performer", "a performer in a musical"),
                     ("like a performer in a musical", "with theatrical flair"),
                     ("theatrically", "in a showy, musical-theatre way")),
    "giant": Style(("a heavy giant", "a huge, heavy giant"), ("like a lumbering giant", "with the heavy steps of a giant"),
                   ("heavily, like a giant", "ponderously, like a heavy giant")),
    "chimpira": Style(("a swaggering thug", "a street punk"), ("swaggering like a thug", "with a thuggish swagger"),
                      ("like a swaggering thug", "with a cocky swagger")),
    "youthful": Style(("a youthful person", "a young person"), ("full of youthful energy", "looking young and lively"),
                      ("youthfully", "with youthful energy")),
}

# Template ids and their forms. Held-out ones are never in a train clip's texts.
TEMPLATES = {
    "people_verb": "{people} {verb}",
    "plain_verb_manner": "{plain} {verb}, {manner}",
    "plain_verb_adverb": "{plain} {verb} {adverb}",
    "gerund_adverb": "{gerund} {adverb}",
    "people_is_gerund": "{people} is {gerund}",
    "clip_of_people_gerund": "a clip of {people} {gerund}",  # held out
    "in_this_clip": "in this clip, {plain} {verb} {adverb}",  # held out
}
HELD_OUT_TEMPLATES = ("clip_of_people_gerund", "in_this_clip")
CMU_TEMPLATES = {
    "cmu_person": "a person {sentence}",
    "cmu_someone": "someone {sentence}",
    "cmu_label": "{label}",
    "cmu_the_subject": "the subject {sentence}",  # held out
}
HELD_OUT_CMU = ("cmu_the_subject",)


def _clean(text: str) -> str:
    text = re.sub(r"\s+", " ", text).strip()
    text = re.sub(r"\s+,", ",", text).strip(" ,")
    return text


def bandai_texts(content: str, style: str, rng: np.random.Generator,
                 side: str | None = None) -> dict[str, str]:
    """Template id -> a description of a Bandai clip, e.g. 'an elderly person waves
    with the right hand'. `side` ("left"/"right"): the hand or leg the clip uses."""
    if content not in BANDAI_CONTENT:
        raise UDEError(f"unknown Bandai content label {content!r}")
    if style not in BANDAI_STYLE:
        raise UDEError(f"unknown Bandai style label {style!r}")
    st = BANDAI_STYLE[style]
    verbs = list(BANDAI_CONTENT[content])
    side_verbs = [(a.format(side=side), b.format(side=side)) for a, b in SIDE_CONTENT[content][1]] \
        if side and content in SIDE_CONTENT else []
    out = {}
    for i, (tid, form) in enumerate(TEMPLATES.items()):
        pool = side_verbs if side_verbs and i % 2 == 0 else verbs
        verb, gerund = pool[int(rng.integers(len(pool)))]
        pick = lambda xs: xs[int(rng.integers(len(xs)))] if xs else ""  # noqa: E731
        text = form.format(people=pick(st.people), plain=pick(PLAIN), verb=verb, gerund=gerund,
                           manner=pick(st.manner), adverb=pick(st.adverb))
        out[tid] = _clean(text)
    return out


# CMU descriptions ("dance - sideways arabesque, turn step, folding arms") into sentences.
_CATEGORY_VERBS = {
    "dance": "dances", "playground": "plays on a playground", "basketball": "plays basketball",
    "soccer": "plays soccer", "football": "plays football", "nursery rhyme": "acts out a nursery rhyme",
    "navigate": "navigates", "vignettes": "acts out a short scene", "conversation": "has a conversation",
    "quarrel": "quarrels", "violence": "fights", "stretch": "stretches", "acrobatics": "does acrobatics",
    "boxing": "boxes", "golf": "plays golf",
}
_VERBS = set("""walk run jog jump climb hang swing sit dangle rock lower turn reach tiptoe bend scoop
rise lift wash punch strike kick hop skip stretch wave throw catch pick put stand step shoot dribble
dance spin twist roll crawl push pull carry sweep look point balance fall get lean march stumble limp
shuffle stride wander hobble veer stop leap whirl drink unscrew screw laugh direct mop fidget follow
wait sweep paint squat cartwheel hold link rush pass stare shake comfort shelter move open close coil
clean hammer saw place whistle bow clap kneel duck dodge slide glide skate flip swim salute""".split())
_NOUN_HEADS = {"step", "steps", "jump", "jumps", "dribble", "turn", "turns", "kick", "kicks", "walk",
               "run", "hop", "hops", "spin", "twist", "twists", "swing", "stride", "leap", "pose"}
_ADVERBS = {"slow": "slowly", "brisk": "briskly", "fast": "fast", "quick": "quickly", "casual": "casually"}
_BODY = {"arm", "arms", "leg", "legs", "hand", "hands", "head", "hips", "feet", "foot", "knees", "knee",
         "shoulders", "shoulder", "elbows", "elbow", "fists", "fist", "body", "face", "chin"}
_GERUND_BASE = {"dancing": "dance", "moving": "move", "waving": "wave", "shaking": "shake", "taking": "take",
                "making": "make", "rising": "rise", "sliding": "slide", "diving": "dive", "skating": "skate",
                "giving": "give", "coming": "come", "using": "use", "closing": "close", "placing": "place",
                "having": "have", "leaving": "leave", "dribbling": "dribble", "juggling": "juggle",
                "wiggling": "wiggle", "stumbling": "stumble", "tumbling": "tumble", "cycling": "cycle",
                "wrestling": "wrestle", "balancing": "balance", "bouncing": "bounce", "loosening": "loosen",
                "tightening": "tighten", "opening": "open", "hammering": "hammer", "coiling": "coil",
                "sawing": "saw", "screwing": "screw", "unscrewing": "unscrew", "pulling": "pull",
                "picking": "pick", "cleaning": "clean", "swinging": "swing", "bending": "bend"}


def _third_person(verb: str) -> str:
    if verb in ("be",):
        return "is"
    if verb == "have":
        return "has"
    if re.search(r"(s|sh|ch|x|z)$", verb) or (verb.endswith("o") and not verb.endswith("oo")):
        return verb + "es"
    if re.search(r"[^aeiou]y$", verb):
        return verb[:-1] + "ies"
    return verb + "s"


def _gerund_to_base(word: str) -> str:
    if word in _GERUND_BASE:
        return _GERUND_BASE[word]
    stem = word[:-3]
    if len(stem) >= 3 and stem[-1] == stem[-2] and stem[-1] not in "lsfz":
        return stem[:-1]  # running -> run
    if re.search(r"[cvz]$", stem) or re.search(r"[bdgkptz]l$", stem):
        return stem + "e"  # dancing -> dance, dribbling -> dribble
    if re.fullmatch(r"[^aeiou]*[aeiou][^aeiouwxy]", stem):
        return stem + "e"  # taking -> take (one vowel, consonant-vowel-consonant)
    return stem


def _is_gerund(word: str) -> bool:
    return word.endswith("ing") and len(word) > 4 and word not in ("swing", "string", "spring", "ceiling")


def _verb_item(words: list[str]) -> str:
    """A verbal item in the third person: 'folding arms' -> 'folds their arms'."""
    head = words[0]
    alts = head.split("/")
    conj = " or ".join(_third_person(_gerund_to_base(a) if _is_gerund(a) else a) for a in alts)
    rest = []
    for k, w in enumerate(words[1:]):
        prev = words[k]
        if w in ("self", "oneself"):
            w = "themselves"
        elif w in _BODY and (prev == head or prev in ("up", "out", "down", "over")):
            w = "their " + w
        rest.append(w)
    return " ".join([conj] + rest)


_MASS = {"swordplay", "tai chi", "boxing", "acrobatics", "salsa", "ballet", "yoga", "karate", "kung fu"}


def _noun_item(words: list[str]) -> str:
    text = " ".join(words).replace("/", " or ")
    last = words[-1].split("/")[-1]
    plural = last.endswith("s") and not last.endswith(("ss", "us", "is"))
    if words[0] in _BODY and words[0].endswith("s") and len(words) > 1:
        return "with " + text  # "arms held high"
    if plural or words[0] in ("a", "an", "the") or text in _MASS:
        return text
    return ("an " if text[0] in "aeiou" else "a ") + text


def _item(text: str) -> tuple[str, str]:
    """('verb' | 'noun', phrase) of one comma-separated item of a CMU description."""
    words = text.split()
    first = words[0].split("/")[0]
    if _is_gerund(first) and not (len(words) > 1 and words[1] in _NOUN_HEADS):
        return "verb", _verb_item(words)
    if first in _VERBS and not (len(words) > 1 and words[1] in _NOUN_HEADS):
        return "verb", _verb_item(words)
    if first in _ADVERBS and len(words) >= 2 and words[1].split("/")[0] in _VERBS:
        return "verb", _verb_item(words[1:]) + " " + _ADVERBS[first]
    return "noun", _noun_item(words)


def _join(parts: list[str]) -> str:
    if len(parts) == 1:
        return parts[0]
    return ", ".join(parts[:-1]) + ", then " + parts[-1]


def cmu_sentence(description: str) -> str:
    """The verb phrase for a CMU description, to follow a subject:
    'dance - sideways arabesque, turn step, folding arms' ->
    'dances: a sideways arabesque, a turn step, then folds their arms'."""
    desc = re.sub(r"\s*\((2 )?subjects?\)?\s*", " ", description.strip().lower())
    if "(human subject)" in desc:  # CMU's animal impressions: "elephant (human subject)"
        animal = desc.replace("(human subject)", "").strip(" .")
        return f"moves like {_noun_item(animal.split())}" if animal else "moves"
    desc = desc.strip(" .")
    if not desc:
        return "moves"
    category, _, rest = desc.partition(" - ")
    if not rest:
        category, rest = "", desc
    items = [_item(re.sub(r"^(and|then) ", "", x.strip())) for x in re.split(r"[,;]", rest)
             if re.sub(r"^(and|then) ", "", x.strip())]
    if not items:
        return "moves"
    if category:
        verb = _CATEGORY_VERBS.get(category.strip())
        if verb is None:
            verb = _verb_item(category.split()) if category.split()[0] in _VERBS else f"does {_noun_item(category.split())}"
        return f"{verb}: {_join([p for _, p in items])}"
    phrases = [p if kind == "verb" else f"does {p}" for kind, p in items]
    return _join(phrases)


def cmu_texts(description: str) -> dict[str, str]:
    """Template id -> a description of a CMU clip."""
    sentence = cmu_sentence(description)
    label = _clean(description.strip().lower().replace(" - ", ": "))
    return {tid: _clean(form.format(sentence=sentence, label=label)) for tid, form in CMU_TEMPLATES.items()}


def split_texts(by_template: dict[str, str], split: str) -> tuple[list[str], list[str]]:
    """(texts for the clip, held-out texts). Train clips never see held-out phrasings;
    val/test clips get both, the held-out ones also listed apart."""
    held = set(HELD_OUT_TEMPLATES) | set(HELD_OUT_CMU)
    seen = list(dict.fromkeys(t for k, t in by_template.items() if k not in held))
    unseen = list(dict.fromkeys(t for k, t in by_template.items() if k in held and t not in seen))
    return (seen, []) if split == "train" else (seen + unseen, unseen)


# --- finding the sources ----------------------------------------------------------------

@dataclass
class SourceClip:
    name: str  # e.g. "bandai2_walk_normal_001", "cmu_05_02"
    source: str  # "bandai" or "cmu"
    path: str
    labels: dict = field(default_factory=dict)
    fps: float | None = None  # overrides the BVH's Frame Time
    drop_first: bool = False  # the T-pose both CMU conversions prepend


def _find_dirs(root: Path, name_re: str, depth: int = 4) -> list[Path]:
    out, level = [], [root]
    for _ in range(depth):
        nxt = []
        for d in level:
            try:
                kids = sorted(p for p in d.iterdir() if p.is_dir())
            except OSError:
                continue
            for k in kids:
                (out if re.fullmatch(name_re, k.name) else nxt).append(k)
        level = nxt
    return out


def _extract(archive: Path, scratch: Path, log) -> None:
    log(f"extracting {archive.name} into {scratch} ...")
    scratch.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["tar", "-xJf", str(archive), "-C", str(scratch)], capture_output=True, text=True)
    if r.returncode != 0:
        raise UDEError(f"{archive}: tar failed ({(r.stderr or '').strip().splitlines()[-1:] or r.returncode})")


def locate_sources(source: Path, scratch: Path, log=print) -> dict[str, list[Path]]:
    """Folders holding the data: {"bandai": [set dirs], "przestr": [...], "iclone": [...]};
    archives in `source` are extracted into `scratch` when no extracted copy is found."""
    source = Path(source)
    if not source.is_dir():
        raise UDEError(f"{source}: source folder does not exist")

    def find(root):
        return {"bandai": [d for d in _find_dirs(root, r"Bandai-Namco-Research-Motiondataset-\d+") if (d / "data").is_dir()],
                "przestr": [d for d in _find_dirs(root, "przestr") if (d / "data").is_dir()],
                "iclone": [d for d in _find_dirs(root, "iclone") if (d / "All_BVH").is_dir()]}

    found = find(source)
    for key, archive in (("bandai", BANDAI_ARCHIVE), ("cmu", CMU_ARCHIVE)):
        keys = ["bandai"] if key == "bandai" else ["przestr", "iclone"]
        if any(found[k] for k in keys) or not (source / archive).is_file():
            continue
        there = find(scratch) if scratch.is_dir() else {k: [] for k in found}
        if not any(there[k] for k in keys):
            _extract(source / archive, scratch, log)
            there = find(scratch)
        else:
            log(f"using the already extracted copy of {archive} in {scratch}")
        for k in keys:
            found[k] = there[k]
    if not any(found.values()):
        raise UDEError(f"{source}: no Bandai Namco or CMU data found (neither {BANDAI_ARCHIVE}, "
                       f"{CMU_ARCHIVE} nor their extracted folders)")
    return found


def _read_cmu_csv(iclone_dirs: list[Path]) -> dict[tuple[int, int], dict]:
    rows = {}
    for d in iclone_dirs:
        path = d / "CMU data.csv"
        if not path.is_file():
            continue
        with open(path, newline="", encoding="utf-8", errors="replace") as f:
            for r in csv.DictReader(f):
                try:
                    key = (int(r["Subject"]), int(r["Trial #"]))
                except (KeyError, TypeError, ValueError):
                    continue
                rows[key] = {"description": (r.get("Motion Description") or "").strip(),
                             "framerate": _num(r.get("framerate")), "frames60": _num(r.get("Frames 60fps"))}
    return rows


def _num(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def _bvh_frames(path: Path) -> int | None:
    with open(path, "rb") as f:
        head = f.read(1 << 20)
    m = re.search(rb"Frames\s*:?\s*(\d+)", head)
    return int(m.group(1)) if m else None


def cmu_fps(row: dict | None, frames: int | None, frame_time_fps: float) -> float:
    """The true frame rate of a CMU file. The CSV's `framerate` is the capture rate;
    the iclone conversion resampled trials to 60 fps (its frame count is the CSV's
    'Frames 60fps'), the przestr files are at the capture rate whatever Frame Time says."""
    if not row or not row.get("framerate"):
        return frame_time_fps
    if row.get("frames60") and frames is not None and abs(frames - row["frames60"]) <= 2:
        return 60.0
    return float(row["framerate"])


def list_clips(found: dict[str, list[Path]]) -> tuple[list[SourceClip], list[str]]:
    """Every clip to convert, and notes about files that are skipped before conversion."""
    clips, notes = [], []
    for d in found["bandai"]:
        n = re.search(r"(\d+)$", d.name).group(1)
        for p in sorted((d / "data").glob("*.bvh")):
            m = re.fullmatch(r"dataset-\d+_(.+)_([a-z-]+)_(\d+)", p.stem)
            if not m or m.group(1) not in BANDAI_CONTENT or m.group(2) not in BANDAI_STYLE:
                notes.append(f"{p.name}: file name does not follow dataset-N_content_style_id; skipped")
                continue
            content, style, ident = m.groups()
            clips.append(SourceClip(f"bandai{n}_{content}_{style}_{ident}", "bandai", str(p),
                                    {"set": int(n), "content": content, "style": style}))
    rows = _read_cmu_csv(found["iclone"])
    for kind, dirs in (("przestr", found["przestr"]), ("iclone", found["iclone"])):
        for d in dirs:
            pattern = "data/*/*.bvh" if kind == "przestr" else "All_BVH/subjects/*/*.bvh"
            for p in sorted(d.glob(pattern)):
                m = re.fullmatch(r"0*(\d+)_0*(\d+)", p.stem)
                if not m:
                    notes.append(f"{p.name}: not a subject_trial file name; skipped")
                    continue
                s, t = int(m.group(1)), int(m.group(2))
                row = rows.get((s, t))
                if row is None:
                    notes.append(f"{p.name}: no row in CMU data.csv; the file's frame rate and a generic text are used")
                labels = {"subject": s, "trial": t, "conversion": kind,
                          "description": row["description"] if row else ""}
                labels["csv"] = row  # for the frame rate (convert_clip)
                # both conversions put a T-pose in frame 0, before the capture starts
                clips.append(SourceClip(f"cmu_{s:02d}_{t:02d}", "cmu", str(p), labels, drop_first=True))
    return clips, notes


# --- converting one clip ---------------------------------------------------------------

def _leg_length(bvh, plan) -> float:
    rest = bvh.rest_positions()
    m = plan.mapping
    legs = [np.linalg.norm(rest[m[f"{s}_Knee"]] - rest[m[f"{s}_Hip"]])
            + np.linalg.norm(rest[m[f"{s}_Ankle"]] - rest[m[f"{s}_Knee"]]) for s in "LR"]
    return float(np.mean(legs)) * plan.unit


def smpl_leg_length() -> float:
    from .skeleton import Skeleton

    r = Skeleton().rest_positions()
    return float(np.mean([np.linalg.norm(r[4] - r[1]) + np.linalg.norm(r[7] - r[4]),
                          np.linalg.norm(r[5] - r[2]) + np.linalg.norm(r[8] - r[5])]))


def trim_glitches(motion: Motion, jump_speed: float = 3.0, limb_speed: float = 20.0,
                  snap_speed: float = 15.0, ends: float = 0.1) -> tuple[Motion, int, int]:
    """Cut frames at a clip's ends where the root teleports (a step more than
    `jump_speed` m/s faster than its neighbours) or a limb snaps (a joint, relative to
    the pelvis, more than `limb_speed` m/s faster than its neighbours, or faster than
    `snap_speed` at all: the CMU conversions blend from a calibration T-pose into the
    capture over a few frames); a jump in the middle is an error."""
    if motion.num_frames < 4:
        return motion, 0, 0
    root = np.linalg.norm(np.diff(motion.trans, axis=0), axis=1) * motion.fps
    local = motion.joints() - motion.trans[:, None]
    limb = np.linalg.norm(np.diff(local, axis=0), axis=2).max(axis=1) * motion.fps

    def jumps(v, limit):
        pad = np.pad(v, 5, mode="reflect" if len(v) > 5 else "edge")  # "edge" would copy an end glitch
        med = np.array([np.median(pad[i:i + 11]) for i in range(len(v))])
        return v - med > limit

    bad = jumps(root, jump_speed) | jumps(limb, limb_speed)
    at_ends = np.flatnonzero(bad | (limb > snap_speed))
    if not len(at_ends):
        return motion, 0, 0
    n = motion.num_frames
    # the CMU calibration T-poses last up to half a second; short clips keep their middle
    edge = max(3, int(ends * n), min(int(motion.fps / 2), n // 4))
    head = at_ends[at_ends < edge]
    tail = at_ends[at_ends >= n - 1 - edge]
    middle = np.setdiff1d(np.flatnonzero(bad), np.concatenate([head, tail]))
    if len(middle):
        i = int(middle[0])
        what = f"root jumps {root[i] / motion.fps:.2f} m" if jumps(root, jump_speed)[i] else \
            f"a joint jumps {limb[i] / motion.fps:.2f} m"
        raise UDEError(f"{what} between frames {i} and {i + 1}")
    a = int(head.max()) + 1 if len(head) else 0
    b = int(tail.min()) + 1 if len(tail) else n
    if b - a < 2:
        raise UDEError(f"glitches all through the clip (frames 0-{a} and {b}-{n} would be cut)")
    return Motion(motion.fps, motion.trans[a:b], motion.poses[a:b]), a, n - b


def convert_clip(spec: SourceClip, smpl_leg: float | None = None) -> tuple[Motion, dict]:
    """BVH -> canonical 20 fps SMPL Motion, and what was done to it."""
    from .bvh import read_bvh
    from .retarget import bvh_to_motion, plan_retarget

    bvh = read_bvh(spec.path)
    fps = spec.fps
    file_fps = 1.0 / bvh.frame_time
    if spec.source == "cmu":
        fps = cmu_fps(spec.labels.get("csv"), bvh.num_frames, file_fps)
    motion = bvh_to_motion(bvh, fps=fps)
    if spec.drop_first:
        motion = Motion(motion.fps, motion.trans[1:], motion.poses[1:])
    plan = plan_retarget(bvh)
    leg = _leg_length(bvh, plan)
    if not leg > 0:
        raise UDEError("legs of zero length")
    scale = (smpl_leg or smpl_leg_length()) / leg
    motion = Motion(motion.fps, motion.trans * scale, motion.poses)
    motion, head, tail = trim_glitches(motion)
    motion = motion.resample(TARGET_FPS).canonicalize()
    if motion.num_frames < MIN_FRAMES:
        raise UDEError(f"only {motion.num_frames} frames at 20 fps (fewer than {MIN_FRAMES})")
    if not (np.isfinite(motion.trans).all() and np.isfinite(motion.poses).all()):
        raise UDEError("conversion produced NaN or infinite values")
    info = {"source_fps": round(float(fps or file_fps), 4), "file_fps": round(file_fps, 4),
            "body_scale": round(scale, 4), "trimmed_frames": [head, tail]}
    return motion, info


def _convert_worker(args):
    spec, smpl_leg = args
    try:
        motion, info = convert_clip(spec, smpl_leg)
        return spec.name, spec.labels.get("conversion", spec.source), motion, info, None
    except UDEError as e:
        return spec.name, spec.labels.get("conversion", spec.source), None, None, _one_line(str(e))
    except Exception as e:  # a bug or an unforeseen file: still reported, never dropped silently
        return spec.name, spec.labels.get("conversion", spec.source), None, None, \
            _one_line(f"{type(e).__name__}: {e}")


def _one_line(text: str) -> str:
    return " ".join(text.split())[:300]


def dominant_side(motion: Motion, limb: str, ratio: float = 2.0) -> str | None:
    """'left' / 'right' when one wrist (or ankle) travels `ratio` times further than
    the other relative to the pelvis; None when both are used."""
    j = motion.joints()
    a, b = (20, 21) if limb == "hand" else (7, 8)
    path = [np.linalg.norm(np.diff(j[:, k] - j[:, 0], axis=0), axis=1).sum() for k in (a, b)]
    if path[0] > ratio * path[1]:
        return "left"
    if path[1] > ratio * path[0]:
        return "right"
    return None


# --- splits -----------------------------------------------------------------------------

def stratum(spec: SourceClip) -> str:
    if spec.source == "bandai":
        return f"bandai:{spec.labels['content']}"
    d = (spec.labels.get("description") or "").lower()
    for word, key in (("dance", "dance"), ("walk", "walk"), ("run", "run"), ("jog", "run"), ("jump", "jump"),
                      ("basketball", "basketball"), ("playground", "playground")):
        if word in d:
            return f"cmu:{key}"
    return "cmu:other"


def assign_splits(strata: dict[str, str], seed: int, existing: dict[str, str] | None = None) -> dict[str, str]:
    """Clip name -> split, 85/7.5/7.5 within each stratum, deterministic by seed.
    Names found in `existing` keep their split."""
    by: dict[str, list[str]] = {}
    for name, s in strata.items():
        by.setdefault(s, []).append(name)
    out = {}
    for s, names in sorted(by.items()):
        names = sorted(names)
        rng = np.random.default_rng([seed, zlib.crc32(s.encode())])
        order = [names[i] for i in rng.permutation(len(names))]
        n = len(order)
        n_val = int(np.floor(n * FRACTIONS["val"] + 0.5)) if n >= 4 else 0
        n_test = int(np.floor(n * FRACTIONS["test"] + 0.5)) if n >= 4 else 0
        for i, name in enumerate(order):
            out[name] = "val" if i < n_val else "test" if i < n_val + n_test else "train"
    if existing:
        for name in out:
            if name in existing:
                out[name] = existing[name]
    return out


def read_existing_splits(out: Path) -> dict[str, str] | None:
    path = Path(out) / "splits.json"
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        return {name: split for split, names in doc.items() if split in FRACTIONS for name in names}
    except (ValueError, AttributeError, TypeError) as e:
        raise UDEError(f"{path}: not a readable splits file ({e}); move it away to make a new split") from None


# --- the build --------------------------------------------------------------------------

@dataclass
class BuildConfig:
    source: Path
    out: Path
    scratch: Path | None = None
    limit: int | None = None
    seed: int = 0
    workers: int = 2
    music: bool = True
    music_tempos: int = 8  # pairings per dance clip (and per mirror)
    music_rhythmic: int = 700  # rhythmic clips (walks, runs) paired once each, at most
    music_spread: float = 0.3  # tempo up to +-30 % off the motion's own (music.pair_with_music)
    frame_repr: str = "rot6d"


def _pool_map(fn, items, workers):
    if workers <= 1 or len(items) <= 1:
        yield from map(fn, items)
        return
    import multiprocessing as mp

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with mp.get_context("fork").Pool(workers) as pool:
        yield from pool.imap(fn, items, chunksize=4)


def _pair_worker(args):
    from .music import pair_with_music

    name, motion, seed, spread = args
    try:
        return name, pair_with_music(motion, seed, spread=spread), None
    except UDEError as e:
        return name, None, _one_line(str(e))
    except Exception as e:
        return name, None, _one_line(f"{type(e).__name__}: {e}")


def _is_dance(spec: SourceClip) -> bool:
    if spec.source == "bandai":
        return spec.labels["content"].startswith("dance")
    return stratum(spec) == "cmu:dance"


def _is_rhythmic(spec: SourceClip) -> bool:
    if spec.source == "bandai":
        return spec.labels["content"] in ("walk", "run", "dash", "walk-left", "walk-right", "walk-back")
    return stratum(spec) in ("cmu:walk", "cmu:run")


def build_dataset(cfg: BuildConfig, log=print) -> dict:
    """Build the dataset folder `cfg.out`; returns the report (also in report.json)."""
    t_start = time.time()
    out = Path(cfg.out)
    own_scratch = cfg.scratch is None
    scratch = Path(tempfile.mkdtemp(prefix="ude-data-")) if own_scratch else Path(cfg.scratch)
    try:
        found = locate_sources(Path(cfg.source), scratch, log)
        specs, notes = list_clips(found)
    except BaseException:
        if own_scratch:
            shutil.rmtree(scratch, ignore_errors=True)
        raise
    try:
        return _build(cfg, out, specs, notes, t_start, log)
    finally:
        if own_scratch:
            shutil.rmtree(scratch, ignore_errors=True)


def _build(cfg, out, specs, notes, t_start, log):
    from .dataset import Clip, MotionDataset
    from .features import encode

    if cfg.limit is not None:
        if cfg.limit <= 0:
            raise UDEError("--limit must be a positive number of clips")
        rng = np.random.default_rng(cfg.seed)
        keep = sorted(rng.permutation(len(specs))[:cfg.limit])
        specs = [specs[i] for i in keep]
    log(f"{len(specs)} BVH files to convert "
        f"({sum(s.source == 'bandai' for s in specs)} Bandai Namco, {sum(s.source == 'cmu' for s in specs)} CMU)")
    existing = read_existing_splits(out)
    smpl_leg = smpl_leg_length()

    # 1. Convert every file.
    failures, converted = [], {}
    for i, (name, kind, motion, info, error) in enumerate(
            _pool_map(_convert_worker, [(s, smpl_leg) for s in specs], cfg.workers)):
        spec = specs[i]
        if error:
            failures.append({"name": name, "file": spec.path, "conversion": kind, "reason": error})
            log(f"FAILED {name} ({Path(spec.path).name}): {error}")
        else:
            converted[(name, kind)] = (spec, motion, info)
        if (i + 1) % 250 == 0:
            log(f"  converted {i + 1}/{len(specs)} ({time.time() - t_start:.0f} s)")

    # 2. One version per CMU trial: iclone (converted straight from CMU's AMC files),
    # przestr where iclone failed or lacks the trial.
    chosen: dict[str, tuple] = {}
    duplicates = []
    for (name, kind), item in sorted(converted.items(), key=lambda kv: kv[0][1] != "iclone"):
        if name in chosen:
            duplicates.append({"trial": name, "kept": chosen[name][0].labels.get("conversion", "bandai"),
                               "dropped": kind})
            continue
        chosen[name] = item
    for f in failures:  # a failure that the other conversion covers is noted, not lost
        f["covered_by_other_conversion"] = f["name"] in chosen
    log(f"{len(chosen)} clips converted, {len(failures)} failures, {len(duplicates)} CMU trials in both "
        f"conversions (kept iclone)")
    if not chosen:
        raise UDEError("no clip could be converted; see the failures above")

    # 3. Splits by original clip, stratified by content.
    names = sorted(chosen)
    splits = assign_splits({n: stratum(chosen[n][0]) for n in names}, cfg.seed, existing)

    # 4. Texts, mirrors, features.
    clips, rows, motions_for_music = [], [], []
    offset = 0
    for name in names:
        spec, motion, info = chosen[name]
        split = splits[name]
        rng = np.random.default_rng([cfg.seed, zlib.crc32(name.encode())])
        if spec.source == "bandai":
            content, style = spec.labels["content"], spec.labels["style"]
            side = dominant_side(motion, SIDE_CONTENT[content][0]) if content in SIDE_CONTENT else None
            original_texts = bandai_texts(content, style, rng, side)
            labels = {"content": content, "style": style, "set": spec.labels["set"]}
        else:
            desc = spec.labels.get("description") or ""
            original_texts = cmu_texts(desc) if desc else {"cmu_person": "a person moves"}
            labels = {"description": desc, "subject": spec.labels["subject"], "trial": spec.labels["trial"],
                      "conversion": spec.labels["conversion"]}
        for mirrored in (False, True):
            m = motion.mirror() if mirrored else motion
            by_template, lab = original_texts, dict(labels)
            if mirrored:  # the body's sides swap, and so do the words and the labels
                by_template = {k: swap_left_right(v) for k, v in original_texts.items()}
                for key in ("content", "description"):
                    if key in lab:
                        lab[key] = swap_left_right(lab[key])
            texts, held = split_texts(by_template, split)
            feats = encode(m, cfg.frame_repr)
            clip_name = name + ("_mirror" if mirrored else "")
            tags = dict(lab, mirrored=mirrored, original=name, stratum=stratum(spec), **info)
            if held:
                tags["heldout_texts"] = held
            clips.append(Clip(clip_name, spec.source, split, texts, offset, len(feats), tags=tags))
            rows.append(feats)
            offset += len(feats)
            if cfg.music and (_is_dance(spec) or _is_rhythmic(spec)):
                motions_for_music.append((clip_name, m, _is_dance(spec), len(clips) - 1))

    # 5. Music pairing: every dance clip several times, a seeded choice of rhythmic ones once.
    audio_rows, music_report = [], {"pairs": 0}
    if cfg.music and motions_for_music:
        jobs = []
        for clip_name, m, dance, idx in motions_for_music:
            if dance:
                jobs += [(clip_name, m, v, idx) for v in range(cfg.music_tempos)]
        rhythmic = [x for x in motions_for_music if not x[2] and x[1].seconds >= 2.5]
        rng = np.random.default_rng([cfg.seed, 7])
        picks = sorted(rng.permutation(len(rhythmic))[:cfg.music_rhythmic])
        jobs += [(rhythmic[i][0], rhythmic[i][1], 0, rhythmic[i][3]) for i in picks]
        log(f"pairing {len(jobs)} motions with synthetic music ...")
        args = [(f"{n}_music{v}", m, (cfg.seed * 1_000_003 + zlib.crc32(f"{n}/{v}".encode())) % 2 ** 31,
                 cfg.music_spread) for n, m, v, _ in jobs]
        audio_offset = 0
        stats = {"before": [], "uniform": [], "after": [], "tracked": []}
        by_kind = {"dance": [], "rhythmic": []}
        warp_kinds = {}
        for k, (pname, pair, error) in enumerate(_pool_map(_pair_worker, args, cfg.workers)):
            base = clips[jobs[k][3]]
            if error:
                failures.append({"name": pname, "file": base.tags.get("original"), "conversion": "music",
                                 "reason": error})
                log(f"FAILED music pairing {pname}: {error}")
                continue
            feats = encode(pair.motion, cfg.frame_repr)
            tags = dict(base.tags, music=dict(pair.info, bas_before=round(pair.bas_before, 4),
                                               bas_uniform=round(pair.bas_uniform, 4),
                                               bas_after=round(pair.bas_after, 4),
                                               bas_after_tracked=round(pair.bas_after_tracked, 4),
                                               natural_bpm=round(pair.natural_bpm, 2), ratio=pair.ratio),
                        paired_from=base.name)
            clips.append(Clip(pname, base.source, base.split, list(base.texts), offset, len(feats),
                              audio_start=audio_offset, bpm=float(pair.music.bpm), tags=tags))
            rows.append(feats)
            audio_rows.append(pair.audio)
            offset += len(feats)
            audio_offset += len(pair.audio)
            for key, v in (("before", pair.bas_before), ("uniform", pair.bas_uniform),
                           ("after", pair.bas_after), ("tracked", pair.bas_after_tracked)):
                stats[key].append(v)
            by_kind["dance" if _clip_is_dance(base) else "rhythmic"].append(
                (pair.bas_before, pair.bas_uniform, pair.bas_after))
            warp_kinds[pair.info["warp"]] = warp_kinds.get(pair.info["warp"], 0) + 1
            if (k + 1) % 50 == 0:
                log(f"  paired {k + 1}/{len(args)} ({time.time() - t_start:.0f} s)")
        music_report = {
            "pairs": len(audio_rows),
            "tempo_spread": cfg.music_spread,
            "seconds": round(sum(len(a) for a in audio_rows) / 60.0, 1),
            "bas_before_mean": _mean(stats["before"]), "bas_tempo_only_mean": _mean(stats["uniform"]),
            "bas_after_mean": _mean(stats["after"]), "bas_after_tracked_beats_mean": _mean(stats["tracked"]),
            "by_kind": {k: {"pairs": len(v), "bas_before_mean": _mean([x[0] for x in v]),
                            "bas_tempo_only_mean": _mean([x[1] for x in v]),
                            "bas_after_mean": _mean([x[2] for x in v])} for k, v in by_kind.items() if v},
            "kept_version": warp_kinds,
        }

    # 6. Save.
    motion = np.concatenate(rows).astype(np.float32)
    audio = np.concatenate(audio_rows).astype(np.float32) if audio_rows else None
    report = _report(cfg, specs, notes, failures, duplicates, clips, music_report, t_start)
    info = _info(cfg, report)
    MotionDataset.save(out, clips, motion, audio, cfg.frame_repr, info)
    report["build_seconds"] = round(time.time() - t_start, 1)
    with atomic_output(out / "report.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1))
    with atomic_output(out / "MODEL_CARD_DATA.md") as tmp:
        tmp.write_text(model_card(report))
    log(_summary(report))
    return report


def _clip_is_dance(clip) -> bool:
    content = clip.tags.get("content", "")
    return content.startswith("dance") or clip.tags.get("stratum") == "cmu:dance"


def _mean(xs):
    return round(float(np.mean(xs)), 4) if xs else None


def _report(cfg, specs, notes, failures, duplicates, clips, music, t_start) -> dict:
    counts: dict = {}
    for c in clips:
        kind = "music" if c.has_audio else ("mirror" if c.tags.get("mirrored") else "original")
        d = counts.setdefault(c.source, {}).setdefault(c.split, {"original": 0, "mirror": 0, "music": 0,
                                                                  "frames": 0})
        d[kind] += 1
        d["frames"] += c.length
    hours = {src: round(sum(c.length for c in clips if c.source == src and not c.tags.get("mirrored")
                            and not c.has_audio) / TARGET_FPS / 3600, 3) for src in counts}
    return {
        "source": str(cfg.source), "seed": cfg.seed, "limit": cfg.limit,
        "files": {"bandai": sum(s.source == "bandai" for s in specs),
                  "cmu_przestr": sum(s.labels.get("conversion") == "przestr" for s in specs),
                  "cmu_iclone": sum(s.labels.get("conversion") == "iclone" for s in specs)},
        "clips": counts, "hours_original": hours,
        "hours_all": round(sum(c.length for c in clips) / TARGET_FPS / 3600, 3),
        "failures": failures, "skipped_files": notes, "duplicates": duplicates,
        "dedup_policy": "CMU trials present in both conversions: the iclone version is kept (converted straight "
                        "from CMU's AMC files); przestr is used for trials iclone lacks or fails on",
        "music": music,
        "conversion_seconds": round(time.time() - t_start, 1),
    }


def _info(cfg, report) -> dict:
    from .music import GENRES

    return {
        "fps": TARGET_FPS, "frame_repr": cfg.frame_repr, "seed": cfg.seed,
        "sources": [dict(BANDAI_LICENCE, files=report["files"]["bandai"]),
                    dict(CMU_LICENCE, files=report["files"]["cmu_przestr"] + report["files"]["cmu_iclone"])],
        "licence_note": "Models trained on this set inherit CC BY-NC 4.0 (non-commercial) from the Bandai Namco data.",
        "splits": FRACTIONS, "split_unit": "clip (a mirror and its music pairings stay with the original)",
        "text_templates": {**TEMPLATES, **CMU_TEMPLATES},
        "held_out_templates": {k: ({**TEMPLATES, **CMU_TEMPLATES})[k] for k in HELD_OUT_TEMPLATES + HELD_OUT_CMU},
        "held_out_note": "held-out phrasings appear only in val/test clips (tags.heldout_texts)",
        "processing": ["retarget to SMPL-24 (retarget.bvh_to_motion)",
                       "CMU: true frame rate from CMU data.csv; the T-pose frame 0 of both CMU conversions dropped",
                       "root translation scaled by SMPL leg length / source leg length",
                       "root-teleport frames at clip ends trimmed", "resampled to 20 fps",
                       "canonicalised (first frame faces +Z over the origin, lowest foot on the floor)",
                       "mirrored copy of every clip (left/right swapped in its texts)"],
        "music": {"synthesizer": "ude_core.music.synthesize (numpy; drums, bass, chords, melody)",
                  "genres": sorted(GENRES),
                  "bpm_range": [70, 180], "pairs": report["music"].get("pairs", 0),
                  "pairing": "motion time-warped so its kinematic beats land on the music's beats "
                             "(music.pair_with_music)"},
        "dedup_policy": report["dedup_policy"],
    }


def _summary(r: dict) -> str:
    lines = ["", "dataset summary"]
    for src, by in sorted(r["clips"].items()):
        for split in ("train", "val", "test"):
            d = by.get(split)
            if d:
                lines.append(f"  {src:7s} {split:5s} {d['original']:5d} clips + {d['mirror']:5d} mirrors + "
                             f"{d['music']:4d} music pairs, {d['frames'] / TARGET_FPS / 3600:.2f} h")
    lines.append(f"  hours of original motion: {r['hours_original']}; with mirrors and music pairs: {r['hours_all']}")
    lost = [f for f in r["failures"] if not f.get("covered_by_other_conversion")]
    lines.append(f"  failures: {len(r['failures'])} ({len(lost)} not covered by another conversion)")
    for f in r["failures"]:
        lines.append(f"    {f['name']} [{f['conversion']}]: {f['reason']}")
    m = r["music"]
    if m.get("pairs"):
        lines.append(f"  music: {m['pairs']} pairs, {m['seconds'] / 60:.1f} min; Beat Align Score before "
                     f"{m['bas_before_mean']}, tempo only {m['bas_tempo_only_mean']}, after {m['bas_after_mean']} "
                     f"(after, against librosa-tracked beats: {m['bas_after_tracked_beats_mean']})")
        for kind, d in m["by_kind"].items():
            lines.append(f"    {kind}: {d['pairs']} pairs, BAS before {d['bas_before_mean']}, tempo only "
                         f"{d['bas_tempo_only_mean']}, after {d['bas_after_mean']}")
    if "build_seconds" in r:
        lines.append(f"  build time: {r['build_seconds']:.0f} s")
    return "\n".join(lines)


def model_card(r: dict) -> str:
    """The data section of the model card, from a build report."""
    out = ["# Model card: training data", "",
           "## Sources and licences", "",
           f"- **{BANDAI_LICENCE['name']}** — licence **{BANDAI_LICENCE['licence']}**. Attribution: "
           f"{BANDAI_LICENCE['attribution']} {BANDAI_LICENCE['url']}",
           f"- **{CMU_LICENCE['name']}** — {CMU_LICENCE['licence']}. Acknowledgement: \"{CMU_LICENCE['attribution']}\"",
           "",
           "A model trained on this data inherits the **non-commercial** term of CC BY-NC 4.0 from the "
           "Bandai Namco data: it may not be used commercially.", "",
           "## Clips and hours", "",
           "| source | split | clips | mirrors | music pairs | hours (all) |", "|---|---|---|---|---|---|"]
    for src, by in sorted(r["clips"].items()):
        for split in ("train", "val", "test"):
            d = by.get(split)
            if d:
                out.append(f"| {src} | {split} | {d['original']} | {d['mirror']} | {d['music']} | "
                           f"{d['frames'] / TARGET_FPS / 3600:.2f} |")
    out += ["", f"Hours of original (unmirrored, unpaired) motion per source: "
                f"{', '.join(f'{k} {v:.2f} h' for k, v in sorted(r['hours_original'].items()))}. "
                f"All clips including mirrors and music pairings: {r['hours_all']:.2f} h.", "",
            f"Files found: {r['files']['bandai']} Bandai Namco BVH, {r['files']['cmu_przestr']} CMU (przestr), "
            f"{r['files']['cmu_iclone']} CMU (iclone). {len(r['duplicates'])} CMU trials exist in both "
            f"conversions; {r['dedup_policy']}. Failures: {len(r['failures'])} (in report.json)"
            + "".join(f"; {f['name']}: {f['reason']}" for f in r["failures"][:10]) + ".", "",
            "Processing: retargeted to SMPL-24, CMU at its true capture rate (CMU data.csv), root translation "
            "scaled to SMPL's leg length, 20 fps, canonicalised, and mirrored (texts with left/right swapped). "
            "Split 85/7.5/7.5 by clip, stratified by content label; mirrors and music pairings stay in their "
            "original's split.", "",
            "## Text descriptions", "",
            "Built from the labels: Bandai content + style in several phrasings (e.g. \"an elderly person waves "
            "with the right hand\", \"someone walks backwards, looking tired\"), CMU's descriptions turned into "
            "sentences. Some phrasings (\"a clip of ...\", \"in this clip, ...\", \"the subject ...\") are held out of "
            "training and appear only in val/test clips (tags.heldout_texts), to test "
            "generalisation to unseen wordings. The vocabulary is small (25 Bandai actions, 19 styles and "
            "CMU's descriptions): prompts far from it will not be understood well.", "",
            "## Music pairing", ""]
    m = r["music"]
    if m.get("pairs"):
        out += [f"No music comes with this motion. {m['pairs']} clips ({m['seconds'] / 60:.1f} min) — dance "
                "(CMU subject 5, Bandai dance) several times at different tempos, and a seeded choice of walks and "
                "runs — were paired with music from the project's own numpy synthesizer (drums, bass, chords, "
                "melody; four-on-the-floor, backbeat rock, half-time, waltz 3/4, swing; 70-180 BPM). The motion "
                "is time-warped so its kinematic beats land on the music's known beats, at a tempo up to "
                f"{100 * m.get('tempo_spread', 0.12):.0f} % off the motion's own (or half / double it), so the "
                "same steps come at many tempos.",
                f"Beat Align Score (AIST++ definition, 60 fps) of the paired data: {m['bas_before_mean']} before "
                f"warping, {m['bas_tempo_only_mean']} with the tempo matched only, {m['bas_after_mean']} after "
                f"(against the beats librosa tracks in the audio: {m['bas_after_tracked_beats_mean']}); "
                "AIST++'s real dance scores 0.237 (its motion was not warped)."]
        for kind, d in m["by_kind"].items():
            out.append(f"- {kind}: {d['pairs']} pairs; BAS {d['bas_before_mean']} before, {d['bas_tempo_only_mean']} "
                       f"tempo only, {d['bas_after_mean']} after.")
        out.append("")
    else:
        out += ["This build has no music pairing.", ""]
    out += ["## Known limits", "",
            "- Synthetic music only: simple timbres and steady tempos; real recordings (vocals, rubato, dense "
            "mixes) are out of distribution for the audio branch.",
            "- Little dance: about 3.5 minutes of real dance (CMU subject 5 ballet-like modern dance, one Bandai "
            "dance); music-driven motion will look like these and like warped walks and runs.",
            "- Retargeting from 22- to 100-joint skeletons onto the SMPL mean body: no hand or finger motion, "
            "proportions normalised to one body, some foot sliding.",
            "- Bandai clips are short (about 4.5 s on average) and more than half are gestures made standing in "
            "place (waves, raised hands, bows).",
            "- Actors' styles are acted labels (\"giant\", \"chimpira\" = a swaggering thug); texts describe the "
            "label, not what a viewer might say.", ""]
    return "\n".join(out)


# --- command line -----------------------------------------------------------------------

def add_data_parser(subparsers) -> None:
    """Register `ude data build ...` on the `ude` command's subparsers."""
    data = subparsers.add_parser("data", help="build the processed training set")
    sub = data.add_subparsers(dest="data_command", required=True)
    b = sub.add_parser("build", help="convert the Bandai Namco / CMU archives into a dataset folder")
    b.add_argument("--source", required=True,
                   help="folder with bandai-namco-motion.tar.xz / cmu-mocap-subset.tar.xz or their extracted contents")
    b.add_argument("--out", required=True, help="dataset folder to write (an existing splits.json there is kept)")
    b.add_argument("--scratch", help="where archives are extracted (default: a temporary folder, removed after)")
    b.add_argument("--limit", type=int, help="convert only this many BVH files (a seeded choice), for quick runs")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    b.add_argument("--music-tempos", type=int, default=8, help="music pairings per dance clip (default 8)")
    b.add_argument("--music-rhythmic", type=int, default=700,
                   help="walk/run clips paired with music once each, at most (default 700)")
    b.add_argument("--music-spread", type=float, default=0.3,
                   help="how far a paired tempo may lie from the motion's own, as a fraction (default 0.3)")
    b.add_argument("--no-music", action="store_true", help="skip the music pairing")
    b.set_defaults(func=cmd_data_build)


def cmd_data_build(a) -> int:
    if a.workers < 1:
        raise UDEError("--workers must be at least 1")
    if not 0 <= a.music_spread < 0.9:
        raise UDEError(f"--music-spread must be in 0..0.9, got {a.music_spread}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = BuildConfig(Path(a.source), out, Path(a.scratch) if a.scratch else None, a.limit, a.seed,
                      a.workers, not a.no_music, a.music_tempos, a.music_rhythmic, a.music_spread)

    def log(msg):
        print(msg, flush=True)

    report = build_dataset(cfg, log)
    print(f"{out}: {sum(sum(d['original'] + d['mirror'] + d['music'] for d in by.values()) for by in report['clips'].values())} "
          f"clips; report in {out / 'report.json'}", file=sys.stderr)
    return 0

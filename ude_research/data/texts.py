"""Text descriptions of the training clips: phrasings from Bandai's labels and CMU's descriptions."""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

import numpy as np

from ude_core.errors import UDEError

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


# --- descriptions of a music pairing -----------------------------------------------------

MUSIC_MOODS = ("happy", "sad", "angry", "proud", "not-confident", "masculine", "feminine", "childish", "old",
               "tired", "active", "giant", "chimpira")
MUSIC_PHRASES = ("to the beat", "to the music", "in time with the music", "to the rhythm", "on the beat",
                 "to the song")


def text_key(text: str) -> str:
    """A text as compared with others: lower case, single spaces, no end punctuation."""
    return " ".join(text.lower().strip(" .!?").split())


def evaluation_prompts() -> frozenset[str]:
    """The prompts of the checks, as `text_key`s: generated descriptions never take one."""
    from ude_research.eval.dev_prompts import DEV_PROMPTS
    from ude_research.eval.music_check import PROMPTS as MUSIC_PROMPTS
    from ude_research.eval.prompt_set import PROMPTS

    every = [*MUSIC_PROMPTS, *(p for v in (*PROMPTS.values(), *DEV_PROMPTS.values()) for p in v)]
    return frozenset(text_key(p) for p in every)


def music_pair_texts(texts: list[str], dance: bool, key: str, avoid=frozenset(), legs_held: bool = False) -> list[str]:
    """A music pairing's descriptions: its clip's own, four of them with the music named
    ("a person walks to the music"), and for a dance six more in a mood ("dances happily"),
    since the clips that carry style words are nearly all walks and runs. Without these a
    prompt's style word or its "to the beat" decides what the music makes (a happy person
    walks), not its verb. A dance on held legs (`music_pairs.hold_legs`) gets ten texts of
    an upper-body dance instead of its clip's, which say nothing of the feet. `key` seeds
    the choice; texts whose `text_key` is in `avoid` (evaluation prompts) are never added."""
    from ude_research.data.phrasings import natural_texts

    rng = np.random.default_rng(zlib.crc32(key.encode()))
    if legs_held:
        made = natural_texts("dance-upper-body", "normal", None, rng, n=5)
        made += natural_texts("dance-upper-body", MUSIC_MOODS[int(rng.integers(len(MUSIC_MOODS)))], None, rng, n=5)
        return [t for t in dict.fromkeys(made) if text_key(t) not in avoid]
    extra = [f"{t.rstrip(' .!?')} {MUSIC_PHRASES[int(rng.integers(len(MUSIC_PHRASES)))]}"
             for t in rng.permutation(texts)[:4]]
    if dance:
        extra += natural_texts("dance-short", MUSIC_MOODS[int(rng.integers(len(MUSIC_MOODS)))], None, rng, n=6)
    return list(dict.fromkeys(list(texts) + [t for t in extra if text_key(t) not in avoid]))

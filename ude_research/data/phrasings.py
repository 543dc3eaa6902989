"""Many natural descriptions of each Bandai motion kind, worded the way users type prompts.

The templates in `texts.py` give each kind three phrasings, so a model trained on them
knows "walks forward" but not "strolls ahead at a relaxed pace", "bow" or "kick!". This
module words every kind in many ways (synonyms, body parts, speed and direction words)
and mixes sentence forms: subject + verb, gerunds, commands, long sentences, casual
wording and the odd typo.

Phrases are written once, in the base form ("lift a foot and ~kick out"), because the
third person, the gerund and the imperative all follow from it by rule, whereas going
back from "goes" or "dances" to the base is guesswork. In the sources:
  "~verb"    a later verb that is conjugated like the first word,
  "{their}"  a possessive that follows the subject (his / her / their / your),
  "{side}"   "left" or "right".
Left/right stay the plain words "left" and "right" (never "leftward"), because the build
mirrors clips and swaps those words with `ude_core.motion.motion.swap_left_right`.
"""

from __future__ import annotations

import re

import numpy as np

from ude_core.errors import UDEError
from ude_research.data.texts import BANDAI_STYLE

# --- verb phrases, base form ------------------------------------------------------------

_DANCE = (
    "dance", "dance to the music", "groove to the beat", "dance freely", "bust some moves",
    "move to the rhythm", "dance around", "perform a dance", "sway and ~spin to the music",
    "dance with big arm movements", "show off some dance moves", "dance to a song",
    "move the whole body to the beat", "break into a dance", "step and ~sway to the music",
    "shimmy and ~twirl", "jam to the music", "bop along to the beat", "dance a routine",
    "get down on the dance floor", "groove and ~bounce to the rhythm", "perform some dance steps",
)

# Kinds whose side is fixed by the label use "{side}" too, filled from the label.
_ONE_HAND_WAVE = (
    "wave with the {side} hand", "wave the {side} hand", "raise the {side} hand and ~wave",
    "wave hello with the {side} hand", "lift the {side} arm and ~wave", "give a wave with the {side} hand",
    "say hi with the {side} hand", "greet someone with a wave of the {side} hand",
    "wave the {side} hand back and forth", "wave {their} {side} hand in the air",
    "wave the {side} arm from side to side", "put up the {side} hand and ~wave",
    "wave at someone with the {side} hand", "give a friendly wave with the {side} hand",
    "wave the {side} hand over the head", "hold up the {side} hand and ~wave it",
    "wave a greeting with the {side} hand",
)
_ONE_HAND_RAISE = (
    "raise the {side} hand", "lift the {side} arm up", "put the {side} hand up",
    "raise the {side} arm above the head", "put up the {side} hand", "hold the {side} hand up high",
    "reach up with the {side} hand", "stretch the {side} arm upward", "lift the {side} hand over the head",
    "shoot the {side} hand up", "raise the {side} hand high in the air", "put the {side} arm in the air",
    "raise {their} {side} hand", "bring the {side} arm up over the head", "hold up the {side} arm",
    "raise the {side} arm straight up", "stick the {side} hand up", "reach the {side} arm toward the sky",
)
# Directions use "{side}" in the source and are filled once per kind.
_WALK_SIDE = (
    "walk forward and to the {side}", "walk diagonally to the {side}", "walk off towards the {side}",
    "veer to the {side}", "veer {side} while walking", "head diagonally {side}",
    "drift to the {side} while walking", "angle off to the {side}", "walk at an angle to the {side}",
    "take a diagonal path to the {side}", "cut diagonally across to the {side}",
    "walk ahead, bearing {side}", "move forward and {side}", "stroll diagonally to the {side}",
    "walk toward the {side} side", "head off to the {side} at an angle",
    "step diagonally forward to the {side}", "walk on a diagonal to the {side}",
    "slant off to the {side}", "wander off to the {side}", "walk forward, drifting {side}",
)
_WALK_TURN = (
    "walk and ~turn {side}", "walk forward, then ~turn to the {side}", "turn {side} while walking",
    "curve to the {side} while walking", "walk in a curve to the {side}", "make a {side} turn while walking",
    "walk and ~curve around to the {side}", "round a corner to the {side}", "take a {side} turn",
    "turn {side} mid-stride", "walk, turning to the {side}", "walk in an arc to the {side}",
    "follow a curve to the {side}", "pivot {side} while walking", "walk ahead and ~swing round to the {side}",
    "change direction to the {side} while walking", "walk along a path that bends to the {side}",
    "turn to the {side} and ~keep walking", "walk, then ~turn {side}", "circle to the {side} while walking",
    "walk around a corner to the {side}", "steer to the {side} while walking",
)

_BASE: dict[str, tuple[str, ...]] = {
    "walk": (
        "walk", "walk forward", "walk straight ahead", "take a walk", "stroll forward",
        "stroll ahead at a relaxed pace", "amble along", "walk at an easy pace", "pace forward",
        "head straight ahead", "walk at a normal pace", "take a few steps forward", "walk in a straight line",
        "move forward at a walking pace", "walk ahead calmly", "go for a walk", "stroll along",
        "saunter forward", "walk casually", "walk ahead with steady steps", "wander forward",
        "make {their} way forward on foot", "walk, swinging the arms naturally", "advance at a walk",
    ),
    "run": (
        "run", "run forward", "jog ahead", "jog forward", "run at a steady pace", "go for a jog",
        "jog along", "trot forward", "run at a moderate pace", "break into a jog", "run straight ahead",
        "lope along", "run ahead at an even pace", "jog in a straight line", "run, pumping the arms",
        "do a light jog", "run forward at a comfortable speed", "keep a steady running pace",
        "jog at an easy pace", "run along, not too fast", "move forward at a jog", "head forward at a jog",
    ),
    "dash": (
        "dash", "dash forward", "sprint ahead", "break into a sprint", "sprint as fast as possible",
        "run as fast as possible", "run at full speed", "race forward", "bolt ahead", "rush forward",
        "charge ahead at top speed", "dart forward", "sprint flat out", "run flat out",
        "dash ahead in a burst of speed", "go full speed ahead", "sprint forward with big strides",
        "run forward really fast", "make a quick dash forward", "hurry forward at top speed",
        "zoom forward", "race ahead at top speed", "sprint hard",
    ),
    "walk-back": (
        "walk backwards", "step backwards", "back away", "back up", "retreat a few steps", "walk in reverse",
        "move backwards", "step back", "take a few steps back", "back off", "retreat backwards",
        "edge backwards", "shuffle backwards", "walk back without turning around",
        "walk backwards, still facing forward", "reverse a few paces", "move back step by step",
        "back away carefully", "walk backward", "retreat while facing ahead", "step back one foot at a time",
        "pace backwards", "go backwards", "inch backwards",
    ),
    "walk-left": tuple(p.replace("{side}", "left") for p in _WALK_SIDE),
    "walk-right": tuple(p.replace("{side}", "right") for p in _WALK_SIDE),
    "walk-turn-left": tuple(p.replace("{side}", "left") for p in _WALK_TURN),
    "walk-turn-right": tuple(p.replace("{side}", "right") for p in _WALK_TURN),
    "bow": (
        "bow", "bow politely", "take a bow", "bow deeply", "bend forward at the waist", "give a polite bow",
        "bow {their} head and upper body", "lean forward in a bow", "make a respectful bow",
        "bow in greeting", "bend at the waist to bow", "lower the upper body in a bow", "dip into a bow",
        "bow courteously", "give a formal bow", "bow low", "do a quick bow", "bow respectfully",
        "bow, lowering the head", "take a deep bow", "fold forward at the hips in a bow", "offer a bow",
        "bow in thanks",
    ),
    "bye": (
        "wave goodbye", "wave a hand to say goodbye", "say goodbye with a wave", "wave bye", "wave farewell",
        "bid farewell with a wave", "wave bye-bye with one hand", "wave someone off",
        "see someone off with a wave", "lift a hand and ~wave goodbye", "give a goodbye wave",
        "wave goodbye to a friend", "wave as a farewell", "say bye with a raised hand",
        "wave a hand from side to side to say goodbye", "raise a hand to say goodbye",
        "wave goodbye with one hand", "give a little farewell wave", "send someone off with a wave",
        "say farewell with a wave of the hand", "wave {their} hand goodbye",
    ),
    "byebye": (
        "wave goodbye with both hands", "wave both arms to say goodbye", "wave a big goodbye",
        "wave both hands to say bye-bye", "say bye-bye with both hands", "give a big two-handed goodbye wave",
        "wave both arms over the head to say farewell", "bid farewell with both hands waving",
        "wave goodbye wildly with both arms", "wave bye-bye with both hands up high",
        "raise both hands and ~wave goodbye", "wave farewell with both hands", "say goodbye, waving both arms",
        "give a big farewell wave with both hands", "wave both hands from side to side to say goodbye",
        "wave goodbye with both arms raised", "wave both hands to see someone off",
        "send someone off with both hands waving", "wave a two-handed goodbye", "wave bye with both hands",
        "wave goodbye, both arms in the air",
    ),
    "guide": (
        "gesture to show someone the way", "point the way with an open hand", "guide someone with a sweep of the arm",
        "show someone the way", "usher someone along", "direct someone with a hand gesture",
        "motion someone forward", "indicate the way with an open palm", "gesture towards the path ahead",
        "lead the way with a gesture", "show the way with an outstretched arm", "point out the direction",
        "present the way with an open hand", "sweep an arm to show the direction",
        "welcome someone in with a wave of the hand", "invite someone to go ahead",
        "extend an arm to guide someone", "gesture politely to lead someone on", "guide a guest along",
        "direct the way like a tour guide", "usher a guest in with an open palm",
        "motion with the hand to show where to go",
    ),
    "respond": (
        "raise a hand to answer", "respond by putting a hand up", "put a hand up to reply",
        "answer with a raised hand", "raise a hand in response", "put up a hand to answer",
        "reply with a quick raise of the hand", "acknowledge someone with a raised hand",
        "lift a hand to respond", "respond with a hand gesture", "answer by lifting a hand",
        "put a hand up in reply", "raise one hand to answer a question", "shoot a hand up to answer",
        "signal a reply with a raised hand", "hold up a hand in answer", "raise a hand like a student answering",
        "put a hand in the air to respond", "reply by raising an arm", "respond to someone with a raised arm",
        "raise {their} hand to answer",
    ),
    "call": (
        "call out to someone", "call someone over", "shout to someone far away", "beckon someone over",
        "wave someone over", "yell to get someone's attention", "call out with a hand by the mouth",
        "cup the hands around the mouth and ~shout", "shout out a name", "call to a friend in the distance",
        "beckon with a hand", "summon someone with a wave", "hail someone", "call out loudly",
        "motion for someone to come closer", "gesture for someone to come over", "shout and ~wave someone over",
        "call over to a friend", "yell across to someone", "call out, waving an arm",
        "beckon someone to come here", "signal someone to come over",
    ),
    "punch": (
        "punch", "throw punches", "punch the air", "box, throwing a series of punches", "jab and ~punch",
        "throw a flurry of punches", "shadowbox", "punch forward", "throw a few jabs",
        "throw a quick combination of punches", "punch with clenched fists", "strike out with the fists",
        "throw jabs and hooks", "punch repeatedly", "box the air", "throw a straight punch",
        "fight, throwing punches", "punch like a boxer", "let loose a series of punches", "throw hard punches",
        "spar with an imaginary opponent", "throw a one-two punch", "lunge forward with a punch",
        "jab at the air", "pummel the air",
    ),
    "kick": (
        "kick", "throw kicks", "kick the air", "swing a leg up in a kick", "lift a foot and ~kick out",
        "kick out with a leg", "deliver a high kick", "throw a front kick", "kick forward",
        "snap a kick forward", "swing the leg up high", "do a martial arts kick", "kick out hard",
        "throw a quick kick", "kick high into the air", "launch a kick", "kick at an imaginary target",
        "raise a knee and ~kick out", "kick like a fighter", "aim a kick forward", "strike with a kick",
        "throw a powerful kick", "perform a kick",
    ),
    "slash": (
        "slash", "slash with a sword", "swing a sword", "cut through the air with a blade", "slash the air",
        "swing a blade", "make a sword cut", "strike with a sword", "slice through the air with a sword",
        "hack with a sword", "swing a katana", "slash downward with a sword", "cut with a sword in a big arc",
        "swing a weapon in a slashing motion", "make a slashing attack", "chop with a sword",
        "swipe with a blade", "lunge and ~slash with a sword", "attack with a sword slash",
        "swing a sword diagonally", "slash at an enemy", "cleave the air with a blade", "deliver a sword strike",
        "swing an imaginary sword",
    ),
    "dance-long": _DANCE + (
        "perform a long dance", "dance for a long time", "dance a long routine", "keep dancing for a while",
        "dance on and on",
    ),
    "dance-short": _DANCE + (
        "perform a short dance", "do a quick dance", "dance briefly", "dance a short routine",
        "do a little dance",
    ),
    "wave-both-hands": (
        "wave both hands", "wave with both arms", "wave both hands in the air", "wave both arms above the head",
        "wave both hands back and forth", "raise both hands and ~wave", "wave hello with both hands",
        "give a big two-handed wave", "wave both arms wildly", "wave both arms from side to side",
        "wave with both hands high", "wave both arms to get attention", "flail both arms in a wave",
        "greet someone with both hands waving", "wave excitedly with both hands", "say hi with both hands",
        "wave both hands over the head", "throw both arms up and ~wave", "wave both hands at someone",
        "wave both arms in greeting", "wave with both hands raised", "swing both arms overhead in a wave",
    ),
    "wave-left-hand": ("wave hello", "wave a hand", "give a friendly wave", "wave at someone", "wave one hand")
    + tuple(p.replace("{side}", "left") for p in _ONE_HAND_WAVE),
    "wave-right-hand": ("wave hello", "wave a hand", "give a friendly wave", "wave at someone", "wave one hand")
    + tuple(p.replace("{side}", "right") for p in _ONE_HAND_WAVE),
    "raise-up-both-hands": (
        "raise both hands", "lift both arms up", "put both hands up in the air", "raise both arms above the head",
        "throw both hands up", "bring both arms up over the head", "lift both hands high",
        "reach both arms up to the sky", "stretch both arms upward", "hold both hands up",
        "put both arms in the air", "raise both hands overhead", "lift both arms straight up",
        "shoot both arms up", "raise both hands high in the air", "put both hands up", "hold both arms up high",
        "raise both arms up together", "reach up with both hands", "thrust both arms up",
        "lift both arms over the head",
    ),
    "raise-up-left-hand": ("raise a hand", "put a hand up", "raise one arm")
    + tuple(p.replace("{side}", "left") for p in _ONE_HAND_RAISE),
    "raise-up-right-hand": ("raise a hand", "put a hand up", "raise one arm")
    + tuple(p.replace("{side}", "right") for p in _ONE_HAND_RAISE),
}

# Side phrasings, used when the clip measurably favours one hand or leg (texts.SIDE_CONTENT)
# or when the label names the side.
_SIDE_BASE: dict[str, tuple[str, ...]] = {
    "bye": ("wave goodbye with the {side} hand", "wave bye with the {side} hand",
            "raise the {side} hand and ~wave goodbye", "say goodbye with a wave of the {side} hand",
            "wave farewell with {their} {side} hand"),
    "guide": ("show the way with the {side} hand", "point the way with the {side} hand",
              "gesture with the {side} arm to show the way", "guide someone with a sweep of the {side} arm",
              "usher someone along with the {side} hand"),
    "respond": ("raise the {side} hand to answer", "put the {side} hand up to reply",
                "answer with the {side} hand raised", "lift the {side} arm in response"),
    "punch": ("throw punches, mostly with the {side} fist", "punch with the {side} fist",
              "jab with the {side} hand", "lead with the {side} fist", "punch the air with the {side} hand"),
    "kick": ("kick with the {side} leg", "swing the {side} leg up", "kick out with the {side} foot",
             "lift the {side} foot and ~kick", "throw a kick with the {side} leg", "kick high with the {side} leg",
             "snap the {side} leg forward in a kick"),
    "slash": ("slash with a sword in the {side} hand", "swing a sword with the {side} hand",
              "hold a blade in the {side} hand and ~slash", "cut through the air with the {side} arm",
              "slash with the {side} arm"),
    "wave-left-hand": _ONE_HAND_WAVE, "wave-right-hand": _ONE_HAND_WAVE,
    "raise-up-left-hand": _ONE_HAND_RAISE, "raise-up-right-hand": _ONE_HAND_RAISE,
}
_LABEL_SIDE = {c: s for c in _BASE for s in ("left", "right") if c.endswith(f"-{s}-hand")}

# Kinds that no capture shows and the data build makes from one that does
# (music_pairs.hold_legs: a dance on still legs). Worded apart from music_check's prompts
# ("dances with the arms only"), which stay a test of the words' meaning.
_MADE_BASE: dict[str, tuple[str, ...]] = {
    "dance-upper-body": (
        "dance with just the upper body", "dance from the waist up", "keep the feet planted and ~dance",
        "groove with the shoulders and arms", "sway the torso and ~swing the arms", "do an upper-body dance",
        "dance without moving the feet", "dance with the upper body, legs still", "stand still and ~dance",
        "move {their} arms and shoulders to the beat", "bop the shoulders and ~swing the arms",
        "dance rooted to the spot", "dance with the top half of the body", "dance without taking a step",
        "keep the legs still and ~groove", "dance with the arms and chest", "throw the arms around, feet fixed",
        "stay planted and ~move the arms to the rhythm", "do arm and shoulder moves to the song",
        "dance standing, with the legs kept still",
    ),
}

# --- conjugation ------------------------------------------------------------------------


def _third_word(verb: str) -> str:
    if verb.endswith(("s", "sh", "ch", "x", "z", "o")):
        return verb + "es"  # goes, does, punches, boxes
    if re.search(r"[^aeiou]y$", verb):
        return verb[:-1] + "ies"  # hurries, shimmies
    return verb + "s"


def _gerund_word(verb: str) -> str:
    if verb.endswith("ie"):
        return verb[:-2] + "ying"
    if verb.endswith(("ee", "oe", "ye")):
        return verb + "ing"  # seeing
    if verb.endswith("e"):
        return verb[:-1] + "ing"  # dancing, waving
    if re.fullmatch(r"[^aeiou]*[aeiou][^aeiouwxy]", verb):
        return verb + verb[-1] + "ing"  # one syllable ending consonant-vowel-consonant: running, stepping
    return verb + "ing"


def _conjugate(phrase: str, form: str) -> str:
    """form 'third' | 'gerund' | 'base': the first word and every "~verb" take that form."""
    fn = {"third": _third_word, "gerund": _gerund_word, "base": lambda v: v}[form]
    return re.sub(r"(?:^|~)([a-z]+)", lambda m: fn(m.group(1)), phrase)


def _public(phrase: str) -> str:
    return _conjugate(phrase, "third").replace("{their}", "their")


KIND_VERBS: dict[str, tuple[str, ...]] = {c: tuple(_public(p) for p in ps) for c, ps in _BASE.items()}
SIDE_VERBS: dict[str, tuple[str, ...]] = {c: tuple(_public(p) for p in ps) for c, ps in _SIDE_BASE.items()}

# --- subjects and styles ----------------------------------------------------------------

SUBJECTS: tuple[str, ...] = (
    "a person", "someone", "he", "she", "a man", "a woman", "a dancer", "my character", "the guy", "a girl",
    "an actor", "the figure", "a boy", "the character", "the man", "the woman", "a guy", "a lady",
    "the avatar", "a performer", "my avatar", "the model", "the actor", "somebody", "a human",
    "the dancer", "this guy", "a character", "a fellow", "the hero", "the player", "my guy",
)
_HIS = {"he", "man", "guy", "boy", "fellow", "grandpa", "gentleman", "showman"}
_HER = {"she", "woman", "girl", "lady", "grandma"}
# Nouns that read well after a style adjective ("an elderly woman", "a tired dancer").
_NOUNS = ("man", "woman", "person", "guy", "girl", "boy", "dancer", "character", "figure", "lady",
          "fellow", "actor")


# Extra style words beyond texts.BANDAI_STYLE: (adjectives, whole people, adverbs, manners).
_EXTRA: dict[str, tuple[tuple[str, ...], ...]] = {
    "happy": (("happy", "cheerful", "joyful", "smiling", "upbeat"), (),
              ("happily", "cheerfully", "joyfully", "gleefully"),
              ("with a big smile", "in a good mood", "smiling", "beaming with joy")),
    "sad": (("sad", "gloomy", "unhappy", "downcast", "depressed"), (),
            ("sadly", "gloomily", "miserably", "glumly"),
            ("head hanging low", "looking down", "in a gloomy mood", "looking miserable")),
    "angry": (("angry", "furious", "mad", "irritated", "annoyed"), (),
              ("angrily", "furiously", "irritably", "aggressively"),
              ("full of rage", "looking furious", "fuming", "in a bad temper")),
    "proud": (("proud", "confident", "self-assured", "haughty"), (),
              ("proudly", "confidently", "haughtily"),
              ("chin held high", "head held high", "with an air of pride")),
    "not-confident": (("shy", "timid", "nervous", "insecure", "unsure", "hesitant"), (),
                      ("timidly", "hesitantly", "nervously", "shyly", "awkwardly"),
                      ("looking unsure", "looking nervous", "without much confidence", "a bit unsure")),
    "masculine": (("manly", "macho", "rugged", "burly", "tough"), ("a macho man", "a tough guy"),
                  ("boldly", "firmly", "powerfully"),
                  ("in a very manly way", "with a macho attitude", "with broad, manly movements")),
    "feminine": (("graceful", "elegant", "ladylike", "dainty"), ("an elegant lady",),
                 ("gracefully", "elegantly", "daintily"),
                 ("with elegant, feminine movements", "in a ladylike way", "with a feminine touch")),
    "childish": (("childish", "playful", "childlike"),
                 ("a kid", "a little kid", "a little boy", "a little girl", "a child"),
                 ("playfully", "childishly"), ("like a little kid", "like a playful child", "acting like a kid")),
    "old": (("old", "elderly", "aged", "frail old"),
            ("an old man", "an old woman", "an elderly man", "an elderly woman", "an old lady", "a grandpa",
             "a grandma", "a senior citizen", "an old guy"),
            ("stiffly", "shakily", "carefully", "slowly"),
            ("like someone very old", "with stiff old joints", "hunched over with age", "looking old")),
    "tired": (("tired", "weary", "sleepy", "drowsy", "worn-out"), (),
              ("wearily", "tiredly", "sluggishly", "lazily", "slowly"),
              ("looking tired", "half asleep", "barely awake", "looking worn out")),
    "exhausted": (("exhausted", "drained", "worn-out"), (),
                  ("wearily", "sluggishly", "heavily", "slowly"),
                  ("completely exhausted", "out of breath", "barely able to go on", "dead tired")),
    "active": (("energetic", "lively", "active", "peppy", "sporty", "bouncy"), (),
               ("energetically", "briskly", "vigorously", "eagerly"),
               ("full of energy", "with lots of pep", "bursting with energy")),
    "musical": (("theatrical", "showy", "dramatic"),
                ("a musical performer", "a broadway star", "a stage actor", "a showman"),
                ("theatrically", "dramatically", "flamboyantly"),
                ("like on a broadway stage", "with big theatrical gestures", "like in a musical", "with showy flair")),
    "giant": (("giant", "huge", "hulking", "massive", "heavy"), ("a giant", "an ogre", "a big heavy guy", "a huge man"),
              ("heavily", "ponderously", "clumsily"),
              ("like a lumbering giant", "with heavy, lumbering movements", "like a huge heavy brute")),
    "chimpira": (("cocky", "thuggish", "swaggering", "tough"),
                 ("a thug", "a street punk", "a gangster", "a punk", "a delinquent", "a street thug"),
                 ("cockily", "aggressively", "arrogantly"),
                 ("with a cocky swagger", "acting tough", "like a street thug", "trying to look tough")),
    "youthful": (("young", "youthful", "teenage", "spry"), ("a teenager", "a young man", "a young woman", "a teen"),
                 ("youthfully", "spryly", "energetically"),
                 ("full of youthful energy", "with a youthful bounce", "like a teenager")),
}
_EXTRA["masculinity"] = _EXTRA["masculine"]
_EXTRA["elderly"] = _EXTRA["old"]
# A slow manner contradicts the speed of a run or a sprint.
_SLOW = re.compile(r"\b(slowly|sluggishly|lazily)\b")
_FAST_KINDS = ("run", "dash")

# Endings for long sentences, by kind family; added only to short phrases that do not
# already say where or how far.
_TAILS = {
    "walk": ("across the room", "for a while", "down the street"),
    "run": ("for a while", "across the field", "down the street"),
    "dash": ("across the field", "down the track"),
    "walk-back": ("a few steps", "a couple of paces"),
    "bow": ("to the audience", "to a guest"),
    "dance": ("for a while", "on stage", "at a party"),
    "kick": ("with force",),
    "punch": ("with force",),
}
# Command openings and the possessive each implies ("make him wave his hand").
_COMMANDS = (("", "your"), ("", "your"), ("", "your"), ("please", "your"), ("now", "your"), ("pls", "your"),
             ("make the character", "their"), ("make him", "his"), ("make her", "her"), ("have him", "his"),
             ("let the character", "their"), ("the character should", "their"), ("i want him to", "his"),
             ("i want the character to", "their"))

# --- assembling texts -------------------------------------------------------------------


def _article(word: str) -> str:
    return "an" if word[0] in "aeiou" else "a"


def _possessive(subject: str) -> str:
    last = subject.split()[-1]
    return "his" if last in _HIS else "her" if last in _HER else "their"


def _pick(rng: np.random.Generator, items):
    return items[int(rng.integers(len(items)))]


def _clean(text: str) -> str:
    text = re.sub(r"\s+", " ", text).strip()
    text = re.sub(r"\s+([,!.])", r"\1", text)
    text = re.sub(r",+", ",", text)
    return text.strip(" ,")


class _Style:
    """The style words for one label, merged from texts.BANDAI_STYLE and _EXTRA."""

    def __init__(self, style: str, content: str):
        base = BANDAI_STYLE[style]
        adjs, people, adverbs, manners = _EXTRA.get(style, ((), (), (), ()))
        self.normal = style == "normal"
        self.adjs = adjs
        self.people = () if self.normal else tuple(base.people) + people
        adverbs = tuple(base.adverb) + adverbs
        manners = tuple(base.manner) + manners
        if content in _FAST_KINDS:
            adverbs = tuple(a for a in adverbs if not _SLOW.search(a))
            manners = tuple(m for m in manners if not _SLOW.search(m))
        self.adverbs = adverbs
        self.ly = tuple(a for a in adverbs if re.fullmatch(r"[a-z]+ly", a))  # fit before the verb
        self.manners = manners

    def subject(self, rng: np.random.Generator) -> str:
        if self.adjs and rng.random() < 0.5:
            adj = _pick(rng, self.adjs)
            noun = _pick(rng, _NOUNS)
            det = _pick(rng, (_article(adj), _article(adj), "the", "my" if noun == "character" else "the"))
            return f"{det} {adj} {noun}"
        return _pick(rng, self.people)

    def after(self, rng: np.random.Generator, phrase: str) -> str:
        """What follows a verb phrase: an adverb, or a manner after a comma."""
        # An adverb reads badly after a comma clause or another -ly word ("bows politely wearily").
        if self.adverbs and not re.search(r",|ly$", phrase) and rng.random() < 0.5:
            return " " + _pick(rng, self.adverbs)
        return ", " + _pick(rng, self.manners) if self.manners else ""


class _Kind:
    """The phrase pool for one content (and side), in base form."""

    def __init__(self, content: str, side: str | None):
        self.content = content
        self.phrases = _BASE[content] if content in _BASE else _MADE_BASE[content]
        self.side_phrases: tuple[str, ...] = ()
        if content in _LABEL_SIDE:  # already holds its side phrases
            return
        if side is not None and content in _SIDE_BASE:
            self.side_phrases = tuple(p.replace("{side}", side) for p in _SIDE_BASE[content])

    def draw(self, rng: np.random.Generator) -> str:
        if self.side_phrases and rng.random() < 0.5:
            return _pick(rng, self.side_phrases)
        return _pick(rng, self.phrases)

    def tail(self, rng: np.random.Generator, phrase: str) -> str:
        family = "dance" if self.content.startswith("dance") else self.content
        tails = [t for t in _TAILS.get(family, ()) if t.split()[0] not in phrase.split()]
        short = len(phrase.split()) <= 3 and "," not in phrase and not re.search(r"step|pace|few|while", phrase)
        return " " + _pick(rng, tails) if tails and short and rng.random() < 0.6 else ""


def _form(kind: _Kind, st: _Style, rng: np.random.Generator) -> str:
    """One description in a randomly chosen sentence form."""
    phrase = kind.draw(rng)
    styled = not st.normal and rng.random() < 0.85
    # Where the style goes: in the subject, after the verb phrase, or (one -ly word) before the verb.
    slot = _pick(rng, ("subject", "after", "after", "before") if st.ly else ("subject", "after")) if styled else ""
    if slot == "before" and phrase.endswith("ly"):  # not "awkwardly backs away carefully"
        slot = "after"
    form = _pick(rng, ("subject", "subject", "subject", "gerund", "is", "caption", "command", "command",
                       "long", "long", "casual"))

    if form in ("command", "gerund"):  # no subject to carry the style
        if form == "command":
            opening, their = _pick(rng, _COMMANDS)
            text = f"{opening} {_conjugate(phrase, 'base')}".replace("{their}", their)
        else:
            opening, text = "", _conjugate(phrase, "gerund").replace("{their}", "their")
        if slot == "before" and not opening:
            text = f"{_pick(rng, st.ly)} {text}"
        elif styled:
            text += st.after(rng, phrase)
        return text + ("!" if form == "command" and rng.random() < 0.25 else "")

    who = st.subject(rng) if slot == "subject" else _pick(rng, SUBJECTS)
    while form == "caption" and who in ("he", "she"):  # "he walking" is no caption
        who = _pick(rng, SUBJECTS)
    if form == "casual":  # no article: "old man waves his hand"
        who = re.sub(r"^(a|an|the) ", "", who)
    their = _possessive(who)
    if form in ("is", "caption"):
        text = f"{who} {'is ' if form == 'is' else ''}{_conjugate(phrase, 'gerund')}"
        if slot in ("after", "before"):
            text += st.after(rng, phrase)
        return text.replace("{their}", their)

    before = f"{_pick(rng, st.ly)} " if slot == "before" else ""
    text = f"{who} {before}{_conjugate(phrase, 'third')}"
    if form != "long":
        return (text + (st.after(rng, phrase) if slot == "after" else "")).replace("{their}", their)
    # Long: "my character slowly walks backwards a few steps, looking unsure".
    text += kind.tail(rng, phrase)
    other = kind.draw(rng)
    if other != phrase and "," not in other + phrase and rng.random() < 0.35:
        text += ", " + _conjugate(other, "gerund")
    if st.manners and (slot in ("after", "before") or (slot == "subject" and rng.random() < 0.3)):
        text += ", " + _pick(rng, st.manners)
    return text.replace("{their}", their)


def _typo(text: str, rng: np.random.Generator) -> str:
    """A dropped or swapped letter in one longer word (never in left/right: mirroring reads them)."""
    spans = [m for m in re.finditer(r"[a-z]{5,}", text) if m.group() not in ("left", "right")]
    for _ in range(4 if spans else 0):
        m = _pick(rng, spans)
        word, i = m.group(), int(rng.integers(1, len(m.group()) - 1))
        new = word[:i] + word[i + 1:] if rng.random() < 0.5 else word[:i] + word[i + 1] + word[i] + word[i + 2:]
        if new != word and new not in _VOCAB:
            return text[:m.start()] + new + text[m.end():]
    return text


TYPO_RATE = 0.125


def _generate(content: str, style: str, side: str | None, rng: np.random.Generator, n: int,
              typo_rate: float) -> list[str]:
    if content not in _BASE and content not in _MADE_BASE:
        raise UDEError(f"unknown Bandai content label {content!r}")
    if style not in BANDAI_STYLE:
        raise UDEError(f"unknown Bandai style label {style!r}")
    if side not in (None, "left", "right"):
        raise UDEError(f"side must be 'left', 'right' or None, not {side!r}")
    if content in _LABEL_SIDE and side not in (None, _LABEL_SIDE[content]):
        raise UDEError(f"{content!r} is a {_LABEL_SIDE[content]} hand motion, not {side!r}")
    kind, st = _Kind(content, side), _Style(style, content)
    out: list[str] = []
    for _ in range(200 * max(n, 1)):
        if len(out) == n:
            break
        text = _clean(_form(kind, st, rng))
        if rng.random() < typo_rate:
            text = _typo(text, rng)
        if rng.random() < 0.1 and not text.endswith("!"):  # some users write proper sentences
            text = text[0].upper() + text[1:] + "."
        if text and text not in out:
            out.append(text)
    if len(out) < n:
        raise UDEError(f"could only phrase {content!r} in {len(out)} distinct ways, not {n}")
    return out


def natural_texts(content: str, style: str, side: str | None, rng: np.random.Generator,
                  n: int = 12) -> list[str]:
    """`n` distinct descriptions of a Bandai clip as users would type them, e.g.
    "an elderly woman ambles along", "kick!", "someone is waving goodbye with the left hand".
    `side` ("left"/"right" or None): the hand or leg the clip favours; kinds named for a side
    ("wave-left-hand") take it from the label. Deterministic for a given `rng` state."""
    return _generate(content, style, side, rng, n, TYPO_RATE)


def command_texts(content: str, side: str | None = None) -> list[str]:
    """Every plain imperative for a kind ("walk backwards", "bow", "kick with the left leg")."""
    if content not in _BASE:
        raise UDEError(f"unknown Bandai content label {content!r}")
    kind = _Kind(content, side)
    phrases = kind.phrases + kind.side_phrases
    return list(dict.fromkeys(_conjugate(p, "base").replace("{their}", "your") for p in phrases))


def _vocabulary() -> frozenset[str]:
    """Every word the generator can write without a typo (so a typo never lands on a real word)."""
    parts: list[str] = list(SUBJECTS) + list(_NOUNS) + [o for o, _ in _COMMANDS]
    parts += ["is his her their your left right a an the my"]
    for ps in list(_BASE.values()) + list(_SIDE_BASE.values()) + list(_MADE_BASE.values()):
        for p in ps:
            parts += [_conjugate(p, f) for f in ("third", "gerund", "base")]
    for st in BANDAI_STYLE.values():
        parts += list(st.people) + list(st.manner) + list(st.adverb)
    for groups in _EXTRA.values():
        parts += [w for g in groups for w in g]
    parts += [t for ts in _TAILS.values() for t in ts]
    return frozenset(w for p in parts for w in re.findall(r"[a-z]+", p.lower()))


_VOCAB = _vocabulary()

"""The natural training descriptions of Bandai motion kinds (ude_research.data.phrasings)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from ude_core.errors import UDEError
from ude_core.motion.motion import swap_left_right
from ude_research.data import phrasings as P
from ude_research.data.texts import BANDAI_CONTENT, BANDAI_STYLE, SIDE_CONTENT

CONTENTS = tuple(BANDAI_CONTENT)
SIDED = {"walk-left", "walk-right", "walk-turn-left", "walk-turn-right", "wave-left-hand", "wave-right-hand",
         "raise-up-left-hand", "raise-up-right-hand"}
SIDE_WORD = re.compile(r"\b(left|right)\b")


def words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())


def test_every_content_has_many_distinct_phrases():
    assert set(P.KIND_VERBS) == set(CONTENTS)
    for content, phrases in P.KIND_VERBS.items():
        assert len(set(phrases)) >= 20, content
        assert all(p and "~" not in p and "{" not in p for p in phrases), content
    for content in SIDE_CONTENT:
        assert content in P.SIDE_VERBS and all("{side}" in p for p in P.SIDE_VERBS[content])
    assert len(set(P.SUBJECTS)) >= 25


def test_left_right_words_only_where_the_kind_has_that_side():
    for content, phrases in P.KIND_VERBS.items():
        found = {w for p in phrases for w in SIDE_WORD.findall(p)}
        expected = {s for s in ("left", "right") if s in content.split("-")}
        assert found == expected, (content, found)
    assert P.KIND_VERBS["walk-right"] == tuple(swap_left_right(p) for p in P.KIND_VERBS["walk-left"])
    rng = np.random.default_rng(1)
    for content in CONTENTS:
        for style in ("normal", "old", "happy"):
            for text in P.natural_texts(content, style, None, rng, n=20):
                found = set(SIDE_WORD.findall(text.lower()))
                if content in SIDED:
                    assert found <= {s for s in ("left", "right") if s in content}, (content, text)
                else:
                    assert not found, (content, text)


def test_n_distinct_deterministic_and_seed_dependent():
    for content in ("walk", "bow", "kick", "dance-long", "wave-left-hand"):
        a = P.natural_texts(content, "tired", None, np.random.default_rng(7), n=16)
        b = P.natural_texts(content, "tired", None, np.random.default_rng(7), n=16)
        c = P.natural_texts(content, "tired", None, np.random.default_rng(8), n=16)
        assert a == b
        assert a != c
        assert len(a) == 16 and len(set(a)) == 16 and all(t.strip() for t in a)
    assert len(P.natural_texts("run", "normal", None, np.random.default_rng(0))) == 12


def test_texts_are_clean_and_avoid_held_out_phrasings():
    rng = np.random.default_rng(3)
    for content in CONTENTS:
        for style in BANDAI_STYLE:
            side = "right" if content in SIDE_CONTENT else None
            for text in P.natural_texts(content, style, side, rng, n=8):
                low = text.lower()
                assert not low.startswith(("a clip of", "in this clip", "the subject")), text
                assert text == text.strip() and "  " not in text and not text.endswith(","), text
                assert not re.search(r"\s[,.!]|,,|\{|\}|~", text), text


def test_side_phrasing_for_a_left_kick():
    rng = np.random.default_rng(0)
    texts = [t for _ in range(5) for t in P.natural_texts("kick", "normal", "left", rng, n=12)]
    sided = [t for t in texts if SIDE_WORD.search(t.lower())]
    assert len(sided) >= 5
    assert all("left" in t.lower() and "right" not in t.lower() for t in sided)
    assert any(re.search(r"\bleft (leg|foot)\b", t.lower()) for t in sided)
    # Without a side, no side words at all.
    assert not any(SIDE_WORD.search(t.lower()) for t in P.natural_texts("kick", "normal", None, rng, n=30))


def test_label_side_kinds_take_their_side_from_the_label():
    texts = P.natural_texts("wave-right-hand", "normal", None, np.random.default_rng(2), n=30)
    assert any("right" in t.lower() for t in texts)
    assert P.natural_texts("wave-right-hand", "normal", "right", np.random.default_rng(2), n=30) == texts
    with pytest.raises(UDEError):
        P.natural_texts("wave-right-hand", "normal", "left", np.random.default_rng(2))


def test_style_words_appear():
    rng = np.random.default_rng(5)
    age = re.compile(r"\b(old|older|elderly|aged|senior|grandpa|grandma|old-timer)\b")
    texts = [t.lower() for _ in range(4) for t in P.natural_texts("walk", "old", None, rng, n=12)]
    assert sum(bool(age.search(t)) for t in texts) >= 5
    tired = [t.lower() for t in P.natural_texts("bow", "tired", None, rng, n=40)]
    assert sum(bool(re.search(r"tired|weary|wearily|sleepy|drowsy|worn|asleep|awake|sluggish|lazily", t))
               for t in tired) >= 20
    # "normal" adds no style word; a run or sprint is never "slow".
    normal = " ".join(P.natural_texts("walk", "normal", None, rng, n=60)).lower()
    assert not re.search(r"\b(old|elderly|tired|happy|sad|angry|wearily|happily)\b", normal)
    fast = " ".join(P.natural_texts("dash", "tired", None, rng, n=60) + P.natural_texts("run", "old", None, rng, n=60))
    assert not re.search(r"\b(slowly|sluggishly|lazily)\b", fast.lower())


def test_imperatives_are_base_forms():
    starts = {
        "walk-back": {"walk", "step", "back", "retreat", "move", "take", "edge", "shuffle", "reverse", "go",
                      "pace", "inch"},
        "kick": {"kick", "throw", "swing", "lift", "deliver", "snap", "do", "launch", "raise", "aim", "strike",
                 "perform"},
        "bow": {"bow", "take", "bend", "give", "lean", "make", "lower", "dip", "do", "fold", "offer"},
        "dash": {"dash", "sprint", "break", "run", "race", "bolt", "rush", "charge", "dart", "go", "make",
                 "hurry", "zoom"},
    }
    for content, allowed in starts.items():
        commands = P.command_texts(content, "left" if content == "kick" else None)
        assert {c.split()[0].strip(",") for c in commands} <= allowed, content
    assert "bow" in P.command_texts("bow", None) and "walk backwards" in P.command_texts("walk-back", None)
    assert "kick with the left leg" in P.command_texts("kick", "left")
    assert "wave your hand goodbye" in P.command_texts("bye", None)
    for content in CONTENTS:  # no third person -s on the verb of a command
        for c in P.command_texts(content, None):
            head = c.split()[0].strip(",")
            assert not head.endswith("s") or head in ("box", "cross"), c
            assert not head.endswith("ing") or head in ("swing", "bring"), c
    # Commands inside natural_texts: "make him <base>", never "make him walks".
    texts = [t.lower() for s in range(10) for t in P.natural_texts("walk-back", "sad", None,
                                                                   np.random.default_rng(s), n=12)]
    for t in texts:
        m = re.match(r"(make him|make her|have him|let the character|the character should|i want him to) (\w+)", t)
        if m:
            assert not m.group(2).endswith("s"), t


def test_conjugation():
    assert P._conjugate("lift a foot and ~kick out", "third") == "lifts a foot and kicks out"
    assert P._conjugate("lift a foot and ~kick out", "gerund") == "lifting a foot and kicking out"
    cases = {"run": ("runs", "running"), "dance": ("dances", "dancing"), "go": ("goes", "going"),
             "hurry": ("hurries", "hurrying"), "punch": ("punches", "punching"), "see": ("sees", "seeing"),
             "box": ("boxes", "boxing"), "step": ("steps", "stepping"), "bow": ("bows", "bowing"),
             "sway": ("sways", "swaying"), "shimmy": ("shimmies", "shimmying"), "lean": ("leans", "leaning")}
    for base, (third, gerund) in cases.items():
        assert (P._third_word(base), P._gerund_word(base)) == (third, gerund)


def _all_texts(typo_rate: float, count: int) -> list[str]:
    rng = np.random.default_rng(11)
    out: list[str] = []
    styles = tuple(BANDAI_STYLE)
    while len(out) < count:
        content = CONTENTS[len(out) // 8 % len(CONTENTS)]
        style = styles[len(out) // 8 % len(styles)]
        side = ("left", "right")[len(out) // 8 % 2] if content in SIDE_CONTENT else None
        out += P._generate(content, style, side, rng, 8, typo_rate)
    return out[:count]


def test_vocabulary_covers_all_untouched_texts():
    unknown = {w for t in _all_texts(0.0, 4000) for w in words(t) if w not in P._VOCAB}
    assert not unknown


def test_typo_rate():
    texts = _all_texts(P.TYPO_RATE, 2000)
    typos = [t for t in texts if any(w not in P._VOCAB for w in words(t))]
    assert 0.03 <= len(typos) / len(texts) <= 0.25
    for t in typos:  # the side words survive, so mirroring still swaps them
        assert sum(w not in P._VOCAB for w in words(t)) == 1, t
        assert not re.search(r"\b(lef|rigt|rihgt|rght|lfet|elft|rigth)\b", t.lower()), t


def test_unknown_labels_raise():
    rng = np.random.default_rng(0)
    with pytest.raises(UDEError):
        P.natural_texts("moonwalk", "normal", None, rng)
    with pytest.raises(UDEError):
        P.natural_texts("walk", "sleepy", None, rng)
    with pytest.raises(UDEError):
        P.natural_texts("kick", "normal", "up", rng)


def test_music_pair_texts_name_the_music_and_give_dances_moods():
    from ude_research.data.texts import MUSIC_PHRASES, music_pair_texts, text_key

    own = ["a person walks", "someone walks forward", "walking ahead", "he strolls", "a man walks"]
    walk = music_pair_texts(own, False, "walk_music0")
    assert walk[:5] == own and len(walk) == 9
    assert all(any(t.endswith(" " + p) for p in MUSIC_PHRASES) for t in walk[5:])
    assert music_pair_texts(own, False, "walk_music0") == walk  # seeded by the key
    dance = music_pair_texts(["a person dances"], True, "dance_music3")
    assert dance[0] == "a person dances" and len(dance) >= 6 and all(t.strip() for t in dance)
    assert len(music_pair_texts(["a person dances"], False, "dance_music3")) == 2  # no moods
    avoid = frozenset(text_key(t) for t in walk[5:])
    assert music_pair_texts(own, False, "walk_music0", avoid) == own


def test_an_upper_body_dance_is_told_as_one_and_never_as_the_checks_prompts():
    from ude_research.data.texts import evaluation_prompts, music_pair_texts, text_key
    from ude_research.eval.music_check import PROMPTS

    own = ["a person dances", "someone dances a routine"]
    held = music_pair_texts(own, True, "cmu_05_02_music0_legs_held", evaluation_prompts(), legs_held=True)
    assert len(held) >= 8 and not set(held) & set(own)
    assert held == music_pair_texts(own, True, "cmu_05_02_music0_legs_held", evaluation_prompts(), legs_held=True)
    words = ("upper", "waist", "feet", "legs", "arms", "shoulders", "spot", "step", "still", "top half", "chest")
    assert sum(any(w in t.lower() for w in words) for t in held) >= 0.7 * len(held)
    assert not {text_key(t) for t in held} & {text_key(p) for p in PROMPTS}
    assert len(P.natural_texts("dance-upper-body", "happy", None, np.random.default_rng(0), n=12)) == 12
    assert "dance-upper-body" not in P.KIND_VERBS  # not a label of the data

"""A development prompt set: the kinds of `prompt_set.PROMPTS`, other wordings.

Inference settings (drafts, the draft pick, sampling cut-offs) are chosen on these prompts, so
that the held-out set stays a test of what was never tuned on. Written apart from both
the training texts and the held-out prompts, in the same registers (bare commands,
third-person sentences, body-part wording, typos); `follow_check --set dev` scores them
with the same measures.
"""

from __future__ import annotations

DEV_PROMPTS: dict[str, tuple[str, ...]] = {
    "walk": ("go for a walk", "the man walks on at an even pace", "a nurse walks down the corridor",
             "steady walking straight on", "she walks over to the window", "wlak ahead"),
    "stroll": ("amble slowly", "a grandpa potters along very slowly", "she takes a slow, lazy walk",
               "an unhurried walk forward", "he creeps along at a snail's pace", "stroll aroud"),
    "jog": ("go for a jog", "a man trots along at a relaxed running pace", "easy jogging forward",
            "she jogs on the spot then jogs ahead", "the boxer jogs during his morning workout",
            "jgo lightly"),
    "run": ("start running", "a thief runs away", "the girl runs to catch the train", "running ahead fast",
            "he breaks into a run", "rnu forward"),
    "sprint": ("go flat out", "a man sprints for the finish line", "full speed dash ahead",
               "she sprints away in a panic", "the runner sprints all out", "sprnit"),
    "walk_backwards": ("step back", "he backs off slowly, facing forward", "reverse walk",
                       "the waiter walks backwards through the door", "a woman retreats a few paces",
                       "walk in reverse"),
    "turn_left": ("curve left", "he strolls and bends his path to the left", "turn to your left while walking",
                  "a woman walks and swings round to the left", "walking, then a left", "lfet turn"),
    "turn_right": ("curve right", "she walks and bends her path to the right", "turn to your right while walking",
                   "a man walks and swings round to the right", "walking, then a right", "rihgt turn"),
    "bow": ("give a bow", "the actor bows at the end of the play", "a deep formal bow",
            "he bends at the hips and lowers his head", "she bows her head and body in thanks", "bowing"),
    "kick": ("kick high", "a kickboxer throws a kick", "swing the right leg up in a kick",
             "she kicks out in front of her", "a footballer kicks hard", "kik"),
    "wave_left": ("wave the left hand", "she says hello with a wave of her left hand",
                  "left arm waving", "a man waves at the bus with his left hand",
                  "waving goodbye, left hand", "wave lft hand"),
    "wave_right": ("wave the right hand", "he says hi with a wave of his right hand",
                   "right arm waving", "a woman waves at a taxi with her right hand",
                   "waving goodbye, right hand", "wave rgiht hand"),
    "wave_both": ("wave both arms", "he flags someone down waving both hands",
                  "both hands waving over the head", "a woman waves both arms happily",
                  "two arms waving hello", "wave bth hands"),
    "raise_left": ("left arm up", "she puts her left hand in the air", "lift your left hand",
                   "a pupil holds up his left hand", "reach up with the left hand", "raise lefthand"),
    "raise_right": ("right arm up", "he puts his right hand in the air", "lift your right hand",
                    "a girl holds up her right hand", "reach up with the right hand", "raise righthand"),
    "raise_both": ("both hands in the air", "he throws his arms up", "lift both arms over the head",
                   "a woman reaches up with both hands", "arms raised high", "rasie both arms"),
    "punch": ("throw a punch", "a fighter jabs forward", "he strikes forward with his fist",
              "a boxer punches at the bag", "quick punches in front", "pnuch"),
    "jump": ("hop up", "he jumps up high", "a small jump on the spot", "she springs into the air",
             "jump up and land", "jmup"),
    "crouch": ("get down low", "he crouches down on his heels", "a squat, knees bent",
               "she lowers herself into a crouch", "the hunter crouches low", "sqaut"),
    "dance": ("start dancing", "a boy dances around", "a happy little dance", "she dances with her whole body",
              "dancing to a song", "dnace"),
}

"""The data card of a build: its sources, licences and figures, as markdown for the model card."""

from __future__ import annotations

from ude_research.data.convert import TARGET_FPS
from ude_research.data.sources import BANDAI_LICENCE, CMU_LICENCE


def data_card(r: dict) -> str:
    """The data card (MODEL_CARD_DATA.md in the dataset folder), from a build report: the
    data section of a model trained on it."""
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
            "Each Bandai clip has 16 descriptions: 5 from its content and style labels, 8 in the words people "
            "type (ude_research/data/phrasings.py: 20-27 verb phrases per kind, 32 subjects such as \"my "
            "character\" or \"a dancer\", commands such as \"kick!\", body-part wording, small typos), and 3 "
            "computed from the clip's own motion (ude_research/data/motion_texts.py: speed, direction and turns, "
            "the limb used, crouching, jumping, leaning, its length); CMU clips get CMU's description and the "
            "motion's sentences. Some phrasings (\"a clip of ...\", \"in this clip, ...\", \"the subject ...\") "
            "are held out of training and appear only in val/test clips (tags.heldout_texts). The motions are "
            "still only what the data shows (25 Bandai actions in 19 styles, CMU's clips): one kick clip and two "
            "punches, for instance.", "",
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
        if m.get("music_texts"):
            out.append("- Each pairing is also described with the music named (four of its clip's texts, as "
                       "\"a person walks to the music\"), and each dance pairing in a mood too (six texts, as "
                       "\"dances happily\"), never in the words of an evaluation prompt (texts.music_pair_texts).")
        if m.get("legs_held"):
            out.append(f"- {m['legs_held']} of the train dance pairings again with the legs held still and the "
                       "pelvis fixed (the upper body as danced; music_pairs.hold_legs), described as a dance of "
                       "the upper body: made motion, not captured.")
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

"""Planted feet, before and after the clean-up: the README's "Feet" table.

    python -m ude_research.eval.feet_check --data DATASET [--model DIR] [--clips 40] [--json OUT]

Three kinds of motion, each measured raw and after `ude_core.post.cleanup.clean_motion`, both on
the contacts the clean-up found (so the two columns count the same frames):
- text: the model from the first text of `--clips` test clips (seeded choice), their lengths;
- music: the model from the music of up to `--clips` test clips with music;
- real: those test clips' own motion (the clean-up should change real feet very little);
- walks and runs: up to `--clips` test clips of walking and running kinds, generated from
  their first text and as they are, for the skating ratio on the same kinds of motion.

Figures: the foot-skating ratio of GMD (`metrics.skating_ratio`: judged on the joints
alone, whatever contacts any detector found; every step of every clip pooled), foot
skate (cm/s) and the share of contact steps sliding faster than 2 cm/s,
floor penetration and float (mm), the largest movement of a planted joint within one
contact span (mm), how far the pelvis moved as a whole (the clip's one floor shift, mm), how
far the other joints moved besides that shift (non-leg joints, mean and max, mm), and the
99th percentile of knee speed (a pop would show there) and the least knee bend (below zero
a knee bends backwards).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ude_research.eval import metrics
from ude_core.post.cleanup import clean_motion
from ude_core.motion.contacts import CONTACT_JOINTS, spans

LEG_JOINTS = (1, 2, 4, 5, 7, 8, 10, 11)
LOCOMOTION = {"walk", "run", "dash", "walk-back", "walk-left", "walk-right", "walk-turn-left", "walk-turn-right"}
OTHER_JOINTS = [j for j in range(24) if j not in LEG_JOINTS]


def compare(raw) -> dict:
    clean = clean_motion(raw)
    c = clean.contacts
    jr, jc = raw.joints().astype(np.float64), clean.joints().astype(np.float64)
    before, after = metrics.foot_metrics(jr, raw.fps, c), metrics.foot_metrics(jc, raw.fps, c)
    shift = float(np.mean(jc[:, 0, 1] - jr[:, 0, 1]))
    d = jc[:, OTHER_JOINTS] - jr[:, OTHER_JOINTS]
    d[..., 1] -= shift
    moved = np.linalg.norm(d, axis=-1)
    hold = 0.0
    for k in range(4):
        for s, e in spans(c[:, k]):
            hold = max(hold, float(np.ptp(jc[s:e, CONTACT_JOINTS[k]], axis=0).max()))
    for f, j, m in ((before, jr, raw), (after, jc, clean)):  # popping would show as knee speed peaks
        f["knee_p99"] = float(np.percentile(np.linalg.norm(np.diff(j[:, [4, 5]], axis=0), axis=-1), 99) * raw.fps)
        # SMPL's knees flex about their X axis: below zero they would bend backwards
        f["knee_bend_min"] = float(np.asarray(m.poses)[:, [4, 5], 0].min())
        f["skating"] = metrics.skating_ratio(j, raw.fps)
    return {"before": before, "after": after, "floor_shift": abs(shift), "other_mean": float(moved.mean()),
            "other_max": float(moved.max()), "hold": hold, "frames": raw.num_frames}


def summary(rows: list[dict]) -> dict:
    out = {}
    for when in ("before", "after"):
        out[when] = {k: float(np.mean([r[when][k] for r in rows])) for k in rows[0][when] if k != "skating"}
        steps = np.sum([r[when]["skating"] for r in rows], axis=0)  # every step of every clip
        out[when]["skating_ratio"] = float(steps[0] / max(steps[1], 1))
        out[when]["knee_bend_min"] = float(np.min([r[when]["knee_bend_min"] for r in rows]))
    for k in ("floor_shift", "other_mean", "hold"):
        out[k] = float(np.mean([r[k] for r in rows]))
    out["other_max"] = float(np.max([r["other_max"] for r in rows]))
    out["hold_max"] = float(np.max([r["hold"] for r in rows]))
    out["clips"] = len(rows)
    return out


def table(results: dict) -> str:
    lines = ["| Motion | | Skating ratio | Skate cm/s | Sliding % | Penetration mm | Float mm | Knee speed p99 m/s | "
             "Least knee bend rad | Planted joint moves mm (mean / max) | Other joints move mm (mean / max) | "
             "Floor shift mm |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, s in results.items():
        for when in ("before", "after"):
            f = s[when]
            extra = (f"{1000 * s['hold']:.2f} / {1000 * s['hold_max']:.2f} | "
                     f"{1000 * s['other_mean']:.1f} / {1000 * s['other_max']:.1f} | {1000 * s['floor_shift']:.1f}"
                     if when == "after" else "| |")
            lines.append(f"| {name} ({s['clips']} clips) | {when} | {f['skating_ratio']:.3f} | {100 * f['skate']:.2f} | "
                         f"{100 * f['skate_share']:.1f} | {1000 * f['penetration']:.2f} | "
                         f"{1000 * f['float']:.2f} | {f['knee_p99']:.2f} | {f['knee_bend_min']:.2f} | {extra} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--model")
    ap.add_argument("--clips", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args()

    from ude_core.models.bundle import load_bundle
    from ude_research.data.dataset import MotionDataset
    from ude_research.eval.evaluate import MUSIC_PREFIX, _DatasetMusicPipeline
    from ude_research.eval.retrieval_model import dataset_motion
    from ude_core.inference.job import Options, Segment
    from ude_core.inference.pipeline import default_model_dir

    ds = MotionDataset.load(a.data)
    rng = np.random.default_rng(a.seed)
    test = [c for c in ds.split("test") if c.length >= 8]
    text = [c for c in test if not c.has_audio and c.texts]
    text = [text[i] for i in sorted(rng.choice(len(text), min(a.clips, len(text)), replace=False))]
    music = [c for c in test if c.has_audio][:a.clips]
    steps = [c for c in test if not c.has_audio and c.texts and c.tags.get("content") in LOCOMOTION][:a.clips]
    pipe = _DatasetMusicPipeline(load_bundle(Path(a.model) if a.model else default_model_dir()))
    raw_opts = dict(cleanup=False)

    rows = {"text": [], "music": [], "real": [], "steps": [], "real steps": []}
    for i, c in enumerate(text):
        seg = Segment("text", prompt=c.texts[0], seconds=c.length / 20)
        (m,) = pipe.generate([seg], Options(seed=a.seed + i, **raw_opts))
        rows["text"].append(compare(m))
    for i, c in enumerate(steps):
        seg = Segment("text", prompt=c.texts[0], seconds=c.length / 20)
        (m,) = pipe.generate([seg], Options(seed=a.seed + 200003 + i, **raw_opts))
        rows["steps"].append(compare(m))
        rows["real steps"].append(compare(dataset_motion(ds, c)))
    for i, c in enumerate(music):
        key = MUSIC_PREFIX + c.name
        pipe.music[key] = ds.clip_audio(c)
        (m,) = pipe.generate([Segment("audio", path=key)], Options(seed=a.seed + 100003 + i, **raw_opts))
        del pipe.music[key]
        rows["music"].append(compare(m))
    for c in text + music:
        rows["real"].append(compare(dataset_motion(ds, c)))
    results = {"generated from text": summary(rows["text"]), "generated from music": summary(rows["music"]),
               "real test clips": summary(rows["real"])}
    if steps:
        results["generated walks and runs"] = summary(rows["steps"])
        results["real walks and runs"] = summary(rows["real steps"])
    print(table(results), end="")
    if a.json:
        from ude_research.eval.evaluate import write_json

        write_json(results, a.json)  # atomic: a stopped run leaves no half file
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

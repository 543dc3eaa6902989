"""Does the model do what a held-out prompt asks? One physical measure per kind.

    python -m ude_research.eval.follow_check [--model DIR] [--seeds 3] [--seconds 4]
        [--kinds walk bow ...] [--limit-per-kind N] [--evaluator DIR] [--data DATASET]
        [--decoder vq|dmd] [--drafts N] [--set held-out|dev] [--json OUT] [--cache JOINTS.npz]

Every prompt of `prompt_set.PROMPTS` (written apart from the training texts) is generated
`--seeds` times: one batched call per prompt with Options(seed=0, samples=S), so the S
samples are the S draws of seed 0, the way behaviour_check makes several samples. Each
sample is scored with its kind's measure (`prompt_set.MEASURES`). Per kind the report
gives the samples, the share passing, the median and range of the measured value, and,
with --data, the share that the evaluator reads back as the kind (`EVALUATOR_KIND`) and
the same measures and reading on the real test clips of the kind, whole clips (the
yardstick: what real motion of that kind scores). Overall: the shares pooled over samples
and averaged over kinds, and the speed order (`speed_order_share` over stroll < walk <
jog < run < sprint). --cache keeps the generated joints, to rescore them without
generating again. `--set dev` scores the development prompts (`dev_prompts.DEV_PROMPTS`)
instead: inference settings are chosen on those, and the held-out set reports them.

The read-back is behaviour_check.run_paraphrases' reading: each content label's prototype
is the mean evaluator embedding of its training texts, and a motion is the label whose
prototype is nearest. Here the labels are every content label of the train split (not
ten), so the read is stricter than run_paraphrases'. It needs the data for the
prototypes: without --data it is skipped.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ude_research.eval import metrics
from ude_research.eval.dev_prompts import DEV_PROMPTS
from ude_research.eval.prompt_set import (EVALUATOR_KIND, MEASURES, PROMPTS, SPEED_ORDER, UNITS,
                                          real_kind_matches, root_speed, speed_order_share)

PROMPT_SETS = {"held-out": PROMPTS, "dev": DEV_PROMPTS}

DEFAULT_EVALUATOR = Path(__file__).resolve().parents[2] / "assets" / "evaluator"


def _say(msg: str) -> None:
    print(f"[follow_check] {msg}", file=sys.stderr, flush=True)


def select_prompts(kinds=None, limit: int | None = None, prompts=PROMPTS) -> dict[str, tuple[str, ...]]:
    """The prompts of `kinds` (default: all), at most `limit` per kind (the first ones)."""
    kinds = list(kinds or prompts)
    unknown = [k for k in kinds if k not in prompts]
    if unknown:
        raise SystemExit(f"follow_check: unknown kinds {unknown}; known: {', '.join(prompts)}")
    return {k: prompts[k][:limit] if limit else prompts[k] for k in kinds}


def generate(pipe, prompts: dict, samples: int, seconds: float, options: dict) -> list[dict]:
    """One row per generated sample: kind, prompt, sample, joints (T, 24, 3), fps."""
    from ude_core.inference.job import Options, Segment

    rows, n, done = [], sum(len(p) for p in prompts.values()), 0
    for kind, texts in prompts.items():
        for prompt in texts:
            motions = pipe.generate([Segment("text", prompt=prompt, seconds=seconds)],
                                    Options(seed=0, samples=samples, **options))
            for s, m in enumerate(motions):
                rows.append({"kind": kind, "prompt": prompt, "sample": s,
                             "joints": m.joints().astype(np.float64), "fps": m.fps})
            done += 1
            if done % 10 == 0 or done == n:
                _say(f"generated {done}/{n} prompts")
    return rows


def model_stamp(model) -> str:
    """The model folder with its files' sizes and times: a cache of another model is stale."""
    from ude_core.inference.pipeline import default_model_dir

    folder = Path(model) if model else default_model_dir()
    if folder is None or not folder.is_dir():
        return str(model)
    files = sorted(f for f in folder.iterdir() if f.suffix in (".json", ".safetensors"))
    return f"{folder.resolve()}|" + "|".join(f"{f.name}:{f.stat().st_size}:{f.stat().st_mtime_ns}" for f in files)


def save_rows(path, rows: list[dict], meta: dict) -> None:
    """The generated joints and their keys, so a later run can rescore them (--cache)."""
    np.savez_compressed(path, joints=np.stack([r["joints"] for r in rows]).astype(np.float32),
                        kinds=np.array([r["kind"] for r in rows]), prompts=np.array([r["prompt"] for r in rows]),
                        samples=np.array([r["sample"] for r in rows]), fps=np.array([r["fps"] for r in rows]),
                        meta=np.array(json.dumps(meta, sort_keys=True)))


def load_rows(path, meta: dict) -> dict:
    """(kind, prompt, sample) -> row saved by save_rows with these settings; {} when the
    file is missing, unreadable or made with other settings (model, seconds, samples...)."""
    try:
        z = np.load(path)
        if str(z["meta"]) != json.dumps(meta, sort_keys=True):
            return {}
        return {(str(k), str(p), int(s)): {"kind": str(k), "prompt": str(p), "sample": int(s),
                                           "joints": j.astype(np.float64), "fps": float(f)}
                for k, p, s, j, f in zip(z["kinds"], z["prompts"], z["samples"], z["joints"], z["fps"])}
    except (OSError, KeyError, ValueError):
        return {}


def cached_generate(model, prompts: dict, samples: int, seconds: float, decoder: str, cache=None,
                    drafts: int | None = None):
    """generate's rows, reading those the cache holds and generating only the others; the
    cache then holds what it held plus the new rows. Returns (rows, prompts generated)."""
    meta = {"model": model_stamp(model), "seconds": seconds, "decoder": decoder, "samples": samples}
    if drafts is not None:
        meta["drafts"] = drafts
    have = load_rows(cache, meta) if cache else {}
    need = {k: tuple(p for p in ps if any((k, p, s) not in have for s in range(samples)))
            for k, ps in prompts.items()}
    need = {k: ps for k, ps in need.items() if ps}
    if need:
        from ude_core.inference.pipeline import UDEPipeline

        new = generate(UDEPipeline.load(model), need, samples, seconds, {"decoder": decoder, "drafts": drafts})
        have.update({(r["kind"], r["prompt"], r["sample"]): r for r in new})
        if cache:
            save_rows(cache, list(have.values()), meta)
    rows = [have[(k, p, s)] for k, ps in prompts.items() for p in ps for s in range(samples)]
    return rows, sum(len(ps) for ps in need.values())


def score(rows: list[dict]) -> None:
    """Adds passed, value and speed to each row (in place)."""
    for r in rows:
        ok, v = MEASURES[r["kind"]](r["joints"], r["fps"])
        r["passed"], r["value"] = bool(ok), float(v)
        r["speed"] = root_speed(r["joints"], r["fps"])


PROTOTYPE_TEXTS = 256  # texts per label the prototype averages (a seeded choice)


def evaluator_reader(evaluator_dir, ds, per_label: int | None = PROTOTYPE_TEXTS):
    """`read(list of joints, fps) -> labels`: behaviour_check.run_paraphrases' reading,
    over every content label of the train split. Each prototype averages at most
    `per_label` of its label's texts (None: all): the build writes ~42,000 distinct train
    texts, which take ~15 min to encode on two busy CPU cores, and the mean of a few
    hundred unit embeddings already points the same way."""
    by_label: dict[str, set] = {}
    for c in ds.split("train"):
        label = c.tags.get("content")
        if label and c.texts:
            by_label.setdefault(label, set()).update(c.texts)
    if not by_label:
        raise SystemExit(f"follow_check: dataset {ds.root} has no training clip with a content label")
    return prototype_reader(evaluator_dir, by_label, per_label)


def prototype_reader(evaluator_dir, by_label: dict, per_label: int | None = None):
    """`read(list of joints, fps) -> labels`: each motion read as the label whose texts'
    mean evaluator embedding (at most `per_label` of them, a seeded choice) is nearest."""
    from ude_research.eval.retrieval_model import load_evaluator

    ev = load_evaluator(evaluator_dir)
    labels = sorted(by_label)
    protos = []
    rng = np.random.default_rng(0)
    for label in labels:
        texts = sorted(by_label[label])
        if per_label and len(texts) > per_label:
            texts = [texts[i] for i in sorted(rng.choice(len(texts), per_label, replace=False))]
        e = ev.encode_texts(texts).mean(0)
        protos.append(e / np.linalg.norm(e))
    protos = np.stack(protos)

    def read(joints: list, fps: float) -> list[str]:
        if not joints:
            return []
        emb = ev.encode_motions([metrics.canonical_joints(j) for j in joints], fps)
        return [labels[i] for i in (emb @ protos.T).argmax(1)]

    read.labels = labels
    return read


def add_reads(rows: list[dict], read) -> None:
    """Adds `read` (the label) and `read_ok` (None for kinds without a Bandai label)."""
    fps = rows[0]["fps"] if rows else 20.0
    for r, label in zip(rows, read([r["joints"] for r in rows], fps)):
        want = EVALUATOR_KIND.get(r["kind"])
        r["read"], r["read_ok"] = label, (None if want is None else label in want)


def real_rows(ds, kinds, seconds: float | None = None) -> list[dict]:
    """Every test clip that does one of `kinds` (prompt_set.real_kind_matches), turned to
    face +Z, as rows like generate's. Music pairs are left out: they keep their clip's tags
    but are time-warped copies, so their speeds are not real. Whole clips by default: a
    real clip's bow or kick can come after its first 4 s (Bandai set 1 clips open with the
    actor standing), and every measure is a mean, an extreme or a limit scaled by the
    duration; `seconds` cuts them."""
    from ude_research.eval.retrieval_model import EVAL_FPS, dataset_joints

    rows = []
    for c in ds.split("test", audio=False):
        for kind in kinds:
            if real_kind_matches(kind, c.tags.get("content"), c.tags.get("description"), c.tags.get("style")):
                j = dataset_joints(ds, c)
                if seconds:
                    j = j[:int(round(seconds * EVAL_FPS))]
                if len(j) >= 2:
                    rows.append({"kind": kind, "prompt": c.name, "sample": 0, "joints": j, "fps": float(EVAL_FPS)})
    return rows


def _share(values) -> float | None:
    v = [x for x in values if x is not None]
    return round(float(np.mean(v)), 3) if v else None


def summarise(rows: list[dict], kinds) -> dict:
    """Per kind: samples, pass share, read-back share, median and range of the value."""
    out = {}
    for kind in kinds:
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue
        vals = np.array([r["value"] for r in rs])
        out[kind] = {"samples": len(rs), "pass": _share([r["passed"] for r in rs]),
                     "read_back": _share([r.get("read_ok") for r in rs]),
                     "median": round(float(np.median(vals)), 3), "min": round(float(vals.min()), 3),
                     "max": round(float(vals.max()), 3), "unit": UNITS[kind]}
    return out


def overall(rows: list[dict], per_kind: dict) -> dict:
    return {"samples": len(rows),
            "pass_pooled": _share([r["passed"] for r in rows]),
            "pass_mean_of_kinds": _share([k["pass"] for k in per_kind.values()]),
            "read_back_pooled": _share([r.get("read_ok") for r in rows]),
            "read_back_mean_of_kinds": _share([k["read_back"] for k in per_kind.values()])}


def speed_order(rows: list[dict]) -> dict:
    """speed_order_share over all speed kinds present, and for each neighbouring pair."""
    speeds = {k: [r["speed"] for r in rows if r["kind"] == k] for k in SPEED_ORDER}
    present = [k for k in SPEED_ORDER if speeds[k]]
    out = {"all_pairs": None if len(present) < 2 else round(speed_order_share(speeds), 3),
           "mean_speed": {k: round(float(np.mean(speeds[k])), 3) for k in present}}
    for a, b in zip(present, present[1:]):
        out[f"{a}<{b}"] = round(speed_order_share(speeds, (a, b)), 3)
    return out


def table(result: dict) -> str:
    gen, real = result["kinds"], result.get("real", {}).get("kinds")
    head = (f"{'kind':<15}{'n':>4}{'pass':>7}{'read':>7}{'median':>9}{'min':>9}{'max':>9}  {'unit':<22}"
            + (f"| {'real n':>6}{'pass':>7}{'read':>7}{'median':>9}" if real is not None else ""))
    lines = [head, "-" * len(head)]
    f = lambda v, w=7: f"{'-':>{w}}" if v is None else f"{v:>{w}.2f}"  # noqa: E731
    for kind, k in gen.items():
        line = (f"{kind:<15}{k['samples']:>4}{f(k['pass'])}{f(k['read_back'])}{f(k['median'], 9)}"
                f"{f(k['min'], 9)}{f(k['max'], 9)}  {k['unit']:<22}")
        if real is not None:
            r = real.get(kind, {})
            line += (f"| {r.get('samples', 0):>6}{f(r.get('pass'))}{f(r.get('read_back'))}"
                     f"{f(r.get('median'), 9)}")
        lines.append(line)
    o = result["overall"]
    lines += ["-" * len(head),
              f"overall: {o['samples']} samples, pass {o['pass_pooled']} pooled / {o['pass_mean_of_kinds']} "
              f"mean of kinds; read-back {o['read_back_pooled']} pooled / {o['read_back_mean_of_kinds']} "
              "mean of kinds"]
    if "overall_unseen" in result:
        u = result["overall_unseen"]
        lines.append(f"prompts that are no training text: {u['samples']} samples, pass {u['pass_pooled']} pooled / "
                     f"{u['pass_mean_of_kinds']} mean of kinds; read-back {u['read_back_pooled']} pooled; "
                     f"speed order {result['speed_order_unseen']['all_pairs']}")
    so = result["speed_order"]
    lines.append("speed order: " + ", ".join(f"{k} {v}" for k, v in so.items() if k != "mean_speed")
                 + "; mean speed " + ", ".join(f"{k} {v}" for k, v in so["mean_speed"].items()))
    if "real" in result:
        ro = result["real"]["overall"]
        lines.append(f"real test clips: {ro['samples']}, pass {ro['pass_pooled']} pooled / "
                     f"{ro['pass_mean_of_kinds']} mean of kinds; read-back {ro['read_back_pooled']}")
    t = result["timing"]
    lines.append(f"wall time {t['total_s']} s (generation {t['generation_s']} s for {t['prompts_generated']} "
                 f"prompts, {t['per_generation_call_s']} s per prompt of {result['samples_per_prompt']} samples)")
    lines += [f"note: {n}" for n in result["notes"]]
    return "\n".join(lines)


def run(model=None, seeds: int = 3, seconds: float = 4.0, kinds=None, limit: int | None = None,
        evaluator=None, data=None, decoder: str = "vq", cache=None, drafts: int | None = None,
        prompt_set: str = "held-out") -> dict:
    t0 = time.monotonic()
    prompts = select_prompts(kinds, limit, PROMPT_SETS[prompt_set])
    notes = [f"samples per prompt are draws 0..{seeds - 1} of one batched call with seed 0"]
    t1 = time.monotonic()
    rows, generated = cached_generate(model, prompts, seeds, seconds, decoder, cache, drafts)
    if cache and generated < sum(len(p) for p in prompts.values()):
        notes.append(f"{sum(len(p) for p in prompts.values()) - generated} prompts' motions read from {cache}")
    gen_s = time.monotonic() - t1
    score(rows)
    ds = read = None
    if data:
        from ude_research.data.dataset import MotionDataset

        ds = MotionDataset.load(data)
        if evaluator is not False:
            read = evaluator_reader(evaluator or DEFAULT_EVALUATOR, ds)
            _say(f"evaluator prototypes ready ({time.monotonic() - t0:.0f} s)")
            add_reads(rows, read)
            _say(f"read back {len(rows)} samples ({time.monotonic() - t0:.0f} s)")
            notes.append(f"read-back among the {len(read.labels)} content labels of the train split")
    else:
        notes.append("no --data: no read-back (the evaluator's kind prototypes come from the data's "
                     "training texts) and no real test clips")
    per_kind = summarise(rows, prompts)
    result = {"model": str(model or "built-in"), "seconds": seconds, "samples_per_prompt": seeds,
              "decoder": decoder, "drafts": drafts, "prompt_set": prompt_set,
              "prompts": sum(len(p) for p in prompts.values()),
              "kinds": per_kind, "overall": overall(rows, per_kind), "speed_order": speed_order(rows)}
    if ds is not None:
        # short commands ("walk", "run!") can coincide with a training text; the headline
        # leaves those prompts out
        from ude_research.data.texts import text_key

        seen = {text_key(t) for c in ds.split("train") for t in c.texts}
        unseen = [r for r in rows if text_key(r["prompt"]) not in seen]
        overlap = sorted({r["prompt"] for r in rows} - {r["prompt"] for r in unseen})
        result["in_training_texts"] = overlap
        result["overall_unseen"] = overall(unseen, summarise(unseen, prompts))
        result["speed_order_unseen"] = speed_order(unseen)
        notes.append(f"{len(overlap)} prompts are also training texts word for word; overall_unseen leaves them out")
    if ds is not None:
        real = real_rows(ds, list(prompts))
        score(real)
        _say(f"{len(real)} real test clips measured ({time.monotonic() - t0:.0f} s)")
        if read is not None:
            add_reads(real, read)
        real_kinds = summarise(real, prompts)
        result["real"] = {"data": str(data), "kinds": real_kinds, "overall": overall(real, real_kinds),
                          "speed_order": speed_order(real)}
    result["timing"] = {"total_s": round(time.monotonic() - t0, 1), "generation_s": round(gen_s, 1),
                        "prompts_generated": generated,
                        "per_generation_call_s": round(gen_s / generated, 2) if generated else None}
    result["notes"] = notes
    result["rows"] = [{k: v for k, v in r.items() if k != "joints"} for r in rows]
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", help="model folder (default: the built-in model)")
    p.add_argument("--seeds", type=int, default=3, help="samples per prompt (default 3)")
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--kinds", nargs="+", help=f"default: all ({', '.join(PROMPTS)})")
    p.add_argument("--limit-per-kind", type=int, help="only the first N prompts of each kind")
    p.add_argument("--evaluator", help=f"evaluator folder for the read-back (default {DEFAULT_EVALUATOR})")
    p.add_argument("--data", help="dataset folder: the read-back's prototypes and the real test clips")
    p.add_argument("--decoder", choices=("vq", "dmd"), default="vq")
    p.add_argument("--drafts", type=int, help="drafts per sample, the best kept (default: the model's)")
    p.add_argument("--set", choices=tuple(PROMPT_SETS), default="held-out", dest="prompt_set",
                   help="the held-out prompts (the report) or the development ones (for choosing settings)")
    p.add_argument("--json", help="write the result (with every sample's row) here")
    p.add_argument("--cache", help="npz of generated joints: the prompts it holds with these settings "
                                   "are read, not generated (to rescore); new ones are added to it")
    a = p.parse_args(argv)
    if not 1 <= a.seeds <= 64:
        raise SystemExit("follow_check: --seeds must be between 1 and 64")
    result = run(a.model, a.seeds, a.seconds, a.kinds, a.limit_per_kind, a.evaluator, a.data, a.decoder, a.cache,
                 a.drafts, a.prompt_set)
    from ude_research.eval.evaluate import report

    return report(result, table(result), a.json)


if __name__ == "__main__":
    sys.exit(main())

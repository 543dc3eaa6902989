"""`ude eval`: the paper's metrics on a dataset's test split, for the model and references.

For every test clip the model generates one motion of the clip's length: from the clip's
first text when it has no music ("text clips"), from its music when it has some ("music
clips"). The same numbers are computed for four sets of motion:

- model:             the bundle's generations (UDEPipeline.generate, one sample per clip);
- ground_truth:      the test clips themselves;
- nearest_neighbour: for each test clip the train clip whose text is nearest by MiniLM
                     sentence embedding (cosine), cut to the test clip's length; music clips
                     only when they have a text, matched among train clips with music;
- wrong_music:       the real music-clip motion scored against another test clip's music
                     (a fixed derangement): what BAS gives for motion that ignores the beat.

Text clips get Top-1/Top-5 retrieval (own text among itself + 60 random distinct test texts,
fixed seed, same candidates for every method, cosine similarity of the contrastive evaluator),
FID_k/FID_m against the ground-truth text clips, Div_k/Div_m and APE/AVE. Music clips get
the Beat Align Score, FID/Div against the ground-truth music clips and APE/AVE. Both get
the foot figures (skate, skate_share, penetration, float) for the model and the ground
truth; `--no-cleanup` evaluates the model without its foot clean-up, `--no-beat-sync` its
music without the beat sync. Music alone is meant to make dance, so the music clips of walks
and runs are also generated with their clip's first text as the prompt ("music_prompted",
the model and those clips' ground truth). See
`ude_research.eval.metrics` for the definitions and the JSON's "protocol" block for the rates used.

The evaluator (`ude_research.eval.retrieval_model`) is read from --evaluator, by default `evaluator/`
beside the model folder (`assets/evaluator` for `assets/ude-default`); when it is missing
one is trained on the train split first and saved there.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ude_core.motion.beats import BAS_FPS, BAS_SIGMA, BEAT_SMOOTHING_SIGMA, music_beat_align_score
from ude_research.eval import metrics
from ude_core.errors import UDEError, atomic_output
from ude_core.inference.job import Options
from ude_core.inference.pipeline import UDEPipeline

FORMAT, FORMAT_VERSION = "ude-eval", 1
METHODS = ("model", "ground_truth", "nearest_neighbour", "wrong_music")
ERROR_KEYS = ("ape", "ape_root", "ave", "ave_root", "avar", "avar_root")
DIST_KEYS = ("fid_k", "fid_m", "div_k", "div_m")
FOOT_KEYS = ("skate", "skate_share", "penetration", "float")
SKATING_KEYS = ("skating_ratio_raw", "skating_ratio_clean")
TEXT_KEYS = ("n", "top1", "top5") + DIST_KEYS + ERROR_KEYS + FOOT_KEYS + SKATING_KEYS
MUSIC_KEYS = ("n", "bas") + DIST_KEYS + ERROR_KEYS + FOOT_KEYS + SKATING_KEYS
RETRIEVAL_CANDIDATES = 61
FPS = 20
MUSIC_PREFIX = "dataset-music:"


@dataclass
class EvalOptions:
    data: str
    model: str | None = None  # default: the shipped model
    evaluator: str | None = None  # default: <model folder>/../evaluator
    split: str = "test"
    seed: int = 0
    decoder: str = "vq"
    steps: int = 20  # DDIM steps when decoder is dmd
    limit: int | None = None  # at most this many clips per modality (seeded choice)
    candidates: int = RETRIEVAL_CANDIDATES
    text_weights: str | None = None  # CLIP weights, for a model trained with CLIP
    evaluator_steps: int = 2000  # when the evaluator is trained on demand
    device: str = "cpu"  # for training the evaluator on demand
    cleanup: bool = True  # the pipeline's foot clean-up (ude_core.post.cleanup)
    audio_hop: int | None = None  # the music window's hop in tokens; None: the model's
    beat_sync: bool = True  # the pipeline's beat sync (ude_core.post.beatsync)
    beat_accent: float = Options.beat_accent  # the beat sync's accent depth
    temperature: float = Options.temperature  # the UTT's sampling, as in `ude generate`
    top_k: int | None = Options.top_k
    top_p: float | None = Options.top_p
    drafts: int | None = Options.drafts  # text: drafts per clip, the best kept (rerank.py); None: the model's


class _DatasetMusicPipeline(UDEPipeline):
    """Reads the music features of dataset clips (already computed at 60 fps) instead of
    decoding an audio file: segments name them as MUSIC_PREFIX + clip name."""

    def __init__(self, bundle, text_encoder=None, text_weights=None):
        super().__init__(bundle, text_encoder, text_weights)
        self.music: dict[str, np.ndarray] = {}

    def _raw_audio_features(self, seg):
        if not seg.path.startswith(MUSIC_PREFIX):
            return super()._raw_audio_features(seg)
        return np.asarray(self.music[seg.path], dtype=np.float32)


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _pick(clips: list, limit: int | None, rng) -> list:
    if limit is None or len(clips) <= limit:
        return clips
    keep = set(rng.choice(len(clips), size=limit, replace=False).tolist())
    return [c for i, c in enumerate(clips) if i in keep]


def _mean_errors(gt: list[np.ndarray], pred: list[np.ndarray]) -> dict:
    rows = [metrics.position_errors(g, p, FPS) for g, p in zip(gt, pred)]
    return {k: float(np.mean([r[k] for r in rows])) for k in ERROR_KEYS}


def _kinetic_geometric(joints: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    k = np.stack([metrics.kinetic_features(j, FPS) for j in joints])
    g = np.stack([metrics.geometric_features(j, FPS) for j in joints])
    return k, g


def _section(keys, motions: list[np.ndarray] | None, gt: list[np.ndarray], real: tuple,
             sims: np.ndarray | None = None, beats: list[np.ndarray] | None = None) -> dict:
    """One method's numbers on one modality; every key present, None where not measured."""
    out = {k: None for k in keys}
    out["n"] = 0 if motions is None else len(motions)
    if not motions:
        return out
    k, g = _kinetic_geometric(motions)
    out["fid_k"], out["fid_m"] = metrics.fid(real[0], k), metrics.fid(real[1], g)
    out["div_k"], out["div_m"] = metrics.diversity(real[0], k), metrics.diversity(real[1], g)
    out.update(_mean_errors(gt, motions))
    if sims is not None and "top1" in out:
        acc = metrics.retrieval_accuracy(sims)
        out["top1"], out["top5"] = acc[1], acc[5]
    if beats is not None and "bas" in out:
        scores = [music_beat_align_score(j, FPS, b) for j, b in zip(motions, beats)]
        scores = [s for s in scores if s is not None]
        out["bas"] = float(np.mean(scores)) if scores else None
    # JSON has no NaN or infinity: a number that could not be computed is null
    return {k: v if v is None or np.isfinite(v) else None for k, v in out.items()}


def _load_evaluator(opts: EvalOptions, ds, model_dir: Path, text_encoder, notes: list) -> tuple:
    from ude_research.eval.retrieval_model import (EvaluatorTrainOptions, load_evaluator, split_key, train_evaluator)

    path = Path(opts.evaluator) if opts.evaluator else model_dir.parent / "evaluator"
    on_demand = not (path / "evaluator.json").is_file()
    if on_demand:
        _say(f"no evaluator in {path}: training one on the train split ({opts.evaluator_steps} steps)")
        ev = train_evaluator(ds, path, options=EvaluatorTrainOptions(
            steps=opts.evaluator_steps, seed=opts.seed, device=opts.device), text_encoder=text_encoder)
    else:
        ev = load_evaluator(path, text_encoder=text_encoder)
    training = ev.meta.get("training", {})
    matches = training.get("split_key") == split_key(ds, "train")
    if not matches:
        notes.append(f"the evaluator in {path} was trained on another train split "
                     f"({training.get('data', 'unknown data')}); retrieval numbers may not compare")
    return ev, {"path": str(path), "trained_on_demand": on_demand, "matches_data": matches,
                "training": training}


def evaluate(opts: EvalOptions, text_encoder=None) -> dict:
    """Run the protocol (module docstring) and return the JSON document as a dict."""
    from ude_core.models.bundle import load_bundle
    from ude_research.data.dataset import MotionDataset, SPLITS, is_dance
    from ude_research.eval.retrieval_model import dataset_motion
    from ude_core.inference.pipeline import default_model_dir
    from ude_core.conditions.text import MINILM_ID, load_text_encoder

    began = time.monotonic()
    if opts.split not in SPLITS:
        raise UDEError(f"unknown split {opts.split!r} (choose {', '.join(SPLITS)})")
    if opts.candidates < 2:
        raise UDEError("retrieval needs at least 2 candidate texts")
    if opts.limit is not None and opts.limit < 1:
        raise UDEError(f"--limit must be at least 1, got {opts.limit}")
    Options(**_sampling(opts)).validate()  # before the long part, not at its first clip
    ds = MotionDataset.load(opts.data)
    model_dir = Path(opts.model) if opts.model else default_model_dir()
    if model_dir is None:
        raise UDEError("no model given and no built-in model found in assets/ (set --model)")
    notes: list[str] = []
    rng = np.random.default_rng(opts.seed)

    test = [c for c in ds.split(opts.split) if c.length >= 4]
    music = _pick([c for c in test if c.has_audio and ds.audio is not None], opts.limit, rng)
    text = _pick([c for c in test if not c.has_audio and c.texts], opts.limit, rng)
    skipped = len(test) - sum(1 for c in test if (c.has_audio and ds.audio is not None)
                              or (not c.has_audio and c.texts))
    if not music and not text:
        raise UDEError(f"{ds.root}: the {opts.split} split has no clip with a text or music to evaluate on")
    if skipped:
        notes.append(f"{skipped} {opts.split} clips have neither a text nor music and were skipped")

    text_encoder = text_encoder or load_text_encoder(MINILM_ID)
    bundle = load_bundle(model_dir)
    shared = text_encoder if bundle.config.text_encoder == text_encoder.id else None
    pipe = _DatasetMusicPipeline(bundle, text_encoder=shared, text_weights=opts.text_weights)
    evaluator, ev_info = _load_evaluator(opts, ds, model_dir, text_encoder, notes)

    _say(f"ground truth: {len(text)} text clips, {len(music)} music clips")
    real_text_motions = [dataset_motion(ds, c) for c in text]  # decoded once: metrics and feet
    real_music_motions = [dataset_motion(ds, c) for c in music]
    gt_text = [metrics.canonical_joints(m.joints().astype(np.float64)) for m in real_text_motions]
    gt_music = [metrics.canonical_joints(m.joints().astype(np.float64)) for m in real_music_motions]
    real_text = _kinetic_geometric(gt_text) if text else None
    real_music = _kinetic_geometric(gt_music) if music else None
    beats = [_music_beats(ds, c) for c in music]

    # the model, then the baselines -------------------------------------------------------
    gen_text, gen_music, feet = _generate(pipe, ds, text, music, opts)
    feet["ground_truth"] = {"text": [_real_feet(m) for m in real_text_motions],
                            "music": [_real_feet(m) for m in real_music_motions]}

    prompted = [i for i, c in enumerate(music) if c.texts and not is_dance(c)]
    if prompted and not bundle.config.utt.audio_prompt:
        notes.append("the model takes no prompt on music (utt.audio_prompt off): music_prompted is empty")
        prompted = []
    gen_prompted = _generate_prompted(pipe, ds, music, prompted, opts)

    # nearest neighbour by text ---------------------------------------------------------
    nn_text, nn_music_idx, nn_music = _nearest_neighbours(ds, text, music, text_encoder, notes)

    # wrong music -----------------------------------------------------------------------
    wrong_beats = None
    if len(music) >= 2:
        order = rng.permutation(len(music))
        partner = np.empty(len(music), dtype=np.int64)
        partner[order] = np.roll(order, -1)  # a derangement: no clip keeps its own music
        wrong_beats = [beats[p] for p in partner]
    elif music:
        notes.append("wrong_music needs at least two music clips; its music numbers are empty")

    retrieval, sims = _retrieval(evaluator, text, {"model": gen_text, "ground_truth": gt_text,
                                                   "nearest_neighbour": nn_text}, opts, notes)

    # numbers ---------------------------------------------------------------------------
    _say("computing metrics")
    t_sets = {"model": gen_text, "ground_truth": gt_text, "nearest_neighbour": nn_text, "wrong_music": None}
    m_sets = {"model": (gen_music, gt_music, beats), "ground_truth": (gt_music, gt_music, beats),
              "nearest_neighbour": (nn_music, [gt_music[i] for i in nn_music_idx],
                                    [beats[i] for i in nn_music_idx]),
              "wrong_music": (gt_music if wrong_beats else None, gt_music, wrong_beats)}
    results = {}
    for name in METHODS:
        motions, gt, b = m_sets[name]
        results[name] = {
            "text": _section(TEXT_KEYS, t_sets[name] if text else None, gt_text, real_text, sims.get(name)),
            "music": _section(MUSIC_KEYS, motions if music else None, gt, real_music, beats=b),
        }
        for modality, rows in feet.get(name, {}).items():
            if rows and results[name][modality]["n"]:
                results[name][modality].update({k: float(np.mean([r[k] for r in rows])) for k in FOOT_KEYS})
                for when in ("raw", "clean"):  # every step of every clip counts, not a mean of clips
                    steps = np.sum([r[f"skating_{when}"] for r in rows], axis=0)
                    results[name][modality][f"skating_ratio_{when}"] = float(steps[0] / max(steps[1], 1))

    gt_prompted = [gt_music[i] for i in prompted]
    real_prompted = _kinetic_geometric(gt_prompted) if prompted else None
    music_prompted = {"clips": len(prompted)} | {
        name: _section(MUSIC_KEYS, motions if prompted else None, gt_prompted, real_prompted,
                       beats=[beats[i] for i in prompted])
        for name, motions in (("model", gen_prompted), ("ground_truth", gt_prompted))}

    return {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "model": model_dir.name, "data": ds.root.name, "split": opts.split,  # names: the file ships with the model
        "options": {k: v for k, v in asdict(opts).items() if k not in ("data", "model", "text_weights")}
                   | {"samples_per_clip": 1, "top_k": bundle.config.top_k if opts.top_k is None else opts.top_k,
                      "drafts": bundle.config.drafts if opts.drafts is None else opts.drafts},
        "clips": {"text": len(text), "music": len(music), "skipped": skipped,
                  "nearest_neighbour_music": len(nn_music_idx)},
        "protocol": {
            "fps": FPS,
            "joints": "24 SMPL joints by forward kinematics, first frame turned to face +Z, "
                      "first frame's root subtracted",
            "kinetic_features": "72 = per joint mean |v_xz|^2, mean v_y^2 (m^2/s^2), mean |a| (m/s^2) at 20 fps",
            "geometric_features": list(metrics.GEOMETRIC_NAMES),
            "fid": "both sets normalised by the ground-truth set of the same modality, Frechet distance "
                   "of Gaussian fits, real part of sqrtm",
            "diversity": "mean pairwise Euclidean distance of the normalised features",
            "bas": {"fps": BAS_FPS, "sigma_frames": BAS_SIGMA,
                    "smoothing_sigma_frames": BEAT_SMOOTHING_SIGMA,
                    "music_beats": "beat column 53 of the 60 fps audio features",
                    "motion": "20 fps joints linearly interpolated to 60 fps; music beats past the "
                              "motion's last frame are ignored"},
            "retrieval": retrieval,
            "errors": "over the frames both motions have; ape/ave: mean joint position (m) / velocity "
                      "(m/s) error, *_root: pelvis only; avar: TEMOS average variance error (m^2)",
            "generation": "one sample per clip, seed = options.seed + clip index, text clips from "
                          "their first text with the clip's length, music clips from their music",
            "music_prompted": "the music clips of walks and runs (not dance) again, each with its "
                              "clip's first text as the music segment's prompt, as the utt stage "
                              "trains them; FID against those clips' real motion",
            "skating_ratio": "GMD / OmniControl foot-skating ratio (metrics.skating_ratio): among the "
                             f"1/{metrics.SKATING_RATE:g} s steps in which an ankle or toe joint stays within "
                             f"{100 * metrics.SKATING_HEIGHT:g} cm of the floor (y = 0), the share moving more than "
                             f"{100 * metrics.SKATING_STEP:g} cm over it; pooled over every step of every clip; "
                             "_raw before the foot clean-up, _clean after it (ude_core.post.cleanup.clean_motion); "
                             "contacts play no part",
            "feet": "world joints, floor y = 0 (metrics.foot_metrics); skate: mean horizontal speed "
                    "(m/s) of heel/toe joints between consecutive contact frames, skate_share: share "
                    f"faster than {metrics.SKATE_SPEED} m/s; penetration: mean depth (m) of the feet's "
                    "lowest point under the floor; float: its mean height (m) while a foot is in "
                    "contact; the model's contacts are its own, others' detected; not for "
                    "nearest_neighbour",
        },
        "evaluator": ev_info,
        "results": results,
        "music_prompted": music_prompted,
        "notes": notes,
        "seconds": round(time.monotonic() - began, 1),
    }


def _sampling(opts: EvalOptions) -> dict:
    """The generation Options that an evaluation shares with `ude generate`."""
    return dict(decoder=opts.decoder, steps=opts.steps, cleanup=opts.cleanup, audio_hop=opts.audio_hop,
                beat_sync=opts.beat_sync, beat_accent=opts.beat_accent, temperature=opts.temperature,
                top_k=opts.top_k, top_p=opts.top_p, drafts=opts.drafts)


def _generate(pipe, ds, text, music, opts: EvalOptions) -> tuple[list, list]:
    """One motion per clip, of the clip's length: from its first text or from its music."""
    from ude_core.inference.job import Segment

    # generated without the clean-up, which runs here, so the feet are measured before and
    # after it on the same motion (the pipeline's clean-up is the same clean_motion call)
    options = _sampling(opts) | {"cleanup": False}
    gen_text, gen_music = [], []
    feet = {"text": [], "music": []}
    for i, c in enumerate(text):
        if (i + 1) % 25 == 0 or i + 1 == len(text):
            _say(f"model: text clip {i + 1}/{len(text)}")
        seg = Segment("text", prompt=c.texts[0], seconds=c.length / FPS)
        (m,) = pipe.generate([seg], Options(seed=opts.seed + i, **options))
        m, row = _feet(m, opts.cleanup)
        gen_text.append(_motion_joints(m))
        feet["text"].append(row)
    for i, c in enumerate(music):
        _say(f"model: music clip {i + 1}/{len(music)}")
        m, row = _feet(_music_motion(pipe, ds, c, Options(seed=_music_seed(opts, i), **options)), opts.cleanup)
        gen_music.append(_motion_joints(m))
        feet["music"].append(row)
    return gen_text, gen_music, {"model": feet}


def _music_seed(opts: EvalOptions, index: int) -> int:
    return opts.seed + 100003 + index


def _music_motion(pipe, ds, clip, options: Options, prompt: str = ""):
    """The model's motion for a dataset clip's music (and a prompt on it)."""
    from ude_core.inference.job import Segment

    key = MUSIC_PREFIX + clip.name
    pipe.music[key] = ds.clip_audio(clip)
    try:
        (m,) = pipe.generate([Segment("audio", path=key, prompt=prompt)], options)
    finally:
        del pipe.music[key]
    return m


def _generate_prompted(pipe, ds, music, indices: list[int], opts: EvalOptions) -> list:
    """music[i] for i in indices generated with its first text as the prompt, at the seed it
    has without: music alone should make dance, so walks and runs to a song are judged as
    asked for."""
    out = []
    for n, i in enumerate(indices):
        _say(f"model: music clip with its text {n + 1}/{len(indices)}")
        options = Options(seed=_music_seed(opts, i), **_sampling(opts))
        out.append(_motion_joints(_music_motion(pipe, ds, music[i], options, prompt=music[i].texts[0])))
    return out


def _feet(raw, cleanup: bool) -> tuple:
    """The generated motion as the user gets it (cleaned when `cleanup`), and its foot
    figures: foot_metrics on its own contacts, and the skating counts before and after."""
    from ude_core.post.cleanup import clean_motion

    if abs(raw.fps - FPS) > 1e-6:
        raw = raw.resample(FPS)
    clean = clean_motion(raw)
    motion = clean if cleanup else raw
    row = metrics.foot_metrics(motion.joints(), FPS, motion.contacts)
    row["skating_raw"] = metrics.skating_ratio(raw.joints(), FPS)
    row["skating_clean"] = metrics.skating_ratio(clean.joints(), FPS)
    return motion, row


def _real_feet(real) -> dict:
    """The same figures for a real clip's motion, and for the clean-up's of it."""
    from ude_core.post.cleanup import clean_motion

    row = metrics.foot_metrics(real.joints(), FPS)
    row["skating_raw"] = metrics.skating_ratio(real.joints(), FPS)
    row["skating_clean"] = metrics.skating_ratio(clean_motion(real).joints(), FPS)
    return row


def _retrieval(evaluator, text, motion_sets: dict, opts: EvalOptions, notes: list) -> tuple[dict, dict]:
    """The protocol block and, per method, (N, C) similarities with the true text first.
    Every method is ranked against the same candidate texts."""
    info = {"requested": opts.candidates, "candidates": None, "distinct_test_texts": 0,
            "reduced": False, "seed": opts.seed, "text": "each clip's first text"}
    if not text:
        return info, {}
    pool = sorted({t for c in text for t in c.texts})
    index = {t: i for i, t in enumerate(pool)}
    cands = metrics.retrieval_candidates([index[c.texts[0]] for c in text],
                                         [{index[t] for t in c.texts} for c in text],
                                         len(pool), opts.candidates, np.random.default_rng(opts.seed))
    info.update(candidates=int(cands.shape[1]), distinct_test_texts=len(pool),
                reduced=int(cands.shape[1]) < opts.candidates)
    if info["reduced"]:
        notes.append(f"the {opts.split} split has only {len(pool)} distinct texts: each motion's "
                     f"text is ranked among {cands.shape[1]}, not {opts.candidates}")
    text_emb = evaluator.encode_texts(pool)[cands]  # (N, C, E)
    sims = {name: np.einsum("nd,ncd->nc", evaluator.encode_motions(motions, FPS), text_emb)
            for name, motions in motion_sets.items() if motions}
    return info, sims


def _motion_joints(motion) -> np.ndarray:
    if abs(motion.fps - FPS) > 1e-6:
        motion = motion.resample(FPS)
    return metrics.canonical_joints(motion.joints())


def _music_beats(ds, clip) -> np.ndarray:
    from ude_core.conditions.audio import music_beats

    return music_beats(ds.clip_audio(clip))


def _nearest_neighbours(ds, text, music, encoder, notes):
    """Train clips retrieved by text, cut to each test clip's length. Returns the text
    list (aligned with `text`, or None), and the indices into `music` and motions of the
    music clips that have a text."""
    from ude_research.eval.retrieval_model import dataset_joints, pooled_text_embeddings

    def retrieve(queries: list[str], candidates: list) -> list:
        texts = sorted({t for c in candidates for t in c.texts})
        owners: dict[str, list] = {}
        for c in candidates:
            for t in c.texts:
                owners.setdefault(t, []).append(c)
        emb = pooled_text_embeddings(encoder, texts)
        q = pooled_text_embeddings(encoder, queries)
        best = (q @ emb.T).argmax(axis=1)
        return [owners[texts[b]][0] for b in best]  # first owner: deterministic

    train = [c for c in ds.split("train") if c.texts and c.length >= 4]
    nn_text = None
    train_text = [c for c in train if not c.has_audio] or train
    if text and train_text:
        found = retrieve([c.texts[0] for c in text], train_text)
        nn_text = [metrics.canonical_joints(dataset_joints(ds, f)[:c.length]) for c, f in zip(text, found)]
    elif text:
        notes.append("nearest_neighbour: the train split has no clip with a text")
    idx = [i for i, c in enumerate(music) if c.texts]
    train_music = [c for c in train if c.has_audio]
    nn_music = []
    if idx and train_music:
        found = retrieve([music[i].texts[0] for i in idx], train_music)
        nn_music = [metrics.canonical_joints(dataset_joints(ds, f)[:music[i].length]) for i, f in zip(idx, found)]
    else:
        idx = []
        if music:
            notes.append("nearest_neighbour on music clips needs test and train music clips with texts; "
                         "its music numbers are empty")
    return nn_text, idx, nn_music


# --- output ------------------------------------------------------------------------------

def write_json(result: dict, path: str | Path) -> Path:
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(result, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return path


def report(result: dict, text: str, path: str | Path | None) -> int:
    """A check's ending: its table printed, its result written to `path` (atomically: a
    stopped run leaves no half file) when one is given; exit status 0."""
    print(text)
    if path:
        write_json(result, path)
    return 0


def _fmt(value, kind: str) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "–"
    if kind == "pct":
        return f"{100 * value:.2f}"
    if kind == "bas":
        return f"{value:.4f}"
    if kind == "err":
        return f"{value:.3f}"
    return f"{value:.2f}"


_LABELS = {"model": "UDE (this model)", "ground_truth": "Ground truth",
           "nearest_neighbour": "Nearest train clip by text", "wrong_music": "Real motion, wrong music"}


def markdown_table(result: dict) -> str:
    """The README's two tables (text-to-motion, music-to-motion) from an eval result."""
    cols_text = [("Top-1 %", "top1", "pct"), ("Top-5 %", "top5", "pct"), ("FID_k", "fid_k", ""),
                 ("FID_m", "fid_m", ""), ("Div_k", "div_k", ""), ("Div_m", "div_m", ""),
                 ("APE", "ape", "err"), ("AVE", "ave", "err"), ("APE root", "ape_root", "err"),
                 ("AVE root", "ave_root", "err")]
    cols_music = [("BAS", "bas", "bas")] + cols_text[2:]
    r = result["results"]
    ret = result["protocol"]["retrieval"]
    lines = []
    for title, modality, cols in (("Text to motion", "text", cols_text), ("Music to motion", "music", cols_music)):
        if not any(r[m][modality]["n"] for m in METHODS):
            continue
        n = result["clips"][modality]
        extra = f", retrieval among {ret['candidates']} texts" if modality == "text" else ""
        lines += [f"**{title}** ({result['split']} split, {n} clips{extra})", "",
                  "| Method | " + " | ".join(c[0] for c in cols) + " |",
                  "|---|" + "---:|" * len(cols)]
        for m in METHODS:
            sec = r[m][modality]
            if sec["n"]:
                lines.append(f"| {_LABELS[m]} | " + " | ".join(_fmt(sec[k], f) for _, k, f in cols) + " |")
        lines.append("")
    feet = [(f"{_LABELS[m]}, {modality}", r[m][modality]) for m in METHODS for modality in ("text", "music")
            if r[m][modality]["n"] and r[m][modality].get("skate") is not None]
    if feet:
        lines += ["**Feet** (contact joints, floor y = 0; skating ratio: GMD's, on the joints alone)", "",
                  "| Motion | Skating ratio before clean-up | after | Skate cm/s | Sliding % | Penetration mm | "
                  "Float mm |", "|---|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {label} | {_fmt(sec.get('skating_ratio_raw'), 'err')} | "
                  f"{_fmt(sec.get('skating_ratio_clean'), 'err')} | {100 * sec['skate']:.2f} | "
                  f"{100 * sec['skate_share']:.1f} | {1000 * sec['penetration']:.2f} | {1000 * sec['float']:.2f} |"
                  for label, sec in feet]
        lines.append("")
    mp = result.get("music_prompted") or {}
    if mp.get("clips"):
        cols = [c for c in cols_music if c[1] in ("bas",) + DIST_KEYS]
        lines += [f"**Music with a prompt** (the {mp['clips']} walks and runs among the music clips, each with its "
                  "clip's text as the prompt)", "",
                  "| Method | " + " | ".join(c[0] for c in cols) + " |", "|---|" + "---:|" * len(cols)]
        lines += [f"| {_LABELS[m]} | " + " | ".join(_fmt(mp[m][k], f) for _, k, f in cols) + " |"
                  for m in ("model", "ground_truth")]
        lines.append("")
    lines.append("APE/AVE in metres and m/s; FID and diversity on kinetic (k) and geometric (m) "
                 "features at 20 fps; BAS at 60 fps (sigma 3 frames).")
    return "\n".join(lines) + "\n"


# --- command line ------------------------------------------------------------------------

def cmd_eval(a) -> int:
    if a.action == "train-evaluator":
        return _cmd_train_evaluator(a)
    if not a.data or not a.json:
        raise UDEError("ude eval needs --data DIR and --json OUT (or: ude eval train-evaluator --data DIR --out DIR)")
    if a.out:
        raise UDEError("--out is for `ude eval train-evaluator`; the results go to --json")
    opts = EvalOptions(data=a.data, model=a.model, evaluator=a.evaluator, split=a.split, seed=a.seed,
                       decoder=a.decoder, steps=a.steps, limit=a.limit, text_weights=a.text_weights,
                       cleanup=a.cleanup, audio_hop=a.audio_hop, beat_sync=a.beat_sync,
                       beat_accent=a.beat_accent, temperature=a.temperature, top_k=a.top_k, top_p=a.top_p,
                       drafts=a.drafts,
                       evaluator_steps=a.evaluator_steps, device=a.device)
    if not Path(a.json).parent.is_dir():
        raise UDEError(f"{a.json}: folder {Path(a.json).parent} does not exist")
    result = evaluate(opts)
    write_json(result, a.json)
    table = markdown_table(result)
    if a.markdown:
        with atomic_output(a.markdown) as tmp:
            tmp.write_text(table, encoding="utf-8")
    print(table, end="")
    print(f"{a.json}: written ({result['seconds']:.0f} s)")
    return 0


def _cmd_train_evaluator(a) -> int:
    from ude_research.eval.retrieval_model import EvaluatorTrainOptions, train_evaluator

    if not a.data or not a.out:
        raise UDEError("ude eval train-evaluator needs --data DIR and --out DIR")
    last = [-1]

    def progress(stage: str, fraction: float) -> None:
        tenth = int(fraction * 10)
        if tenth != last[0]:
            last[0] = tenth
            _say(f"{stage}: {100 * fraction:.0f}%")

    ev = train_evaluator(a.data, a.out, options=EvaluatorTrainOptions(
        steps=a.evaluator_steps, batch=a.batch, seed=a.seed, time_limit=a.time_limit, device=a.device),
        progress=progress)
    t = ev.meta["training"]
    val = t.get("val")
    print(f"{a.out}: evaluator trained on {t['clips']} clips / {t['texts']} texts, {t['steps']} steps, "
          f"loss {t['loss']}" + (f", val top-1 {val['top1']:.3f} top-5 {val['top5']:.3f} "
                                 f"among {val['candidates']}" if val else ""))
    return 0


def add_eval_parser(subparsers) -> argparse.ArgumentParser:
    """Register `ude eval` (and `ude eval train-evaluator`) on the CLI's subparsers."""
    p = subparsers.add_parser(
        "eval", help="the paper's metrics on a dataset's test split",
        description="ude eval --model DIR --data DIR --json OUT: FID_k, FID_m, Div_k, Div_m, Beat Align "
                    "Score, text retrieval Top-1/Top-5 among 61 texts and APE/AVE for the model, the "
                    "ground truth and two baselines.  ude eval train-evaluator --data DIR --out DIR: "
                    "train the contrastive motion-text evaluator on the train split.")
    p.add_argument("action", nargs="?", choices=("run", "train-evaluator"), default="run")
    p.add_argument("--model", help="model bundle folder (default: the model shipped in assets/)")
    p.add_argument("--data", help="processed dataset folder (`ude data build`)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--markdown", help="also write the README tables here")
    p.add_argument("--evaluator", help="evaluator folder (default: evaluator/ beside the model; "
                                       "trained on the train split when missing)")
    p.add_argument("--split", default="test", help="split to evaluate on (default test)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--decoder", choices=("vq", "dmd"), default="vq")
    p.add_argument("--steps", type=int, default=20, help="diffusion steps for --decoder dmd")
    p.add_argument("--limit", type=int, help="at most this many clips per modality")
    p.add_argument("--audio-hop", type=int, metavar="TOKENS",
                   help="tokens the music window slides per step (default: the model's)")
    p.add_argument("--no-cleanup", dest="cleanup", action="store_false",
                   help="evaluate the decoded motion without the foot clean-up")
    p.add_argument("--no-beat-sync", dest="beat_sync", action="store_false",
                   help="evaluate the model's music motion without the beat sync")
    p.add_argument("--beat-accent", type=float, metavar="DEPTH", default=Options.beat_accent,
                   help=f"the beat sync's accent depth (default {Options.beat_accent})")
    p.add_argument("--temperature", type=float, default=Options.temperature,
                   help=f"the UTT's sampling temperature (default {Options.temperature})")
    p.add_argument("--top-k", type=int, help="sample among the k likeliest tokens (default: the model's; 0: all)")
    p.add_argument("--top-p", type=float, help="nucleus sampling (default: off)")
    p.add_argument("--drafts", type=int, help="text: drafts per clip, the one moving most like the "
                                              "retrieved clips kept (default: the model's)")
    p.add_argument("--text-weights", help="CLIP ViT-B/32 weights, for a model trained with CLIP")
    p.add_argument("--out", help="train-evaluator: the evaluator folder to write")
    p.add_argument("--evaluator-steps", type=int, default=2000, help="evaluator training steps")
    p.add_argument("--batch", type=int, default=64, help="train-evaluator: batch size")
    p.add_argument("--time-limit", type=float, help="train-evaluator: stop after this many seconds")
    p.add_argument("--device", default="cpu", help="device for evaluator training (cpu, cuda)")
    p.set_defaults(func=cmd_eval)
    return p

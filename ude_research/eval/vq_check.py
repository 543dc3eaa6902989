"""Does the motion survive the tokens? Real clips through the VQ, measured per kind.

    python -m ude_research.eval.vq_check --data DATASET [--model DIR] [--splits val test]
        [--window-seconds 8] [--json OUT]

Everything the UTT writes is decoded from VQ tokens, so a movement the VQ cannot hold
(a hand waving, a kick's height) is one no prompt can get. Every clip as captured (music
pairs left out) of the chosen splits is cut into windows of `--window-seconds` (the
decoders' 8 s), each window encoded and decoded by the model's VQ, and real and decoded
windows measured alike, on SMPL-24 joints:

- limb speed (prompt_set.limb_speed: the joints' mean speed relative to the pelvis, how
  much the body moves rather than travels) and root speed, decoded over real;
- repeated tokens: the share of a window's tokens equal to the one before (a wave held
  by one code repeated shows here);
- the kind's physical measure (prompt_set.MEASURES) wherever the clip is of a kind the
  held-out prompts ask for (prompt_set.real_kind_matches), real and decoded: the share
  passing.

Per content label (or CMU stratum) and pooled over every window; the mean of the labels'
limb speed ratios is the headline (a label is one kind of motion, whatever its clip count).

Beats: the music pairs of the same splits (originals, not mirrored), windows cut alike,
real and decoded (given the pair's beats where the decoder hears them, vq.frame_beats),
each scored with music_check's Beat Align Score against its own music and against as many
random beats (music_check.random_beat_bas): how close to the beat the tokens let any
model come. Dances and walks or runs apart.

Loads only the bundle's VQ and statistics, so a VQ being trained can be checked before
the other stages exist.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ude_research.eval.prompt_set import MEASURES, limb_speed, real_kind_matches, root_speed


def _say(msg: str) -> None:
    print(f"[vq_check] {msg}", file=sys.stderr, flush=True)


def windows(length: int, size: int, step: int) -> list[tuple[int, int]]:
    """(start, end) frame ranges: consecutive windows of `size` frames, the last one ending at
    the clip's end; a clip shorter than `size` is one window; every length a multiple of
    `step` (the VQ's downsampling)."""
    size = size // step * step
    if length < step:
        return []
    if length <= size:
        return [(0, length // step * step)]
    starts = list(range(0, length - size + 1, size))
    if starts[-1] + size < length:
        starts.append(length - size)
    return [(s, s + size) for s in starts]


def label_of(clip) -> str:
    return clip.tags.get("content") or clip.tags.get("stratum") or clip.source


def round_trip(vq, frames: np.ndarray, mean: np.ndarray, std: np.ndarray, beats=None):
    """Raw frames (T, D) -> (decoded raw frames (T, D), tokens (T/4,)); `beats` (T,
    beat_dims) for a decoder that hears them."""
    import torch

    x = torch.from_numpy(((frames - mean) / std).astype(np.float32))[None]
    with torch.inference_mode():
        idx = vq.encode(x)
        rec = vq.decode(idx, None if beats is None else torch.from_numpy(beats)[None])[0].numpy()
    return rec * std + mean, idx[0].numpy()


def measure_window(real_j: np.ndarray, rec_j: np.ndarray, tokens: np.ndarray, kinds: list[str],
                   fps: float) -> dict:
    """One window's row: speeds, repeated tokens, and each kind's measure real and decoded."""
    row = {"limb_real": limb_speed(real_j, fps), "limb_vq": limb_speed(rec_j, fps),
           "root_real": root_speed(real_j, fps), "root_vq": root_speed(rec_j, fps),
           "repeated": float(np.mean(tokens[1:] == tokens[:-1])) if len(tokens) > 1 else 0.0,
           "kinds": {}}
    for k in kinds:
        row["kinds"][k] = {"real": bool(MEASURES[k](real_j, fps)[0]), "vq": bool(MEASURES[k](rec_j, fps)[0])}
    return row


def _ratios(rows, key: str) -> list[float]:
    """Decoded / real per window, over the windows whose real value is not ~0."""
    return [w[f"{key}_vq"] / w[f"{key}_real"] for w in rows if w[f"{key}_real"] > 1e-3]


def _rounded(values, reduce) -> float | None:
    return round(float(reduce(values)), 3) if values else None


def summarise(rows: list[dict]) -> dict:
    limb = _ratios(rows, "limb")
    out = {"windows": len(rows), "limb_ratio": _rounded(limb, np.mean), "limb_ratio_min": _rounded(limb, min),
           "root_ratio": _rounded(_ratios(rows, "root"), np.mean),
           "repeated_tokens": round(float(np.mean([w["repeated"] for w in rows])), 3)}
    kinds = sorted({k for w in rows for k in w["kinds"]})
    if kinds:
        out["measures"] = {k: {"windows": sum(k in w["kinds"] for w in rows),
                               "real_pass": round(float(np.mean([w["kinds"][k]["real"] for w in rows
                                                                 if k in w["kinds"]])), 3),
                               "vq_pass": round(float(np.mean([w["kinds"][k]["vq"] for w in rows
                                                               if k in w["kinds"]])), 3)} for k in kinds}
    return out


def beat_rows(ds, vq, clips, mean, std, size: int, fps: float) -> dict[str, list[dict]]:
    """BAS real and decoded, each with its random-beat control, per window of each music
    pair; keyed "dance" and "walk_run"."""
    from ude_core.models.vq import frame_beats
    from ude_core.motion.features import decode
    from ude_research.data.dataset import is_dance
    from ude_core.motion.beats import BAS_FPS, resample_joints
    from ude_research.eval.music_check import bas_frames, kinematic_beat_frames, random_beat_bas

    out = {"dance": [], "walk_run": []}
    for c in clips:
        frames = ds.clip_features(c)
        for s, e in windows(len(frames), size, vq.downsample):
            music = ds.window_beats(c, s, e - s)  # motion frames from s
            hear = frame_beats(music, e - s) if vq.cfg.beat_dims else None
            rec, _ = round_trip(vq, frames[s:e], mean, std, hear)
            beats60 = music * (BAS_FPS / fps)
            count = int(np.sum(beats60 <= (e - s - 1) * BAS_FPS / fps))
            row = {}
            for key, f in (("real", frames[s:e]), ("vq", rec)):
                j = decode(f, ds.frame_repr, fps=fps).joints().astype(np.float64)
                row[key] = bas_frames(kinematic_beat_frames(j, fps), beats60, len(resample_joints(j, fps, BAS_FPS)))
                row[f"{key}_random"] = random_beat_bas(j, fps, count)
            if row["real"] is not None and row["real_random"] is not None:
                out["dance" if is_dance(c) else "walk_run"].append(row)
    return out


def beat_summary(rows: list[dict]) -> dict:
    if not rows:
        return {"windows": 0}
    m = {k: float(np.mean([r[k] for r in rows])) for k in ("real", "real_random", "vq", "vq_random")}
    return {"windows": len(rows), **{f"bas_{k}": round(v, 3) for k, v in m.items()},
            "real_over_random": round(m["real"] / m["real_random"], 3) if m["real_random"] else None,
            "vq_over_random": round(m["vq"] / m["vq_random"], 3) if m["vq_random"] else None}


def run(data, model=None, splits=("val", "test"), window_seconds: float = 8.0) -> dict:
    from ude_core.inference.pipeline import default_model_dir
    from ude_core.models.bundle import load_bundle
    from ude_core.motion.features import decode
    from ude_research.data.dataset import MotionDataset

    t0 = time.monotonic()
    ds = MotionDataset.load(data)
    bundle = load_bundle(model or default_model_dir(), only=("vq",))
    cfg, vq = bundle.config, bundle.vq.eval()
    if ds.motion.shape[1] != cfg.frame_dim:
        raise SystemExit(f"vq_check: the data has {ds.motion.shape[1]} numbers per frame, the model "
                         f"{cfg.frame_dim}: built for another frame layout")
    mean = bundle.stats["motion_mean"].float().numpy()
    std = bundle.stats["motion_std"].float().numpy()
    size = int(round(window_seconds * cfg.fps))
    by_label: dict[str, list[dict]] = {}
    clips = [c for s in splits for c in ds.split(s, audio=False)]
    if not clips:
        raise SystemExit(f"vq_check: dataset {ds.root} has no clip without music in {', '.join(splits)}")
    for c in clips:
        t = c.tags
        kinds = [k for k in MEASURES if real_kind_matches(k, t.get("content"), t.get("description"), t.get("style"))]
        frames = ds.clip_features(c)
        for s, e in windows(len(frames), size, cfg.downsample):
            rec, tokens = round_trip(vq, frames[s:e], mean, std)
            real_j = decode(frames[s:e], ds.frame_repr, fps=cfg.fps).joints().astype(np.float64)
            rec_j = decode(rec, ds.frame_repr, fps=cfg.fps).joints().astype(np.float64)
            by_label.setdefault(label_of(c), []).append(measure_window(real_j, rec_j, tokens, kinds, cfg.fps))
    pairs = [c for s in splits for c in ds.split(s, audio=True) if not c.tags.get("mirrored")]
    beats = {k: beat_summary(v) for k, v in beat_rows(ds, vq, pairs, mean, std, size, cfg.fps).items()}
    labels = {k: summarise(v) for k, v in sorted(by_label.items())}
    ratios = [v["limb_ratio"] for v in labels.values() if v["limb_ratio"] is not None]
    pooled = summarise([w for v in by_label.values() for w in v])
    _say(f"{pooled['windows']} windows of {len(clips)} clips in {time.monotonic() - t0:.0f} s")
    return {"model": str(model or "built-in"), "data": str(data), "splits": list(splits),
            "window_seconds": window_seconds, "clips": len(clips),
            "limb_ratio_mean_of_labels": round(float(np.mean(ratios)), 3) if ratios else None,
            "pooled": pooled, "labels": labels, "beats": beats, "decoder_hears_beats": bool(cfg.vq.beat_dims)}


def table(result: dict) -> str:
    head = f"{'label':<22}{'windows':>8}{'limb':>7}{'min':>7}{'root':>7}{'repeat':>8}  measures real -> vq"
    lines = [head, "-" * len(head)]
    f = lambda v: f"{'-':>7}" if v is None else f"{v:>7.2f}"  # noqa: E731
    for label, s in [*result["labels"].items(), ("all windows", result["pooled"])]:
        m = ", ".join(f"{k} {v['real_pass']:.2f}->{v['vq_pass']:.2f}" for k, v in s.get("measures", {}).items())
        lines.append(f"{label:<22}{s['windows']:>8}{f(s['limb_ratio'])}{f(s['limb_ratio_min'])}"
                     f"{f(s['root_ratio'])}{s['repeated_tokens']:>8.2f}  {m}")
    lines.append(f"limb speed decoded / real, mean of labels: {result['limb_ratio_mean_of_labels']} "
                 f"({result['clips']} clips of {', '.join(result['splits'])}, windows of "
                 f"{result['window_seconds']} s)")
    heard = "given the beats" if result.get("decoder_hears_beats") else "from tokens alone"
    for kind, b in result.get("beats", {}).items():
        if b["windows"]:
            lines.append(f"music pairs, {kind}: {b['windows']} windows, BAS real {b['bas_real']:.3f} "
                         f"({b['real_over_random']:.2f}x random), decoded {heard} {b['bas_vq']:.3f} "
                         f"({b['vq_over_random']:.2f}x random)")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset folder (ude data build)")
    p.add_argument("--model", help="model folder (default: the built-in model); only its VQ is read")
    p.add_argument("--splits", nargs="+", default=["val", "test"], choices=("train", "val", "test"))
    p.add_argument("--window-seconds", type=float, default=8.0)
    p.add_argument("--json", help="write the result here")
    a = p.parse_args(argv)
    if not 0.5 <= a.window_seconds <= 60:
        raise SystemExit("vq_check: --window-seconds must be between 0.5 and 60")
    result = run(a.data, a.model, tuple(a.splits), a.window_seconds)
    from ude_research.eval.evaluate import report

    return report(result, table(result), a.json)


if __name__ == "__main__":
    sys.exit(main())

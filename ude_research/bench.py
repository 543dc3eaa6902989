"""`ude bench`: how fast generation is on this machine, every figure from one run.

For the shipped default model and for the `paper` configuration (random weights: speed
does not depend on them) it times text encoding, UTT token sampling with and without the
KV-cache, VQ decoding, the DMD (1000 DDPM steps, DDIM at 50, 20 and 10), audio features
per minute of music, end-to-end 8 s text->motion and 30 s audio->motion, and a
10-minute song's peak memory; on the Blender side, writing keys for 10,000 frames x 24
bones and retargeting them onto a generated Rigify rig.

"Reference" rows run our own code the way the authors' release computes (the
pipeline's `recompute`): no KV-cache, every audio window encoded on its own and sampled
over the whole sequence. Fast and reference paths are run with the same seed and their
outputs compared, so each speed-up comes with its proof that results did not change.
The authors' published numbers for their release (two cores, fp32) are printed beside ours.

Timings are the best of a few runs for short items and a single run for long ones; the
machine's load average and any `ude train` running beside are recorded, since on a
shared machine they inflate every figure. Memory is the peak resident set size of a
child process (the 10-minute song, the Blender part) or of this process so far.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError, atomic_output

# The authors' release on a two-core machine, random weights of its sizes, fp32, 2 threads.
PUBLISHED = {"text_8s_vq": 2.8, "audio_30s_vq": 57.0, "dmd_ddpm1000_per_sample_8s": 64.0,
             "dmd_ddpm1000_3_samples_8s": 160.0, "peak_memory_mb": 2000.0}
PROMPT = "a person walks forward and waves with the right hand"


@dataclass
class BenchOptions:
    quick: bool = False         # tests-sized: tiny configs, short clips, no Rigify
    full: bool = False          # also 3 samples x 1000 DDPM steps (minutes), paper: same song again
    model: str | None = None    # default: the shipped model
    threads: int | None = None  # default: torch's choice, which follows OMP_NUM_THREADS
    blender: bool = True        # the Blender timings (need bpy)
    long_song_seconds: float = 600.0  # 0: no long song


def _best(fn, repeat: int = 3, long: float = 1.0):
    """(wall seconds, CPU seconds of this process, last result) of the fastest run: one run
    if it takes over `long` seconds, else the best of `repeat`. On a busy machine the CPU
    time of a one-thread run is close to what the wall time would be on an idle one."""
    times, out = [], None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        times.append((time.perf_counter() - t, time.process_time() - c))
        if times[-1][0] > long:
            break
    wall, cpu = min(times)
    return round(wall, 4), round(cpu, 4), out


def peak_mb() -> float:
    """This process's peak resident memory. VmHWM, where there is one, since ru_maxrss
    survives exec and a child would report its parent's peak."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    scale = 1 << 20 if sys.platform == "darwin" else 1024  # bytes on macOS, KiB elsewhere
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / scale, 1)


def write_song(path: Path, seconds: float, sr: int = 22050) -> Path:
    """A stereo wav with a 120 BPM pulse over two tones: music-like enough for every feature."""
    import soundfile as sf

    t = np.arange(int(sr * seconds)) / sr
    y = 0.25 * np.sin(2 * np.pi * 220 * t) + 0.15 * np.sin(2 * np.pi * 330 * t)
    y = (y * (0.4 + 0.6 * (np.sin(2 * np.pi * 2 * t) > 0.6))).astype(np.float32)
    sf.write(str(path), np.stack([y, y], 1), sr, subtype="PCM_16")
    return path


def machine() -> dict:
    import torch

    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "torch": torch.__version__,
            "python": platform.python_version(), "platform": platform.platform(),
            "load_average": [round(x, 2) for x in os.getloadavg()]}


# --- models ----------------------------------------------------------------------------------

def tiny_config(name: str):
    """A tests-sized stand-in for `default` or `paper`: the same structure, widths of 32."""
    from ude_core.models.config import MATEConfig, UTTConfig, VQConfig, default_config, paper_config

    base = default_config() if name == "default" else paper_config(384, "minilm-l6-v2")
    return replace(base, name=f"{name}-tiny",
                   vq=VQConfig(codebook_size=64, code_dim=32, width=32, depth=1, dec_layers=1, dec_heads=2, dec_ff=64),
                   mate=MATEConfig(width=32, heads=2, ff=64, layers=1),
                   utt=UTTConfig(width=32, heads=2, layers=2, noise_dim=8, aligned_audio=base.utt.aligned_audio),
                   dmd=replace(base.dmd, width=32, heads=2, ff=64, enc_layers=1, dec_layers=1,
                               num_steps=50, sample_steps=min(base.dmd.sample_steps, 50)))


def _random_clip(tmp: Path) -> Path:
    """CLIP ViT-B/32's text tower with random weights, as a file ClipTextEncoder reads."""
    import open_clip
    import torch
    from safetensors.torch import save_file

    from ude_core.conditions.text import _TEXT_PARTS

    logging.disable(logging.WARNING)  # "no pretrained weights loaded": none are wanted
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            model = open_clip.create_model("ViT-B-32", pretrained=None, quick_gelu=True)
    finally:
        logging.disable(logging.NOTSET)
    state = {k: v.contiguous() for k, v in model.state_dict().items() if k.split(".")[0] in _TEXT_PARTS}
    path = tmp / "clip-random.safetensors"
    save_file(state, str(path))
    return path


def _pipelines(opts: BenchOptions, tmp: Path) -> dict:
    """{name: (pipeline, description)} for the default model and the paper configuration."""
    import torch

    from ude_core.models.bundle import Bundle, build_module, build_modules
    from ude_core.models.config import paper_config
    from ude_core.inference.pipeline import UDEPipeline, default_model_dir

    out = {}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        if opts.quick:
            encoder = None
            for name in ("default", "paper"):
                cfg = tiny_config(name)
                bundle = Bundle(tmp / cfg.name, cfg, build_modules(cfg), {})
                pipe = UDEPipeline(bundle, text_encoder=encoder)
                encoder = pipe.text_encoder  # both use MiniLM: load it once
                out[name] = (pipe, f"{cfg.name}: random weights")
            return out
        path = Path(opts.model) if opts.model else default_model_dir()
        if path is None:
            raise UDEError("no model to benchmark: give --model or install the built-in one")
        pipe = UDEPipeline.load(path)
        note = f"{path.name}: trained weights"
        if not pipe.bundle.has("dmd"):  # a model without a DMD: time one of its size
            pipe.bundle.modules["dmd"] = build_module("dmd", pipe.config).eval()
            note += ", random-weight DMD of its size"
        out["default"] = (pipe, note)
        cfg = paper_config()
        bundle = Bundle(tmp / "paper", cfg, build_modules(cfg), {})
        out["paper"] = (UDEPipeline(bundle, text_weights=str(_random_clip(tmp))),
                        "paper: random weights, CLIP ViT-B/32 text tower with random weights")
    return out


# --- measurements ----------------------------------------------------------------------------

def _same(a, b) -> dict:
    """How far two lists of Motions are apart: tokens identical, how many leading tokens
    agree (where they differ, one draw landed within float rounding of a token's boundary
    and the rest of the sequence follows from it), largest pose difference."""
    def leading(x, y):
        d = np.flatnonzero(x != y)
        return int(d[0]) if len(d) else len(x)

    return {"tokens_identical": all(np.array_equal(x.tokens, y.tokens) for x, y in zip(a, b)),
            "leading_tokens_equal": min(leading(x.tokens, y.tokens) for x, y in zip(a, b)),
            "tokens": int(len(a[0].tokens)),
            "max_pose_difference": float(max(np.abs(x.poses - y.poses).max() for x, y in zip(a, b)))}


def bench_model(pipe, opts: BenchOptions, song30: Path, say) -> dict:
    import torch

    from ude_core.inference.job import Options, Segment

    r: dict = {}
    cpu: dict = {}
    cfg, utt = pipe.config, pipe.bundle.utt

    def timed(key, fn, repeat=3):
        r[key], cpu[key], out = _best(fn, repeat)
        return out

    text_seconds = 8.0
    n = round(text_seconds * cfg.fps / cfg.downsample)

    t = time.perf_counter()
    logging.disable(logging.WARNING)  # open_clip: "no pretrained weights" for the random CLIP
    try:
        pipe.text_encoder.encode([PROMPT])
    finally:
        logging.disable(logging.NOTSET)
    r["text_encoder_load_and_first_call"] = round(time.perf_counter() - t, 3)
    timed("text_encoding", lambda: pipe.text_encoder.encode([PROMPT]))
    glob, seq, mask, cond_kw = pipe._encode_text(PROMPT, 1)  # cond_kw: retrieved clips, if the model has them
    say(f"  text encoding {r['text_encoding']:.3f} s")

    def sample(cache):
        with torch.inference_mode():
            return utt.sample(glob, seq, mask, n, generator=torch.Generator().manual_seed(0), use_cache=cache,
                              **cond_kw)

    cached = timed("utt_40_tokens_cached", lambda: sample(True))
    uncached = timed("utt_40_tokens_uncached", lambda: sample(False))
    r["kv_cache_speedup"] = round(r["utt_40_tokens_uncached"] / r["utt_40_tokens_cached"], 2)
    r["kv_cache_tokens_identical"] = bool(torch.equal(cached, uncached))
    say(f"  UTT {n} tokens: {r['utt_40_tokens_cached']:.3f} s cached, {r['utt_40_tokens_uncached']:.3f} s "
        f"uncached ({r['kv_cache_speedup']}x, identical: {r['kv_cache_tokens_identical']})")

    with torch.inference_mode():
        timed("vq_decode_8s", lambda: pipe.bundle.vq.decode(cached))
        dmd, diffusion = pipe.bundle.dmd, pipe.bundle.diffusion()
        shape = (1, n * cfg.downsample, cfg.frame_dim)
        gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
        timed("dmd_ddpm1000_8s", lambda: diffusion.ddpm_sample(dmd.denoiser(cached), shape, generator=gen()))
        say(f"  VQ decode {r['vq_decode_8s']:.3f} s, DMD 1000 DDPM steps {r['dmd_ddpm1000_8s']:.2f} s")
        for steps in (50, 20, 10):  # (a quick run's tiny DMD has 50 steps in all)
            timed(f"dmd_ddim{steps}_8s",
                  lambda: diffusion.ddim_sample(dmd.denoiser(cached), shape, steps=steps, generator=gen()))
        # several samples: one batch through the sampler, against one sample after another
        three = cached.expand(3, -1)
        timed("dmd_ddim20_3_samples_batched",
              lambda: diffusion.ddim_sample(dmd.denoiser(three), (3,) + shape[1:], steps=20, generator=gen()))
        r["dmd_ddim20_3_samples_one_by_one"] = round(3 * r["dmd_ddim20_8s"], 4)
        if opts.full or opts.quick:  # minutes, and 3 x the one-sample figure at most
            timed("dmd_ddpm1000_3_samples_batched",
                  lambda: diffusion.ddpm_sample(dmd.denoiser(three), (3,) + shape[1:], generator=gen()))
    say(f"  DDIM 50/20/10: {r['dmd_ddim50_8s']:.3f} / {r['dmd_ddim20_8s']:.3f} / {r['dmd_ddim10_8s']:.3f} s; "
        f"3 samples batched {r['dmd_ddim20_3_samples_batched']:.3f} s")

    text = [Segment("text", prompt=PROMPT, seconds=text_seconds)]
    audio = [Segment("audio", path=str(song30))]
    def generate(segs, options):
        pipe._last_features = (None, None)  # a first generation from this song: features included
        return pipe.generate(segs, options)

    for name, segs, options in (("text_8s_vq", text, Options(seed=0)),
                                ("text_8s_dmd_ddim20", text, Options(seed=0, decoder="dmd", steps=20)),
                                # the authors' work, token for token: their window, no beat sync, one draw
                                ("audio_30s_vq", audio, Options(seed=0, audio_hop=1, beat_sync=False,
                                                                music_drafts=1))):
        pipe.recompute = False
        fast = timed(name, lambda: generate(segs, options))
        if name == "text_8s_dmd_ddim20":  # the decoder has no cache: the reference would only repeat
            say(f"  end to end {name}: {r[name]:.3f} s")
            continue
        pipe.recompute = True
        try:
            ref = timed(name + "_reference", lambda: generate(segs, options), repeat=2)
        finally:
            pipe.recompute = False
        r[name + "_speedup"] = round(r[name + "_reference"] / r[name], 2)
        r[name + "_matches_reference"] = _same(fast, ref)
        say(f"  end to end {name}: {r[name]:.3f} s, reference {r[name + '_reference']:.3f} s "
            f"({r[name + '_speedup']}x, {r[name + '_matches_reference']})")
    r["model_audio_hop"] = cfg.audio_hop
    if cfg.audio_hop > 1:  # what the model does by default: not the authors' window, so no identity check
        timed("audio_30s_vq_model_hop", lambda: generate(audio, Options(seed=0)))
        say(f"  30 s audio->motion, the model's defaults (window hop of {cfg.audio_hop} tokens, beat sync): "
            f"{r['audio_30s_vq_model_hop']:.3f} s")
    if cfg.music_drafts > 1:  # what --no-beat-sync costs with the model's music drafts
        timed("audio_30s_vq_no_beat_sync", lambda: generate(audio, Options(seed=0, beat_sync=False)))
        say(f"  30 s audio->motion without beat sync, {cfg.music_drafts} music drafts: "
            f"{r['audio_30s_vq_no_beat_sync']:.3f} s")
    if opts.full or opts.quick or cfg.name.startswith("default"):
        # generating again from the same song (another seed, say) reuses its features
        timed("audio_30s_vq_same_song_again", lambda: pipe.generate(audio, Options(seed=1)))
        say(f"  30 s audio->motion again, same song: {r['audio_30s_vq_same_song_again']:.3f} s")
    r["peak_memory_mb_so_far"] = peak_mb()
    r["cpu_seconds"] = cpu
    return r


def bench_features(seconds: float, tmp: Path) -> dict:
    from ude_core.conditions.audio import features_from_file

    song = write_song(tmp / "minute.wav", seconds)
    t, c, feats = _best(lambda: features_from_file(song), repeat=1)
    return {"seconds_of_music": seconds, "seconds": t, "cpu_seconds": c, "per_minute": round(t * 60 / seconds, 3),
            "frames": int(feats.shape[0])}


def bench_startup(model: Path | None, song: Path, seconds: float = 30.0, repeat: int = 3) -> dict:
    """Whole-process wall time of what a user runs, next to a bare `import torch` measured
    in the same run (the floor: everything above it is start-up of ours). Best of `repeat`."""
    model_args = ["--model", str(model)] if model else []
    commands = {
        "import_torch": [sys.executable, "-c", "import torch"],
        "generate_text_8s": [sys.executable, "-m", "ude_core.cli", "generate", "--text", "a person walks forward",
                             "--seconds", "8", *model_args],
        "generate_audio_30s": [sys.executable, "-m", "ude_core.cli", "generate", "--audio", str(song),
                               "--start", "0", "--end", f"{seconds:g}", *model_args],
    }
    out = {}
    with tempfile.TemporaryDirectory(prefix="ude-startup-") as tmp:
        for name, cmd in commands.items():
            best = None
            for i in range(repeat):
                full = cmd + (["--out", str(Path(tmp) / f"{name}-{i}.npz")] if "generate" in cmd else [])
                t = time.perf_counter()
                try:
                    done = subprocess.run(full, capture_output=True, text=True, timeout=600, cwd=tmp)
                except subprocess.TimeoutExpired:
                    return {"error": f"{name}: took over 600 s"}
                took = time.perf_counter() - t
                if done.returncode != 0:
                    return {"error": f"{name}: {(done.stderr.strip().splitlines() or ['failed'])[-1][:300]}"}
                best = took if best is None else min(best, took)
            out[name] = round(best, 3)
    for name in ("generate_text_8s", "generate_audio_30s"):
        out[f"{name}_over_torch"] = round(out[name] / out["import_torch"], 2)
    return out


def _child(code: str, timeout: float) -> dict:
    """Run `code` in a fresh interpreter; it prints one JSON line last."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parent.parent)]
                                                       + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    try:
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"took over {timeout:.0f} s"}
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": tail[:300]}
    return json.loads(lines[-1])


def long_song_child(model: str, song: str, threads: int | None) -> None:
    """In a child process: generate from the whole song, print seconds and peak memory."""
    import torch

    from ude_core.inference.job import Segment
    from ude_core.inference.pipeline import UDEPipeline

    if threads:
        torch.set_num_threads(threads)
    pipe = UDEPipeline.load(model)
    t = time.perf_counter()
    (m,) = pipe.generate([Segment("audio", path=song)])
    print(json.dumps({"seconds": round(time.perf_counter() - t, 2), "frames": m.num_frames,
                      "peak_memory_mb": peak_mb()}))


# --- the run ---------------------------------------------------------------------------------

def _targets(res: dict) -> list[dict]:
    d, p = res["models"]["default"], res["models"]["paper"]
    rows = [("default: 8 s text->motion, VQ", d["text_8s_vq"], "<=", 1.0),
            ("default: 8 s text->motion, DMD 20 DDIM steps", d["text_8s_dmd_ddim20"], "<=", 3.0),
            ("default: 30 s audio->motion, VQ, the authors' token-by-token window", d["audio_30s_vq"], "<=", 3.0),
            ("default: KV-cache speed-up, 40 tokens", d["kv_cache_speedup"], ">=", 5.0),
            ("paper: KV-cache speed-up, 40 tokens", p["kv_cache_speedup"], ">=", 5.0),
            ("paper: 8 s text speed-up over our reference run", p["text_8s_vq_speedup"], ">=", 5.0),
            ("paper: 30 s audio speed-up over our reference run", p["audio_30s_vq_speedup"], ">=", 5.0),
            ("paper: 8 s text speed-up over the published 2.8 s",
             round(PUBLISHED["text_8s_vq"] / p["text_8s_vq"], 2), ">=", 5.0),
            ("paper: 30 s audio speed-up over the published 57 s",
             round(PUBLISHED["audio_30s_vq"] / p["audio_30s_vq"], 2), ">=", 5.0)]
    if "audio_30s_vq_model_hop" in d:
        rows.insert(3, (f"default: 30 s audio->motion, VQ, the model's defaults (window hop {d['model_audio_hop']}, "
                        "beat sync)",
                        d["audio_30s_vq_model_hop"], "<=", 3.0))
    s = res.get("startup", {})
    if "generate_text_8s_over_torch" in s:
        rows += [("start-up: `ude generate --text`, 8 s, over `import torch`", s["generate_text_8s_over_torch"], "<=", 1.6),
                 ("start-up: `ude generate --audio`, 30 s, over `import torch`", s["generate_audio_30s_over_torch"],
                  "<=", 2.5)]
    b = res.get("blender", {})
    if "keys_write" in b:
        rows.append((f"keys for {b['frames']} frames x 24 bones", b["keys_write"], "<=", 0.5))
    out = [{"target": name, "value": v, "limit": f"{op} {lim}", "met": v <= lim if op == "<=" else v >= lim}
           for name, v, op, lim in rows]
    for name in ("default", "paper"):
        m = res["models"][name]
        same = all(m[k]["tokens_identical"] for k in m if k.endswith("_matches_reference"))
        out.append({"target": f"{name}: reference and fast paths give the same tokens", "value": same,
                    "limit": "== True", "met": same and m["kv_cache_tokens_identical"]})
    return out


def run(opts: BenchOptions, say=print) -> dict:
    import torch

    from ude_core.inference.job import Segment

    if opts.threads:
        torch.set_num_threads(opts.threads)
    start = time.perf_counter()
    res = {"format": "ude-bench", "format_version": 1, "quick": opts.quick, "machine": machine(),
           "published_reference": PUBLISHED, "models": {}}
    with tempfile.TemporaryDirectory(prefix="ude-bench-") as tmp_name:
        tmp = Path(tmp_name)
        song30 = write_song(tmp / "song30.wav", 9.0 if opts.quick else 30.0)  # quick: 5 window slides
        pipes = _pipelines(opts, tmp)
        # warm up: lazy imports, torch's first-call costs
        warm, _ = pipes["default"]
        warm.generate([Segment("audio", path=str(song30), end=8.4)])
        for name, (pipe, note) in pipes.items():
            say(f"{name} ({note})")
            res["models"][name] = dict(bench_model(pipe, opts, song30, say), description=note)
        del pipes, warm
        if opts.quick:
            from ude_core.models.bundle import init_bundle

            startup_model = init_bundle(tmp / "startup-tiny", tiny_config("default"))
        else:
            startup_model = Path(opts.model) if opts.model else None
        res["startup"] = bench_startup(startup_model, song30, seconds=9.0 if opts.quick else 30.0,
                                       repeat=1 if opts.quick else 3)
        say(f"start-up (whole process, best of runs): {res['startup']}")
        res["audio_features"] = bench_features(10.0 if opts.quick else 60.0, tmp)
        say(f"audio features: {res['audio_features']['per_minute']:.2f} s per minute of music")

        seconds = min(9.0, opts.long_song_seconds) if opts.quick else opts.long_song_seconds
        if seconds > 0:
            song = write_song(tmp / "long.wav", seconds)
            if opts.quick or opts.model is None:
                from ude_core.inference.pipeline import default_model_dir
                model = None if opts.quick else default_model_dir()
                if model is None:
                    from ude_core.models.bundle import init_bundle
                    model = init_bundle(tmp / "tiny", tiny_config("default"))
            else:
                model = Path(opts.model)
            code = (f"from ude_research.bench import long_song_child; "
                    f"long_song_child({str(model)!r}, {str(song)!r}, {opts.threads!r})")
            res["long_song"] = dict(_child(code, timeout=1800), seconds_of_music=seconds)
            say(f"{seconds:g} s song: {res['long_song']}")

        if opts.blender:
            frames = 500 if opts.quick else 10_000
            code = (f"import sys; sys.argv = ['bench']; from ude_research.bench_blender import blender_child; "
                    f"blender_child({frames}, {not opts.quick})")
            res["blender"] = _child(code, timeout=600)
            say(f"Blender: {res['blender']}")
    res["machine"]["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    res["targets"] = _targets(res)
    res["seconds"] = round(time.perf_counter() - start, 1)
    return res


def table(res: dict) -> str:
    """The README table: one row per measurement, default and paper side by side."""
    d, p = res["models"]["default"], res["models"]["paper"]
    rows = [("text encoding (one prompt)", "text_encoding", None),
            ("UTT 40 tokens, KV-cache", "utt_40_tokens_cached", None),
            ("UTT 40 tokens, recomputed (reference)", "utt_40_tokens_uncached", None),
            ("VQ decoding, 8 s", "vq_decode_8s", None),
            ("DMD 1000 DDPM steps, 8 s", "dmd_ddpm1000_8s", "dmd_ddpm1000_per_sample_8s"),
            ("DMD 1000 DDPM steps, 3 samples batched", "dmd_ddpm1000_3_samples_batched", "dmd_ddpm1000_3_samples_8s"),
            ("DMD DDIM 50 steps, 8 s", "dmd_ddim50_8s", None),
            ("DMD DDIM 20 steps, 8 s", "dmd_ddim20_8s", None),
            ("DMD DDIM 10 steps, 8 s", "dmd_ddim10_8s", None),
            ("DMD DDIM 20, 3 samples batched", "dmd_ddim20_3_samples_batched", None),
            ("8 s text->motion, VQ", "text_8s_vq", None),
            ("8 s text->motion, VQ, reference", "text_8s_vq_reference", "text_8s_vq"),
            ("8 s text->motion, DMD 20 DDIM", "text_8s_dmd_ddim20", None),
            ("30 s audio->motion, VQ (window hop 1, the authors')", "audio_30s_vq", None),
            ("30 s audio->motion, VQ, the model's defaults (its window hop, beat sync)", "audio_30s_vq_model_hop", None),
            ("30 s audio->motion, VQ, no beat sync (the model's music drafts)", "audio_30s_vq_no_beat_sync", None),
            ("30 s audio->motion, VQ, reference", "audio_30s_vq_reference", "audio_30s_vq"),
            ("30 s audio->motion again, same song", "audio_30s_vq_same_song_again", None),
            ("bench process peak memory so far (MB, both models loaded)", "peak_memory_mb_so_far", None)]
    fmt = lambda v: "-" if v is None else f"{v:.3f}" if v < 10 else f"{v:.1f}"  # noqa: E731
    lines = ["| seconds | default | paper | authors' release (paper sizes) |", "|---|---:|---:|---:|"]
    for label, key, pub in rows:
        lines.append(f"| {label} | {fmt(d.get(key))} | {fmt(p.get(key))} | "
                     f"{'' if pub is None else fmt(PUBLISHED.get(pub) if pub in PUBLISHED else None)} |")
    f, s, b = res["audio_features"], res.get("long_song", {}), res.get("blender", {})
    lines.append(f"| audio features per minute of music | {fmt(f['per_minute'])} | | |")
    if "seconds" in s:
        lines.append(f"| {s['seconds_of_music'] / 60:g}-minute song -> motion (default) | {fmt(s['seconds'])} | | |")
        lines.append(f"| {s['seconds_of_music'] / 60:g}-minute song, peak memory (MB) | {fmt(s['peak_memory_mb'])} | "
                     f"| ~{PUBLISHED['peak_memory_mb']:.0f} |")
    if "keys_write" in b:
        lines.append(f"| Blender: keys for {b['frames']} frames x 24 bones | {fmt(b['keys_write'])} | | |")
    if "rigify_total" in b:
        lines.append(f"| Blender: retarget {b['frames']} frames onto Rigify, keys included | "
                     f"{fmt(b['rigify_total'])} | | |")
    return "\n".join(lines)


def cmd_bench(a) -> int:
    opts = BenchOptions(quick=a.quick, full=a.full, model=a.model, threads=a.threads, blender=not a.no_blender)
    res = run(opts, say=lambda line: print(line, file=sys.stderr, flush=True))
    print(table(res))
    m = res["machine"]
    print(f"\n{m['cpu']}, {m['cpu_count']} CPUs, {m['torch_threads']} torch threads, load average "
          f"{m['load_average']} -> {m['load_average_end']}")
    if res["quick"]:
        print("quick run: tiny models and clips shorter than the labels say; the targets below mean nothing")
    for t in res["targets"]:
        print(f"{'met ' if t['met'] else 'MISS'}  {t['target']}: {t['value']} (target {t['limit']})")
    if a.json:
        with atomic_output(a.json) as tmp:
            tmp.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
    return 0


def add_bench_parser(sub) -> None:
    b = sub.add_parser("bench", help="time generation on this machine (default model and paper sizes)")
    b.add_argument("--json", help="write every figure here")
    b.add_argument("--quick", action="store_true", help="tiny models and short clips (seconds, for tests)")
    b.add_argument("--full", action="store_true", help="also 3 samples x 1000 DDPM steps (minutes)")
    b.add_argument("--model", help="model bundle to time as the default (default: the shipped one)")
    b.add_argument("--threads", type=int, help="torch threads (default: torch's, following OMP_NUM_THREADS)")
    b.add_argument("--no-blender", action="store_true", help="skip the Blender timings")
    b.set_defaults(func=cmd_bench)

"""Segments and job files: what to generate, in order.

A job file (TOML) is shared by `ude generate --job` and the add-on's headless batch:

    seed = 1                 # optional defaults for every job
    decoder = "vq"

    [[jobs]]                 # or, for a single job, put `segments` at the top level
    out = "wave_then_dance.npz"
    [[jobs.segments]]
    kind = "text"
    prompt = "a person waves with the left hand"
    seconds = 4
    [[jobs.segments]]
    kind = "audio"
    path = "song.wav"        # relative to the job file
    start = 10.0
    end = 30.0
    prompt = "a happy person dances"   # optional: steers the dance (Options.prompt_weight)

A segment may carry its own `seed`; without one it gets `segment_seed(seed, index)`, so that
each segment draws from its own random stream. A job that regenerates one segment of an
earlier motion names that motion's file and the segment (counted from 1):

    [[jobs]]
    from = "wave_then_dance.npz"   # its tokens, segments and options (its provenance)
    regenerate = 2
    seed = 7                 # the new seed of that segment
    out = "wave_then_dance-2.npz"
    # [[jobs.segments]] may follow: the chain with segment 2 edited (default: the file's)
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from ..errors import UDEError, unknown_keys
from ..models.config import MAX_DRAFTS

MAX_SECONDS = 30 * 60.0  # longer than any song we expect; beyond this is surely a typo
MAX_JOB_BYTES = 1 << 20
MAX_SEGMENTS = 1000
MAX_SEED = 2 ** 63  # seeds are 0 .. 2**63 - 1 (torch.Generator.manual_seed's range)


@dataclass(frozen=True)
class Segment:
    kind: str  # "text" or "audio"
    prompt: str = ""
    seconds: float | None = None  # length of a text segment
    path: str = ""  # audio file
    start: float | None = None  # seconds into the audio file
    end: float | None = None
    seed: int | None = None  # this segment's random stream; None: segment_seed(Options.seed, index)

    def validate(self, where: str = "segment") -> "Segment":
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int)
                                      or not 0 <= self.seed < MAX_SEED):
            raise UDEError(f"{where}: seed must be a whole number from 0 to 2**63 - 1, got {self.seed!r}")
        if self.kind == "text":
            if not self.prompt.strip():
                raise UDEError(f"{where}: empty prompt")
            check_seconds(self.seconds, f"{where}: seconds")
        elif self.kind == "audio":
            if not self.path:
                raise UDEError(f"{where}: audio segment needs a path")
            for name in ("start", "end"):
                value = getattr(self, name)
                if value is not None and not (math.isfinite(value) and value >= 0):
                    raise UDEError(f"{where}: {name} must be a non-negative number of seconds, got {value}")
            if self.start is not None and self.end is not None and self.end <= self.start:
                raise UDEError(f"{where}: end ({self.end}) must be after start ({self.start})")
        else:
            raise UDEError(f"{where}: kind must be 'text' or 'audio', got {self.kind!r}")
        return self


def check_seconds(seconds, what: str = "seconds") -> float:
    if seconds is None or isinstance(seconds, bool) or not isinstance(seconds, (int, float)):
        raise UDEError(f"{what} must be a number, got {seconds!r}")
    if not math.isfinite(seconds) or seconds <= 0:
        raise UDEError(f"{what} must be positive and finite, got {seconds}")
    if seconds > MAX_SECONDS:
        raise UDEError(f"{what} = {seconds} is more than the limit of {MAX_SECONDS:g}")
    return float(seconds)


MAX_BEAT_ACCENT = 0.6  # beyond it the motion all but stops on every beat
MAX_PROMPT_WEIGHT = 3.0  # beyond it the prompt's vector is far outside what training showed


@dataclass(frozen=True)
class Options:
    """How to sample and decode; the same for every segment of a job."""

    seed: int = 0
    samples: int = 1
    decoder: str = "vq"  # "vq" (fast, deterministic) or "dmd" (diffusion, seeded)
    steps: int | None = None  # diffusion steps (DDIM below the model's 1000; all = DDPM); None: the model's
    temperature: float = 1.0
    top_k: int | None = None  # sample among the k likeliest tokens; None: the model's; 0: all tokens
    top_p: float | None = None
    cleanup: bool = True  # plant the feet (ude_core.post.cleanup): foot locking, leg IK, grounding
    audio_hop: int | None = None  # tokens the music window slides per step; None: the model's
    beat_sync: bool = True  # music: the motion takes the music's tempo and lands on its beats (beatsync)
    beat_accent: float = 0.3  # with beat_sync: how much the motion eases into each beat (0: not at all)
    prompt_weight: float = 1.0  # a music segment's prompt: 0 ignores it, 1 as trained, more insists
    beat_joins: bool = True  # a text segment next to music ends or starts on a beat of it (inference/chain.py)
    drafts: int | None = None  # text: drafts per take, the one moving most like the retrieved clips kept; None: the model's
    music_drafts: int | None = None  # music: drafts per take, the one keeping the beat best kept; None: the model's without beat sync, 1 with

    def validate(self) -> "Options":
        if self.decoder not in ("vq", "dmd"):
            raise UDEError(f"decoder must be 'vq' or 'dmd', got {self.decoder!r}")
        if not 1 <= self.samples <= 64:
            raise UDEError(f"samples must be between 1 and 64, got {self.samples}")
        if not 0 <= self.seed < MAX_SEED:
            raise UDEError(f"seed must be between 0 and 2**63 - 1, got {self.seed}")
        if self.steps is not None and not 1 <= self.steps <= 1000:
            raise UDEError(f"steps must be between 1 and 1000, got {self.steps}")
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise UDEError(f"temperature must be positive, got {self.temperature}")
        if self.top_k is not None and self.top_k < 0:
            raise UDEError(f"top_k must be 0 (all tokens) or more, got {self.top_k}")
        if self.top_p is not None and not 0 < self.top_p <= 1:
            raise UDEError(f"top_p must be in (0, 1], got {self.top_p}")
        for name in ("drafts", "music_drafts"):
            if getattr(self, name) is not None and not 1 <= getattr(self, name) <= MAX_DRAFTS:
                raise UDEError(f"{name} must be between 1 and {MAX_DRAFTS}, got {getattr(self, name)}")
        if self.audio_hop is not None and not 1 <= self.audio_hop <= 40:
            raise UDEError(f"audio_hop must be between 1 and 40 tokens, got {self.audio_hop}")
        if not (math.isfinite(self.beat_accent) and 0 <= self.beat_accent <= MAX_BEAT_ACCENT):
            raise UDEError(f"beat_accent must be between 0 and {MAX_BEAT_ACCENT}, got {self.beat_accent}")
        if not (math.isfinite(self.prompt_weight) and 0 <= self.prompt_weight <= MAX_PROMPT_WEIGHT):
            raise UDEError(f"prompt_weight must be between 0 and {MAX_PROMPT_WEIGHT:g}, got {self.prompt_weight}")
        for name in ("cleanup", "beat_sync", "beat_joins"):
            if not isinstance(getattr(self, name), bool):
                raise UDEError(f"{name} must be true or false, got {getattr(self, name)!r}")
        return self


def _derived_seed(*words: int) -> int:
    import numpy as np

    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0] >> np.uint64(1))


def segment_seed(seed: int, index: int) -> int:
    """The seed of segment `index` (from 0) of a job seeded `seed`: each segment draws from
    its own stream, so drawing one segment again leaves the others' streams as they were."""
    return _derived_seed(int(seed), 1, int(index))


def decode_seed(seed: int, take: int) -> int:
    """The diffusion decoder's seed for take `take` (from 0) of a job seeded `seed`: the
    same for every chain of segments, so a take decodes the same wherever it is decoded."""
    return _derived_seed(int(seed), 2, int(take))


@dataclass(frozen=True)
class Regenerate:
    """Draw one segment of an earlier motion again (UDEPipeline.regenerate)."""

    previous: str  # the earlier motion's .npz (tokens and provenance)
    index: int  # the segment, from 0 (job files and the command line count from 1)
    seed: int | None = None  # its new seed; None: its own


@dataclass(frozen=True)
class Job:
    segments: tuple[Segment, ...]  # empty in a regenerating job that keeps the earlier motion's
    options: Options = field(default_factory=Options)
    out: str = ""  # output file, relative paths resolved against the job file
    extra: dict = field(default_factory=dict)  # keys for other front ends (the add-on's batch)
    regenerate: Regenerate | None = None


_SEGMENT_KEYS = {f.name for f in fields(Segment)}
_OPTION_KEYS = {f.name for f in fields(Options)}


def _typed(value, kind, where):
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise UDEError(f"{where} must be {kind.__name__}, got {value!r}")
    return value


def _segment(raw, where: str, base: Path) -> Segment:
    if not isinstance(raw, dict):
        raise UDEError(f"{where} must be a table")
    unknown = set(raw) - _SEGMENT_KEYS
    if unknown:
        raise unknown_keys(where, unknown)
    if "kind" not in raw:
        raise UDEError(f"{where}: needs a kind ('text' or 'audio')")
    kw = {}
    for key, value in raw.items():
        kind = str if key in ("kind", "prompt", "path") else int if key == "seed" else float
        kw[key] = _typed(value, kind, f"{where}.{key}")
    seg = Segment(**kw)
    if seg.kind == "audio" and seg.path and not Path(seg.path).is_absolute():
        seg = replace(seg, path=str(base / seg.path))
    return seg.validate(where)


def _options(raw: dict, defaults: Options, where: str) -> Options:
    kw = {}
    for key in _OPTION_KEYS & set(raw):
        kind = {"decoder": str, "temperature": float, "top_p": float, "cleanup": bool,
                "beat_sync": bool, "beat_accent": float, "prompt_weight": float,
                "beat_joins": bool}.get(key, int)
        kw[key] = _typed(raw[key], kind, f"{where}.{key}")
    try:
        return replace(defaults, **kw).validate()
    except UDEError as e:
        raise UDEError(f"{where}: {e}") from None


def parse_job_text(text: str, base: Path, name: str = "job") -> list[Job]:
    """Parse a job file's text; relative audio and output paths resolve against `base`."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UDEError(f"{name}: not valid TOML ({e})") from None
    raw_jobs = doc.get("jobs")
    if raw_jobs is None:
        raw_jobs = [{k: v for k, v in doc.items() if k not in _OPTION_KEYS or k == "seed"}]
    elif stray := set(doc) - _OPTION_KEYS - {"jobs"}:  # beside [[jobs]], only defaults of the options
        raise unknown_keys(name, stray, "beside [[jobs]] only sampling options may stand; put the rest in each job")
    if not isinstance(raw_jobs, list) or not raw_jobs:
        raise UDEError(f"{name}: 'jobs' must be a non-empty list of tables")
    defaults = _options(doc, Options(), name)
    jobs = []
    for i, raw in enumerate(raw_jobs):
        where = f"{name}: jobs[{i}]"
        if not isinstance(raw, dict):
            raise UDEError(f"{where} must be a table")
        regen = _regenerate(raw, where, base)
        segs = raw.get("segments", [] if regen else None)
        if not isinstance(segs, list) or not (segs or regen):
            raise UDEError(f"{where}: needs at least one [[segments]] entry")
        if len(segs) > MAX_SEGMENTS:
            raise UDEError(f"{where}: {len(segs)} segments is more than the limit of {MAX_SEGMENTS}")
        segments = tuple(_segment(s, f"{where}.segments[{j}]", base) for j, s in enumerate(segs))
        out = raw.get("out", "")
        if not isinstance(out, str):
            raise UDEError(f"{where}.out must be a string")
        if out and not Path(out).is_absolute():
            out = str(base / out)
        extra = {k: v for k, v in raw.items() if k not in _JOB_KEYS and k not in _OPTION_KEYS}
        jobs.append(Job(segments, _options(raw, defaults, where), out, extra, regen))
    return jobs


_JOB_KEYS = ("segments", "out", "from", "regenerate")


def _regenerate(raw: dict, where: str, base: Path) -> Regenerate | None:
    """A job's `from` and `regenerate` keys; its own `seed` is then the segment's new seed
    (the other options are the earlier motion's)."""
    if "from" not in raw and "regenerate" not in raw:
        return None
    if "from" not in raw or "regenerate" not in raw:
        raise UDEError(f"{where}: `from` (the earlier motion) and `regenerate` (its segment, from 1) go together")
    previous = _typed(raw["from"], str, f"{where}.from")
    index = _typed(raw["regenerate"], int, f"{where}.regenerate")
    if index < 1:
        raise UDEError(f"{where}.regenerate counts segments from 1, got {index}")
    seed = _typed(raw["seed"], int, f"{where}.seed") if "seed" in raw else None
    if seed is not None and not 0 <= seed < MAX_SEED:
        raise UDEError(f"{where}.seed must be between 0 and 2**63 - 1, got {seed}")
    return Regenerate(str(base / previous) if previous and not Path(previous).is_absolute() else previous,
                      index - 1, seed)


def load_job_file(path: str | Path) -> list[Job]:
    path = Path(path)
    if not path.is_file():
        raise UDEError(f"{path}: no such job file")
    if path.stat().st_size > MAX_JOB_BYTES:
        raise UDEError(f"{path}: job file is larger than {MAX_JOB_BYTES} bytes")
    try:
        text = path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError) as e:
        raise UDEError(f"{path}: cannot read job file ({e})") from None
    return parse_job_text(text, path.parent, str(path))

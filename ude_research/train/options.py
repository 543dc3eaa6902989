"""Training options: what `ude train` takes, and the stages it trains."""

from __future__ import annotations

import math
from dataclasses import dataclass

STAGES = ("vq", "utt", "dmd")
STAGE_LR = {"vq": 2e-4, "utt": 2e-4, "dmd": 1e-4}
VQ_WINDOW = 64
EXIT_STOPPED = 75  # EX_TEMPFAIL: stopped early with a checkpoint; run again to resume
COLUMNS = {
    "vq": ["loss", "rec", "vel", "codebook", "commit", "foot_contact", "foot_vel", "speed", "usage", "perplexity",
           "restarted", "val_loss", "val_rec", "val_usage", "val_foot_contact"],
    "utt": ["loss", "ce_text", "acc_text", "ce_audio", "acc_audio", "adv_g", "adv_d", "beat", "beat_ratio",
            "beat_ratio_real", "hold", "reward", "reward_pg", "reward_kl", "val_ce_text", "val_acc_text",
            "val_ce_audio", "val_acc_audio"],
    "dmd": ["loss", "foot_contact", "foot_vel", "val_loss"],
}



@dataclass
class TrainOptions:
    stage: str
    data: str
    out: str
    config: object = None       # preset name, config JSON file or UDEConfig; None: the bundle's, else "default"
    steps: int = 20000
    batch: int = 32             # windows per process
    lr: float | None = None     # None: STAGE_LR
    warmup: int = 500
    schedule: str = "cosine"    # cosine (to 10 %), step (x0.1 at 2/3), constant
    window: int | None = None   # frames; None: 64 for vq, config.window_frames otherwise
    device: str | None = None   # None: cuda when available
    threads: int | None = None
    seed: int = 0
    val_every: int = 500
    ckpt_every: int = 500
    log_every: int = 10
    time_limit: float | None = None  # minutes of wall time for this run
    fresh: bool = False
    card: str | None = None
    adv: bool = True
    adv_start: int | None = None     # None: a fifth of --steps
    audio_ratio: float = 0.3         # share of utt steps on music batches
    audio_batch: int | None = None   # windows per music batch (None: batch); a music window costs ~20 text ones
    token_stride: int = 8            # tokens between cached window starts
    restart_every: int = 200
    grad_clip: float = 1.0
    weight_decay: float = 0.01
    text_weights: str | None = None  # CLIP weights for a config trained with CLIP
    progress: bool = True
    text_encoder: object = None      # a loaded TextEncoder to reuse (Python callers, tests)
    stop_after: int | None = None    # stop cleanly after this many steps of this run, like time_limit
    init: str | None = None          # fine-tuning: a fresh stage starts from this bundle's weights
    balance: float = 0.0             # clips drawn with weight (clips in their stratum) ** -balance
    decoder_only: bool = False       # vq: train the decoder alone; the encoder and codebook, so the tokens, stay
    foot_weight: float = 0.0         # vq, dmd: the feet's contact and velocity terms (foot_loss.py)
    speed_weight: float = 0.0        # vq: the joints' mean speed per frame against the real one (vq_stage.py)
    beat_weight: float = 0.0         # utt: music steps' beat loss (beat_loss.py)
    self_retrieval: float = 0.0      # utt: share of retrieved text windows shown their own clip first
    token_noise: float = 0.0         # utt: a window's history swapped for random codes, at rates up to this
    music_token_noise: float | None = None  # utt: that rate on music windows (None: token_noise)
    dance_prompt: float = 0.5        # utt: share of dance music windows prompted with their text (the rest: music alone)
    hold_music: float = 0.0          # utt: weight of the KL to the --init bundle's output on music alone (hold.py)
    beat_reward: float = 0.0         # utt: weight of the beat reward on the UTT's own draws (beat_reward.py)
    beat_draws: bool = False         # utt: the beat loss on the UTT's own draws instead of teacher-forced windows


# The options that shape what a run learns; state.json keeps them so that a bundle can say how
# it was made and a resume with other ones is pointed out (device, paths, logging are left out).
RECIPE = ("steps", "batch", "lr", "warmup", "schedule", "window", "seed", "adv", "adv_start",
          "audio_ratio", "audio_batch", "token_stride", "restart_every", "grad_clip",
          "weight_decay", "init", "balance", "decoder_only", "foot_weight", "speed_weight", "beat_weight", "self_retrieval",
          "token_noise", "music_token_noise", "dance_prompt", "hold_music",
          "beat_reward", "beat_draws")


def recipe(opts: TrainOptions) -> dict:
    return {k: getattr(opts, k) for k in RECIPE}


# --- small helpers ------------------------------------------------------------------------
def lr_at(step: int, base: float, warmup: int, total: int, schedule: str) -> float:
    if warmup > 0 and step < warmup:
        return base * (step + 1) / warmup
    if schedule == "constant":
        return base
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    if schedule == "cosine":
        return base * (0.1 + 0.45 * (1 + math.cos(math.pi * p)))
    return base * (0.1 if p >= 2 / 3 else 1.0)

"""Holding music alone through a fine-tune (`ude train utt --hold-music WEIGHT`).

Every music-heavy fine-tune of the built-in model lost some of what music alone made
(docs/training.md, "What was tried"), whatever share of the windows was left to it: the
real tokens it is trained on are not what made the built-in model dance. So the music
windows without a prompt also learn the --init bundle's own next-token distribution
(knowledge distillation, KL from that frozen MATE + UTT), while prompted windows and text
windows learn from the data alone.
"""

from __future__ import annotations

from ude_core.errors import UDEError


def load_teacher(run, generator_module):
    """The --init bundle's MATE + UTT, frozen and in eval mode, as one generator module
    (`generator_module` is utt_stage's, passed in since utt_stage imports this module)."""
    from ude_core.models.bundle import load_bundle

    if not run.opts.init:
        raise UDEError("--hold-music keeps what the --init bundle's music alone makes: give --init BUNDLE")
    teacher = load_bundle(run.opts.init, only=("mate", "utt"), device=run.dist.device)
    if teacher.missing:
        raise UDEError(f"--hold-music: --init bundle {run.opts.init} has no {teacher.missing[0]}")
    # the teacher hears the same condition as the student: the same MATE, UTT and codes
    cfg = run.cfg
    if (teacher.config.mate, teacher.config.utt, teacher.config.codebook_size) != \
            (cfg.mate, cfg.utt, cfg.codebook_size):
        raise UDEError(f"--hold-music: --init bundle {run.opts.init} has another MATE or UTT than this config "
                       "(the teacher must be the same model)")
    mate, utt = (teacher.modules[k].requires_grad_(False) for k in ("mate", "utt"))
    return generator_module(mate, utt, cfg.audio_per_token).eval()


def take_rows(value, rows):
    """The given batch rows of a condition: a tensor, a tuple of them, or None."""
    if value is None:
        return None
    if isinstance(value, tuple):
        return tuple(take_rows(v, rows) for v in value)
    return value[rows]


def kl_to_teacher(logits, teacher_logits, mask):
    """Mean over the masked tokens of KL(teacher || student), both (B, T, codes)."""
    import torch.nn.functional as F

    student = F.log_softmax(logits[mask].float(), dim=-1)
    teacher = F.log_softmax(teacher_logits[mask].float(), dim=-1)
    return (teacher.exp() * (teacher - student)).sum(-1).mean()

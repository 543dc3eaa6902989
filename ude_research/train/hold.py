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
    from pathlib import Path

    from ude_core.models.bundle import _read_safetensors, build_module

    if not run.opts.init:
        raise UDEError("--hold-music keeps what the --init bundle's music alone makes: give --init BUNDLE")
    cfg, modules = run.cfg, {}
    for name in ("mate", "utt"):
        file = Path(run.opts.init) / f"{name}.safetensors"
        if not file.is_file():
            raise UDEError(f"--hold-music: --init bundle {run.opts.init} has no {name}")
        m = build_module(name, cfg)
        have, given = m.state_dict(), _read_safetensors(file)
        # a teacher with tensors at their random start would teach noise: every one must fit
        if set(have) != set(given) or any(given[k].shape != have[k].shape for k in have):
            raise UDEError(f"--hold-music: {file} does not fit this config (the teacher must be the same model)")
        m.load_state_dict(given)
        modules[name] = m.to(run.dist.device).eval().requires_grad_(False)
    return generator_module(modules["mate"], modules["utt"], cfg.audio_per_token).eval()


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

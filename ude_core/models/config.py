"""Model configuration: one typed dataclass per network, gathered in `UDEConfig`.

Two presets:

- `paper_config()`: the sizes of the UDE authors' public demo release (Zhou and Wang,
  CVPR 2023); where it and the paper disagree, the release wins (MATE 8 layers where the
  paper says 6, discriminator weight 0.1 where it says 1).
- `default_config()`: the shipped CPU model, ~14 M parameters (VQ 4.8, MATE 1.9, UTT 3.7,
  DMD 4.0). Width 256 everywhere keeps every product small enough for one core: on one
  core 8 s of motion takes ~0.1 s to sample 40 tokens and ~0.01 s to VQ-decode, or
  ~0.3 s with DMD at 20 DDIM steps; a batch of 32 eight-second windows trains in about
  1 s (VQ, DMD) or 0.6 s (MATE + UTT on text), so an hour per stage is a few thousand
  steps, tens of epochs over the project's ~4 hours of motion capture. The codebook
  (512 x 256) is smaller than the paper's 2048 x 1024 because a few hours of motion
  cannot populate 2048 codes (HumanML3D + AIST++ is ~30 hours), and unused codes only
  make the UTT's softmax harder to learn. The audio condition (481 positions per 8 s)
  is the expensive input: MATE + UTT on audio costs ~0.5 s per window to train.

Sub-configs hold only their own hyper-parameters; what links them (frame_dim, the
codebook size, the MATE width) is passed to the model constructors from `UDEConfig`,
so one number is never stored twice. JSON round trip: `to_dict()` / `from_dict()`,
strict about unknown keys and types because a bundle's config.json is user input.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

from ..errors import UDEError, unknown_keys

MAX_DRAFTS = 16  # each draft is sampled, so the UTT's time grows with them
FRAME_BEAT_DIMS = 4  # the columns of vq.frame_beats, what a beat-hearing decoder takes per frame


@dataclass
class VQConfig:
    codebook_size: int = 512
    code_dim: int = 256
    width: int = 256           # conv channels of encoder and decoder
    depth: int = 2             # residual blocks per down/up stage
    dilation_growth: int = 3   # residual block i uses dilation growth**i
    dec_layers: int = 2        # transformer layers at the end of the decoder
    dec_heads: int = 4
    dec_ff: int = 512
    beta: float = 1.0          # commitment weight (paper and release: 1)
    vel_weight: float = 0.5    # velocity reconstruction term; not in the paper, reduces jitter
    root_weight: float = 1.0   # weight of the first 3 channels (the root) in both terms; see vq.py
    restart_pool: int = 4096   # recent encoder outputs kept to revive dead codes
    dropout: float = 0.0
    beat_dims: int = 0         # music beat features per frame the decoder hears (vq.FRAME_BEAT_DIMS; 0: none)


@dataclass
class MATEConfig:
    width: int = 256
    heads: int = 4
    ff: int = 512
    layers: int = 3
    max_len: int = 512         # positions, aggregation token included (8 s audio = 1 + 480)
    dropout: float = 0.1


@dataclass
class UTTConfig:
    width: int = 256
    heads: int = 4
    layers: int = 4
    mlp_ratio: int = 4
    block_size: int = 160      # motion positions (start token + tokens)
    max_cond_len: int = 512    # condition positions: global + sequence embedding
    noise_dim: int = 64        # z of the noise-injection branch
    noise_scale: float = 0.1   # z ~ U(-scale, scale), as in the authors' demo
    dropout: float = 0.1
    # Not in the paper: add the music under each token to that token's input (utt.audio_slots),
    # so the model need not learn from positions alone which audio frames belong to a slot.
    aligned_audio: bool = False
    # Not in the paper: retrieval-augmented conditioning (conditions/retrieval.py): the tokens
    # of the `retrieval` training clips nearest the prompt join the condition; 0 = off.
    retrieval: int = 0
    retrieval_tokens: int = 40  # tokens kept per retrieved clip (8 s)
    # the k retrieved clips come from k different original clips (False: a clip and its
    # mirror may fill two slots, as the first retrieval models were trained)
    retrieval_distinct: bool = False
    # Not in the paper: a music segment may carry a prompt; its MATE text vector joins glob'.
    audio_prompt: bool = False
    # Not in the paper: beat phase and beat interval of the music under each token slot
    # (utt.beat_slots) join that slot's input, so the beat need not be found in 438 numbers.
    beat_features: bool = False
    # conditional PatchGAN discriminator, trained together with MATE + UTT
    adv_weight: float = 0.1
    disc_width: int = 256
    disc_heads: int = 4
    disc_layers: int = 2


@dataclass
class DMDConfig:
    width: int = 256
    heads: int = 4
    ff: int = 512
    enc_layers: int = 3        # token transformer encoder
    dec_layers: int = 4        # diffusion transformer over the noisy frames
    dropout: float = 0.1
    num_steps: int = 1000
    schedule: str = "linear"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    sampler: str = "ddim"      # inference default; the paper samples all steps with DDPM
    sample_steps: int = 20
    prediction: str = "epsilon"  # what the network predicts: "epsilon" (the paper), "sample" (x0) or "v"
    frame_condition: bool = False  # also add each token's encoding to its frames (the paper: pooled only)
    vel_weight: float = 0.0    # velocity term on the predicted x0 (not in the paper; against jitter)
    root_weight: float = 1.0   # loss weight of the root channels, as vq.root_weight (not in the paper)
    # Sample with the root channels held to the VQ decoder's reading of the same tokens (not
    # in the paper): the DMD alone drifts towards the data's common forward travel.
    vq_root: bool = False


@dataclass
class UDEConfig:
    frame_dim: int
    text_dim: int
    text_encoder: str
    name: str = "custom"
    fps: int = 20
    downsample: int = 4        # frames per motion token
    window_frames: int = 160   # training window, 8 s
    audio_hop: int = 1         # tokens the music window slides per MATE encoding; 1 = the authors' window
    beat_sync_bpm: float = 100.0  # the model's own pace with music, in motion beats per minute (beatsync)
    # Sampling default: draw each token among the k likeliest (0: from the whole distribution).
    # A trained model's setting: it cuts the tail where the prompt's rarer details get lost.
    top_k: int = 0
    # Text segments: drafts drawn per take, the one moving most like the retrieved clips kept
    # (inference/rerank.py); 1 draws one. Needs utt.retrieval.
    drafts: int = 1
    # Music segments without beat sync: drafts drawn per take, the one whose motion keeps the
    # music's beat best beyond chance (motion/beats.py, beat_gain) kept; 1 draws one.
    music_drafts: int = 1
    audio_dim: int = 438
    audio_fps: int = 60
    vq: VQConfig = field(default_factory=VQConfig)
    mate: MATEConfig = field(default_factory=MATEConfig)
    utt: UTTConfig = field(default_factory=UTTConfig)
    dmd: DMDConfig = field(default_factory=DMDConfig)

    def __post_init__(self):
        self.validate()

    # derived sizes -------------------------------------------------------------------
    @property
    def codebook_size(self) -> int:
        return self.vq.codebook_size

    @property
    def frames_per_token(self) -> int:
        return self.downsample

    @property
    def window_tokens(self) -> int:
        return self.window_frames // self.downsample

    @property
    def audio_per_token(self) -> int:
        """Audio feature frames per motion token (12 at 60 fps audio, 20 fps motion, 4x)."""
        return self.audio_fps * self.downsample // self.fps

    @property
    def audio_window(self) -> int:
        """Audio feature frames in one window (480 for 8 s)."""
        return self.window_tokens * self.audio_per_token

    def validate(self) -> None:
        def need(ok, msg):
            if not ok:
                raise UDEError(f"model config: {msg}")

        for name in ("frame_dim", "text_dim", "fps", "downsample", "window_frames", "audio_dim", "audio_fps"):
            need(getattr(self, name) > 0, f"{name} must be positive")
        d = self.downsample
        need(d & (d - 1) == 0, f"downsample must be a power of two, got {d}")
        need(self.window_frames % d == 0, f"window_frames {self.window_frames} is not a multiple of downsample {d}")
        need(self.audio_fps * d % self.fps == 0, "audio frames per motion token must be a whole number")
        for sub, width, heads in ((self.vq, "width", "dec_heads"), (self.mate, "width", "heads"),
                                  (self.utt, "width", "heads"), (self.utt, "disc_width", "disc_heads"),
                                  (self.dmd, "width", "heads")):
            need(getattr(sub, width) % getattr(sub, heads) == 0,
                 f"{type(sub).__name__}.{width} is not divisible by its {heads}")
        need(self.vq.codebook_size >= 2, "codebook_size must be at least 2")
        need(self.vq.beat_dims in (0, FRAME_BEAT_DIMS),
             f"vq.beat_dims must be 0 (no beats) or {FRAME_BEAT_DIMS}, got {self.vq.beat_dims}")
        for sub in ("vq", "dmd"):
            w = getattr(self, sub).root_weight
            need(w > 0, f"{sub}.root_weight must be positive, got {w}")
        need(self.mate.max_len >= 1 + self.audio_window,
             f"mate.max_len {self.mate.max_len} cannot hold an audio window of {self.audio_window} frames")
        need(self.utt.max_cond_len >= self.mate.max_len, "utt.max_cond_len must be at least mate.max_len")
        need(self.utt.block_size >= self.window_tokens, "utt.block_size must hold a window of tokens")
        need(1 <= self.audio_hop <= self.window_tokens, "audio_hop must be between 1 and a window of tokens")
        need(20 <= self.beat_sync_bpm <= 300, "beat_sync_bpm must be between 20 and 300")
        need(1 <= self.drafts <= MAX_DRAFTS, f"drafts must be between 1 and {MAX_DRAFTS}, got {self.drafts}")
        need(1 <= self.music_drafts <= MAX_DRAFTS,
             f"music_drafts must be between 1 and {MAX_DRAFTS}, got {self.music_drafts}")
        need(0 <= self.top_k <= self.vq.codebook_size,
             f"top_k must be between 0 (off) and the codebook size {self.vq.codebook_size}, got {self.top_k}")
        need(self.dmd.schedule in ("linear", "cosine"), f"unknown diffusion schedule {self.dmd.schedule!r}")
        need(self.dmd.sampler in ("ddpm", "ddim"), f"unknown sampler {self.dmd.sampler!r}")
        need(self.dmd.prediction in ("epsilon", "sample", "v"),
             f"unknown dmd.prediction {self.dmd.prediction!r} (epsilon, sample or v)")
        need(0 < self.dmd.sample_steps <= self.dmd.num_steps, "dmd.sample_steps must be in 1..num_steps")

    # JSON ----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "UDEConfig":
        return _from_dict(cls, d, "config")


def _from_dict(cls, d, where: str):
    if not isinstance(d, dict):
        raise UDEError(f"{where}: expected an object, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise unknown_keys(where, unknown)
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise UDEError(f"{where}: missing key {f.name}")
            continue
        kind, value, at = hints[f.name], d[f.name], f"{where}.{f.name}"
        if dataclasses.is_dataclass(kind):
            kw[f.name] = _from_dict(kind, value, at)
        elif kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            kw[f.name] = float(value)
        elif isinstance(value, kind) and not (kind is int and isinstance(value, bool)):
            kw[f.name] = value
        else:
            raise UDEError(f"{at}: expected {kind.__name__}, got {value!r}")
    return cls(**kw)


def paper_config(text_dim: int = 512, text_encoder: str = "clip-vit-b32") -> UDEConfig:
    """The authors' released sizes: about 100 M parameters without CLIP (VQ decoder 42 M,
    UTT 28 M, DMD 35 M, MATE 19 M); CLIP's text tower adds about 63 M."""
    return UDEConfig(
        name="paper", frame_dim=75, text_dim=text_dim, text_encoder=text_encoder,
        vq=VQConfig(codebook_size=2048, code_dim=1024, width=1024, depth=2, dec_layers=2,
                    dec_heads=8, dec_ff=2048, beta=1.0, vel_weight=0.0),
        mate=MATEConfig(width=512, heads=8, ff=1024, layers=8, max_len=512),
        utt=UTTConfig(width=512, heads=8, layers=8, mlp_ratio=4, block_size=160, max_cond_len=512,
                      noise_dim=512, adv_weight=0.1, disc_width=512, disc_heads=8, disc_layers=2),
        dmd=DMDConfig(width=512, heads=8, ff=1024, enc_layers=8, dec_layers=8, num_steps=1000,
                      schedule="linear", sampler="ddpm", sample_steps=1000),
    )


def default_config(frame_dim: int = 147, text_dim: int = 384, text_encoder: str = "minilm-l6-v2") -> UDEConfig:
    """The shipped CPU-sized model (see the module docstring for the sizing)."""
    return UDEConfig(name="default", frame_dim=frame_dim, text_dim=text_dim, text_encoder=text_encoder,
                     utt=UTTConfig(aligned_audio=True),
                     dmd=DMDConfig(prediction="sample", frame_condition=True, vel_weight=0.5,
                                   vq_root=True))


def config_by_name(name: str) -> UDEConfig:
    presets = {"paper": paper_config, "default": default_config}
    if name not in presets:
        raise UDEError(f"unknown model config {name!r} (choose {' or '.join(presets)})")
    return presets[name]()

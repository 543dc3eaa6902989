"""Checkpoint bundles: a folder of JSON and safetensors, never pickle.

    config.json          {"format": "ude-bundle", "format_version": 1, "config": UDEConfig.to_dict()}
                         (the text encoder id is config.text_encoder)
    vq.safetensors       one file per trained module; any may be absent (DMD before its
    mate.safetensors     stage is trained): the bundle reports it only when that module
    utt.safetensors      is asked for
    dmd.safetensors
    stats.safetensors    normalisation ("motion_mean"/"motion_std" of the frame features,
                         "audio_mean"/"audio_std"), a retrieval index ("retrieval_*",
                         conditions/retrieval.py) and any other tensors
    MODEL_CARD.md        what the model was trained on and under which licence

Modules are rebuilt from config.json and their weights loaded strictly. Loading only
ever parses JSON and safetensors: a checkpoint offered as .pt/.pth/.pkl/.ckpt is
refused unopened, since unpickling runs arbitrary code.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from .config import UDEConfig
from ..errors import UDEError

FORMAT, FORMAT_VERSION = "ude-bundle", 1
MODULE_NAMES = ("vq", "mate", "utt", "dmd", "discriminator")
INFERENCE_MODULES = ("vq", "mate", "utt", "dmd")
STATS_MEAN, STATS_STD = "motion_mean", "motion_std"
AUDIO_MEAN, AUDIO_STD = "audio_mean", "audio_std"
PICKLE_SUFFIXES = (".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".bin")
_DESCRIPTION = {"vq": "VQ-VAE (MQ)", "mate": "MATE encoder", "utt": "UTT token transformer",
                "dmd": "diffusion motion decoder (DMD)", "discriminator": "discriminator"}


def build_module(name: str, config: UDEConfig) -> nn.Module:
    """A freshly initialised module of the bundle, sized by `config`."""
    from .discriminator import Discriminator
    from .dmd import DMD
    from .mate import MATE
    from .utt import UTT
    from .vq import VQVAE

    builders = {
        "vq": lambda: VQVAE(config.vq, config.frame_dim, config.downsample),
        "mate": lambda: MATE(config.mate, config.text_dim, config.audio_dim),
        "utt": lambda: UTT(config.utt, config.codebook_size, config.mate.width),
        "dmd": lambda: DMD(config.dmd, config.frame_dim, config.codebook_size, config.downsample),
        "discriminator": lambda: Discriminator(config.utt, config.frame_dim, config.mate.width, config.downsample),
    }
    if name not in builders:
        raise ValueError(f"unknown bundle module {name!r} (expected one of {', '.join(MODULE_NAMES)})")
    return builders[name]()


def build_modules(config: UDEConfig, names=INFERENCE_MODULES) -> dict[str, nn.Module]:
    return {name: build_module(name, config) for name in names}


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@dataclass
class Bundle:
    path: Path
    config: UDEConfig
    modules: dict[str, nn.Module]
    stats: dict[str, torch.Tensor]
    card: str = ""
    missing: tuple[str, ...] = field(default_factory=tuple)

    def module(self, name: str) -> nn.Module:
        if name in self.modules:
            return self.modules[name]
        if name not in MODULE_NAMES:
            raise ValueError(f"unknown bundle module {name!r}")
        pickles = [p.name for p in _pickle_files(self.path) if p.stem == name]
        hint = (f"; it has {pickles[0]} but refusing to load pickle, convert it to {name}.safetensors"
                if pickles else "; train that stage first" if name in self.missing else "")
        raise UDEError(f"bundle {self.path} has no {name}.safetensors ({_DESCRIPTION[name]}){hint}")

    def has(self, name: str) -> bool:
        return name in self.modules

    @property
    def vq(self):
        return self.module("vq")

    @property
    def mate(self):
        return self.module("mate")

    @property
    def utt(self):
        return self.module("utt")

    @property
    def dmd(self):
        return self.module("dmd")

    def diffusion(self):
        from .diffusion import GaussianDiffusion
        return GaussianDiffusion.from_config(self.config.dmd)

    def to(self, device) -> "Bundle":
        for m in self.modules.values():
            m.to(device)
        return self


# saving --------------------------------------------------------------------------------
def _check_module(name: str, module: nn.Module, config: UDEConfig) -> None:
    """A module saved into a bundle must be exactly what its config.json rebuilds."""
    # Built for real, not on the meta device: under meta, torch imports triton, whose
    # LLVM clashes with Mesa's inside Blender after a render and crashes the process.
    with torch.random.fork_rng(devices=[]):  # the caller's random state is left alone
        want = build_module(name, config).state_dict()
    have = module.state_dict()
    bad = sorted(set(want) ^ set(have)) or [k for k in want if want[k].shape != have[k].shape]
    if bad:
        raise ValueError(f"module {name} does not match the config ({len(bad)} mismatched tensors, e.g. {bad[0]})")


def _tensor(value) -> torch.Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(np.ascontiguousarray(value))
    elif not isinstance(value, torch.Tensor):
        value = torch.as_tensor(value)
    return value.detach().cpu().contiguous()


def save_bundle(path, config: UDEConfig, modules: dict[str, nn.Module], stats: dict, card: str) -> Path:
    """Write a bundle folder atomically: built in a temporary folder beside `path`, then
    renamed into place; an existing bundle there is replaced only once the new one is
    complete. A folder that is not a bundle is never replaced."""
    from safetensors.torch import save_file

    path = Path(path)
    for name, module in modules.items():
        if name not in MODULE_NAMES:
            raise ValueError(f"unknown bundle module {name!r} (expected one of {', '.join(MODULE_NAMES)})")
        _check_module(name, module, config)
    if not path.parent.is_dir():
        raise UDEError(f"{path}: folder {path.parent} does not exist")
    if path.exists() and not (path.is_dir() and (path / "config.json").is_file()):
        raise UDEError(f"{path} exists and is not a model bundle; refusing to replace it")

    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    old = None
    try:
        doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": config.to_dict()}
        (tmp / "config.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        for name, module in modules.items():
            tensors = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
            save_file(tensors, str(tmp / f"{name}.safetensors"), metadata={"format": FORMAT, "module": name})
        save_file({k: _tensor(v) for k, v in stats.items()}, str(tmp / "stats.safetensors"),
                  metadata={"format": FORMAT})
        (tmp / "MODEL_CARD.md").write_text(card, encoding="utf-8")
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            old.rmdir()
            os.replace(path, old)
        try:
            os.replace(tmp, path)
        except BaseException:
            if old is not None:
                os.replace(old, path)
                old = None
            raise
    except OSError as e:
        raise UDEError(f"{path}: could not write the bundle ({e})") from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    return path


def default_stats(config: UDEConfig) -> dict[str, np.ndarray]:
    """Identity normalisation, for a bundle whose data statistics are not known yet."""
    return {STATS_MEAN: np.zeros(config.frame_dim, np.float32), STATS_STD: np.ones(config.frame_dim, np.float32),
            AUDIO_MEAN: np.zeros(config.audio_dim, np.float32), AUDIO_STD: np.ones(config.audio_dim, np.float32)}


def init_bundle(path, config: UDEConfig, seed: int = 0, modules=INFERENCE_MODULES, card: str | None = None) -> Path:
    """Write a randomly initialised bundle (for `ude init`): every module present, untrained."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        built = build_modules(config, modules)
    if card is None:
        card = (f"# UDE model card\n\nConfig `{config.name}`, randomly initialised (seed {seed}). "
                "Untrained: it generates noise-like motion and was trained on no data.\n")
    return save_bundle(path, config, built, default_stats(config), card)


# loading -------------------------------------------------------------------------------
def _pickle_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in PICKLE_SUFFIXES)


def _read_safetensors(file: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file
    try:
        return load_file(str(file))
    except Exception as e:  # safetensors raises its own error types for truncation and bad headers
        raise UDEError(f"{file.name}: unreadable or corrupt safetensors file ({type(e).__name__}: {e})") from e


def load_bundle(path, only=None, device="cpu") -> Bundle:
    """Read a bundle folder; `only` limits which modules are built (default: all present)."""
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() in PICKLE_SUFFIXES:
            raise UDEError(f"{path.name} is a pickle checkpoint; refusing to load pickle "
                           "(it can run arbitrary code); use a bundle folder with safetensors")
        raise UDEError(f"{path} is a file, not a model bundle folder")
    if not path.is_dir():
        raise UDEError(f"model bundle {path} does not exist")
    cfg_file = path / "config.json"
    if not cfg_file.is_file():
        files = [p for p in path.iterdir() if p.is_file()]
        pickles = _pickle_files(path)
        if pickles and len(pickles) == len(files):
            raise UDEError(f"{path} holds only pickle checkpoints ({pickles[0].name}); refusing to load pickle")
        raise UDEError(f"{path} is not a model bundle: config.json is missing")
    try:
        doc = json.loads(cfg_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UDEError(f"config.json: unreadable ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise UDEError(f"config.json in {path} is not a UDE bundle config")
    if doc.get("format_version") != FORMAT_VERSION:
        raise UDEError(f"config.json: bundle format version {doc.get('format_version')!r} is not supported "
                       f"(this version reads {FORMAT_VERSION})")
    config = UDEConfig.from_dict(doc.get("config"))

    stats_file = path / "stats.safetensors"
    if not stats_file.is_file():
        raise UDEError(f"stats.safetensors is missing from bundle {path}")
    stats = _read_safetensors(stats_file)
    card_file = path / "MODEL_CARD.md"
    card = card_file.read_text(encoding="utf-8") if card_file.is_file() else ""

    names = MODULE_NAMES if only is None else tuple(only)
    modules, missing = {}, []
    for name in names:
        file = path / f"{name}.safetensors"
        if not file.is_file():
            if name not in MODULE_NAMES:
                raise ValueError(f"unknown bundle module {name!r}")
            missing.append(name)
            continue
        module = build_module(name, config)
        try:
            module.load_state_dict(_read_safetensors(file), strict=True)
        except RuntimeError as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else "shape mismatch"
            raise UDEError(f"{file.name} does not match config.json ({first})") from e
        modules[name] = module.to(device).eval()
    return Bundle(path=path, config=config, modules=modules, stats={k: v.to(device) for k, v in stats.items()},
                  card=card, missing=tuple(missing))

"""Checkpoints, resuming, and the CSV log of a stage."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ude_core.errors import UDEError, atomic_output
from ude_research.train.options import COLUMNS, RECIPE, recipe
from ude_research.train.run import say


def rng_state(run) -> dict:
    import torch

    state = {"numpy": run.rng.bit_generator.state, "torch": torch.get_rng_state()}
    if run.dist.device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(run.dist.device)
    return state


def save_checkpoint(run, st, step: int, elapsed: float, finished: bool, extra: dict) -> None:
    import torch
    from safetensors.torch import save_file

    states = run.dist.gather(rng_state(run))  # collective: every process takes part
    if run.dist.main:
        model_name, optim_name = f"model-{step:08d}.safetensors", f"optim-{step:08d}.pt"
        tensors = {f"{name}.{k}": v.detach().cpu().contiguous() for name, m in st.modules.items()
                   for k, v in m.state_dict().items()}
        if hasattr(st, "buffers"):
            tensors.update({f"@{k}": v.detach().cpu().contiguous() for k, v in st.buffers().items()})
        with atomic_output(run.dir / model_name) as tmp:
            save_file(tensors, str(tmp), metadata={"stage": run.opts.stage, "step": str(step)})
        optim = {"optimizers": {k: o.state_dict() for k, o in st.optimizers.items()},
                 "torch_rng": [s["torch"] for s in states],
                 "cuda_rng": [s["cuda"] for s in states if "cuda" in s]}
        with atomic_output(run.dir / optim_name) as tmp:
            torch.save(optim, tmp)
        doc = {"stage": run.opts.stage, "step": step, "elapsed": elapsed, "finished": finished,
               "model": model_name, "optim": optim_name, "world_size": run.dist.world,
               "numpy_rng": [s["numpy"] for s in states], "config": run.cfg.to_dict(),
               "recipe": recipe(run.opts), "data": run.data_key, **extra}
        with atomic_output(run.dir / "state.json") as tmp:
            tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
        for old in list(run.dir.glob("model-*.safetensors")) + list(run.dir.glob("optim-*.pt")):
            if old.name not in (model_name, optim_name):
                old.unlink(missing_ok=True)
    run.dist.barrier()


def init_from(run, st, folder: str) -> bool:
    """Fine-tuning: the stage's modules start from the weights in another bundle. Tensors
    that only this config has (e.g. aligned_audio's utt.slot_proj) keep their initial
    values, a module the bundle lacks starts from scratch; anything else that differs is
    refused, since it would be a different model. True when any module was loaded."""
    from ude_core.models.bundle import _read_safetensors

    root = Path(folder)
    if not (root / "config.json").is_file():
        raise UDEError(f"--init {folder}: not a model bundle (config.json is missing)")
    loaded = False
    for name, m in st.modules.items():
        file = root / f"{name}.safetensors"
        if not file.is_file():
            say(run, f"note: --init bundle has no {name}; it starts from scratch")
            continue
        have, given = m.state_dict(), _read_safetensors(file)
        bad = sorted(k for k in given if k not in have or given[k].shape != have[k].shape)
        if bad:
            raise UDEError(f"--init {file}: does not fit this config ({len(bad)} tensors differ, e.g. {bad[0]})")
        m.load_state_dict(given, strict=False)
        loaded = True
        new = sorted(set(have) - set(given))
        if new:
            say(run, f"note: {name} starts with {len(new)} new tensor(s) at their initial values ({new[0]}, ...)")
    return loaded


def same_config(saved, cfg) -> bool:
    """A checkpoint's config against this run's UDEConfig, read back so that settings added
    since it was written (absent there, at their defaults here) do not count as a change."""
    from ude_core.models.config import UDEConfig

    try:
        return UDEConfig.from_dict(saved) == cfg
    except UDEError:
        return False


def load_checkpoint(run, st, extra: dict) -> tuple[int, float]:
    """Restore the stage from state.json; returns (step, elapsed seconds)."""
    import torch
    from safetensors.torch import load_file

    file = run.dir / "state.json"
    try:
        doc = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise UDEError(f"{file}: unreadable checkpoint state ({e}); use --fresh") from e
    if not same_config(doc.get("config"), run.cfg):
        raise UDEError(f"the {run.opts.stage} checkpoint in {run.dir} was made with another config; use --fresh")
    for k, v in extra.items():
        if doc.get(k) != v:
            raise UDEError(f"the {run.opts.stage} checkpoint in {run.dir} was trained on another VQ; use --fresh")
    if doc.get("data") != run.data_key:
        say(run, "note: the dataset changed since the checkpoint; training goes on with the new data")
    before, now = doc.get("recipe", {}), recipe(run.opts)
    changed = [f"{k} {before[k]} -> {now[k]}" for k in RECIPE if k in before and before[k] != now[k]]
    if changed:
        say(run, "note: resuming with other options than the checkpoint's: " + ", ".join(changed))
    try:
        tensors = load_file(str(run.dir / doc["model"]), device=str(run.dist.device))
        optim = torch.load(run.dir / doc["optim"], map_location=run.dist.device, weights_only=True)
    except Exception as e:
        raise UDEError(f"{run.dir}: unreadable checkpoint files ({type(e).__name__}: {e}); use --fresh") from e
    for name, m in st.modules.items():
        m.load_state_dict({k[len(name) + 1:]: v for k, v in tensors.items() if k.startswith(name + ".")})
    if hasattr(st, "set_buffers"):
        st.set_buffers({k[1:]: v for k, v in tensors.items() if k.startswith("@")})
    for k, o in st.optimizers.items():
        o.load_state_dict(optim["optimizers"][k])
    if doc.get("world_size") == run.dist.world:
        run.rng.bit_generator.state = doc["numpy_rng"][run.dist.rank]
        torch.set_rng_state(optim["torch_rng"][run.dist.rank].cpu())
        if run.dist.device.type == "cuda" and optim["cuda_rng"]:
            torch.cuda.set_rng_state(optim["cuda_rng"][run.dist.rank].cpu(), run.dist.device)
    else:  # another number of processes: fresh streams, still distinct per process and per resume
        run.rng = np.random.default_rng((run.opts.seed, run.dist.rank, int(doc["step"])))
        torch.manual_seed(hash((run.opts.seed, run.dist.rank, int(doc["step"]))) % (2 ** 31))
    return int(doc["step"]), float(doc.get("elapsed", 0.0))


class Log:
    """log.csv with a fixed header per stage; rows past the checkpoint are dropped on resume."""

    def __init__(self, path: Path, stage: str, resume_step: int | None, main: bool):
        self.path, self.fields, self.main = path, ["step", "time", "lr"] + COLUMNS[stage], main
        if not main:
            return
        rows = []
        if resume_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if r.get("step", "").isdigit() and int(r["step"]) <= resume_step]
        with atomic_output(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, self.fields, extrasaction="ignore")

    def write(self, row: dict) -> None:
        if self.main:
            self.writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
            self.file.flush()

    def close(self):
        if self.main:
            self.file.close()

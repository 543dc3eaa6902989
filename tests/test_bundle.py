"""Model config JSON and checkpoint bundles: round trips, atomic writes, refusing pickle."""

import json
import pickle

import numpy as np
import pytest
import torch

from ude_core.models.bundle import (AUDIO_STD, STATS_MEAN, STATS_STD, build_module, build_modules, count_parameters,
                             init_bundle, load_bundle, save_bundle)
from ude_core.models.config import (DMDConfig, MATEConfig, UDEConfig, UTTConfig, VQConfig, config_by_name,
                             default_config, paper_config)
from ude_core.errors import UDEError


def tiny_config() -> UDEConfig:
    return UDEConfig(
        name="tiny", frame_dim=12, text_dim=10, text_encoder="test-encoder", window_frames=16,
        vq=VQConfig(codebook_size=16, code_dim=8, width=16, depth=1, dec_layers=1, dec_heads=2, dec_ff=32,
                    restart_pool=64),
        mate=MATEConfig(width=16, heads=2, ff=32, layers=1, max_len=64),
        utt=UTTConfig(width=16, heads=2, layers=1, block_size=16, max_cond_len=64, noise_dim=4,
                      disc_width=16, disc_heads=2, disc_layers=1),
        dmd=DMDConfig(width=16, heads=2, ff=32, enc_layers=1, dec_layers=1, num_steps=50, sample_steps=5),
    )


def tiny_modules(cfg, names=("vq", "mate", "utt", "dmd")):
    torch.manual_seed(0)
    return build_modules(cfg, names)


def stats_for(cfg):
    return {STATS_MEAN: np.arange(cfg.frame_dim, dtype=np.float32), STATS_STD: torch.full((cfg.frame_dim,), 2.0),
            "fps": np.array([20.0])}


# --- config -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper", "default"])
def test_config_json_round_trip(name):
    cfg = config_by_name(name)
    back = UDEConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    assert cfg.window_tokens == 40 and cfg.audio_per_token == 12 and cfg.audio_window == 480


def test_presets():
    paper, default = paper_config(), default_config()
    assert (paper.frame_dim, paper.text_dim, paper.text_encoder) == (75, 512, "clip-vit-b32")
    assert (paper.vq.codebook_size, paper.vq.code_dim, paper.mate.layers, paper.utt.layers) == (2048, 1024, 8, 8)
    assert paper.utt.adv_weight == 0.1 and paper.dmd.num_steps == 1000 and paper.dmd.sampler == "ddpm"
    assert (default.frame_dim, default.text_dim, default.text_encoder) == (147, 384, "minilm-l6-v2")
    assert default.dmd.num_steps == 1000 and default.dmd.sample_steps == 20
    assert default_config(frame_dim=75).frame_dim == 75
    with pytest.raises(UDEError, match="unknown model config"):
        config_by_name("huge")


def test_config_from_dict_is_strict():
    d = default_config().to_dict()
    d["vq"]["codebook_sise"] = 5
    with pytest.raises(UDEError, match="config.vq: unknown key"):
        UDEConfig.from_dict(d)
    d = default_config().to_dict()
    d["utt"]["layers"] = "four"
    with pytest.raises(UDEError, match="config.utt.layers"):
        UDEConfig.from_dict(d)
    d = default_config().to_dict()
    d["frame_dim"] = True
    with pytest.raises(UDEError, match="frame_dim"):
        UDEConfig.from_dict(d)
    d = default_config().to_dict()
    del d["text_dim"]
    with pytest.raises(UDEError, match="missing key text_dim"):
        UDEConfig.from_dict(d)
    d = default_config().to_dict()
    d["dmd"]["beta_end"] = 1  # ints are fine where floats are expected
    assert UDEConfig.from_dict(d).dmd.beta_end == 1.0
    d["window_frames"] = 162
    with pytest.raises(UDEError, match="multiple"):
        UDEConfig.from_dict(d)
    d = default_config().to_dict()
    d["vq"]["root_weight"] = -1.0
    with pytest.raises(UDEError, match="root_weight must be positive"):
        UDEConfig.from_dict(d)
    del d["vq"]["root_weight"]  # bundles from before the key load with weight 1
    assert UDEConfig.from_dict(d).vq.root_weight == 1.0
    d["top_k"] = d["vq"]["codebook_size"] + 1
    with pytest.raises(UDEError, match="top_k must be between 0"):
        UDEConfig.from_dict(d)
    del d["top_k"]  # older bundles sample from the whole distribution
    assert UDEConfig.from_dict(d).top_k == 0


def test_parameter_counts_near_the_release():
    """The authors' demo release: VQ decoder 42 M, UTT 28 M, DMD 35 M, MATE 19 M parameters
    (built on the meta device)."""
    cfg = paper_config()
    with torch.device("meta"):
        vq, mate, utt, dmd = (build_module(n, cfg) for n in ("vq", "mate", "utt", "dmd"))
    assert count_parameters(vq.decoder) == pytest.approx(42e6, rel=0.1)
    assert count_parameters(utt) == pytest.approx(28e6, rel=0.1)
    assert count_parameters(dmd) == pytest.approx(35e6, rel=0.1)
    assert count_parameters(mate) == pytest.approx(19e6, rel=0.15)
    with torch.device("meta"):
        small = sum(count_parameters(build_module(n, default_config())) for n in ("vq", "mate", "utt", "dmd"))
    assert small < 20e6


# --- bundles ------------------------------------------------------------------------------
def outputs(cfg, modules):
    g = torch.Generator().manual_seed(0)
    tokens = torch.randint(0, cfg.codebook_size, (2, 4), generator=g)
    text = torch.randn(2, 5, cfg.text_dim, generator=g)
    x = torch.randn(2, 16, cfg.frame_dim, generator=g)
    with torch.no_grad():
        glob, seq, mask = modules["mate"](text, None, "text")
        return {
            "vq": modules["vq"].decode(tokens),
            "mate": glob,
            "utt": modules["utt"](glob, seq, mask, tokens),
            "sample": modules["utt"].sample(glob, seq, mask, 5, generator=torch.Generator().manual_seed(1)),
            "dmd": modules["dmd"](x, torch.tensor([3, 40]), tokens),
        }


def test_save_load_round_trip_gives_identical_outputs(tmp_path):
    cfg = tiny_config()
    modules = tiny_modules(cfg)
    for m in modules.values():
        m.eval()
    path = save_bundle(tmp_path / "model", cfg, modules, stats_for(cfg), "# card\nCC BY-NC 4.0\n")
    assert sorted(p.name for p in path.iterdir()) == sorted(
        ["config.json", "vq.safetensors", "mate.safetensors", "utt.safetensors", "dmd.safetensors",
         "stats.safetensors", "MODEL_CARD.md"])
    doc = json.loads((path / "config.json").read_text())
    assert doc["format_version"] == 1 and doc["config"]["text_encoder"] == "test-encoder"

    b = load_bundle(path)
    assert b.config == cfg and b.card == "# card\nCC BY-NC 4.0\n"
    assert torch.equal(b.stats[STATS_MEAN], torch.arange(12, dtype=torch.float32))
    assert torch.equal(b.stats[STATS_STD], torch.full((12,), 2.0)) and "fps" in b.stats
    want, got = outputs(cfg, modules), outputs(cfg, b.modules)
    for key in want:
        assert torch.equal(want[key], got[key]), key
    assert b.diffusion().num_steps == 50
    assert not any(m.training for m in b.modules.values())


def test_missing_module_is_reported_only_when_asked_for(tmp_path):
    cfg = tiny_config()
    save_bundle(tmp_path / "m", cfg, tiny_modules(cfg, ("vq", "mate", "utt")), stats_for(cfg), "card")
    b = load_bundle(tmp_path / "m")
    assert b.vq is b.modules["vq"] and b.has("utt") and not b.has("dmd")
    with pytest.raises(UDEError, match=r"no dmd\.safetensors"):
        b.dmd
    only = load_bundle(tmp_path / "m", only=["vq"])
    assert set(only.modules) == {"vq"}


class _Exploit:
    """Unpickling this object would create a marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_pickle_checkpoints_are_refused_unopened(tmp_path, monkeypatch):
    marker = tmp_path / "PWNED"
    evil = tmp_path / "model.pt"
    evil.write_bytes(pickle.dumps(_Exploit(marker)))

    def forbidden(*a, **k):
        raise AssertionError("unpickling attempted")
    monkeypatch.setattr(torch, "load", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)

    for offered in (evil, tmp_path):  # the file itself, and a folder holding only it
        with pytest.raises(UDEError, match="refusing to load pickle"):
            load_bundle(offered)
    for suffix in (".pth", ".pkl", ".ckpt"):
        other = tmp_path / f"weights{suffix}"
        other.write_bytes(evil.read_bytes())
        with pytest.raises(UDEError, match="refusing to load pickle"):
            load_bundle(other)

    # a bundle whose module was swapped for a pickle: the module is missing, the pickle untouched
    cfg = tiny_config()
    bundle = save_bundle(tmp_path / "b", cfg, tiny_modules(cfg, ("vq", "mate")), stats_for(cfg), "card")
    (bundle / "utt.pt").write_bytes(evil.read_bytes())
    b = load_bundle(bundle)
    with pytest.raises(UDEError, match="refusing to load pickle"):
        b.utt
    assert not marker.exists()


def test_missing_and_corrupt_files_name_the_file(tmp_path):
    cfg = tiny_config()
    path = save_bundle(tmp_path / "m", cfg, tiny_modules(cfg), stats_for(cfg), "card")

    data = (path / "utt.safetensors").read_bytes()
    (path / "utt.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(UDEError, match=r"utt\.safetensors"):
        load_bundle(path)
    (path / "utt.safetensors").write_bytes(b"\x00" * 40)
    with pytest.raises(UDEError, match=r"utt\.safetensors"):
        load_bundle(path)
    (path / "utt.safetensors").write_bytes(data)

    other = tiny_config()
    other.utt.layers = 2  # weights of a different architecture
    from safetensors.torch import save_file
    save_file(build_module("utt", other).state_dict(), str(path / "utt.safetensors"))
    with pytest.raises(UDEError, match=r"utt\.safetensors does not match"):
        load_bundle(path)
    (path / "utt.safetensors").write_bytes(data)

    (path / "stats.safetensors").rename(path / "stats.bak")
    with pytest.raises(UDEError, match=r"stats\.safetensors"):
        load_bundle(path)
    (path / "stats.bak").rename(path / "stats.safetensors")

    text = (path / "config.json").read_text()
    (path / "config.json").write_text(text[:20])
    with pytest.raises(UDEError, match=r"config\.json"):
        load_bundle(path)
    doc = json.loads(text)
    doc["config"]["vq"]["bogus"] = 1
    (path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(UDEError, match="unknown key"):
        load_bundle(path)
    (path / "config.json").unlink()
    with pytest.raises(UDEError, match=r"config\.json is missing"):
        load_bundle(path)
    with pytest.raises(UDEError, match="does not exist"):
        load_bundle(tmp_path / "nowhere")


def test_saving_is_atomic_and_replaces_only_bundles(tmp_path):
    cfg = tiny_config()
    path = save_bundle(tmp_path / "m", cfg, tiny_modules(cfg, ("vq",)), stats_for(cfg), "first")
    save_bundle(path, cfg, tiny_modules(cfg, ("vq", "mate")), stats_for(cfg), "second")
    assert load_bundle(path).card == "second" and (path / "mate.safetensors").exists()

    with pytest.raises(Exception):  # a failure half-way (a stat that is no tensor) keeps the old bundle
        save_bundle(path, cfg, tiny_modules(cfg), {"bad": object()}, "third")
    b = load_bundle(path)
    assert b.card == "second" and not b.has("dmd")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no temporary folders left behind

    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(b"x")
    with pytest.raises(UDEError, match="not a model bundle"):
        save_bundle(folder, cfg, {}, stats_for(cfg), "card")
    assert (folder / "a.jpg").exists()

    wrong = tiny_config()
    wrong.vq.width = 24
    with pytest.raises(ValueError, match="does not match the config"):
        save_bundle(tmp_path / "w", cfg, {"vq": build_module("vq", wrong)}, stats_for(cfg), "card")
    with pytest.raises(ValueError, match="unknown bundle module"):
        save_bundle(tmp_path / "w", cfg, {"gpt": build_module("vq", cfg)}, stats_for(cfg), "card")
    assert not (tmp_path / "w").exists()


def test_init_bundle_is_loadable_and_seeded(tmp_path):
    cfg = tiny_config()
    state = torch.random.get_rng_state()
    init_bundle(tmp_path / "a", cfg, seed=3)
    init_bundle(tmp_path / "b", cfg, seed=3)
    assert torch.equal(state, torch.random.get_rng_state())  # the global RNG is left alone
    a, b = load_bundle(tmp_path / "a"), load_bundle(tmp_path / "b")
    assert set(a.modules) == {"vq", "mate", "utt", "dmd"} and a.missing == ("discriminator",)
    for name in a.modules:
        sa, sb = a.modules[name].state_dict(), b.modules[name].state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert torch.equal(a.stats[STATS_STD], torch.ones(12)) and "Untrained" in a.card
    assert a.stats[STATS_MEAN].shape == (12,) and a.stats[AUDIO_STD].shape == (438,)
    assert count_parameters(a.vq) == sum(v.numel() for v in a.vq.state_dict().values())

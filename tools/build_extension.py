"""Assemble the Blender extension: the add-on, the engine beside it, the manifest.

Blender wants `blender_manifest.toml` and `__init__.py` side by side at the root of
the extension, while the repository keeps the add-on (`ude_blender/`) and the engine
(`ude_core/`, which only uses relative imports) apart. This copies them into one
folder, `ude_core` as a sub-package, and zips it.

    python tools/build_extension.py dist/            # -> dist/ude_blender-<version>.zip
    python tools/build_extension.py --dir build/ext  # the unzipped folder only
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "tests")


def assemble(dest: Path) -> Path:
    """Lay the extension out in `dest` (a previous build there is replaced) and return it."""
    if dest.exists():
        if not (dest / "blender_manifest.toml").is_file():
            sys.exit(f"build_extension: {dest} exists and is not a previous build; refusing to replace it")
        shutil.rmtree(dest)
    shutil.copytree(ROOT / "ude_blender", dest, ignore=IGNORE)
    shutil.copytree(ROOT / "ude_core", dest / "ude_core", ignore=IGNORE)
    shutil.copy2(ROOT / "blender_manifest.toml", dest / "blender_manifest.toml")
    presets = ROOT / "assets" / "rig_presets"
    if presets.is_dir():
        shutil.copytree(presets, dest / "rig_presets", ignore=IGNORE)
    model = ROOT / "assets" / "ude-default"  # pipeline.default_model_dir looks for it here
    if (model / "config.json").is_file():
        # inference needs no discriminator: it is only used in training
        skip = shutil.ignore_patterns("__pycache__", "*.pyc", "discriminator.safetensors", "train")
        shutil.copytree(model, dest / "assets" / "ude-default", ignore=skip)
    return dest


def build_zip(out_dir: Path) -> Path:
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = out_dir / f".{manifest['id']}-staging"
    assemble(staging)
    zip_path = out_dir / f"{manifest['id']}-{manifest['version']}.zip"
    tmp = zip_path.with_suffix(".zip.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(staging.rglob("*")):
            if f.is_file():
                zf.write(f, f.relative_to(staging).as_posix())
    tmp.replace(zip_path)
    shutil.rmtree(staging)
    return zip_path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="dist", help="folder for the zip")
    p.add_argument("--dir", help="only lay out the unzipped extension in this folder")
    a = p.parse_args(argv)
    print(assemble(Path(a.dir)) if a.dir else build_zip(Path(a.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The extension we ship validates with Blender's own validator from the bpy wheel."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import build_extension  # noqa: E402


def _validator() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None:
        pytest.skip("the bpy wheel is not installed")
    for parent in Path(spec.origin).parents:
        found = sorted(parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if found:
            return found[-1]
    raise AssertionError("bpy wheel has no blender_ext.py validator")


def _validate(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(_validator()), "validate", str(path)],
                          capture_output=True, text=True, timeout=120)


def test_manifest_fields_cover_blender_42_to_52():
    m = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert m["schema_version"] == "1.0.0" and m["type"] == "add-on"
    assert m["blender_version_min"] == "4.2.0"
    # exactly the tested range (make test-blender): 4.2 LTS to every 5.2.x, nothing newer
    assert tuple(int(x) for x in m["blender_version_max"].split(".")) == (5, 3, 0)
    assert len(m["tagline"]) <= 64 and m["tagline"][-1] not in ".!?"
    assert {"files", "network"} <= set(m["permissions"])


def test_built_extension_validates(tmp_path):
    zip_path = build_extension.build_zip(tmp_path)
    r = _validate(zip_path)
    assert r.returncode == 0, r.stdout + r.stderr
    folder = build_extension.assemble(tmp_path / "ext")
    assert (folder / "ude_core" / "motion" / "motion.py").is_file()
    r = _validate(folder)
    assert r.returncode == 0, r.stdout + r.stderr


def test_validator_rejects_a_broken_manifest(tmp_path):
    folder = build_extension.assemble(tmp_path / "ext")
    text = (folder / "blender_manifest.toml").read_text().replace('blender_version_min = "4.2.0"', "")
    (folder / "blender_manifest.toml").write_text(text)
    assert _validate(folder).returncode != 0


def test_assemble_refuses_to_replace_a_folder_that_is_not_a_build(tmp_path):
    precious = tmp_path / "work"
    precious.mkdir()
    (precious / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit):
        build_extension.assemble(precious)
    assert (precious / "notes.txt").read_text() == "mine"


def test_addon_installs_exactly_the_engines_requirements():
    """The add-on's dependency installer and pyproject.toml list the same packages."""
    import ast

    tree = ast.parse((ROOT / "ude_blender" / "prefs.py").read_text())
    lists = {t.targets[0].id: ast.literal_eval(t.value) for t in tree.body
             if isinstance(t, ast.Assign) and getattr(t.targets[0], "id", "") in ("REQUIREMENTS", "OPTIONAL")}
    addon = {req for _, req in lists["REQUIREMENTS"] + lists["OPTIONAL"]}
    project = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"])
    assert addon == project

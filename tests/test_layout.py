"""The layout's rules, read from the source: what may import what, and what ships.

- The engine (`ude_core`) never imports bpy, the add-on or the research code, at module
  level or inside a function, so it runs in Blender without them and outside Blender
  without bpy.
- The add-on (`ude_blender`) never imports the research code; its `pure/` helpers
  never import bpy, so they are testable without Blender.
- The extension zip holds the engine and the add-on, not the research code or the tests.
"""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import build_extension  # noqa: E402


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports anywhere in it, relative imports made absolute."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    if path.name != "__init__.py":
        package = package.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([node.module] if node.module else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def offences(folder: str, forbidden: tuple[str, ...]) -> list[str]:
    out = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for name in sorted(imported_modules(path)):
            if any(name == f or name.startswith(f + ".") for f in forbidden):
                out.append(f"{path.relative_to(ROOT)} imports {name}")
    return out


def test_imported_modules_resolves_relative_imports(tmp_path, monkeypatch):
    # the checker itself: a relative import two levels up is seen as the absolute module
    pkg = tmp_path / "a" / "b"
    pkg.mkdir(parents=True)
    (pkg / "c.py").write_text("from ..x import y\nimport bpy\ndef f():\n    from . import z\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert {"a.x", "a.x.y", "bpy", "a.b", "a.b.z"} <= imported_modules(pkg / "c.py")


def test_engine_imports_neither_bpy_nor_the_addon_nor_research():
    assert offences("ude_core", ("bpy", "ude_blender", "ude_research")) == []


def test_addon_never_imports_research_and_its_pure_helpers_never_import_bpy():
    assert offences("ude_blender", ("ude_research",)) == []
    assert offences("ude_blender/pure", ("bpy", "mathutils")) == []


@pytest.mark.parametrize("folder", ["ude_core", "ude_blender", "ude_research", "tools"])
def test_modules_stay_small(folder):
    long = [f"{p.relative_to(ROOT)}: {n} lines" for p in sorted((ROOT / folder).rglob("*.py"))
            if (n := len(p.read_text(encoding="utf-8").splitlines())) >= 900]
    assert long == []


def test_extension_ships_engine_and_addon_only(tmp_path):
    ext = build_extension.assemble(tmp_path / "ext")
    files = {p.relative_to(ext).as_posix() for p in ext.rglob("*") if p.is_file()}
    assert {"blender_manifest.toml", "__init__.py", "pure/engine.py", "ude_core/inference/pipeline.py",
            "assets/ude-default/config.json"} <= files
    assert not [f for f in files if "ude_research" in f or f.startswith("tests/") or "/test_" in f]


def test_research_commands_plug_into_ude_and_engine_commands_do_without_them(tmp_path):
    import subprocess

    code = ("import sys; from ude_core import cli\n"
            f"assert cli.main(['convert', {str(tmp_path / 'missing.bvh')!r}, 'out.npz']) == 2\n"
            "assert not [m for m in sys.modules if m.startswith('ude_research')], 'an engine command imported research'\n"
            "names = set(cli.build_parser()._subparsers._group_actions[0].choices)\n"
            "assert {'generate', 'convert', 'data', 'train', 'eval', 'bench'} <= names, names\n"
            "print('OK')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.stdout.strip().endswith("OK"), r.stdout + r.stderr
    assert "missing.bvh: no such file" in r.stderr

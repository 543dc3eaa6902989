"""The built extension installs into Blender, finds its bundled engine and presets, runs
Generate, and disables cleanly; the preferences' dependency check and pip command."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import build_extension  # noqa: E402

SCRIPT = r'''
import sys, bpy
sys.path.insert(0, {tests!r})
bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default", enable_on_install=True)
pkg = "bl_ext.user_default.ude_blender"
assert pkg in bpy.context.preferences.addons, "not enabled"
mod = sys.modules[pkg]
engine, mapping, prefs = (sys.modules[pkg + "." + n] for n in ("pure.engine", "pure.mapping", "prefs"))
assert engine.core.__name__ == pkg + ".ude_core", engine.core.__name__
assert mapping.bundled_dir().is_dir() and len(mapping.load_presets(mapping.bundled_dir())) >= 8
assert prefs.get(bpy.context) is not None
assert prefs.deps_dir(create=False).startswith({res!r})
import test_blender_support as tb
engine.load_pipeline = lambda model_dir=None: tb.FakePipeline()
item = bpy.context.scene.ude.segments.add()
item.kind, item.prompt, item.seconds = "TEXT", "a person waves", 1.0
assert bpy.ops.ude.generate() == {{"FINISHED"}}
assert bpy.context.scene.ude.target.animation_data.action is not None
bpy.ops.preferences.addon_disable(module=pkg)
assert not hasattr(bpy.types.Scene, "ude")
print("EXTENSION OK")
'''


def test_built_extension_installs_generates_and_disables(tmp_path):
    zip_path = build_extension.build_zip(tmp_path / "dist")
    res = tmp_path / "user"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(res), "OMP_NUM_THREADS": "1"}
    script = SCRIPT.format(tests=str(ROOT / "tests"), zip=str(zip_path), res=str(res))
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env,
                       cwd=tmp_path)
    assert "EXTENSION OK" in r.stdout, (r.stdout + r.stderr)[-3000:]


def test_dependency_check_runs_in_a_child_interpreter():
    import ude_blender.prefs as prefs

    missing = prefs.check(modules=["json", "surely_not_a_module_xyz"])
    assert missing == ("surely_not_a_module_xyz",)
    assert "ModuleNotFoundError" in prefs.STATE.detail


def test_pip_command_installs_into_the_user_folder_and_keeps_blenders_numpy(tmp_path):
    import numpy

    import ude_blender.prefs as prefs

    cmd = prefs.pip_command(str(tmp_path), cpu_torch=True)
    assert cmd[:4] == [sys.executable, "-m", "pip", "install"]
    assert cmd[cmd.index("--target") + 1] == str(tmp_path)
    assert f"numpy=={numpy.__version__}" in cmd and any(c.startswith("torch") for c in cmd)
    assert prefs.TORCH_CPU_INDEX in cmd


def test_install_progress_and_failure_are_reported(tmp_path):
    import ude_blender.prefs as prefs
    from ude_blender.pure.worker import Task

    fake_pip = [sys.executable, "-c", "print('Collecting torch'); print('Collecting numpy'); "
                "print('Installing collected packages: torch'); import sys; sys.exit({code})",
                "--target", str(tmp_path)]
    ok = Task(lambda p, c: prefs.run_install([a.format(code=0) for a in fake_pip], p, c)).start().wait(60)
    stages = [m.stage for m in ok if m.kind == "progress"]
    assert stages[0] == "starting pip" and "Collecting torch" in stages and stages[-1] == "done"
    assert ok[-1].kind == "done" and str(tmp_path) in ok[-1].result
    bad = Task(lambda p, c: prefs.run_install([a.format(code=3) for a in fake_pip], p, c)).start().wait(60)
    assert bad[-1].kind == "error" and bad[-1].error.startswith("pip failed (exit 3)")


def test_preferences_timer_shows_the_install_outcome(tmp_path, monkeypatch):
    """The preferences' timer drains the pip task: progress while it runs, then its last
    line as the message, the task gone and the timer ended."""
    import ude_blender.prefs as prefs
    from ude_blender.pure.worker import Task

    monkeypatch.setattr(prefs, "STATE", prefs.DepsState(checked=True))
    added = []
    monkeypatch.setattr(prefs, "add_deps_to_path", lambda: added.append(1))
    for code, message in ((0, str(tmp_path)), (3, "pip failed (exit 3)")):
        cmd = [sys.executable, "-c", f"print('Collecting torch'); import sys; sys.exit({code})",
               "--target", str(tmp_path)]
        prefs.STATE.task = task = Task(lambda p, c: prefs.run_install(cmd, p, c)).start()
        task.thread.join(60)
        assert prefs._drain_install() is None and prefs.STATE.task is None
        assert message in prefs.STATE.message and prefs.STATE.stage
    assert added == [1] and not prefs.STATE.checked  # only the successful install re-checks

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


# --- a session's life: enable, disable, enable again; the real installer --------------

CYCLE = r'''
import sys, threading, warnings, bpy
hook, filters, meta_path = warnings.showwarning, warnings.filters[:], sys.meta_path[:]
bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default", enable_on_install=True)
pkg = "bl_ext.user_default.ude_blender"
def ours(h):
    return getattr(h, "__module__", "").startswith(pkg)
for _ in range(3):
    bpy.ops.preferences.addon_disable(module=pkg)
    ops, prefs = sys.modules[pkg + ".ops"], sys.modules[pkg + ".prefs"]
    assert not hasattr(bpy.types.Scene, "ude")
    assert not [h for n in ("load_pre", "load_post", "depsgraph_update_post", "save_pre")
                for h in getattr(bpy.app.handlers, n) if ours(h)]
    assert not any(bpy.app.timers.is_registered(t) for t in (ops._drain, prefs._drain_check, prefs._drain_install))
    assert not [t for t in threading.enumerate() if t.name.startswith("UDE")]
    assert warnings.showwarning == hook, (warnings.showwarning, hook)
    assert not [f for f in warnings.filters if "ude" in getattr(f[2], "__module__", "")], warnings.filters[:3]
    assert sys.meta_path == meta_path, (sys.meta_path, meta_path)
    bpy.ops.preferences.addon_enable(module=pkg)
    assert hasattr(bpy.types.Scene, "ude") and warnings.showwarning != hook
    assert sum(ours(h) for h in bpy.app.handlers.load_pre) == 1
print("CYCLE OK")
'''


def test_enable_disable_and_enable_again_in_one_session(tmp_path):
    zip_path = build_extension.build_zip(tmp_path / "dist")
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "user"), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", CYCLE.format(zip=str(zip_path))], capture_output=True, text=True,
                       timeout=300, env=env, cwd=tmp_path)
    assert "CYCLE OK" in r.stdout, (r.stdout + r.stderr)[-3000:]


def make_wheel(folder: Path, name: str, version: str, code: str, requires=()) -> Path:
    """A pure-Python wheel, written by hand (no build tools, no network)."""
    import zipfile

    module, dist = name.replace("-", "_"), f"{name.replace('-', '_')}-{version}"
    files = {f"{module}/__init__.py": code,
             f"{dist}.dist-info/METADATA": "Metadata-Version: 2.1\nName: " + name + "\nVersion: " + version + "\n"
             + "".join(f"Requires-Dist: {r}\n" for r in requires),
             f"{dist}.dist-info/WHEEL": "Wheel-Version: 1.0\nGenerator: ude-tests\nRoot-Is-Purelib: true\n"
                                        "Tag: py3-none-any\n"}
    files[f"{dist}.dist-info/RECORD"] = "".join(f"{p},,\n" for p in files) + f"{dist}.dist-info/RECORD,,\n"
    path = folder / f"{dist}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as z:
        for p, text in files.items():
            z.writestr(p, text)
    return path


INSTALL = r'''
import sys, time, bpy
bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default", enable_on_install=True)
pkg = "bl_ext.user_default.ude_blender"
prefs = sys.modules[pkg + ".prefs"]
prefs.REQUIREMENTS, prefs.OPTIONAL = (("ude_probe_a", "ude-probe-a>=1"),), ()
real = prefs.pip_command
prefs.pip_command = lambda target, cpu_torch=True, extra=(): real(target, cpu_torch, extra, numpy_pin=False)
assert bpy.ops.ude.install_dependencies() == {{"FINISHED"}}
assert prefs.STATE.task is not None and bpy.app.timers.is_registered(prefs._drain_install)
end = time.monotonic() + 120
while bpy.app.timers.is_registered(prefs._drain_install):  # as Blender's event loop runs it
    interval = prefs._drain_install()
    if interval is None:
        bpy.app.timers.unregister(prefs._drain_install)
        break
    assert time.monotonic() < end, "pip still running"
    time.sleep(interval)
assert prefs.STATE.task is None and "installed into" in prefs.STATE.message, prefs.STATE.message
print("INSTALLED", prefs.deps_dir(create=False))
'''

USE = r'''
import sys, bpy
pkg = "bl_ext.user_default.ude_blender"
bpy.ops.preferences.addon_enable(module=pkg)
prefs, engine = sys.modules[pkg + ".prefs"], sys.modules[pkg + ".pure.engine"]
folder = prefs.deps_dir(create=False)
assert folder.startswith({res!r}) and folder in sys.path, (folder, sys.path[-3:])
assert sys.path.index(folder) > sys.path.index(next(p for p in sys.path if p.endswith("site-packages")))
import ude_probe_a
assert ude_probe_a.__file__.startswith(folder) and ude_probe_a.answer() == 42
assert prefs.check(modules=["ude_probe_a", "ude_probe_b", "numpy"]) == ()
assert engine.core.__name__ == pkg + ".ude_core"
print("USED OK")
'''


def test_the_installer_installs_real_wheels_that_a_new_blender_then_imports(tmp_path):
    """pip, through the add-on's Install button and timer, from a local folder of wheels
    into a fresh extension user folder; a new Blender process finds them."""
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    make_wheel(wheels, "ude-probe-b", "1.0", "VALUE = 41\n")
    make_wheel(wheels, "ude-probe-a", "1.2", "import ude_probe_b\n\ndef answer():\n    return ude_probe_b.VALUE + 1\n",
               requires=["ude-probe-b>=1"])
    zip_path = build_extension.build_zip(tmp_path / "dist")
    res = tmp_path / "user"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(res), "OMP_NUM_THREADS": "1", "UDE_WHEELS": str(wheels)}
    r = subprocess.run([sys.executable, "-c", INSTALL.format(zip=str(zip_path))], capture_output=True, text=True,
                       timeout=300, env=env, cwd=tmp_path)
    assert "INSTALLED" in r.stdout, (r.stdout + r.stderr)[-3000:]
    folder = Path(r.stdout.split("INSTALLED", 1)[1].split()[0])
    assert (folder / "ude_probe_a" / "__init__.py").is_file() and (folder / "ude_probe_b").is_dir()
    env.pop("UDE_WHEELS")
    r = subprocess.run([sys.executable, "-c", USE.format(res=str(res))], capture_output=True, text=True,
                       timeout=300, env=env, cwd=tmp_path)
    assert "USED OK" in r.stdout, (r.stdout + r.stderr)[-3000:]

"""The paths that otherwise only run in a live Blender session: Generate in its worker
thread with the timer that applies the result (run here as Blender's event loop runs
timers: the bpy module never fires them), Cancel during a threaded run, the dependency
check off the main thread, the engine's warnings through the queue, and enabling,
disabling and enabling again leaving nothing behind (threads, timers, handlers, hooks)."""

from __future__ import annotations

import sys
import threading
import time
import warnings

import pytest

import test_blender_support as tb

bpy = pytest.importorskip("bpy")

import ude_blender  # noqa: E402
from ude_blender import ops, prefs  # noqa: E402
from ude_blender.pure import engine, worker  # noqa: E402

from test_blender_support import add_text, addon, fake, relay, status  # noqa: E402,F401  (shared fixtures)

TICK_LIMIT = 0.05  # main-thread work per timer tick while a generation runs


def ude_threads():
    return [t for t in threading.enumerate() if t.name.startswith("UDE") and t.is_alive()]


def test_threaded_generate_is_applied_by_its_timer(fake, monkeypatch):
    tb.use_fake_pipeline(monkeypatch, delay=1.0)
    add_text(bpy.context.scene)
    t0 = time.perf_counter()
    assert bpy.ops.ude.generate(threaded=True) == {"FINISHED"}
    pressed = time.perf_counter() - t0
    assert ops.SESSION.busy() and status().running and bpy.app.timers.is_registered(ops._drain)
    assert ops.SESSION.task.thread is not threading.current_thread()
    ticks = tb.run_timer(ops._drain)
    assert not ops.SESSION.busy() and not status().running and not status().error
    assert bpy.context.scene.ude.target.animation_data.action.name.startswith("UDE")
    progress, apply = ticks[:-1], ticks[-1]
    print(f"\nthreaded Generate: pressed {1000 * pressed:.1f} ms, {len(progress)} progress ticks, "
          f"max {1000 * max(progress):.2f} ms, apply {1000 * apply:.1f} ms")
    assert len(progress) >= 5 and max(progress) < TICK_LIMIT


def test_cancel_during_a_threaded_run(fake, monkeypatch):
    tb.use_fake_pipeline(monkeypatch, delay=30.0)
    arm = tb.mixamo_apose()
    scene = bpy.context.scene
    scene.ude.target = arm
    add_text(scene)
    assert bpy.ops.ude.generate(threaded=True) == {"FINISHED"}
    job = ops.SESSION.task
    for _ in range(3):  # a few ticks of progress, as the UI shows them
        time.sleep(ops.POLL_SECONDS)
        assert ops._drain() == ops.POLL_SECONDS
    assert status().stage == "sampling tokens" and status().running
    t = time.perf_counter()
    assert bpy.ops.ude.cancel() == {"FINISHED"}
    job.thread.join(1.0)
    assert not job.thread.is_alive() and time.perf_counter() - t < 1.0
    assert tb.run_timer(ops._drain, timeout=2.0) == [] or not bpy.app.timers.is_registered(ops._drain)
    assert status().info == "cancelled" and not status().running
    assert arm.animation_data is None and not bpy.data.actions


def test_the_engines_warnings_come_back_through_the_queue(fake, relay, monkeypatch):
    """The worker never touches the process's warning hooks: a UDEWarning raised on the
    worker thread reaches the user; the same warning from another thread goes on as usual."""
    from ude_core.conditions import text as T

    real = fake.generate
    hooks = []

    def encodes(segments, options, progress=None, cancel=None):
        hooks.append(warnings.showwarning)
        T.clean_prompts([s.prompt for s in segments if s.kind == "text"])
        hooks.append(warnings.showwarning)
        return real(segments, options, progress, cancel)

    monkeypatch.setattr(fake, "generate", encodes)
    add_text(bpy.context.scene, prompt="walk in a circle " * 400)
    registered = warnings.showwarning
    for _ in range(2):  # the same prompt warns every time, not only the first
        assert bpy.ops.ude.generate(threaded=True) == {"FINISHED"}
        tb.run_timer(ops._drain)
        assert not status().error and "only the first 4000 are read" in status().info
    assert hooks == [registered] * 4 and warnings.showwarning is registered
    passed = []  # another thread's warning goes to the hook that was there before
    monkeypatch.setattr(relay, "_previous", lambda message, category, *args, **kw: passed.append(category))
    t = threading.Thread(target=T.clean_prompts, args=(["x" * 5000],))
    t.start()
    t.join()
    assert [c.__name__ for c in passed] == ["PromptTruncatedWarning"]


def test_the_dependency_check_runs_off_the_main_thread(addon, monkeypatch):
    monkeypatch.setattr(prefs, "STATE", prefs.DepsState())
    slow = "import time; time.sleep(0.5)\n"
    monkeypatch.setattr(prefs, "_CHECK", slow + prefs._CHECK)  # as torch's import takes seconds
    t0 = time.perf_counter()
    assert bpy.ops.ude.check_dependencies(threaded=True) == {"FINISHED"}
    pressed = time.perf_counter() - t0
    assert prefs.STATE.check_task is not None and bpy.app.timers.is_registered(prefs._drain_check)
    ticks = tb.run_timer(prefs._drain_check)
    print(f"\ndependency check: pressed {1000 * pressed:.1f} ms, {len(ticks)} ticks, "
          f"max {1000 * max(ticks):.2f} ms")
    assert pressed < 0.1 and max(ticks) < TICK_LIMIT and len(ticks) >= 2
    assert prefs.STATE.checked and prefs.STATE.check_task is None
    assert set(prefs.STATE.missing) <= {m for m, _ in prefs.REQUIREMENTS}


def test_disable_while_busy_leaves_nothing_behind(addon, monkeypatch):
    """Disabled mid-generation, mid-preload and mid-check; then enabled again, twice."""
    ude_blender.unregister()
    assert not worker.RELAY.installed
    hook0, filters0, meta_path = warnings.showwarning, list(warnings.filters), list(sys.meta_path)
    ude_blender.register()
    for _ in range(2):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        tb.use_fake_pipeline(monkeypatch, delay=30.0)
        add_text(bpy.context.scene)
        assert bpy.ops.ude.generate(threaded=True) == {"FINISHED"}
        released = threading.Event()
        monkeypatch.setattr(engine, "load_pipeline", lambda model_dir=None: released.wait(1.0))
        engine.forget_pipelines()
        ops.preload("elsewhere")
        prefs.STATE.check_task = None
        monkeypatch.setattr(prefs, "_CHECK", "import time; time.sleep(30)\n" + prefs._CHECK)
        prefs.start_check()
        time.sleep(0.2)
        assert len(ude_threads()) >= 3
        t = time.perf_counter()
        ude_blender.unregister()
        assert time.perf_counter() - t < ops.STOP_SECONDS + 1
        assert ude_threads() == [], ude_threads()
        assert not prefs._children
        for timer in (ops._drain, prefs._drain_check, prefs._drain_install):
            assert not bpy.app.timers.is_registered(timer)
        assert ops._on_load_pre not in bpy.app.handlers.load_pre
        assert ops._on_load_post not in bpy.app.handlers.load_post
        assert warnings.showwarning == hook0 and warnings.filters == filters0
        assert engine._NO_TRITON not in sys.meta_path and sys.modules.get("triton", 0) is not None
        assert sys.meta_path == meta_path
        assert not [h for name in dir(bpy.app.handlers) if not name.startswith("_")
                    for h in (getattr(bpy.app.handlers, name) if isinstance(getattr(bpy.app.handlers, name), list)
                              else ()) if getattr(h, "__module__", "").startswith("ude_blender")]
        monkeypatch.undo()
        ude_blender.register()
        assert bpy.app.handlers.load_pre.count(ops._on_load_pre) == 1
    engine.forget_pipelines()
    tb.use_fake_pipeline(monkeypatch)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    add_text(bpy.context.scene)
    assert bpy.ops.ude.generate() == {"FINISHED"}  # and it still works


TRITON = r'''
import os, sys
sys.path.insert(0, {fake!r})  # a stand-in triton: importing it leaves a mark
import bpy
from ude_blender.pure import engine
with engine.keep_triton_out():
    import torch._dynamo.utils  # what open_clip's torchvision pulls in: probes triton at import
    import torch.utils._triton as tt
    assert not tt.has_triton_package() and "triton" not in sys.modules
assert engine._NO_TRITON not in sys.meta_path
import triton  # another add-on's import: works as usual
assert triton.MARK == "stand-in" and sys.modules["triton"] is triton
print("TRITON OK")
'''


def test_torch_is_kept_from_triton_without_hiding_it_from_others(tmp_path):
    """The guard against triton's LLVM in Blender (engine.keep_triton_out) answers "not
    installed" to torch only, while the engine loads or generates; in its own process."""
    import os
    import subprocess

    pytest.importorskip("torch")
    (tmp_path / "triton").mkdir()
    (tmp_path / "triton" / "__init__.py").write_text('MARK = "stand-in"\n')
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": root}
    r = subprocess.run([sys.executable, "-c", TRITON.format(fake=str(tmp_path))], capture_output=True, text=True,
                       timeout=300, env=env)
    assert "TRITON OK" in r.stdout, (r.stdout + r.stderr)[-3000:]

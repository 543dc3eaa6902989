"""Run engine work off Blender's main thread; hand results back through a queue. No bpy.

The worker never touches bpy: it only calls the engine and puts messages on its queue.
The main thread drains the queue (`drain`, from a bpy.app.timers callback in the UI) and
does every bpy call itself; background mode runs the work on the calling thread
(`run_sync`).

The engine's warnings for the user (UDEWarning: a prompt cut short) come back on the queue
too, like progress. They are caught by RELAY, one wrapper of warnings.showwarning put in
place from the main thread when the add-on is enabled and taken out when it is disabled:
it hands a UDEWarning raised on a thread that has asked for them (a Task, run_sync) to
that thread and passes everything else on to the hook that was there before, untouched.
No thread ever swaps the process's warning hooks while work runs.
"""

from __future__ import annotations

import queue
import threading
import traceback
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable

from .engine import UDEError, errors, is_cancelled_error


class TaskCancelled(Exception):
    """Raised inside the worker at the next progress report after Cancel."""


@dataclass
class Message:
    kind: str  # "progress", "warning" (in error), "done", "error", "cancelled"
    stage: str = ""
    fraction: float = 0.0
    result: Any = None
    error: str = ""


class WarningRelay:
    """UDEWarnings raised on a thread with a sink go to that sink, as one line each."""

    _FILTER = ("always", None, errors.UDEWarning, None, 0)

    def __init__(self):
        self._sinks: dict[int, Callable[[str], None]] = {}
        self._previous = None
        self.installed = False

    def install(self) -> None:
        """From the main thread (register). Every UDEWarning is shown, not only the first
        from each place, so that the same long prompt warns on every Generate."""
        if self.installed:
            return
        self._previous = warnings.showwarning
        warnings.showwarning = self._show
        if self._FILTER not in warnings.filters:
            warnings.filterwarnings("always", category=errors.UDEWarning)
        self.installed = True

    def uninstall(self) -> None:
        """From the main thread (unregister). Put back what was there if nobody wrapped our
        hook since; otherwise ours stays in their chain as a plain pass-through."""
        if not self.installed:
            return
        if warnings.showwarning == self._show:
            warnings.showwarning = self._previous
        try:
            warnings.filters.remove(self._FILTER)
            warnings._filters_mutated()
        except (ValueError, AttributeError):
            pass
        self.installed = False
        self._sinks.clear()

    def _show(self, message, category, filename, lineno, file=None, line=None):
        sink = self._sinks.get(threading.get_ident()) if self.installed else None
        if sink is not None and issubclass(category, errors.UDEWarning):
            sink(" ".join(str(message).split()))
            return
        previous = self._previous
        if previous is None or previous == self._show:  # never ourselves: no loop
            previous = getattr(warnings, "_showwarning_orig", None)
        if previous is not None:
            previous(message, category, filename, lineno, file, line)

    @contextmanager
    def capture(self, sink: Callable[[str], None] | None):
        """UDEWarnings raised on this thread while inside go to sink (when installed)."""
        if sink is None:
            yield
            return
        ident = threading.get_ident()
        self._sinks[ident] = sink
        try:
            yield
        finally:
            self._sinks.pop(ident, None)


RELAY = WarningRelay()


Work = Callable[[Callable[[str, float], None], Callable[[], bool]], Any]


def one_line(exc: BaseException) -> str:
    """A readable single line for any exception: UDEError as is, anything else named."""
    text = " ".join(str(exc).split())
    if isinstance(exc, UDEError):
        return text or "invalid input"
    if isinstance(exc, MemoryError):
        return "out of memory: try a shorter motion or fewer variations"
    return f"internal error ({type(exc).__name__}: {text})" if text else f"internal error ({type(exc).__name__})"


class Task:
    """One piece of work: `work(progress, cancelled)` run in a daemon thread."""

    def __init__(self, work: Work, name: str = "UDE"):
        self._work = work
        self._cancel = threading.Event()
        self.queue: queue.Queue[Message] = queue.Queue()
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> "Task":
        self.thread.start()
        return self

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def _progress(self, stage: str, fraction: float) -> None:
        if self._cancel.is_set():
            raise TaskCancelled()
        self.queue.put(Message("progress", stage=str(stage), fraction=min(max(float(fraction), 0.0), 1.0)))

    def _warn(self, line: str) -> None:
        self.queue.put(Message("warning", error=line))

    def stop(self, timeout: float = 2.0) -> bool:
        """Cancel and wait up to `timeout` s for the thread to end; True when it has."""
        self.cancel()
        if self.thread.is_alive() and self.thread is not threading.current_thread():
            self.thread.join(timeout)
        return not self.thread.is_alive()

    def _run(self) -> None:
        try:
            with RELAY.capture(self._warn):
                result = self._work(self._progress, self._cancel.is_set)
            if self._cancel.is_set():
                raise TaskCancelled()
            self.queue.put(Message("done", result=result))
        except BaseException as e:  # noqa: BLE001 - every failure must reach the UI as a line
            if isinstance(e, TaskCancelled) or is_cancelled_error(e):
                self.queue.put(Message("cancelled"))
                return
            if not isinstance(e, UDEError):
                traceback.print_exc()
            self.queue.put(Message("error", error=one_line(e)))

    def poll(self) -> list[Message]:
        """Everything queued so far, without blocking."""
        out = []
        while True:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                return out

    def wait(self, timeout: float | None = None) -> list[Message]:
        self.thread.join(timeout)
        return self.poll()


def drain(task: Task | None, on_progress: Callable[[str, float], None], on_done: Callable[[Any], None],
          on_error: Callable[[str], None], on_cancelled: Callable[[], None], interval: float,
          on_warning: Callable[[str], None] | None = None) -> float | None:
    """One tick of a bpy.app.timers callback, on the main thread: take the task's messages
    until its queue is empty, each progress message to on_progress(stage, fraction), each
    warning to on_warning(line) (dropped without one); the
    first final one to on_done(result), on_error(line) or on_cancelled(), and then None,
    which ends the timer. Still running: `interval`, the seconds to the next tick. No task:
    None. A callback's exception propagates (the caller decides what the user sees)."""
    if task is None:
        return None
    for msg in task.poll():
        if msg.kind == "progress":
            on_progress(msg.stage, msg.fraction)
        elif msg.kind == "warning":
            if on_warning is not None:
                on_warning(msg.error)
        elif msg.kind == "done":
            on_done(msg.result)
            return None
        elif msg.kind == "error":
            on_error(msg.error)
            return None
        elif msg.kind == "cancelled":
            on_cancelled()
            return None
        else:
            raise ValueError(f"unknown worker message kind {msg.kind!r}")
    return interval


def run_sync(work: Work, progress: Callable[[str, float], None] | None = None,
             cancelled: Callable[[], bool] | None = None, warn: Callable[[str], None] | None = None) -> Any:
    """Background mode: the same work on the calling thread; exceptions propagate. The
    engine's UDEWarnings go to warn(line)."""
    with RELAY.capture(warn):
        return work(progress or (lambda stage, fraction: None), cancelled or (lambda: False))

"""Run engine work off Blender's main thread; hand results back through a queue. No bpy.

The worker never touches bpy: it only calls the engine and puts messages on its queue.
The main thread drains the queue (`drain`, from a bpy.app.timers callback in the UI) and
does every bpy call itself; background mode runs the work on the calling thread
(`run_sync`).
"""

from __future__ import annotations

import queue
import threading
import traceback
from dataclasses import dataclass
from typing import Any, Callable

from .engine import UDEError, is_cancelled_error


class TaskCancelled(Exception):
    """Raised inside the worker at the next progress report after Cancel."""


@dataclass
class Message:
    kind: str  # "progress", "done", "error", "cancelled"
    stage: str = ""
    fraction: float = 0.0
    result: Any = None
    error: str = ""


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

    def _run(self) -> None:
        try:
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
          on_error: Callable[[str], None], on_cancelled: Callable[[], None], interval: float) -> float | None:
    """One tick of a bpy.app.timers callback, on the main thread: take the task's messages
    until its queue is empty, each progress message to on_progress(stage, fraction); the
    first final one to on_done(result), on_error(line) or on_cancelled(), and then None,
    which ends the timer. Still running: `interval`, the seconds to the next tick. No task:
    None. A callback's exception propagates (the caller decides what the user sees)."""
    if task is None:
        return None
    for msg in task.poll():
        if msg.kind == "progress":
            on_progress(msg.stage, msg.fraction)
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
             cancelled: Callable[[], bool] | None = None) -> Any:
    """Background mode: the same work on the calling thread; exceptions propagate."""
    return work(progress or (lambda stage, fraction: None), cancelled or (lambda: False))

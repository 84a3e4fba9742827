"""The process's GL thread: the one thread where the embedded renderer's EGL context is current, for good.

EGL has one current context per thread, and habitat-sim renders with whatever context is current in its thread
(it makes its own current once, when its renderer starts). Both libraries also get the same EGLDisplay for
Mesa's one device, and closing a habitat-sim Simulator calls ``eglTerminate`` on it, which destroys every
context on that display that is not current somewhere. The embedded renderer therefore creates its moderngl
context in a thread of its own and runs every GL call there (:meth:`GLThread.call`): it never touches the
calling thread's current context, and, being current in that thread, it outlives habitat-sim's terminate.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable
from typing import Any, Optional


class GLThread:
    """A daemon thread that owns a moderngl EGL context and runs submitted functions on it, one at a time."""

    def __init__(self, create_context: Callable[[], Any]) -> None:
        self._jobs: queue.Queue = queue.Queue()
        self._results: queue.Queue = queue.Queue()
        self._lock = threading.Lock()  # one caller at a time: results come back in order
        self._thread = threading.Thread(target=self._run, args=(create_context,), name="cm2-gl", daemon=True)
        self._thread.start()
        ok, value = self._results.get()
        if not ok:
            raise value
        self.ctx = value

    def _run(self, create_context: Callable[[], Any]) -> None:
        try:
            ctx = create_context()
        except BaseException as e:  # handed to the creating thread
            self._results.put((False, e))
            return
        self._results.put((True, ctx))
        while True:
            fn, args = self._jobs.get()
            try:
                self._results.put((True, fn(*args)))
            except BaseException as e:  # re-raised in the caller
                self._results.put((False, e))

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` run in the GL thread; its result, or its exception raised here."""
        if threading.current_thread() is self._thread:
            return fn(*args)
        with self._lock:
            self._jobs.put((fn, args))
            ok, value = self._results.get()
        if not ok:
            raise value
        return value


_THREAD: Optional[GLThread] = None
_PID: Optional[int] = None


def gl_thread(create_context: Callable[[], Any]) -> GLThread:
    """This process's GL thread (started on first use; a child process after a fork starts its own)."""
    global _THREAD, _PID
    if _THREAD is None or _PID != os.getpid():
        _THREAD = GLThread(create_context)
        _PID = os.getpid()
    return _THREAD

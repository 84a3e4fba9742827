"""The calling thread's current EGL context, saved and put back around the creation of another one.

EGL has one current context per thread, and habitat-sim renders with whatever context is current (it makes
its own current once, when its renderer starts). moderngl's ``create_standalone_context`` makes the new
context current and forgets the previous one, after which habitat-sim draws into the wrong context
(``RenderTarget.cpp: framebuffer_.checkStatus(...) == Complete failed``). :func:`preserved` saves the
current context before and restores it after; :func:`using` makes a context current for a block and puts
back whichever other context was current before (nesting is free). moderngl's own ``with ctx:`` is not used:
it keeps a single saved slot, so a nested block restores the wrong context.
"""

from __future__ import annotations

import ctypes
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Optional

EGL_DRAW = 0x3059
EGL_READ = 0x305A

_LIB: Optional[ctypes.CDLL] = None


def _egl() -> Optional[ctypes.CDLL]:
    global _LIB
    if _LIB is None:
        try:
            lib = ctypes.CDLL("libEGL.so.1")
        except OSError:
            return None
        for name in ("eglGetCurrentDisplay", "eglGetCurrentContext"):
            getattr(lib, name).restype = ctypes.c_void_p
        lib.eglGetCurrentSurface.restype = ctypes.c_void_p
        lib.eglGetCurrentSurface.argtypes = [ctypes.c_int32]
        lib.eglMakeCurrent.restype = ctypes.c_uint32
        lib.eglMakeCurrent.argtypes = [ctypes.c_void_p] * 4
        _LIB = lib
    return _LIB


def current() -> Optional[tuple[int, int, int, int]]:
    """(display, draw surface, read surface, context) current in this thread, or None when there is none."""
    lib = _egl()
    if lib is None or not lib.eglGetCurrentContext():
        return None
    return (
        lib.eglGetCurrentDisplay(),
        lib.eglGetCurrentSurface(EGL_DRAW),
        lib.eglGetCurrentSurface(EGL_READ),
        lib.eglGetCurrentContext(),
    )


def make_current(state: tuple[int, int, int, int]) -> bool:
    lib = _egl()
    return bool(lib is not None and lib.eglMakeCurrent(*state))


@contextmanager
def using(state: Optional[tuple[int, int, int, int]]) -> Iterator[None]:
    """Make ``state`` current for the block; afterwards restore the context that was current before, if it
    was another one (when none was, ``state`` stays current: the next block costs nothing)."""
    if state is None:  # no EGL library: nothing to switch
        yield
        return
    before = current()
    if before != state and not make_current(state):
        raise RuntimeError("could not make the renderer's EGL context current (eglMakeCurrent failed)")
    try:
        yield
    finally:
        if before is not None and before != state:
            make_current(before)


@contextmanager
def preserved() -> Iterator[None]:
    """Run the block, then make the context that was current before it current again (if there was one)."""
    before = current()
    try:
        yield
    finally:
        if before is not None and current() != before and not make_current(before):
            raise RuntimeError(
                "could not restore the EGL context that was current before (eglMakeCurrent failed)"
            )

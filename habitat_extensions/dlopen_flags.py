"""Keep habitat-sim's ``RTLD_GLOBAL`` from leaking into every later import (it kills Mesa's llvmpipe).

``corrade/__init__.py`` (imported by ``magnum``, imported by ``habitat_sim``) calls
``sys.setdlopenflags(sys.getdlopenflags() | RTLD_GLOBAL)`` so that its statically linked modules share one copy
of their globals, and never restores the flags. Every extension module imported afterwards is then loaded into
the process's global symbol scope. One of them is ``triton/_C/libtriton.so`` (imported through
``torchvision.ops`` -> ``torch._dynamo`` -> ``torch.utils._triton``), which carries a statically linked LLVM and
exports its symbols. When Mesa later loads its own ``libLLVM-15.so`` for llvmpipe (the first EGL context,
ours or habitat-sim's), that library's ``cl::opt`` constructors bind to triton's copy, register the same options
twice and abort the process: ``LLVM ERROR: Option 'default' already exists!``.

:func:`install` (called at interpreter start by ``compat.install`` when habitat_sim is present) wraps the import
of ``corrade`` / ``magnum`` / ``habitat_sim``: the dlopen flags are put back to their previous value once the
outermost of these imports has finished. Their own extension modules (``_corrade``, ``_magnum``,
``habitat_sim_bindings``) are all loaded inside that import, so they still share their globals as intended.

The other order breaks too, habitat-sim or not: Mesa loads its DRI driver (and so ``libLLVM-15.so``) with
RTLD_GLOBAL, and a libtriton.so loaded after the first EGL context binds its LLVM to Mesa's and crashes
(segmentation fault in ``import triton``). :func:`preload_llvm_users` imports triton (where installed) before
that first context: the embedded renderer calls it, and so does the guard once habitat_sim is imported.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import sys
import types
from typing import Any

# Packages whose import may turn on RTLD_GLOBAL (corrade does; magnum and habitat_sim import it).
GUARDED_PACKAGES = ("corrade", "magnum", "habitat_sim")
# Extension modules with a statically linked, exported LLVM that must be loaded before Mesa's libLLVM.
LLVM_USERS = ("triton",)

_depth = 0
_saved_flags: int | None = None


def global_flag_set() -> bool:
    """True when extension modules imported now would be loaded with ``RTLD_GLOBAL``."""
    return bool(sys.getdlopenflags() & os.RTLD_GLOBAL)


class _FlagRestoringLoader(importlib.abc.Loader):
    """Runs the wrapped loader; the outermost guarded import restores the dlopen flags it started with."""

    def __init__(self, inner: importlib.abc.Loader) -> None:
        self.inner = inner

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType | None:
        return self.inner.create_module(spec)

    def exec_module(self, module: types.ModuleType) -> None:
        global _depth, _saved_flags
        if _depth == 0:
            _saved_flags = sys.getdlopenflags()
        _depth += 1
        try:
            self.inner.exec_module(module)
        finally:
            _depth -= 1
            if _depth == 0 and _saved_flags is not None:
                sys.setdlopenflags(_saved_flags)
                _saved_flags = None
                preload_llvm_users()  # before habitat-sim's renderer can load Mesa

    def __getattr__(self, name: str) -> Any:  # get_resource_reader, is_package, ... of the real loader
        return getattr(self.inner, name)


class DlopenFlagsGuard(importlib.abc.MetaPathFinder):
    """Finds the guarded packages with the other finders and wraps their loaders."""

    def find_spec(
        self, fullname: str, path: Any = None, target: Any = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in GUARDED_PACKAGES:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                if spec.loader is not None and not isinstance(spec.loader, _FlagRestoringLoader):
                    spec.loader = _FlagRestoringLoader(spec.loader)
                return spec
        return None


def preload_llvm_users() -> None:
    """Import the installed :data:`LLVM_USERS` now (with RTLD_GLOBAL off), so that Mesa's libLLVM, loaded
    later, cannot capture their LLVM symbols. Idempotent and cheap once done; failures are left to whoever
    imports them for real."""
    import importlib
    import importlib.util

    for name in LLVM_USERS:
        if name in sys.modules:
            continue
        try:
            if importlib.util.find_spec(name) is None:
                continue
            flags = sys.getdlopenflags()
            sys.setdlopenflags(flags & ~os.RTLD_GLOBAL)
            try:
                importlib.import_module(name)
            finally:
                sys.setdlopenflags(flags)
        except Exception:  # a broken optional package must not stop rendering
            continue


def install() -> bool:
    """Put the guard first on ``sys.meta_path`` (idempotent). Returns True if it is installed now.

    Too late for packages already imported: then the flags are restored right away, which protects every
    later import.
    """
    if any(isinstance(f, DlopenFlagsGuard) for f in sys.meta_path):
        return True
    if any(name in sys.modules for name in GUARDED_PACKAGES) and global_flag_set():
        sys.setdlopenflags(sys.getdlopenflags() & ~os.RTLD_GLOBAL)
    sys.meta_path.insert(0, DlopenFlagsGuard())
    return True

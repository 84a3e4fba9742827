"""Imports run one way: checked in a fresh interpreter, where ``sys.modules`` shows everything an import loaded.

- The task extensions (``habitat_extensions.task``) and the shared facts below them run on habitat-sim: importing
  every one of them loads no embedded-world module and no ``cm2_habitat`` module.
- ``habitat_extensions`` as a whole (its top, ``registration``, imports both sub-packages) loads no
  ``cm2_habitat`` module.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# Prints the modules it imported and every loaded module under a forbidden prefix, as JSON.
_PROBE = textwrap.dedent(
    """
    import importlib, json, pkgutil, sys

    import habitat_extensions
    import habitat_extensions.task

    forbidden = tuple(sys.argv[1].split(","))
    if sys.argv[2] == "task":
        # Every shared module (below both sub-packages) and every module of the task extensions.
        names = [
            f"habitat_extensions.{m.name}"
            for m in pkgutil.iter_modules(habitat_extensions.__path__)
            if m.name not in ("embedded", "task", "registration")
        ]
        names += [
            m.name for m in pkgutil.walk_packages(habitat_extensions.task.__path__, "habitat_extensions.task.")
        ]
    else:
        names = ["habitat_extensions.registration"]
    for name in names:
        importlib.import_module(name)
    if sys.argv[2] != "task":
        habitat_extensions.registration.register_all()
    loaded = sorted(m for m in sys.modules if m.startswith(forbidden))
    print(json.dumps({"imported": names, "forbidden_loaded": loaded}))
    """
)


def _probe(kind: str, forbidden: tuple[str, ...]) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, ",".join(forbidden), kind],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_task_extensions_load_neither_the_embedded_world_nor_cm2_habitat() -> None:
    found = _probe("task", ("habitat_extensions.embedded", "cm2_habitat"))
    imported = set(found["imported"])
    # The walk found the modules a habitat-sim user reuses (so an empty walk cannot pass).
    for name in ("sensors", "measures", "mapping", "poses", "gt_maps", "configs", "dataset", "follower"):
        assert f"habitat_extensions.task.{name}" in imported, name
    for name in ("conventions", "semantics", "io", "utils", "text"):
        assert f"habitat_extensions.{name}" in imported, name
    assert found["forbidden_loaded"] == [], (
        "a task-extension or shared module imports the embedded world or cm2_habitat: "
        f"{found['forbidden_loaded']}"
    )


def test_habitat_extensions_never_load_cm2_habitat() -> None:
    found = _probe("all", ("cm2_habitat",))
    assert found["forbidden_loaded"] == [], (
        f"habitat_extensions imports cm2_habitat: {found['forbidden_loaded']}"
    )

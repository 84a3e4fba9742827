"""The embedded world and habitat-sim in one process: habitat-sim's RTLD_GLOBAL must not abort Mesa's llvmpipe.

corrade (imported by habitat_sim) turns on RTLD_GLOBAL for every later import; triton's libtriton.so (pulled in
by torchvision.ops -> torch._dynamo) then exports its private LLVM globally and Mesa's libLLVM aborts with
"LLVM ERROR: Option 'default' already exists!" on the first EGL context (see habitat_extensions.dlopen_flags).
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

HAS_HABITAT_SIM = importlib.util.find_spec("habitat_sim") is not None
HAS_TRITON = importlib.util.find_spec("triton") is not None

FAKE_CORRADE = "import ctypes, sys\nsys.setdlopenflags(sys.getdlopenflags() | ctypes.RTLD_GLOBAL)\n"

PROBE_FLAGS = textwrap.dedent(
    """
    import json, os, sys
    from habitat_extensions.dlopen_flags import DlopenFlagsGuard
    if sys.argv[1] == "unguarded":
        sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, DlopenFlagsGuard)]
    before = sys.getdlopenflags()
    import corrade
    print(json.dumps({"before_global": bool(before & os.RTLD_GLOBAL),
                      "after_global": bool(sys.getdlopenflags() & os.RTLD_GLOBAL),
                      "guarded": any(isinstance(f, DlopenFlagsGuard) for f in sys.meta_path)}))
    """
)

# habitat_sim first, then what pulls in triton, then the embedded renderer's first EGL context.
PROBE_RENDER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from habitat_extensions.dlopen_flags import DlopenFlagsGuard
    if sys.argv[1] == "unguarded":
        sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, DlopenFlagsGuard)]
    import habitat_sim  # noqa: F401
    import torchvision.ops  # noqa: F401  (torch._dynamo -> import triton, where it is installed)
    from habitat_extensions.embedded.worlds.house import generate_house
    from habitat_extensions.embedded.worlds.mesh import house_mesh
    from habitat_extensions.embedded.worlds.renderer import Renderer
    house = generate_house(3, min_rooms=3, max_rooms=4)
    renderer = Renderer()
    renderer.set_mesh(house_mesh(house))
    _, depth, ids = renderer.render(np.array([0.0, 1.25, 0.0]), np.eye(3), 32, 32, 90.0)
    print("RENDERED", float((depth > 0).mean()), int(ids.max()), "triton" in sys.modules)
    """
)


def _run(code: str, *args: str, extra_path: str | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if extra_path:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (extra_path, env.get("PYTHONPATH", "")) if p)
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=300, cwd="/"
    )


def test_guard_puts_the_dlopen_flags_back_after_corrade(tmp_path: Path) -> None:
    """A corrade that turns RTLD_GLOBAL on (as the real one does) leaves it off once imported; without the
    guard it stays on."""
    import json

    (tmp_path / "corrade").mkdir()
    (tmp_path / "corrade" / "__init__.py").write_text(FAKE_CORRADE)
    runs = {}
    for mode in ("guarded", "unguarded"):
        out = _run(PROBE_FLAGS, mode, extra_path=str(tmp_path))
        assert out.returncode == 0, out.stderr[-3000:]
        runs[mode] = json.loads(out.stdout.strip().splitlines()[-1])
    assert runs["guarded"] == {"before_global": False, "after_global": False, "guarded": True}
    assert runs["unguarded"] == {"before_global": False, "after_global": True, "guarded": False}


@pytest.mark.skipif(not HAS_HABITAT_SIM, reason="habitat_sim is not installed: nothing to coexist with")
def test_embedded_renderer_works_after_habitat_sim_and_triton() -> None:
    out = _run(PROBE_RENDER, "guarded")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "LLVM ERROR" not in out.stderr
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("RENDERED"))
    _, covered, max_id, triton_loaded = line.split()
    assert float(covered) == 1.0 and int(max_id) > 0  # a closed house: every pixel sees geometry
    assert triton_loaded == str(HAS_TRITON)


@pytest.mark.skipif(not HAS_HABITAT_SIM, reason="habitat_sim is not installed: nothing to coexist with")
@pytest.mark.skipif(not HAS_TRITON, reason="triton is not installed: the second LLVM is never loaded")
def test_without_the_guard_the_same_process_aborts() -> None:
    """The control: the abort the guard prevents is real in this environment."""
    out = _run(PROBE_RENDER, "unguarded")
    assert out.returncode != 0
    assert "LLVM ERROR: Option 'default' already exists!" in out.stderr


@pytest.mark.skipif(not HAS_HABITAT_SIM, reason="habitat_sim is not installed: nothing to coexist with")
def test_both_renderers_take_turns_in_one_process(tmp_path: Path) -> None:
    """In this (pytest's) process: the embedded renderer, then habitat-sim's, alternately, then habitat-sim closes
    (terminating the EGL display both share) and the embedded renderer still draws the same frame."""
    import habitat_sim
    import magnum as mn
    import numpy as np

    from habitat_extensions.embedded.habitat_sim_export import export_house
    from habitat_extensions.embedded.worlds.house import generate_house
    from habitat_extensions.embedded.worlds.mesh import house_mesh
    from habitat_extensions.embedded.worlds.renderer import Renderer

    house = generate_house(3, min_rooms=3, max_rooms=4)
    eye = np.array([0.0, 1.25, 0.0])
    renderer = Renderer()
    renderer.set_mesh(house_mesh(house))
    first = renderer.render(eye, np.eye(3), 32, 32, 90.0)[1]
    backend = habitat_sim.SimulatorConfiguration()
    backend.scene_id = str(export_house(house, tmp_path, navmesh=False).glb)
    backend.gpu_device_id = -1
    spec = habitat_sim.CameraSensorSpec()
    spec.uuid, spec.sensor_type, spec.resolution = "depth", habitat_sim.SensorType.DEPTH, [32, 32]
    spec.position = mn.Vector3(0.0, 1.25, 0.0)
    agent = habitat_sim.agent.AgentConfiguration()
    agent.sensor_specifications = [spec]
    sim = habitat_sim.Simulator(habitat_sim.Configuration(backend, [agent]))
    try:
        state = habitat_sim.AgentState()
        state.position = np.zeros(3, dtype=np.float32)
        sim.get_agent(0).set_state(state, reset_sensors=True)
        for _ in range(2):
            theirs = sim.get_sensor_observations()["depth"]
            ours = renderer.render(eye, np.eye(3), 32, 32, 90.0)[1]
            assert (np.abs(theirs - ours) < 0.02).mean() >= 0.99  # the same house, each in its own context
    finally:
        sim.close()
    assert np.array_equal(renderer.render(eye, np.eye(3), 32, 32, 90.0)[1], first)
    renderer.close()


PROBE_MESA_FIRST = textwrap.dedent(
    """
    import sys
    if sys.argv[1] == "renderer":
        from habitat_extensions.embedded.worlds.renderer import get_context
        get_context()  # preloads triton, then Mesa (RTLD_GLOBAL libLLVM)
    else:
        import moderngl
        moderngl.create_standalone_context(backend="egl")
    import torchvision.ops  # noqa: F401  (-> triton)
    print("IMPORTED", "triton" in sys.modules)
    """
)


@pytest.mark.skipif(not HAS_TRITON, reason="triton is not installed: no LLVM to load after Mesa's")
def test_triton_after_the_first_egl_context_is_safe() -> None:
    """Mesa loads its libLLVM with RTLD_GLOBAL: a triton imported after a bare EGL context crashes (the control);
    after the embedded renderer's context (which loads triton first) it imports fine. With or without habitat-sim."""
    ours = _run(PROBE_MESA_FIRST, "renderer")
    assert ours.returncode == 0, ours.stderr[-3000:]
    assert "IMPORTED True" in ours.stdout
    bare = _run(PROBE_MESA_FIRST, "bare")
    assert bare.returncode != 0  # -11: segmentation fault inside libtriton's LLVM initialisers

"""The habitat_sim shim: active without habitat_sim, absent (and never shadowing) with it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from habitat_extensions.compat import habitat_sim_available

HAS_HABITAT_SIM = habitat_sim_available()

PROBE_WITHOUT_SIM = textwrap.dedent(
    """
    import json, sys
    from habitat_extensions.compat import HabitatSimAbsentFinder, STUB_MARKER
    import habitat, habitat_baselines
    from habitat_baselines.common.baseline_registry import baseline_registry
    import habitat.gym.gym_wrapper
    import habitat_baselines.rl.ppo.habitat_evaluator
    import habitat_baselines.rl.ddppo.policy.resnet_policy
    from habitat.tasks.rearrange.rearrange_sim import add_perf_timing_func
    from habitat.tasks.rearrange.rearrange_sensors import GfxReplayMeasure
    from habitat.tasks.nav.instance_image_nav_task import InstanceImageGoalSensor

    def f(x):
        return x + 1

    rearrange = sys.modules["habitat.tasks.rearrange"]
    try:
        GfxReplayMeasure()
        constructed = True
    except ImportError as err:
        constructed = str(err)
    print(json.dumps({
        "finder": any(isinstance(m, HabitatSimAbsentFinder) for m in sys.meta_path),
        "stubbed": getattr(rearrange, STUB_MARKER, False),
        "decorated_is_same": add_perf_timing_func()(f) is f,
        "gfx_uuid": GfxReplayMeasure.cls_uuid,
        "iign_uuid": InstanceImageGoalSensor.cls_uuid,
        "constructed": constructed,
        "nav_task_registered": habitat.registry.get_task("VLN-v0") is not None,
    }))
    """
)

PROBE_WITH_FAKE_SIM = textwrap.dedent(
    """
    import json, sys
    import habitat_extensions.compat as compat
    installed = compat.install()
    try:
        import habitat.tasks.rearrange
        error = None
    except ImportError as err:  # the real module needs magnum, which the fake habitat_sim does not bring
        error = f"{type(err).__name__}: {err}"
    print(json.dumps({
        "install_returned": installed,
        "finder": any(isinstance(m, compat.HabitatSimAbsentFinder) for m in sys.meta_path),
        "error": error,
    }))
    """
)


def _run(code: str, extra_path: str | None = None) -> dict:
    env = dict(os.environ)
    if extra_path:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (extra_path, env.get("PYTHONPATH", "")) if p)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300, cwd="/"
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(HAS_HABITAT_SIM, reason="habitat_sim is installed: the shim steps aside, nothing to stub")
def test_habitat_imports_without_habitat_sim() -> None:
    result = _run(PROBE_WITHOUT_SIM)
    assert result["finder"] is True  # installed by the .pth at interpreter start
    assert result["stubbed"] is True
    assert result["decorated_is_same"] is True
    assert result["gfx_uuid"] == "gfx_replay_keyframes_string"
    assert result["iign_uuid"] == "instance_imagegoal"
    assert "needs habitat_sim" in result["constructed"]
    assert result["nav_task_registered"] is True


def test_real_habitat_sim_is_never_shadowed(tmp_path: Path) -> None:
    fake = tmp_path / "habitat_sim"
    fake.mkdir()
    (fake / "__init__.py").write_text("FAKE = True\n")
    result = _run(PROBE_WITH_FAKE_SIM, extra_path=str(tmp_path))
    assert result["install_returned"] is False
    assert result["finder"] is False
    # The real habitat.tasks.rearrange was imported and failed on its own imports: magnum where magnum is
    # absent, the fake habitat_sim's missing submodules where habitat-sim (and so magnum) is installed.
    assert result["error"] is not None
    assert ("habitat_sim" if HAS_HABITAT_SIM else "magnum") in result["error"]

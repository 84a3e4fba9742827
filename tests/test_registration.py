"""Self-registration: hydra finds our plugin under `python -m habitat_baselines.run` from any directory."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run_habitat_baselines(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "habitat_baselines.run", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
        env={**os.environ, "HYDRA_FULL_ERROR": "1"},
    )


def test_search_path_has_our_configs_and_habitats(tmp_path: Path) -> None:
    out = _run_habitat_baselines(["--config-name=cm2", "--info", "searchpath"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"file://{REPO / 'config'}" in out.stdout
    assert "pkg://habitat.config" in out.stdout
    assert out.stdout.count(f"file://{REPO / 'config'}") == 1


def test_our_config_composes_from_outside_the_repo(tmp_path: Path) -> None:
    out = _run_habitat_baselines(["--config-name=cm2", "--cfg", "job"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "trainer_name: cm2" in out.stdout
    assert "type: VLN-v0" in out.stdout


def test_plugin_registers_trainer() -> None:
    code = (
        "from hydra.core.config_search_path import ConfigSearchPath\n"
        "from hydra._internal.config_search_path_impl import ConfigSearchPathImpl\n"
        "from hydra_plugins.cm2_habitat_plugin import CM2HabitatSearchPathPlugin\n"
        "from habitat_baselines.common.baseline_registry import baseline_registry\n"
        "assert baseline_registry.get_trainer('cm2') is None\n"
        "CM2HabitatSearchPathPlugin().manipulate_search_path(ConfigSearchPathImpl())\n"
        "t = baseline_registry.get_trainer('cm2')\n"
        "print(t.__module__, t.__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd="/")
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["cm2_habitat.trainer", "CM2Trainer"]


@pytest.mark.parametrize("module", ["habitat_extensions", "habitat_extensions.compat"])
def test_habitat_extensions_never_imports_cm2_habitat(module: str) -> None:
    code = f"import sys, {module}; print(any(m.startswith('cm2_habitat') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"

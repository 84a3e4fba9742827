"""Every cm2 setting is range-checked at trainer start and keys the schema does not know are refused, also when
force-added with ``+cm2.``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cm2_habitat.config_checks import RANGES, check_cm2_config, schema_paths
from cm2_habitat.registration import compose_config

VARIANTS = ("cm2", "cm2_gt", "cm2_no_map_attn", "rgb_segmentation", "mp3d/cm2", "mp3d/cm2_gt")


@pytest.mark.parametrize("name", VARIANTS)
def test_shipped_configs_pass(name: str) -> None:
    check_cm2_config(compose_config(name).cm2)


def test_every_rule_names_a_setting_of_the_schema() -> None:
    assert set(RANGES) <= schema_paths()
    assert {"controller.tau", "controller.gamma", "model.map_size", "train.lr"} <= set(RANGES)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("cm2.controller.gamma=7", "cm2.controller.gamma must be in [0, 1], got 7.0"),
        ("cm2.controller.gamma=-3", "cm2.controller.gamma must be in [0, 1], got -3.0"),
        ("cm2.controller.tau=-1", "cm2.controller.tau must be > 0, got -1.0"),
        ("cm2.model.map_size=100", "cm2.model.map_size must be a positive multiple of 16, got 100"),
        (
            "cm2.train.precision=fp16",
            "cm2.train.precision must be one of ['auto', 'float32', 'bfloat16', 'float16']",
        ),
        (
            "cm2.model.num_heads=3",
            "cm2.model.feature_dim (128) must be a multiple of cm2.model.num_heads (3)",
        ),
        ("cm2.controller.local_policy=ddppo", "local_policy=ddppo needs cm2.controller.ddppo_checkpoint"),
        (
            "+cm2.controller.tauu=1",
            "cm2.controller.tauu is not a setting of cm2 (did you mean cm2.controller.tau?)",
        ),
        ("+cm2.extra=1", "cm2.extra is not a setting of cm2"),
    ],
)
def test_bad_settings_are_refused_with_the_key_and_value(override: str, message: str) -> None:
    with pytest.raises(ValueError) as err:
        check_cm2_config(compose_config("cm2", [override]).cm2)
    assert message in str(err.value)


def test_all_problems_are_listed_at_once() -> None:
    cfg = compose_config("cm2", ["cm2.controller.gamma=7", "cm2.controller.tau=0", "+cm2.eval.foo=1"])
    with pytest.raises(ValueError) as err:
        check_cm2_config(cfg.cm2)
    assert str(err.value).count("\n  ") == 3


def test_run_command_refuses_before_any_work(tmp_path: Path) -> None:
    cmd = [
        sys.executable,
        "-m",
        "habitat_baselines.run",
        "--config-name=cm2",
        "habitat_baselines.evaluate=True",
        "cm2.controller.gamma=7",
        "+cm2.controller.tauu=1",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert "cm2.controller.gamma must be in [0, 1], got 7.0" in out
    assert "did you mean cm2.controller.tau?" in out
    assert not (tmp_path / "data").exists()  # nothing was collected, trained or written

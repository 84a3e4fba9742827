"""The README's commands compose under hydra, and the relative links of the README and the docs resolve.

Every ``habitat_baselines.run`` command in a ``bash`` block of the README and of ``docs/`` (plain or under
``torchrun``) is composed as ``habitat_baselines.run`` composes it, with the trainer's range checks, and so are
the overrides the main job passes; one command also goes through the CLI's ``--cfg job``. The numbered MP3D steps
must write where their ``-> path`` comments say. A renamed config, key or output path fails here.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from cm2_habitat.config_checks import check_cm2_config
from cm2_habitat.main_job import BUDGETS, shipped_runs
from cm2_habitat.registration import compose_config

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
MARKDOWN = [README, REPO / "CONTRIBUTING.md", *sorted((REPO / "docs").glob("*.md"))]

FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*$", re.M)


def code_blocks(text: str, language: str) -> list[str]:
    return [body for lang, body in FENCE.findall(text) if lang == language]


def shell_commands(block: str) -> list[list[str]]:
    """The block's commands as argv lists (continuation lines joined, comments dropped)."""
    joined = re.sub(r"\\\n", " ", block)
    return [argv for line in joined.splitlines() if (argv := shlex.split(line, comments=True))]


def hydra_command(argv: list[str]) -> tuple[str, list[str]] | None:
    """``(config name, overrides)`` of a ``-m habitat_baselines.run`` command; None for any other command."""
    if "habitat_baselines.run" not in argv:
        return None
    at = argv.index("habitat_baselines.run")
    if at == 0 or argv[at - 1] != "-m":
        raise ValueError(f"{shlex.join(argv)}: habitat_baselines.run is not run with -m")
    name, overrides = None, []
    args = iter(argv[at + 1 :])
    for arg in args:
        if arg.startswith("--config-name="):
            name = arg.split("=", 1)[1]
        elif arg == "--config-name":
            name = next(args)
        elif arg in ("--cfg", "-c"):  # prints the config instead of running: composes all the same
            next(args)
        elif arg.startswith("-"):
            raise ValueError(f"{shlex.join(argv)}: unexpected option {arg}")
        else:
            overrides.append(arg)
    if name is None:
        raise ValueError(f"{shlex.join(argv)}: no --config-name")
    return name, overrides


def documented_commands(path: Path) -> list[tuple[str, list[str]]]:
    found = []
    for block in code_blocks(path.read_text(), "bash"):
        for argv in shell_commands(block):
            command = hydra_command(argv)
            if command is not None:
                found.append(command)
    return found


def main_job_commands() -> list[tuple[str, list[str]]]:
    """What ``cm2_habitat.main_job`` runs for each ``--train`` budget (the checkpoint path is filled in at run
    time), and the two evaluations of a shipped model."""
    commands = []
    for budget in BUDGETS.values():
        commands.append(("rgb_segmentation", budget["segmenter"]))
        commands.append(("cm2", budget["train"]))
        evaluate = ["habitat_baselines.evaluate=True", "habitat_baselines.eval_ckpt_path_dir=data/ckpt.1.pth"]
        commands.append(("cm2", evaluate + budget["eval"]))
    world, subsets, out = (
        Path("data/default_world"),
        Path("data/shipped_eval/subsets"),
        Path("data/shipped_eval/x"),
    )
    for overrides in shipped_runs(
        world, subsets, Path("models/cm2_gt/cm2_gt.pth"), out, out / "predictions.json"
    ):
        commands.append(("cm2_gt", overrides))
    return commands


def compose_checked(name: str, overrides: list[str]):
    cfg = compose_config(name, overrides)
    check_cm2_config(cfg.cm2)
    return cfg


README_COMMANDS = documented_commands(README)
DOC_COMMANDS = [c for path in MARKDOWN[1:] for c in documented_commands(path)]
ALL_COMMANDS = README_COMMANDS + DOC_COMMANDS + main_job_commands()


def test_the_readme_shows_the_commands_a_user_runs() -> None:
    # Guards the parser: a README whose blocks stopped parsing would otherwise pass every test below.
    names = [name for name, _ in README_COMMANDS]
    assert len(README_COMMANDS) >= 12
    assert {"mp3d/rgb_segmentation", "mp3d/cm2", "mp3d/cm2_gt", "cm2", "cm2_gt", "rgb_segmentation"} <= set(
        names
    )
    mp3d_stages = [o for name, over in README_COMMANDS if name == "mp3d/cm2" for o in over]
    assert {"cm2.stage=collect", "cm2.stage=train", "cm2.inference.enabled=True"} <= set(mp3d_stages)


@pytest.mark.parametrize(
    ("name", "overrides"), ALL_COMMANDS, ids=[" ".join([n, *o])[:90] for n, o in ALL_COMMANDS]
)
def test_documented_command_composes(name: str, overrides: list[str]) -> None:
    cfg = compose_checked(name, overrides)
    assert cfg.habitat_baselines.trainer_name == "cm2"
    for override in overrides:  # each value is where the command says (not silently dropped)
        key, _, value = override.partition("=")
        if key.startswith("+"):  # an added config group (+backend=habitat_sim), not a value
            continue
        node = cfg
        for part in key.split("."):
            node = node[part]
        assert str(node).replace(" ", "").strip("\"'") == value.strip("\"'"), override


def output_paths(cfg) -> set[str]:
    """What each stage writes, as the README names it (``<id>`` for a checkpoint number)."""
    c, hb = cfg.cm2, cfg.habitat_baselines
    return {
        c.segmenter.checkpoint,
        c.data.store_path,
        f"{hb.checkpoint_folder}/ckpt.<id>.pth",
        f"{c.eval.output_dir}/stats_ckpt<id>_{hb.eval.split}.json",
        c.inference.predictions_file.format(split=c.inference.split),
    }


def numbered_steps(text: str) -> list[tuple[str, list[str]]]:
    """``(output path, the step's first command)`` for every ``# N. ... -> path`` comment of a bash block."""
    steps = []
    for block in code_blocks(text, "bash"):
        lines = block.splitlines()
        for at, line in enumerate(lines):
            step = re.match(r"#\s*\d+\..*->\s*(\S+)\s*$", line)
            if step:
                command = next(c for c in shell_commands("\n".join(lines[at + 1 :])) if c)
                steps.append((step.group(1), command))
    return steps


def test_the_mp3d_steps_name_what_they_write() -> None:
    steps = numbered_steps(README.read_text())
    assert len(steps) == 5
    for path, argv in steps:
        command = hydra_command(argv)
        assert command is not None, argv
        assert path in output_paths(compose_checked(*command)), (path, command)


def test_the_readmes_mp3d_steps_are_the_rehearsed_commands() -> None:
    """Every command of the README's MP3D steps is one of docs/gpus.md's, which tests/test_mp3d_rehearsal.py runs
    in order on habitat-sim: the README shows nothing the rehearsal leaves out."""
    text = README.read_text()
    section = text[text.index("## Reproducing CM2 on R2R-CE") :]
    section = section[: section.index("\n## ", 1)]
    steps = [argv for block in code_blocks(section, "bash") for argv in shell_commands(block)]
    rehearsed = {tuple(a) for block in code_blocks((REPO / "docs" / "gpus.md").read_text(), "bash")
                 for a in shell_commands(block)}  # fmt: skip
    assert len(steps) >= 8
    assert [shlex.join(a) for a in steps if tuple(a) not in rehearsed] == []


def test_a_wrong_key_or_value_does_not_compose() -> None:
    # The control: what the tests above would catch.
    with pytest.raises(Exception, match="lrr"):
        compose_checked("cm2", ["cm2.train.lrr=1e-4"])
    with pytest.raises(Exception, match="nope"):
        compose_checked("mp3d/nope", [])
    with pytest.raises(ValueError, match=r"cm2\.stage"):
        compose_checked("mp3d/cm2", ["cm2.stage=evaluate"])
    with pytest.raises(ValueError, match="no --config-name"):
        hydra_command(shlex.split("python -m habitat_baselines.run cm2.stage=train"))


def test_shell_parsing_keeps_hydra_quotes() -> None:
    block = "torchrun --nproc_per_node=2 -m habitat_baselines.run --config-name=cm2 \\\n    'a.b=\"x/{split}\"'  # c\n"
    (argv,) = shell_commands(block)
    assert hydra_command(argv) == ("cm2", ['a.b="x/{split}"'])


def _cli(name: str, overrides: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    cmd = [sys.executable, "-m", "habitat_baselines.run", f"--config-name={name}", *overrides, "--cfg", "job"]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_the_cli_prints_a_readme_command_with_cfg_job() -> None:
    name, overrides = next((n, o) for n, o in README_COMMANDS if n == "mp3d/cm2" and "cm2.stage=train" in o)
    done = _cli(name, overrides)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "stage: train" in done.stdout and "R2R_VLNCE_v1-3_preprocessed" in done.stdout
    wrong = _cli(name, [*overrides, "cm2.train.lrr=1"])
    assert wrong.returncode != 0 and "lrr" in wrong.stderr


def test_the_python_requirement_is_the_same_everywhere() -> None:
    # pyproject's range, the set-up script's check and the README's install line name one version.
    required = re.findall(r'^requires-python = "(.*)"$', (REPO / "pyproject.toml").read_text(), re.M)
    assert required == [">=3.11,<3.12"]
    assert "sys.version_info[:2] == (3, 11)" in (REPO / "scripts/setup_env.sh").read_text()
    assert "Python 3.11 on Linux" in README.read_text()


# ---- links ---------------------------------------------------------------------------------------------


def heading_anchors(text: str) -> set[str]:
    """GitHub's anchors of a markdown file's headings (lower case, punctuation dropped, spaces -> hyphens)."""
    text = FENCE.sub("", text)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in HEADING.findall(text)}


def broken_links(path: Path, text: str | None = None) -> list[str]:
    """Relative links of a markdown file whose target (file, folder or heading) does not exist."""
    text = path.read_text() if text is None else text
    problems = []
    for target in LINK.findall(FENCE.sub("", text)):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            problems.append(f"{path.name}: {target} (no {dest})")
        elif anchor and dest.suffix == ".md" and anchor not in heading_anchors(dest.read_text()):
            problems.append(f"{path.name}: {target} (no heading #{anchor} in {dest.name})")
    return problems


@pytest.mark.parametrize("path", MARKDOWN, ids=[p.name for p in MARKDOWN])
def test_relative_links_resolve(path: Path) -> None:
    assert broken_links(path) == []


def test_the_link_check_finds_a_broken_link() -> None:
    # The control: a missing file and a missing heading are reported, a good link and a URL are not.
    text = "[a](docs/missing.md) [b](CONTRIBUTING.md#no-such-heading) [c](LICENSE) [d](https://x.org/y)"
    assert broken_links(README, text) == [
        f"README.md: docs/missing.md (no {REPO / 'docs/missing.md'})",
        "README.md: CONTRIBUTING.md#no-such-heading (no heading #no-such-heading in CONTRIBUTING.md)",
    ]
    assert "quick-start" in heading_anchors(README.read_text())

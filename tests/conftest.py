"""Shared fixtures: small generated houses on disk, a handmade corridor house, simulator configs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Optional

import pytest

from cm2_habitat.models.precision import bfloat16_is_fast
from habitat_extensions.embedded.worlds.house import generate_house
from habitat_extensions.embedded.worlds.model import FLOOR_THICKNESS, WALL_THICKNESS, House, Room, SceneObject
from habitat_extensions.embedded.worlds.scene_files import write_scene
from habitat_extensions.semantics import MPCAT40_ID


def skip_where_bf16_is_emulated(cost: str) -> pytest.MarkDecorator:
    """Skips a bf16 test on a CPU without AMX or AVX512-BF16, where it costs ``cost`` and
    ``cm2.train.precision=auto`` trains in fp32 anyway."""
    return pytest.mark.skipif(
        not bfloat16_is_fast("cpu"),
        reason=f"bf16 is emulated on this CPU (no AMX, no AVX512-BF16): {cost}, "
        "and cm2.train.precision=auto trains in fp32 on it",
    )


CORRIDOR_HALF_WIDTH = 1.0  # wall centre lines at x = +-1
CORRIDOR_HALF_LENGTH = 5.0  # wall centre lines at z = +-5
CORRIDOR_WALL_HEIGHT = 2.5


def corridor_house(obstacle: bool = False, scene_id: Optional[str] = None) -> House:
    """A 2 m x 10 m single room along z with known geometry (optionally a box blocking most of its width).

    Object ids: 1 floor, 2 wall -z (end wall), 3 wall +z, 4 wall -x, 5 wall +x, 6 ceiling, 7 obstacle.
    """
    w, ln, h, t = CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_LENGTH, CORRIDOR_WALL_HEIGHT, WALL_THICKNESS
    specs = [
        ("floor", ((-w, -FLOOR_THICKNESS, -ln), (w, 0.0, ln))),
        ("wall", ((-w - t / 2, 0.0, -ln - t / 2), (w + t / 2, h, -ln + t / 2))),
        ("wall", ((-w - t / 2, 0.0, ln - t / 2), (w + t / 2, h, ln + t / 2))),
        ("wall", ((-w - t / 2, 0.0, -ln + t / 2), (-w + t / 2, h, ln - t / 2))),
        ("wall", ((w - t / 2, 0.0, -ln + t / 2), (w + t / 2, h, ln - t / 2))),
        ("ceiling", ((-w, h, -ln), (w, h + FLOOR_THICKNESS, ln))),
    ]
    if obstacle:
        # Leaves a 0.5 m gap along the +x wall.
        specs.append(("cabinet", ((-w + t / 2, 0.0, -0.3), (w - t / 2 - 0.5, 1.0, 0.3))))
    objects = [
        SceneObject(i + 1, f"{cat}_{i}", cat, MPCAT40_ID[cat], "hallway_0", lo, hi)
        for i, (cat, (lo, hi)) in enumerate(specs)
    ]
    sid = scene_id or ("corridor_obstacle" if obstacle else "corridor")
    return House(sid, 0, [Room("hallway_0", "hallway", (-w, -ln), (w, ln))], objects, [], h, 0.0)


def generate_command(out: Path, scenes: int = 3, episodes_per_scene: int = 3, *extra: str) -> list[str]:
    """The dataset generator's command line, as a user runs it (``--no-progress``)."""
    return [sys.executable, "-m", "habitat_extensions.embedded.datasets.generate", "--out", str(out),
            "--scenes", str(scenes), "--episodes-per-scene", str(episodes_per_scene), "--no-progress",
            *extra]  # fmt: skip


def generate_world(out: Path, scenes: int = 3, episodes_per_scene: int = 3, timeout: int = 300) -> Path:
    """A generated world (:func:`generate_command`, run from ``out``'s parent); its stderr fails the test."""
    gen = subprocess.run(
        generate_command(out, scenes, episodes_per_scene),
        cwd=out.parent,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert gen.returncode == 0, gen.stderr[-3000:]
    return out


@pytest.fixture(scope="session")
def scenes_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scenes dir with two generated houses (seeds 1, 2) and the two corridor houses."""
    d = tmp_path_factory.mktemp("scenes")
    for seed in (1, 2):
        write_scene(generate_house(seed, min_rooms=4, max_rooms=7), d)
    write_scene(corridor_house(False), d)
    write_scene(corridor_house(True), d)
    return d


@pytest.fixture(scope="session")
def house_glbs(scenes_dir: Path) -> dict[str, Path]:
    return {p.stem: p for p in sorted(scenes_dir.glob("*/*.glb"))}


def pointnav_dataset(vln: dict, scene_id: str) -> object:
    """A PointNav dataset of one episode: a VLN episode's start and its goal (radius 0.2 m) in ``scene_id``."""
    from habitat.datasets.pointnav.pointnav_dataset import PointNavDatasetV1
    from habitat.tasks.nav.nav import NavigationEpisode, NavigationGoal

    dataset = PointNavDatasetV1()
    dataset.episodes = [
        NavigationEpisode(
            episode_id="0",
            scene_id=scene_id,
            start_position=vln["start_position"],
            start_rotation=vln["start_rotation"],
            goals=[NavigationGoal(position=vln["goals"][0]["position"], radius=0.2)],
        )
    ]
    return dataset


def make_habitat_config(
    scene: str, size: int = 64, semantic: bool = True, extra: tuple[str, ...] = ()
) -> object:
    """The stock VLN-CE benchmark config on CM2Embedded-v0 with RGB + depth (+ semantic) of ``size``."""
    from habitat.config.default import get_config

    s = "habitat.simulator.agents.main_agent.sim_sensors"
    overrides = [
        "habitat.simulator.type=CM2Embedded-v0",
        f"habitat.simulator.scene={scene}",
        f"{s}.rgb_sensor.width={size}",
        f"{s}.rgb_sensor.height={size}",
        f"{s}.depth_sensor.width={size}",
        f"{s}.depth_sensor.height={size}",
    ]
    if semantic:
        overrides += [
            f"+habitat/simulator/sim_sensors@{s}.semantic_sensor=semantic_sensor",
            f"{s}.semantic_sensor.width={size}",
            f"{s}.semantic_sensor.height={size}",
        ]
    return get_config("benchmark/nav/vln_r2r.yaml", overrides=[*overrides, *extra])


@pytest.fixture()
def make_sim():
    """Factory: ``make_sim(scene_path, size=64, ...) -> EmbeddedSimulator``; closes them after the test."""
    import habitat_extensions.embedded.simulator as simmod

    sims = []

    def _make(scene: Path | str, size: int = 64, semantic: bool = True, extra: tuple[str, ...] = ()):
        cfg = make_habitat_config(str(scene), size=size, semantic=semantic, extra=extra)
        sim = simmod.EmbeddedSimulator(config=cfg.habitat.simulator)
        sims.append(sim)
        return sim

    yield _make
    for sim in sims:
        sim.close()

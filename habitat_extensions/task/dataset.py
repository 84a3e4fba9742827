"""``CM2R2RVLN-v1``: habitat's ``R2RVLN-v1`` loader with errors that name the file and the episode.

Same format, same episodes, same scene-path resolution (it is a subclass and reuses ``from_json``); before
handing the data over it runs :func:`~habitat_extensions.task.dataset_checks.check_split_data`, so a
malformed file, a missing or unknown scene, a missing field or a start that is not navigable (on scenes a
registered pathfinder provider knows: the embedded houses once :mod:`habitat_extensions.embedded` is imported,
which :mod:`habitat_extensions.registration` does) fails at load time with ``<file>: episode <id>: <what>`` instead of a bare ``KeyError`` deep inside habitat or the
simulator. Select it with ``habitat.dataset.type=CM2R2RVLN-v1``.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Optional

from habitat.core.registry import registry
from habitat.datasets.vln.r2r_vln_dataset import VLNDatasetV1

from habitat_extensions.io import DatasetError, read_json_gz
from habitat_extensions.task.dataset_checks import check_split_data

if TYPE_CHECKING:
    from omegaconf import DictConfig

MAX_PROBLEMS_SHOWN = 10


@registry.register_dataset(name="CM2R2RVLN-v1")
class CheckedVLNDatasetV1(VLNDatasetV1):
    """R2RVLN-v1 that validates before loading (see the module docstring)."""

    def __init__(self, config: Optional[DictConfig] = None) -> None:
        self.episodes = []
        if config is None:
            return
        path = config.data_path.format(split=config.split)
        data = read_json_gz(path)
        problems = check_split_data(data, path, config.scenes_dir)
        if problems:
            shown = "\n  ".join(str(p) for p in problems[:MAX_PROBLEMS_SHOWN])
            more = len(problems) - MAX_PROBLEMS_SHOWN
            tail = f"\n  ... and {more} more" if more > 0 else ""
            first = problems[0]
            raise DatasetError(
                f"{len(problems)} problem(s) in the dataset:\n  {shown}{tail}",
                file=first.file,
                episode_id=first.episode_id,
            )
        # habitat's from_json takes a string; re-serialising costs little next to building the episodes.
        self.from_json(json.dumps(data), scenes_dir=config.scenes_dir)
        self.episodes = list(filter(self.build_content_scenes_filter(config), self.episodes))

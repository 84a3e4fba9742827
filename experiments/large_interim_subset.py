"""N val_unseen episodes of the large evaluation subset spread over its houses, and the same episodes with the
shuffled instructions (the no-language control), with their GT files, for ``python -m experiments.large_interim_eval``.

    python -m experiments.large_interim_subset EVAL_SUBSET_FOLDER OUT_FOLDER N
"""

from __future__ import annotations

import sys
from pathlib import Path

from habitat_extensions.io import read_json_gz
from habitat_extensions.task.episode_subsets import select_spread, write_split_subset


def main(subset: Path, out: Path, n: int, split: str = "val_unseen") -> None:
    source = subset / "subset" / split / f"{split}.json.gz"
    chosen = select_spread(read_json_gz(source)["episodes"], n)
    ids = [str(e["episode_id"]) for e in chosen]
    for kind in ("subset", "subset_shuffled"):  # the control keeps the subset's episodes
        folder = subset / kind / split
        write_split_subset(
            folder / f"{split}.json.gz", ids, out / kind, split, gt_path=folder / f"{split}_gt.json.gz"
        )
        print(f"{kind} {split}: {len(ids)} episodes in {len({e['scene_id'] for e in chosen})} houses")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]))

"""N val_unseen episodes of the large evaluation subset spread over its houses, and the same episodes with the
shuffled instructions (the no-language control), with their GT files, for ``python -m experiments.large_interim_eval``.

    python -m experiments.large_interim_subset EVAL_SUBSET_FOLDER OUT_FOLDER N
"""

from __future__ import annotations

import gzip
import json
import sys
from pathlib import Path

from experiments.cm2_runs import select_spread


def main(subset: Path, out: Path, n: int, split: str = "val_unseen") -> None:
    ids: set[str] = set()
    for kind in ("subset", "subset_shuffled"):  # the control keeps the subset's episodes
        folder = subset / kind / split
        with gzip.open(folder / f"{split}.json.gz", "rt") as f:
            data = json.load(f)
        with gzip.open(folder / f"{split}_gt.json.gz", "rt") as f:
            gt = json.load(f)
        if kind == "subset":
            ids = {str(e["episode_id"]) for e in select_spread(data["episodes"], n)}
        episodes = [e for e in data["episodes"] if str(e["episode_id"]) in ids]
        target = out / kind / split
        target.mkdir(parents=True, exist_ok=True)
        with gzip.open(target / f"{split}.json.gz", "wt") as f:
            json.dump({**data, "episodes": episodes}, f)
        with gzip.open(target / f"{split}_gt.json.gz", "wt") as f:
            json.dump({k: v for k, v in gt.items() if k in ids}, f)
        print(f"{kind} {split}: {len(episodes)} episodes in {len({e['scene_id'] for e in episodes})} houses")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]))

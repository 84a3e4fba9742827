"""A synthetic sample store (random maps and waypoints in the real layout) for tests and benchmarks that
exercise training without a simulator."""

from __future__ import annotations

import numpy as np

from cm2_habitat.configs import geometry_record
from habitat_extensions.conventions import NUM_WAYPOINTS, MapGeometry
from habitat_extensions.semantics import NUM_CM2_CLASSES

from .store import SampleStore


def write_synthetic_store(
    path: str,
    episodes: int = 4,
    steps: int = 6,
    map_size: int = 64,
    num_waypoints: int = NUM_WAYPOINTS,
    vocab_size: int = 1000,
    seed: int = 0,
) -> int:
    """Write ``episodes`` x ``steps`` samples; returns the number of samples. Deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    s = map_size
    items = []
    for e in range(episodes):
        n_tokens = int(rng.integers(8, 24))
        ids = rng.integers(1000, 1000 + vocab_size, n_tokens).astype(np.int64)
        ids[0], ids[-1] = 101, 102  # [CLS] ... [SEP]
        episode = {"instruction_ids": ids, "instruction_mask": np.ones(n_tokens, dtype=np.uint8)}
        samples = []
        for t in range(steps):
            occupancy = rng.integers(0, 3, (s, s))
            probs = np.eye(3, dtype=np.float32)[occupancy].transpose(2, 0, 1)
            rows = np.sort(rng.uniform(0, s, num_waypoints))[::-1]
            cols = rng.uniform(0, s, num_waypoints)
            visible = (rng.random(num_waypoints) < 0.8).astype(np.float32)
            traversed = (np.arange(num_waypoints) <= t).astype(np.float32)
            samples.append(
                {
                    "occupancy_input": (probs * 255).astype(np.uint8),
                    "semantic_projection": rng.integers(0, NUM_CM2_CLASSES, (s, s)).astype(np.uint8),
                    "gt_semantic": rng.integers(0, NUM_CM2_CLASSES, (s, s)).astype(np.uint8),
                    "gt_occupancy": occupancy.astype(np.uint8),
                    "waypoints": np.stack([rows, cols, visible, traversed], 1).astype(np.float32),
                    "relative_pose": np.array([0.1 * t, -0.2 * t, 0.05 * t], dtype=np.float32),
                }
            )
        items.append((f"synthetic{e:03d}", episode, samples, {"synthetic": True}))
    with SampleStore(path) as store:
        store.write_episodes(items)
        store.write_meta({"synthetic": True, "map_size": s, "geometry": geometry_record(MapGeometry(size=s))})
    return episodes * steps

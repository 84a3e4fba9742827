"""o_t and chi_hat by the two projection rules (``cm2.model.projection``: plugin | authors) on the same frames.

    python benchmarks/bench_projection.py [--split val_unseen] [--episodes 6] [--max-steps 100] [--data DIR]
                                          [--json benchmarks/results/projection.json]

Walks the reference paths of ``--episodes`` episodes of ``--split`` in a small generated world (3 houses x 4
episodes, or ``--data``'s world) once, keeping every frame (256 x 256 depth, per-pixel CM2 class ids of the semantic
camera, relative pose, ground-truth occupancy map), then maps the same frames by each rule, fresh maps per episode,
in this process on one thread (run it with OMP_NUM_THREADS=1). Per rule:

- observed cells: the fraction of the 192 x 192 egocentric o_t with evidence (plugin: not void; authors: not the
  uniform prior), the mean over steps, and after each episode's first frame alone;
- far pixels: the share of the frames' depth readings beyond 3 m (what the authors' range drops);
- o_t agreement: on observed cells, how often o_t's most probable class (occupied / free) is the ground-truth map's;
- chi_hat cells: the fraction of the egocentric map that the frame's kept points fall in;
- ms per step: ground projection + global-map update + egocentric crop (o_t), and chi_hat from the frame's class ids
  (labels of the semantic camera stand in for the segmenter's, whose network costs the same under either rule);
- stored bytes of a sample's chi_hat (uint8, zlib level 3 as the sample store; ids vs 27 histograms).

Prints a table and writes the JSON atomically.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

from bench_common import ROOT, load_average, prepare_world

RULES = ("plugin", "authors")


def record_frames(
    cwd: Path, split: str, episodes: int, max_steps: int
) -> tuple[Any, list[list[dict[str, Any]]]]:
    """The depth camera and every frame of the first ``episodes`` episodes of ``split`` along their reference
    actions."""
    import os

    import numpy as np

    from cm2_habitat.data.collect import collection_config
    from cm2_habitat.data.ground_truth import load_gt_actions, reference_action
    from cm2_habitat.envs import make_cm2_env
    from cm2_habitat.observations import DEPTH, GT_OCCUPANCY_MAP, RELATIVE_POSE, SEMANTIC_FRAME, camera_of
    from cm2_habitat.registration import compose_config

    os.chdir(cwd)
    cfg = compose_config(
        "cm2",
        [
            "cm2.segmenter.use_gt_semantics=True",
            "cm2.model.projection=plugin",
            f"cm2.data.split={split}",
        ],
    )
    env = make_cm2_env(collection_config(cfg))
    env.enable_semantic_frames()
    habitat_env = env.habitat_env
    gt = load_gt_actions(cfg, split)
    out: list[list[dict[str, Any]]] = []
    try:
        for _ in range(episodes):
            obs = env.reset()
            episode, frames, t = habitat_env.current_episode, [], 0
            while True:
                frames.append(
                    {
                        "depth": np.array(obs[DEPTH]),
                        "labels": np.array(obs[SEMANTIC_FRAME]),
                        "pose": np.array(obs[RELATIVE_POSE]),
                        "gt_occupancy": np.array(obs[GT_OCCUPANCY_MAP]),
                    }
                )
                if habitat_env.episode_over or t + 1 >= max_steps:
                    break
                obs = env.step(reference_action(gt[str(episode.episode_id)], t, max_steps))[0]
                t += 1
            out.append(frames)
    finally:
        env.close()
    return camera_of(cfg), out


def measure(rule: str, episodes: list[list[dict[str, Any]]], camera: Any) -> dict[str, Any]:
    import numpy as np
    import torch

    from cm2_habitat.observations import ObservationMapper, authors_chi_hat, quantize
    from habitat_extensions.conventions import DEFAULT_MAP, Occupancy
    from habitat_extensions.semantics import CM2_CLASS_ID, NUM_CM2_CLASSES
    from habitat_extensions.task.mapping import observed_cells

    mapper = ObservationMapper(
        1, camera, DEFAULT_MAP, None, None, torch.device("cpu"), semantic_projection=False, projection=rule
    )
    uniform = quantize(torch.tensor(1.0 / NUM_CM2_CLASSES))  # chi_hat of a cell without points
    o_ms, chi_ms, observed, first, agree, chi_cells, chi_bytes = [], [], [], [], [], [], []
    for frames in episodes:
        for t, frame in enumerate(frames):
            obs = {
                "depth": torch.from_numpy(frame["depth"]).unsqueeze(0),
                "relative_pose": torch.from_numpy(frame["pose"]).unsqueeze(0),
            }
            start = time.perf_counter()
            occupancy = mapper.step(obs, torch.tensor([t == 0]))["occupancy_input"][0].float() / 255.0
            o_ms.append((time.perf_counter() - start) * 1000)
            depth = obs["depth"].permute(0, 3, 1, 2)
            labels = torch.from_numpy(frame["labels"].astype(np.int64)).reshape(1, *frame["labels"].shape[:2])
            start = time.perf_counter()
            points = mapper.projector.points(depth)
            if rule == "authors":
                chi = authors_chi_hat(mapper.projector, labels, points)
            else:
                chi = mapper.projector.project_labels(
                    labels, NUM_CM2_CLASSES, points, free_class=CM2_CLASS_ID["free-space"]
                ).ids
            chi_ms.append((time.perf_counter() - start) * 1000)
            if rule == "authors":
                cells = (chi[0] != uniform).any(0)
            else:
                cells = chi[0] > 0
            chi_cells.append(float(cells.float().mean()))
            chi_bytes.append(len(zlib.compress(chi[0].numpy().tobytes(), 3)))
            has_evidence = observed_cells(occupancy, rule)
            observed.append(float(has_evidence.float().mean()))
            if t == 0:
                first.append(observed[-1])
            gt = torch.from_numpy(frame["gt_occupancy"].astype(np.int64))
            known = has_evidence & (gt != int(Occupancy.VOID))
            if known.any():
                mine = torch.where(occupancy[1] > occupancy[2], int(Occupancy.OCCUPIED), int(Occupancy.FREE))
                agree.append(float((mine == gt)[known].float().mean()))
    return {
        "steps": len(o_ms),
        "observed_cell_fraction": statistics.fmean(observed),
        "observed_cell_fraction_first_frame": statistics.fmean(first),
        "o_t_agreement_with_gt": statistics.fmean(agree) if agree else float("nan"),
        "chi_hat_cell_fraction": statistics.fmean(chi_cells),
        "o_t_ms_per_step": statistics.median(o_ms),
        "chi_hat_ms_per_step": statistics.median(chi_ms),
        "chi_hat_stored_bytes": statistics.fmean(chi_bytes),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--max-steps", type=int, default=100, help="frames per episode at most")
    parser.add_argument(
        "--data", type=Path, help="a generated world (default: generate 3 houses x 4 episodes)"
    )
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "projection.json")
    args = parser.parse_args(argv)

    import torch

    from cm2_habitat.registration import register_all
    from habitat_extensions.utils import atomic_write_json

    register_all()
    result: dict[str, Any] = {
        "load_before": load_average(),
        "torch_threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
    }
    with tempfile.TemporaryDirectory(prefix="cm2_projection_bench_") as tmp:
        cwd = prepare_world(Path(tmp), args.data, 3, 4)
        camera, episodes = record_frames(cwd, args.split, args.episodes, args.max_steps)
    result.update(split=args.split, episodes=len(episodes))
    metres = torch.cat(
        [camera.metric_depth(torch.from_numpy(f["depth"])).flatten() for e in episodes for f in e]
    )
    valid = metres[(metres > 1e-3) & (metres < camera.max_depth * (1 - 1e-4))]
    result["depth_pixels_beyond_3m"] = float((valid > 3.0).float().mean())
    result["rules"] = {rule: measure(rule, episodes, camera) for rule in RULES}
    result["load_after"] = load_average()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, result, sort_keys=True)

    steps = result["rules"]["plugin"]["steps"]
    print(
        f"{len(episodes)} {args.split} episodes, {steps} frames, {result['torch_threads']} thread(s); "
        f"{100 * result['depth_pixels_beyond_3m']:.1f} % of the depth readings beyond 3 m"
    )
    print(
        "| rule | observed cells of o_t (first frame) | o_t = GT on observed | chi_hat cells | o_t ms/step "
        "| chi_hat ms/step | chi_hat bytes stored |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for rule, r in result["rules"].items():
        print(
            f"| {rule} | {100 * r['observed_cell_fraction']:.1f} % "
            f"({100 * r['observed_cell_fraction_first_frame']:.1f} %) | {100 * r['o_t_agreement_with_gt']:.1f} % | "
            f"{100 * r['chi_hat_cell_fraction']:.1f} % | {r['o_t_ms_per_step']:.2f} | "
            f"{r['chi_hat_ms_per_step']:.2f} | {r['chi_hat_stored_bytes']:,.0f} |"
        )
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

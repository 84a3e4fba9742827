"""experiments.map_intervals: Table 3's pooled metrics, and intervals that resample episodes."""

from __future__ import annotations

import pytest
import torch

from cm2_habitat.models import ConfusionMatrix
from experiments.map_intervals import EpisodeMapCounts, map_intervals, paired_map_difference


def episode_counts(seed: int, samples: int = 3, classes: int = 5, accuracy: float = 0.7) -> EpisodeMapCounts:
    """An episode's counts from ``samples`` random 16 x 16 maps whose prediction is right on ~``accuracy``."""
    g = torch.Generator().manual_seed(seed)
    counts = EpisodeMapCounts(classes)
    for _ in range(samples):
        target = torch.randint(0, classes, (16, 16), generator=g)
        wrong = torch.rand(16, 16, generator=g) > accuracy
        prediction = torch.where(wrong, torch.randint(0, classes, (16, 16), generator=g), target)
        counts.add_map(torch.nn.functional.one_hot(prediction, classes).permute(2, 0, 1).float(), target)
        counts.add_waypoints(torch.rand(1, 10, generator=g) < accuracy, torch.ones(1, 10, dtype=torch.bool))
    return counts


def test_the_pooled_metrics_are_table_3s_and_a_shared_row_differs_by_nothing() -> None:
    g = torch.Generator().manual_seed(1)
    logits, target = torch.randn(4, 5, 16, 16, generator=g), torch.randint(0, 5, (4, 16, 16), generator=g)
    target[0, :2] = -1  # outside the classes: counted by neither
    pooled, by_episode = ConfusionMatrix(5), {}
    for b in range(4):
        pooled.update(logits[b : b + 1], target[b : b + 1])
        by_episode.setdefault(f"e{b // 2}", EpisodeMapCounts(5)).add_map(logits[b], target[b])
    expected = pooled.compute()
    per_episode = {k: {**c.to_dict(True), "pcw_correct": 3, "pcw_counted": 4} for k, c in by_episode.items()}
    got = map_intervals(per_episode)
    assert got["IoU"]["value"] == pytest.approx(float(expected["mean_iou"]), abs=1e-12)
    assert got["F1"]["value"] == pytest.approx(float(expected["mean_f1"]), abs=1e-12)
    assert got["PCW"]["value"] == 0.75 and got["PCW"]["ci95"] == [0.75, 0.75]
    same = paired_map_difference(per_episode, per_episode)
    assert all(d["difference"] == 0 and d["ci95"] == [0.0, 0.0] for d in same.values())
    assert list(same) == ["IoU", "F1", "PCW"]


def test_a_better_map_is_told_apart_and_pcw_only_rows_have_pcw_alone() -> None:
    better = {f"e{i}": episode_counts(i, accuracy=0.8).to_dict(True) for i in range(40)}
    worse = {f"e{i}": episode_counts(i, accuracy=0.6).to_dict(True) for i in range(40)}
    paired = paired_map_difference(better, worse)
    for metric in ("IoU", "F1", "PCW"):
        low, high = paired[metric]["ci95"]
        assert 0 < low <= paired[metric]["difference"] <= high, metric
        assert paired[metric]["episodes"] == 40
    alone = map_intervals(worse)["IoU"]
    assert alone["ci95"][0] < alone["value"] < alone["ci95"][1]  # 40 episodes: an interval of some width
    # A CM2-GT row scores waypoints only: no map counts, so no IoU / F1.
    waypoints_only = {
        k: {"pcw_correct": v["pcw_correct"], "pcw_counted": v["pcw_counted"]} for k, v in worse.items()
    }
    assert list(map_intervals(waypoints_only)) == ["PCW"]
    with pytest.raises(ValueError, match="share no episode"):
        paired_map_difference(better, {"other": worse["e0"]})


def test_map_metrics_keeps_each_episodes_counts_which_pool_to_its_numbers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """cm2_runs.map_metrics on 5 samples of 2 episodes (a stand-in model and store): the per-episode counts
    pool back to the row's IoU / F1 / PCW."""
    from types import SimpleNamespace

    import cm2_habitat.checkpoints as checkpoints
    import cm2_habitat.data.dataset as dataset_module
    from experiments import cm2_runs
    from habitat_extensions.conventions import DEFAULT_MAP

    g = torch.Generator().manual_seed(3)
    samples = [
        {
            "instruction_ids": torch.ones(4, dtype=torch.long),
            "instruction_mask": torch.ones(4, dtype=torch.long),
            "semantic_target": torch.randint(0, 27, (192, 192), generator=g),
            "occupancy_target": torch.randint(0, 3, (192, 192), generator=g),
            "waypoint_rc": torch.rand(10, 2, generator=g) * 24,
            "waypoint_visible": torch.rand(10, generator=g) > 0.3,
        }
        for _ in range(5)
    ]

    class Store:
        index = [("ep_a", 0), ("ep_a", 1), ("ep_a", 2), ("ep_b", 0), ("ep_b", 1)]

        def __init__(self, *args: object) -> None:
            pass

        def __len__(self) -> int:
            return len(self.index)

        def __getitem__(self, i: int) -> dict:
            return samples[i]

    class Model:
        config = SimpleNamespace(geometry=DEFAULT_MAP, variant="cm2", num_waypoints=10)

        def __call__(self, batch: dict) -> dict:
            b = batch["semantic_target"].shape[0]
            return {
                "semantic_logits": torch.randn(b, 27, 192, 192, generator=g),
                "occupancy_logits": torch.randn(b, 3, 192, 192, generator=g),
                "waypoint_heatmaps": torch.rand(b, 10, 24, 24, generator=g),
            }

    monkeypatch.setattr(checkpoints, "model_from_checkpoint", lambda path: Model())
    monkeypatch.setattr(dataset_module, "CM2SampleDataset", Store)
    metrics = cm2_runs.map_metrics(None, None, batch_size=2)
    assert sorted(metrics["per_episode"]) == ["ep_a", "ep_b"] and metrics["num_samples"] == 5
    pooled = map_intervals(metrics["per_episode"])
    for name in ("IoU", "F1", "PCW"):
        assert pooled[name]["value"] == pytest.approx(metrics[name], abs=1e-9), name
    counted = sum(int(s["waypoint_visible"].sum()) for s in samples)
    assert sum(e["pcw_counted"] for e in metrics["per_episode"].values()) == counted


def test_the_map_attention_check_reads_paired_intervals() -> None:
    from experiments.reporting import verdicts
    from experiments.reporting.results import Results

    def row(name: str, accuracy: float) -> dict:
        per_episode = {f"e{i}": episode_counts(i, accuracy=accuracy).to_dict(True) for i in range(30)}
        return {"name": name, "kind": "map_eval", "status": "ok",
                "metrics": {"IoU": 0.0, "F1": 0.0, "PCW": 0.0, "per_episode": per_episode}}  # fmt: skip

    res = Results({"map_cm2": row("map_cm2", 0.8), "map_cm2_no_map_attn": row("map_cm2_no_map_attn", 0.6)})
    check = verdicts.map_attention_expectation(res)
    assert check["verdict"] == "held" and len(check["evidence"]) == 3
    assert (
        check["evidence"][0].startswith("IoU: CM2 − w/o-MapAttn = +")
        and "30 episodes resampled" in check["evidence"][0]
    )
    res = Results({"map_cm2": row("map_cm2", 0.7), "map_cm2_no_map_attn": row("map_cm2_no_map_attn", 0.7)})
    assert verdicts.map_attention_expectation(res)["verdict"].endswith("(within noise)")  # the same maps

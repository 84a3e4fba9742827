"""torchrun's ranks simulated with 2 gloo processes on the CPU, torch's collective timeout shrunk to 2 s: rank 0
collecting the sample store (``cm2.stage=cm2``) and an evaluation rank that finishes early both wait past it
(they would in NCCL's 10 min / gloo's 30 min on MP3D), and rank 0's failed collection is the other ranks' error."""

from __future__ import annotations

import json
import os
import time
from datetime import timedelta
from pathlib import Path
from typing import Any

import torch
from habitat_baselines.rl.ddppo.ddp_utils import find_free_port

from cm2_habitat.registration import compose_config

SHORT_TIMEOUT = timedelta(seconds=2)  # torch's default collective timeout inside the simulated ranks
LONGER = 5.0  # seconds rank 0 works while the other rank waits


def _as_launched_rank(rank: int, port: int) -> None:
    """torchrun's variables for ``rank`` of 2, and torch's default collective timeout shortened."""
    os.environ.update(
        {
            "LOCAL_RANK": str(rank),
            "RANK": str(rank),
            "WORLD_SIZE": "2",
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "MAIN_PORT": str(port),
            "OMP_NUM_THREADS": "1",
        }
    )
    torch.distributed.distributed_c10d.default_pg_timeout = SHORT_TIMEOUT


def _train_rank(rank: int, port: int, config: Any, out: str, fail: bool) -> None:
    _as_launched_rank(rank, port)
    import cm2_habitat.trainer as trainer

    record: dict[str, Any] = {}

    def collect(cfg: Any) -> None:
        record["group_during_collection"] = torch.distributed.is_initialized()
        time.sleep(LONGER)
        if fail:
            raise OSError("disk full")

    def train(cfg: Any, device: torch.device, ranks: Any) -> None:
        torch.distributed.barrier()
        record["world_size"] = ranks.world_size

    trainer.collect_training_data, trainer.train_cm2 = collect, train
    try:
        trainer.CM2Trainer(config).train()
    except Exception as err:
        record["error"] = f"{type(err).__name__}: {err}"
    Path(out, f"rank{rank}.json").write_text(json.dumps(record))


def _eval_rank(rank: int, port: int, config: Any, out: str) -> None:
    _as_launched_rank(rank, port)
    import cm2_habitat.trainer as trainer
    from cm2_habitat.episodes import gather_episode_results

    def evaluate(cfg: Any, device: torch.device) -> None:
        if rank == 0:
            time.sleep(LONGER)  # rank 0's episodes take longer; rank 1 is done and waits in the gather
        merged = gather_episode_results({f"episode{rank}": rank})
        Path(out, f"rank{rank}.json").write_text(json.dumps(merged))

    trainer.evaluate_checkpoints = evaluate
    trainer.CM2Trainer(config).eval()


def _spawn(target: Any, *args: Any) -> None:
    torch.multiprocessing.start_processes(
        target, args=(find_free_port(), *args), nprocs=2, join=True, start_method="spawn"
    )


def _ranks(out: Path) -> list[dict]:
    return [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]


def test_rank_0_collects_before_the_process_group_while_the_others_wait(tmp_path: Path) -> None:
    config = compose_config("cm2", ("cm2.stage=cm2", "cm2.train.ddp_backend=gloo"))
    _spawn(_train_rank, config, str(tmp_path), False)
    first, second = _ranks(tmp_path)
    assert first == {"group_during_collection": False, "world_size": 2}
    assert second == {"world_size": 2}  # rank 1 did not collect, waited past the 2 s timeout, then trained


def test_rank_0_s_failed_collection_is_the_other_ranks_error(tmp_path: Path) -> None:
    config = compose_config("cm2", ("cm2.stage=cm2", "cm2.train.ddp_backend=gloo"))
    _spawn(_train_rank, config, str(tmp_path), True)
    first, second = _ranks(tmp_path)
    assert first == {"group_during_collection": False, "error": "OSError: disk full"}
    assert second["error"].startswith("RuntimeError: rank 0 failed to prepare the training data")
    assert second["error"].endswith("OSError: disk full") and "world_size" not in second


def test_an_evaluation_rank_that_is_done_waits_for_the_others(tmp_path: Path) -> None:
    config = compose_config("cm2", ("habitat_baselines.evaluate=True",))
    _spawn(_eval_rank, config, str(tmp_path))
    assert _ranks(tmp_path) == [{"episode0": 0, "episode1": 1}] * 2


def _listing_rank(config: Any) -> None:
    import cm2_habitat.evaluation as evaluation

    rank = torch.distributed.get_rank()
    out = Path(config.cm2.eval.output_dir)
    found = [str(out / "ckpt.0.pth"), str(out / "ckpt.1.pth")]
    # Rank 1 lists the folder a moment later, when a new checkpoint has appeared.
    evaluation.list_checkpoints = lambda folder: found + ([str(out / "ckpt.2.pth")] if rank == 1 else [])
    evaluated: list[str] = []
    evaluation.evaluate_checkpoint = lambda cfg, path, writer, device: evaluated.append(path) or {}
    evaluation._evaluate_checkpoints_locked(config, torch.device("cpu"))
    Path(out, f"rank{rank}.json").write_text(json.dumps(evaluated))


def test_every_evaluation_rank_evaluates_rank_0_s_listing(tmp_path: Path, monkeypatch) -> None:
    from cm2_habitat.local_ranks import run_local_ranks

    config = compose_config(
        "cm2",
        (
            "habitat_baselines.evaluate=True",
            f"habitat_baselines.eval_ckpt_path_dir={tmp_path}",
            f"habitat_baselines.tensorboard_dir={tmp_path / 'tb'}",
            f"cm2.eval.output_dir={tmp_path}",
        ),
    )
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    run_local_ranks(_listing_rank, config, 2)
    expected = [str(tmp_path / "ckpt.0.pth"), str(tmp_path / "ckpt.1.pth")]
    assert [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)] == [expected, expected]

"""Reproduce CM2's experiments on the embedded benchmark and write ``results/``.

Usage::

    python -m experiments.run                       # --budget small: every variant, then the report
    python -m experiments.run --only random oracle_reference   # some variants (and what they depend on)
    python -m experiments.run --budget full --work /scratch/cm2   # the paper's sample counts (GPU machine)
    python -m experiments.run --report-only          # re-render results/README.md from the cached runs
    python -m experiments.run --list                 # the plan: variants, kinds, hashes, cached or not

Builds the dataset if missing, runs each variant with fixed seeds and caches its result as
``<out>/runs/<budget>/<variant>.json``; a rerun skips a variant whose JSON exists with the same config hash
(its own config chained with those of its dependencies), so a killed run resumes. CM2 stages themselves
resume too (the trainer from its last checkpoint, the evaluation per episode), in work folders named by hash
under ``--work`` (default ``<data root>/experiments/<budget>``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Optional

from experiments import baselines as bl
from experiments import carry, cm2_runs, instruction_controls
from experiments.common import atomic_write_json, config_hash, dataset_sha256
from experiments.variants import (
    BUDGETS,
    CONTROL_KINDS,
    MODEL_SPECS,
    STORE_SPECS,
    Budget,
    Variant,
    closure,
    model_overrides,
    plan,
)

RESULT_VERSION = 1  # bump when a result's meaning changes: every cached run is redone
logger = logging.getLogger("experiments")


class Runner:
    """Runs variants of one budget with caching; ``run(variant)`` returns its result dict."""

    def __init__(
        self,
        budget: Budget,
        out: Path,
        work: Path,
        seed: int = 0,
        force: Sequence[str] = (),
        data_root: Optional[Path] = None,
        carry_root: Optional[Path] = None,
        carry_every_s: float = carry.KEEP_EVERY_S,
    ) -> None:
        self.budget, self.out, self.work, self.seed = budget, out, work, seed
        # Training states and evaluations' episode records carried in the repository (experiments.carry):
        # restored before a training or an evaluated split, saved every carry_every_s while it runs and at its end.
        self.carry_root, self.carry_every_s = carry_root, carry_every_s
        self.paths = bl.DataPaths(data_root or (bl.REPO / budget.data_root))
        self.dataset_params = self._existing_params() or budget.dataset.to_dict()
        self.variants = plan(budget, seed, self.dataset_params)
        self.force = set(force)
        self._hashes: dict[str, str] = {}
        self._data_sha256: Optional[str] = None
        self._finished_splits: dict[str, dict[str, Any]] = {}  # a navigation row's splits done so far
        self.handlers: dict[str, Callable[[Variant], dict[str, Any]]] = {
            "baseline": self._baseline,
            "segmenter": self._segmenter,
            "store": self._store,
            "train": self._train,
            "subset": self._subset,
            "controls_data": self._controls_data,
            "nav_eval": self._nav_eval,
            "map_eval": self._map_eval,
            "qualitative": self._qualitative,
        }

    # ---- caching -------------------------------------------------------------------------------------------
    def full_hash(self, name: str) -> str:
        if name not in self._hashes:
            v = self.variants[name]
            deps = {d: self.full_hash(d) for d in v.depends}
            self._hashes[name] = config_hash(
                {"v": RESULT_VERSION, "kind": v.kind, "config": v.config, "deps": deps}
            )
        return self._hashes[name]

    def result_path(self, name: str) -> Path:
        return self.out / "runs" / self.budget.name / f"{name}.json"

    def data_sha256(self) -> Optional[str]:
        """:func:`experiments.common.dataset_sha256` of this budget's dataset (None before it exists)."""
        if self._data_sha256 is None:
            self._data_sha256 = dataset_sha256(self.paths.dataset_dir)
        return self._data_sha256

    def cached(self, name: str) -> Optional[dict[str, Any]]:
        """The stored result if it is finished, matches the current config hash and, where it recorded the
        dataset it ran on (``data_sha256``), was made on this one."""
        path = self.result_path(name)
        if not path.is_file():
            return None
        try:
            result = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if result.get("status") != "ok" or result.get("config_hash") != self.full_hash(name):
            return None
        recorded = result.get("data_sha256")
        if recorded is not None and recorded != self.data_sha256():
            logger.info(f"[stale] {name}: made on another dataset than {self.paths.dataset_dir}")
            return None
        return result

    def _gone(self, name: str, result: dict[str, Any]) -> Optional[str]:
        """The first missing file of a cached result whose files later stages read from the work folder and are
        cheap to make again (the evaluation subset's episodes, the controls' episodes, the segmenter, a
        training's checkpoint where its state is carried), else None: on a new machine the result stays but its
        work folder is gone, so ``run`` makes them again (a carried training is restored, not trained again)."""
        kind = self.variants[name].kind
        found = self._in_workdir(name, result)
        if kind == "subset":
            files = [t.format(split=split) for t in found["data_path"].values() for split in found["splits"]]
        elif kind == "controls_data":
            files = [t.format(split=found["split"]) for t in found["data_path"].values()]
        elif kind == "train" and self.carry_root is not None:  # its carried state brings the checkpoint back
            files = [found["checkpoint"]]
        elif kind == "segmenter":
            files = [found["checkpoint"]]
        else:
            files = []
        return next((f for f in files if not Path(f).exists()), None)

    def workdir(self, name: str) -> Path:
        return self.work / f"{name}-{self.full_hash(name)}"

    def run(self, name: str) -> dict[str, Any]:
        """Run ``name`` unless cached (dependencies must have been run before)."""
        v = self.variants[name]
        if name not in self.force:
            hit = self.cached(name)
            gone = None if hit is None else self._gone(name, hit)
            if gone is not None:
                logger.info(f"[gone] {name}: its files are not in the work folder ({gone}); made again")
            elif hit is not None:
                logger.info(f"[skip] {name}: cached ({self.result_path(name)})")
                return hit
        for dep in v.depends:
            if self.cached(dep) is None:
                raise RuntimeError(f"{name} needs {dep}, which has no finished result")
        workdir = self.workdir(name)
        if name in self.force and workdir.exists():
            # The stages resume from what their work folder holds (checkpoints, per-episode eval records), so a
            # forced rerun starts from an empty one; the old one is kept beside it until the next forced rerun.
            previous = workdir.with_name(workdir.name + ".previous")
            shutil.rmtree(previous, ignore_errors=True)
            workdir.rename(previous)
            logger.info(f"[force] {name}: moved {workdir} to {previous}")
        if (
            name in self.force
            and self.carry_root is not None
            and carry.discard(self.carry_root, workdir.name)
        ):
            logger.info(f"[force] {name}: removed what {self.carry_root} carried for {workdir.name}")
        logger.info(f"[run] {name} ({v.kind})")
        t0 = time.perf_counter()
        record = self._record(name)
        try:
            payload = self.handlers[v.kind](v)
        except Exception as err:
            record.update(
                status="failed",
                error=f"{type(err).__name__}: {err}",
                wall_s=time.perf_counter() - t0,
                traceback=traceback.format_exc()[-4000:],
            )
            if name in self._finished_splits:  # a row's splits done before the failure keep their numbers
                record["splits"] = self._finished_splits.pop(name)
            atomic_write_json(self.result_path(name), record)
            raise
        record.update(status="ok", wall_s=time.perf_counter() - t0, finished_at=time.time(), **payload)
        atomic_write_json(self.result_path(name), record)
        logger.info(f"[done] {name} in {record['wall_s']:.1f} s")
        return record

    def _record(self, name: str) -> dict[str, Any]:
        """What a result records of its variant besides its payload."""
        v = self.variants[name]
        return {
            "name": name,
            "kind": v.kind,
            "label": v.label,
            "config": v.config,
            "depends": list(v.depends),
            "config_hash": self.full_hash(name),
            "data_sha256": self.data_sha256(),
            "budget": self.budget.name,
            "splits_planned": list(v.splits),
        }

    def _save_partial(self, name: str, payload: dict[str, Any]) -> None:
        """The splits a navigation row has finished, as a result of status ``partial``: not finished for the
        runner and the report, but readable (``experiments.ship_model``) before the row's last split ends."""
        atomic_write_json(self.result_path(name), {**self._record(name), "status": "partial", **payload})

    def dep(self, name: str) -> dict[str, Any]:
        """A finished dependency's result, its output paths resolved in this runner's work folder."""
        hit = self.cached(name)
        if hit is None:
            raise RuntimeError(f"dependency {name} has no finished result")
        return self._in_workdir(name, hit)

    def _in_workdir(self, name: str, stored: Any) -> Any:
        """``stored`` (a result, or any value in it) with each path into a moved copy of ``name``'s work folder
        (another checkout, a renamed data root) pointed at this runner's; other values are left as they are."""
        if isinstance(stored, dict):
            return {k: self._in_workdir(name, v) for k, v in stored.items()}
        if isinstance(stored, list):
            return [self._in_workdir(name, v) for v in stored]
        folder = self.workdir(name)
        if not isinstance(stored, str) or f"/{folder.name}/" not in stored or stored.startswith(str(folder)):
            return stored
        if Path(stored).exists() or not folder.is_dir():
            return stored
        return str(folder) + stored[stored.index(f"/{folder.name}/") + len(folder.name) + 1 :]

    # ---- dataset -------------------------------------------------------------------------------------------
    def _existing_params(self) -> Optional[dict[str, Any]]:
        manifest = self.paths.dataset_dir / "manifest.json"
        if not manifest.is_file():
            return None
        return json.loads(manifest.read_text()).get("params")

    def ensure_dataset(self) -> dict[str, Any]:
        """Generate the budget's dataset if there is none at the data root; an existing one is used as it is
        (its own generation parameters enter the variants' hashes). Returns the manifest."""
        from habitat_extensions.embedded.datasets import generate as gen

        if self.paths.exists():
            manifest = json.loads((self.paths.dataset_dir / "manifest.json").read_text())
            if manifest.get("params") != self.budget.dataset.to_dict():
                logger.warning(
                    f"using the existing dataset at {self.paths.root} ({manifest.get('params')}), "
                    f"not the {self.budget.name} budget's ({self.budget.dataset})"
                )
            return manifest

        # One worker on the shared small machine; every core for the large dataset of the full budget.
        workers = 1 if self.budget.name == "small" else (os.cpu_count() or 1)
        manifest = gen.generate(self.paths.root, self.budget.dataset, workers=workers, progress=False)
        self.dataset_params = manifest["params"]
        self.variants = plan(self.budget, self.seed, self.dataset_params)
        self._hashes.clear()
        return manifest

    # ---- kinds ---------------------------------------------------------------------------------------------
    def _baseline(self, v: Variant) -> dict[str, Any]:
        stats = bl.train_statistics(self.paths)
        res = bl.run_baseline(
            v.config["agent"],
            self.paths,
            v.splits,
            seed=self.seed,
            max_episodes=int(v.config["episodes"]),
            stats=stats,
            max_episode_steps=int(v.config["max_steps"]),
        )
        for split, r in res.splits.items():
            logger.info(f"  {v.name} {split}: {bl.format_row(r['aggregate'])}")
        return {"splits": res.splits, "train_statistics": stats.to_dict()}

    def _common(self, name: str) -> dict[str, Any]:
        return {
            **cm2_runs.data_overrides(self.paths),
            "habitat.seed": self.seed,
            "cm2.seed": self.seed,
            "habitat_baselines.num_environments": self.budget.num_environments,
            "cm2.segmenter.input_downsample": self.budget.segmenter_downsample,
        }

    def _segmenter_ckpt(self) -> str:
        return self.dep("segmenter")["checkpoint"]

    def _segmenter(self, v: Variant) -> dict[str, Any]:
        wd = self.workdir(v.name)
        ckpt = wd / "segmenter.pth"
        o = {
            **self._common(v.name),
            "cm2.segmenter.checkpoint": str(ckpt),
            "cm2.segmenter.frames_path": str(wd / "frames"),
            "cm2.segmenter.num_frames": self.budget.seg_frames,
            "cm2.segmenter.num_updates": self.budget.seg_updates,
            "habitat_baselines.tensorboard_dir": str(wd / "tb"),
        }
        restored = None
        if self.carry_root is not None and v.name not in self.force:
            restored = carry.restore_segmenter(self.carry_root, wd, self.data_sha256())
        if restored is not None:
            logger.info(f"[carry] {v.name}: restored {ckpt.name} from {self.carry_root}")
            wall = 0.0
        else:
            wall = cm2_runs.run_stage("rgb_segmentation", o, self.work / "logs" / f"{v.name}.log")
        if self.carry_root is not None:
            carry.save_segmenter(wd, self.carry_root, self.data_sha256())
        earlier = (self.cached(v.name) or {}) if restored is not None else {}  # its curves stay in the result
        return {
            "checkpoint": str(ckpt),
            "stage_wall_s": earlier.get("stage_wall_s", wall),
            "curves": earlier.get("curves") or cm2_runs.learning_curves(wd / "tb", 1),
        }

    def _store(self, v: Variant) -> dict[str, Any]:
        wd = self.workdir(v.name)
        spec = STORE_SPECS[v.name.removeprefix("store_")]
        o = {
            **self._common(v.name),
            **v.config["overrides"],  # variants.store_overrides: the spec's and the budget's projection rule
            "cm2.stage": "collect",
            "cm2.data.split": "train",
            "cm2.data.num_episodes": v.config["episodes"],
            "cm2.data.spread_over_scenes": bool(v.config.get("spread_over_scenes", False)),
            "cm2.data.store_path": str(wd / "store"),
            "habitat_baselines.tensorboard_dir": str(wd / "tb"),
        }
        if spec["needs_segmenter"]:
            o["cm2.segmenter.checkpoint"] = self._segmenter_ckpt()
        wall = cm2_runs.run_stage(spec["config_name"], o, self.work / "logs" / f"{v.name}.log")
        return {"store_path": str(wd / "store"), "stage_wall_s": wall}

    def _model_overrides(self, model: str) -> dict[str, Any]:
        spec = MODEL_SPECS[model]
        o = model_overrides(self.budget, model)
        if spec["config_name"] == "cm2":
            o["cm2.segmenter.checkpoint"] = self._segmenter_ckpt()
        return o

    def _train(self, v: Variant) -> dict[str, Any]:
        model = v.name.removeprefix("model_")
        spec = MODEL_SPECS[model]
        wd = self.workdir(v.name)
        if v.config.get("data_source") == "ground_truth":
            # The replayed poses are kept beside the runs: a resumed training reads them back.
            data = {
                "cm2.data.source": "ground_truth",
                "cm2.data.ground_truth_cache": str(self.work / "ground_truth_replays"),
            }
        else:
            # The trainer first completes its store (cm2.data.collect), so it must ask for the store's episodes.
            store = self.variants[f"store_{spec['store']}"]
            data = {
                "cm2.data.source": "store",
                "cm2.data.store_path": self.dep(store.name)["store_path"],
                "cm2.data.spread_over_scenes": bool(store.config.get("spread_over_scenes", False)),
            }
        # A forced rerun starts from nothing, so it takes nothing carried either.
        restored = None
        if self.carry_root is not None and v.name not in self.force:
            restored = carry.restore(self.carry_root, wd, self.data_sha256())
        if restored is not None:
            logger.info(f"[carry] {v.name}: restored update {restored['update']:,} from {self.carry_root}")
        updates, batch = int(v.config["updates"]), int(v.config["batch_size"])
        interval = max(1, math.ceil(updates / max(1, int(v.config["checkpoints"]))))
        o = {
            **self._common(v.name),
            **self._model_overrides(model),
            "cm2.stage": "cm2",
            "cm2.data.split": "train",
            "cm2.data.num_episodes": int(v.config["train_episodes"]),
            **data,
            "habitat_baselines.num_updates": updates,
            "cm2.train.batch_size": batch,
            "habitat_baselines.checkpoint_interval": interval,
            "habitat_baselines.num_checkpoints": int(v.config["checkpoints"]),
            "habitat_baselines.checkpoint_folder": str(wd / "checkpoints"),
            "habitat_baselines.tensorboard_dir": str(wd / "tb"),
            "habitat_baselines.log_interval": max(1, min(25, updates // 20)),
        }
        if v.config.get("warm_start_from"):
            o["cm2.train.init_from"] = self.dep(v.config["warm_start_from"])["checkpoint"]
        log = self.work / "logs" / f"{v.name}.log"
        if carry.trained_update(wd) >= updates:
            # Nothing left to train (a carried final state has no optimizer state to resume from, and the stage
            # would only build its data).
            wall = 0.0
        elif self.carry_root is None:
            wall = cm2_runs.run_stage(spec["config_name"], o, log)
        else:
            with carry.Keeper(wd, self.carry_root, self.data_sha256(), self.carry_every_s) as keeper:
                wall = cm2_runs.run_stage(spec["config_name"], o, log)
            if keeper.record is not None:
                logger.info(
                    f"[carry] {v.name}: update {keeper.record['update']:,} carried to {self.carry_root}"
                )
        ckpt = cm2_runs.latest_checkpoint(wd / "checkpoints")
        if ckpt is None:
            raise cm2_runs.StageError(f"training {v.name} left no checkpoint in {wd / 'checkpoints'}")
        return {
            "checkpoint": str(ckpt),
            "samples": updates * batch,
            "stage_wall_s": wall,
            "curves": cm2_runs.learning_curves(wd / "tb", batch),
        }

    def _subset(self, v: Variant) -> dict[str, Any]:
        return cm2_runs.write_subset_datasets(
            self.paths,
            self.workdir(v.name),
            int(v.config["episodes_per_split"]),
            ("val_seen", "val_unseen"),
            self.seed,
        )

    def _controls_data(self, v: Variant) -> dict[str, Any]:
        """The controls' episodes (:mod:`experiments.instruction_controls`) of the subset's ``split``; the other
        paths' instructions come from the whole split. Keeps each episode's facts and the object-search
        agent's successes in the result, which the report pairs with the model rows."""
        sub, split, out = self.dep("eval_subset"), v.config["split"], self.workdir(v.name)
        summary = instruction_controls.write_controls(
            sub["data_path"]["subset"],
            sub["gt_path"]["subset"],
            self.paths.scenes_dir,
            split,
            out,
            seed=int(v.config["seed"]),
            pool_path=self.paths.data_path(),
        )
        return {
            **summary,
            "facts": _read_jsonl(out / f"facts_{split}.jsonl"),
            "object_search": _read_jsonl(out / f"object_search_{split}.jsonl"),
        }

    def _eval_overrides(
        self,
        model: str,
        split: str,
        out_dir: Path,
        subset_kind: str,
        tau: float,
        gamma: Optional[float] = None,
    ) -> dict[str, Any]:
        # A control's episodes come from the instruction_controls variant, the others from the subset.
        sub = self.dep("instruction_controls" if subset_kind in CONTROL_KINDS else "eval_subset")
        o = {
            **self._common(model),
            **cm2_runs.data_overrides(self.paths, sub["data_path"][subset_kind], sub["gt_path"][subset_kind]),
            **self._model_overrides(model),
            "habitat_baselines.evaluate": True,
            "habitat_baselines.eval_ckpt_path_dir": self.dep(f"model_{model}")["checkpoint"],
            "habitat_baselines.eval.split": split,
            "habitat_baselines.test_episode_count": -1,
            "cm2.eval.output_dir": str(out_dir),
            "cm2.controller.tau": float(tau),
            "habitat_baselines.tensorboard_dir": str(out_dir / "tb"),
            "habitat_baselines.video_dir": str(out_dir / "videos"),
            "habitat.environment.max_episode_steps": self.budget.max_episode_steps,
        }
        if gamma is not None:
            o["cm2.controller.gamma"] = float(gamma)
        return o

    def _nav_eval(self, v: Variant) -> dict[str, Any]:
        model = v.config["model"]
        kind = v.config.get("instructions") or ("subset_shuffled" if v.config["shuffle"] else "subset")
        splits: dict[str, Any] = {}
        # val_unseen first: the split the expectations and a shipped model's card read, so a run cut off
        # between the splits has it (each split resumes per episode).
        for split in sorted(v.splits, key=lambda s: s != "val_unseen"):
            out_dir = self.workdir(v.name) / split
            o = self._eval_overrides(model, split, out_dir, kind, v.config["tau"], v.config.get("gamma"))
            config_name, log = MODEL_SPECS[model]["config_name"], self.work / "logs" / f"{v.name}_{split}.log"
            if self.carry_root is None:
                wall = cm2_runs.run_stage(config_name, o, log)
            else:  # the split's episode records carried like a training's state: resumed on a new machine
                if carry.restore_evaluation(self.carry_root, out_dir, self.data_sha256()) is not None:
                    logger.info(f"[carry] {v.name} {split}: episode records restored from {self.carry_root}")
                with carry.Keeper(
                    out_dir, self.carry_root, self.data_sha256(), self.carry_every_s, carry.save_evaluation
                ):
                    wall = cm2_runs.run_stage(config_name, o, log)
            ev = cm2_runs.read_eval_output(out_dir, split)
            agg = bl.aggregate(ev["episodes"]) if ev["episodes"] else {}
            agg["PCW"] = ev["stats"].get("PCW", float("nan"))
            splits[split] = {
                "aggregate": agg,
                "stats": ev["stats"],
                "episodes": ev["episodes"],
                "wall_s": wall,
            }
            logger.info(f"  {v.name} {split}: {bl.format_row(agg)}")
            self._finished_splits[v.name] = splits
            if len(splits) < len(v.splits):
                self._save_partial(v.name, {"splits": splits})
        self._finished_splits.pop(v.name, None)
        return {"splits": splits}

    def _val_store(self, split: str) -> Path:
        """Validation samples (CM2 inputs with the segmenter's chi_hat, GT maps, waypoints) of the subset."""
        seg = self.dep("segmenter")
        sub = self.dep("eval_subset")
        key = config_hash(
            {
                "seg": seg["config_hash"],
                "sub": sub["config_hash"],
                "split": split,
                "n": self.budget.map_eval_episodes,
                # Named only where set, so the other budgets' folders keep their names.
                **({"projection": self.budget.cm2_projection} if self.budget.cm2_projection else {}),
            }
        )
        path = self.work / f"val_store_{split}-{key}"
        o = {
            **self._common("val_store"),
            **cm2_runs.data_overrides(self.paths, sub["data_path"]["subset"], sub["gt_path"]["subset"]),
            "cm2.stage": "collect",
            "cm2.data.split": split,
            "cm2.data.num_episodes": self.budget.map_eval_episodes,
            "cm2.data.store_path": str(path / "store"),
            "cm2.segmenter.checkpoint": seg["checkpoint"],
            "habitat_baselines.tensorboard_dir": str(path / "tb"),
        }
        if self.budget.cm2_projection is not None:  # the inputs CM2 was trained on
            o["cm2.model.projection"] = self.budget.cm2_projection
        cm2_runs.run_stage("cm2", o, self.work / "logs" / f"val_store_{split}.log")  # no-op when complete
        return path / "store"

    def _map_eval(self, v: Variant) -> dict[str, Any]:
        split = v.config["split"]
        store = self._val_store(split)
        ckpt = Path(self.dep(f"model_{v.config['model']}")["checkpoint"])
        metrics = cm2_runs.map_metrics(store, ckpt, max_samples=int(v.config["samples"]))
        shown = " ".join(f"{k} {metrics[k]:.3f}" for k in ("IoU", "F1", "PCW") if metrics[k] is not None)
        logger.info(f"  {v.name} {split}: {shown}")
        extra: dict[str, Any] = {}
        if v.config["model"] == "cm2":
            from experiments import figures

            extra["figures"] = figures.attention_figures(store, ckpt, self.out / "figures")
        return {"split": split, "metrics": metrics, **extra}

    def _qualitative(self, v: Variant) -> dict[str, Any]:
        from experiments import figures

        split = v.splits[0]
        out_dir = self.workdir(v.name) / split
        o = self._eval_overrides(v.config["model"], split, out_dir, "subset", 0.5)
        o.update(
            {
                "cm2.eval.save_frames": True,
                "cm2.eval.max_frame_episodes": int(v.config["episodes"]),
                "habitat_baselines.test_episode_count": int(v.config["episodes"]),
            }
        )
        wall = cm2_runs.run_stage(
            MODEL_SPECS[v.config["model"]]["config_name"], o, self.work / "logs" / f"{v.name}.log"
        )
        figs = figures.episode_strips(out_dir / "videos", self.out / "figures")
        return {"figures": figs, "stage_wall_s": wall}


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _parse(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__.split("\n")[0])
    p.add_argument("--budget", choices=sorted(BUDGETS), default="small")
    p.add_argument("--only", nargs="+", metavar="NAME", help="variants to run (their dependencies run too)")
    p.add_argument("--out", default="results", help="report folder (README.md, runs/, figures/)")
    p.add_argument(
        "--work", default=None, help="checkpoints, stores, eval outputs (default <data>/experiments/<budget>)"
    )
    p.add_argument("--data-root", default=None, help="dataset root (default: the budget's, e.g. data)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--carry",
        default=None,
        help="training states and evaluation records carried in the repository (python -m experiments.carry): "
        "restored before a training or an evaluated split, saved while it runs (--carry-every-min) and at its end",
    )
    p.add_argument(
        "--carry-every-min",
        type=float,
        default=carry.KEEP_EVERY_S / 60,
        help="with --carry: minutes between two saves of a running training's state or evaluation's records",
    )
    p.add_argument(
        "--force",
        nargs="*",
        default=[],
        metavar="NAME",
        help="rerun these from scratch even if cached (their work folder is moved to <folder>.previous)",
    )
    p.add_argument(
        "--model-preset",
        choices=("faithful", "cpu_small"),
        default=None,
        help="cm2.model.preset of every CM2 model (default: the budget's); give another --out",
    )
    p.add_argument("--report-only", action="store_true", help="only re-render the report from cached runs")
    p.add_argument("--list", action="store_true", help="print the plan and exit")
    p.add_argument(
        "--keep-going", action="store_true", help="after a failed variant, run the ones not needing it"
    )
    return p.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    budget = BUDGETS[args.budget]
    if args.model_preset:  # other model hashes, the same stores: an equal-budget comparison of the presets
        budget = dataclasses.replace(budget, model_preset=args.model_preset)
    out = Path(args.out)
    data_root = Path(args.data_root) if args.data_root else bl.REPO / budget.data_root
    work = Path(args.work) if args.work else data_root / "experiments" / budget.name
    runner = Runner(
        budget,
        out,
        work,
        seed=args.seed,
        force=args.force,
        data_root=data_root,
        carry_root=Path(args.carry) if args.carry else None,
        carry_every_s=60 * args.carry_every_min,
    )
    default = list(budget.default_variants) if budget.default_variants else list(runner.variants)
    names = closure(runner.variants, args.only or default)
    if args.list:
        for n in names:
            v = runner.variants[n]
            state = "cached" if runner.cached(n) else "todo"
            print(f"{n:24s} {v.kind:12s} {runner.full_hash(n)} {state}  deps={','.join(v.depends) or '-'}")
        return 0
    from experiments import report

    failed: list[str] = []
    t0 = time.perf_counter()
    if not args.report_only:
        if not runner.paths.exists():
            logger.info(f"building the dataset under {runner.paths.root} ({budget.dataset})")
        runner.ensure_dataset()
        for n in names:
            if any(d in failed for d in runner.variants[n].depends):
                logger.warning(f"[skip] {n}: a dependency failed")
                failed.append(n)
                continue
            try:
                runner.run(n)
                report.write_report(runner, out)  # cheap: the report is current after every variant
            except Exception as err:
                logger.error(f"[fail] {n}: {err}")
                failed.append(n)
                if not args.keep_going:
                    break
    path = report.write_report(runner, out)
    logger.info(f"report: {path} ({time.perf_counter() - t0:.0f} s this run)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

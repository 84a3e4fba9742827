"""A long training carried across machines: its resume state kept in the repository.

A run's work folder lives outside the work tree (``~/.cache``), so a later session on the *same* machine resumes
it; a new machine starts with none of it, and the large run lost its progress that way twice (updates 26,500
and ~6,900). ``save`` copies each training folder's newest resume state (the file
:func:`cm2_habitat.training.resume_source` picks: the resume point or the latest numbered checkpoint) and its loss
log into ``<carry>/<work folder name>/``, beside a record of the dataset it trained on; the experiment runner
(``python -m experiments.run --carry <carry>``) restores it before the training stage when the work folder is
behind it, and while the training runs it saves it every 30 minutes and when it ends (:class:`Keeper`), so a
session cut off mid-training still leaves its latest resume point in the work tree. A world generated again
by the same generator has the same dataset hash; another one is an error.

What is carried is compact, ~31 MB for the large run's CM2-GT (7.3M weights) and ~48 MB for CM2 (11.4M) instead of
resume files of 88 and 137 MB: the weights exactly (their bytes split into planes and deflated, ~15 % smaller),
Adam's second moments (running averages over ~1,000 updates) as 8-bit codes of their logarithm, each within half
a code step (1.2 % in the median tensor of CM2-GT's state, 11 % in its widest, whose values span ~75 octaves),
and not its first moments, which the restored run starts from zero: with beta1 = 0.9 they are made again from
the next ~20 gradients. So a carried run goes on close to, not bit for bit like, one that never
moved. States carried in the earlier form (plain weights, bf16 second moments) restore as well.

The pre-trained segmenter is carried too (:func:`save_segmenter`, ~5 MB), so that a new machine makes CM2's
store and evaluations with the segmenter the earlier ones used.

An evaluation is carried the same way (:func:`save_evaluation` / :func:`restore_evaluation`): the per-episode
records of a navigation row's split (``<row>-<hash>/<split>/episodes_ckpt*.jsonl``, every local rank's, a few KB
gzipped), restored before the split is evaluated, so it resumes at the next episode on a new machine too.

    python -m experiments.carry --work ~/.cache/cm2-habitat/large/work --data-root ~/.cache/cm2-habitat/large/data \\
        --carry results/large/carry            # save every training folder's state (before a session ends)
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import logging
import shutil
import sys
import threading
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from cm2_habitat.checkpoints import atomic_torch_save, save_checkpoint
from cm2_habitat.training import resume_source
from experiments.baselines import DataPaths
from experiments.common import atomic_write_bytes, atomic_write_json, dataset_sha256
from habitat_extensions.utils import file_sha256

RECORD = "carry.json"
LOSS_LOG = "losses.jsonl.gz"
STATE = "state.pt"
EPISODE_RECORDS = "episodes_ckpt*.jsonl"  # an evaluation's per-episode records (cm2_habitat.evaluation)
DROPPED = "exp_avg"  # Adam's first moment: rebuilt within ~20 updates, so not worth its 29 MB
KEEP_EVERY_S = 1800.0  # how often a running training's state is carried (a save takes a few seconds)

logger = logging.getLogger("experiments")


class CarryError(ValueError):
    """A carried state that does not belong to the run it would be restored into."""


PACKED = "packed"  # the key of a tensor stored as bytes by pack_exact / pack_log_codes
SECOND_MOMENTS = ("exp_avg_sq", "max_exp_avg_sq")  # non-negative: their logarithm is coded in 8 bits


def pack_exact(tensor: torch.Tensor) -> dict[str, Any]:
    """A float32 / float64 / float16 tensor kept exactly, in fewer bytes: its bytes split into planes (every
    value's first byte, then every second byte, ...: the sign-and-exponent plane of trained weights repeats a
    lot) and deflated."""
    array = tensor.detach().cpu().contiguous().numpy()
    planes = array.reshape(-1).view(np.uint8).reshape(-1, array.itemsize).T.tobytes()
    data = _byte_tensor(zlib.compress(planes, 6))
    return {PACKED: "planes", "dtype": str(array.dtype), "shape": list(array.shape), "data": data}


def pack_log_codes(tensor: torch.Tensor) -> dict[str, Any]:
    """A non-negative tensor (Adam's second moments) as 8-bit codes: 0 for 0, else 1-255 spread evenly over the
    log2 range of its positive values (deflated), so each value comes back within half a code step in log2."""
    values = tensor.detach().float().cpu()
    if not bool(torch.isfinite(values).all()):
        raise CarryError(
            "second moments with NaN or inf: the training diverged, its state is not worth carrying"
        )
    positive = values > 0
    codes = torch.zeros(values.shape, dtype=torch.uint8)
    low = step = 0.0
    if positive.any():
        logs = torch.log2(values[positive])
        low, high = float(logs.min()), float(logs.max())
        step = max((high - low) / 254.0, 1e-12)
        codes[positive] = (torch.round((logs - low) / step) + 1).clamp(1, 255).to(torch.uint8)
    data = _byte_tensor(zlib.compress(codes.numpy().tobytes(), 6))
    return {PACKED: "log_codes", "shape": list(values.shape), "low": low, "step": step, "data": data}


def _byte_tensor(data: bytes) -> torch.Tensor:
    """Bytes as a uint8 tensor: torch.save stores a tensor's bytes as they are, a ``bytes`` object ~1.5x larger."""
    return torch.frombuffer(bytearray(data), dtype=torch.uint8)


def unpack(packed: dict[str, Any]) -> torch.Tensor:
    """The tensor that :func:`pack_exact` (bit for bit) or :func:`pack_log_codes` (float32) stored."""
    if packed[PACKED] == "planes":
        dtype = np.dtype(packed["dtype"])
        planes = np.frombuffer(zlib.decompress(packed["data"].numpy()), np.uint8).reshape(dtype.itemsize, -1)
        return torch.from_numpy(planes.T.copy().view(dtype).reshape(packed["shape"]))
    if packed[PACKED] == "log_codes":
        codes = torch.from_numpy(np.frombuffer(zlib.decompress(packed["data"].numpy()), np.uint8).copy())
        values = torch.exp2(packed["low"] + (codes.float() - 1.0) * packed["step"])
        return torch.where(codes > 0, values, torch.zeros(())).reshape(packed["shape"])
    raise CarryError(f"a carried tensor is packed as {packed[PACKED]!r}, which this version cannot read")


def _is_packed(value: Any) -> bool:
    return isinstance(value, dict) and PACKED in value


def compact_weights(state_dict: dict[str, Any]) -> dict[str, Any]:
    """A model state dict with its float tensors packed exactly (:func:`pack_exact`)."""
    return {
        name: pack_exact(value)
        if torch.is_tensor(value) and value.dtype in (torch.float32, torch.float64, torch.float16)
        else value
        for name, value in state_dict.items()
    }


def expand_weights(state_dict: dict[str, Any]) -> dict[str, Any]:
    """:func:`compact_weights` undone, bit for bit (a state dict of plain tensors passes through)."""
    return {name: unpack(value) if _is_packed(value) else value for name, value in state_dict.items()}


def compact_optimizer(optimizer: dict[str, Any]) -> dict[str, Any]:
    """An optimizer state dict without :data:`DROPPED`, its second moments as 8-bit log codes
    (:func:`pack_log_codes`) and any other float tensor in bf16."""
    state = {}
    for key, entry in optimizer["state"].items():
        compact = {}
        for name, value in entry.items():
            if name == DROPPED:
                continue
            if torch.is_tensor(value) and value.is_floating_point() and value.dim() > 0:
                value = pack_log_codes(value) if name in SECOND_MOMENTS else value.to(torch.bfloat16)
            compact[name] = value
        state[key] = compact
    return {**optimizer, "state": state}


def expand_optimizer(optimizer: dict[str, Any]) -> dict[str, Any]:
    """:func:`compact_optimizer` undone: fp32 tensors, and zero first moments shaped like the second ones (also
    for states carried with bf16 second moments)."""
    state = {}
    for key, entry in optimizer["state"].items():
        full = {}
        for name, value in entry.items():
            if _is_packed(value):
                value = unpack(value)
            elif torch.is_tensor(value) and value.is_floating_point() and value.dim() > 0:
                value = value.float()
            full[name] = value
        if "exp_avg_sq" in full:
            full[DROPPED] = torch.zeros_like(full["exp_avg_sq"])
        state[key] = full
    return {**optimizer, "state": state}


def _update(source: Optional[tuple[str, dict]]) -> int:
    return -1 if source is None else int(source[1]["extra_state"]["update"])


def trained_update(work_dir: Path) -> int:
    """The update a training folder's newest state has reached (-1: none yet)."""
    return _update(resume_source(str(work_dir / "checkpoints")))


def finished_training(checkpoint: dict[str, Any]) -> bool:
    """Whether ``checkpoint`` is its run's last: its update has reached the configured
    ``habitat_baselines.num_updates``, or, for a length given as ``cm2.train.num_samples`` (``num_updates``
    -1), its samples have reached that. A length it does not record: not finished."""
    config = checkpoint.get("config") or {}
    extra = checkpoint["extra_state"]
    updates = int((config.get("habitat_baselines") or {}).get("num_updates", -1))
    if updates > 0:
        return int(extra["update"]) >= updates
    samples = int(((config.get("cm2") or {}).get("train") or {}).get("num_samples", -1))
    return samples > 0 and int(extra.get("samples_seen", 0)) >= samples


def save(work_dir: Path, carry_root: Path, data_sha256: Optional[str]) -> Optional[dict[str, Any]]:
    """Carry ``work_dir``'s newest resume state (and loss log) into ``carry_root/<work_dir.name>/``; returns the
    record, or None when the folder has no state yet. A carry already at that update is left as it is. A finished
    training's last checkpoint is carried without its optimizer state."""
    source = resume_source(str(work_dir / "checkpoints"))
    if source is None:
        return None
    path, checkpoint = source
    finished = finished_training(checkpoint)
    if "optimizer" not in checkpoint and not finished:
        raise CarryError(
            f"{path} has no optimizer state: it is not a run's latest state, nothing to resume from"
        )
    entry = carry_root / work_dir.name
    record_path = entry / RECORD
    old = json.loads(record_path.read_text()) if record_path.is_file() else None
    record = {
        "file": Path(path).name,
        "update": int(checkpoint["extra_state"]["update"]),
        "samples_seen": int(checkpoint["extra_state"]["samples_seen"]),
        "data_sha256": data_sha256,
        "work_folder": work_dir.name,
    }
    if old is not None and {k: old.get(k) for k in record} == record and (entry / STATE).is_file():
        return old
    compact = {**checkpoint, "state_dict": compact_weights(checkpoint["state_dict"])}
    if finished:  # only evaluations read it now: its optimizer state would be carried for nothing
        compact.pop("optimizer", None)
    else:
        compact["optimizer"] = compact_optimizer(checkpoint["optimizer"])
    atomic_torch_save(compact, entry / STATE)
    log = work_dir / "tb" / "losses.jsonl"
    if log.is_file():
        atomic_write_bytes(entry / LOSS_LOG, gzip.compress(log.read_bytes(), mtime=0))
    record["state_sha256"] = file_sha256(entry / STATE)
    atomic_write_json(record_path, record)  # last: a record names only files that are complete
    return record


def _carried(entry: Path, data_sha256: Optional[str]) -> Optional[dict[str, Any]]:
    """The record carried in ``entry`` (None when there is none); :class:`CarryError` when it was made on
    another dataset than ``data_sha256``."""
    if not (entry / RECORD).is_file():
        return None
    record = json.loads((entry / RECORD).read_text())
    if record.get("data_sha256") != data_sha256:
        raise CarryError(
            f"what is carried in {entry} was made on dataset {str(record.get('data_sha256'))[:16]}..., but the "
            f"run now uses {str(data_sha256)[:16]}... (a world from another generator): remove {entry} to start "
            "it again"
        )
    return record


def restore(carry_root: Path, work_dir: Path, data_sha256: Optional[str]) -> Optional[dict[str, Any]]:
    """Put the state carried for ``work_dir`` back when the folder is behind it (a new machine); returns the
    record when it restored one. Raises :class:`CarryError` when it was trained on another dataset."""
    entry = carry_root / work_dir.name
    record = _carried(entry, data_sha256)
    if record is None:
        return None
    checkpoints = work_dir / "checkpoints"
    if trained_update(work_dir) >= int(record["update"]):
        return None
    if file_sha256(entry / STATE) != record["state_sha256"]:
        raise CarryError(f"{entry / STATE} is damaged: its sha256 is not the one {entry / RECORD} records")
    compact = torch.load(entry / STATE, map_location="cpu", weights_only=False)
    full = {**compact, "state_dict": expand_weights(compact["state_dict"])}
    if "optimizer" in compact:
        full["optimizer"] = expand_optimizer(compact["optimizer"])
    save_checkpoint(checkpoints / record["file"], full)
    if (entry / LOSS_LOG).is_file():  # the trainer drops the lines past the resume point itself
        atomic_write_bytes(work_dir / "tb" / "losses.jsonl", gzip.decompress((entry / LOSS_LOG).read_bytes()))
    return record


def _complete_lines(path: Path) -> bytes:
    """``path``'s bytes up to its last newline: a record being appended is not carried half-written."""
    data = path.read_bytes()
    return data[: data.rfind(b"\n") + 1]


def evaluation_entry(carry_root: Path, out_dir: Path) -> Path:
    """Where the evaluation in ``out_dir`` (``<row>-<hash>/<split>``) is carried: the same two names."""
    return carry_root / out_dir.parent.name / out_dir.name


def save_evaluation(out_dir: Path, carry_root: Path, data_sha256: Optional[str]) -> Optional[dict[str, Any]]:
    """Carry the per-episode records of the evaluation in ``out_dir`` (complete lines, gzipped); returns the
    record (file -> records carried and their sha256), or None when it has none yet. Unchanged records are not
    written again."""
    files = {path.name: _complete_lines(path) for path in sorted(out_dir.glob(EPISODE_RECORDS))}
    files = {name: data for name, data in files.items() if data}
    if not files:
        return None
    entry = evaluation_entry(carry_root, out_dir)
    record = {
        "data_sha256": data_sha256,
        "evaluation": f"{out_dir.parent.name}/{out_dir.name}",
        "records": {
            name: {"records": data.count(b"\n"), "sha256": hashlib.sha256(data).hexdigest()}
            for name, data in files.items()
        },
    }
    record_path = entry / RECORD
    if record_path.is_file() and json.loads(record_path.read_text()) == record:
        return record
    for name, data in files.items():
        atomic_write_bytes(entry / f"{name}.gz", gzip.compress(data, mtime=0))
    atomic_write_json(record_path, record)  # last: a record names only files that are complete
    return record


def _read_carried(entry: Path, name: str, sha256: str, instead: str) -> bytes:
    """The bytes of ``entry/<name>.gz``, checked against the ``sha256`` its record holds; :class:`CarryError`
    naming the file (and what removing ``entry`` does: ``instead``) when it cannot be read or is damaged."""
    try:
        data = gzip.decompress((entry / f"{name}.gz").read_bytes())
    except (OSError, EOFError) as err:
        raise CarryError(f"{entry / name}.gz cannot be read ({err}): remove {entry} to {instead}") from err
    if hashlib.sha256(data).hexdigest() != sha256:
        raise CarryError(f"{entry / name}.gz is damaged: its sha256 is not the one {entry / RECORD} records")
    return data


def restore_evaluation(
    carry_root: Path, out_dir: Path, data_sha256: Optional[str]
) -> Optional[dict[str, Any]]:
    """Replace each per-episode record file of ``out_dir``'s evaluation that has fewer records than the carried
    one by the carried file (a new machine); returns the record when it restored any. Raises
    :class:`CarryError` for another dataset's records or a damaged file."""
    entry = evaluation_entry(carry_root, out_dir)
    record = _carried(entry, data_sha256)
    if record is None:
        return None
    restored = False
    for name, carried in record["records"].items():
        target = out_dir / name
        have = _complete_lines(target).count(b"\n") if target.is_file() else 0
        if have >= int(carried["records"]):
            continue
        atomic_write_bytes(target, _read_carried(entry, name, carried["sha256"], "evaluate again"))
        restored = True
    return record if restored else None


SEGMENTER = "segmenter.pth"  # the segmenter stage's checkpoint, in its work folder


def save_segmenter(work_dir: Path, carry_root: Path, data_sha256: Optional[str]) -> Optional[dict[str, Any]]:
    """Carry the pre-trained segmenter of ``work_dir`` (the ``segmenter`` stage's folder; ~5 MB gzipped): a new
    machine then reads the same chi_hat as the store and the CM2 trainings made so far, instead of a segmenter
    trained again. Returns the record (None before the stage wrote it); an unchanged one is not written again."""
    source = work_dir / SEGMENTER
    if not source.is_file():
        return None
    data = source.read_bytes()
    entry = carry_root / work_dir.name
    record = {
        "data_sha256": data_sha256,
        "file": SEGMENTER,
        "sha256": hashlib.sha256(data).hexdigest(),
        "work_folder": work_dir.name,
    }
    record_path = entry / RECORD
    if record_path.is_file() and json.loads(record_path.read_text()) == record:
        return record
    atomic_write_bytes(entry / f"{SEGMENTER}.gz", gzip.compress(data, mtime=0))
    atomic_write_json(record_path, record)  # last: a record names only files that are complete
    return record


def restore_segmenter(
    carry_root: Path, work_dir: Path, data_sha256: Optional[str]
) -> Optional[dict[str, Any]]:
    """Put the carried segmenter back into ``work_dir`` when it has none; returns the record when it did.
    :class:`CarryError` for another dataset's segmenter or a damaged file."""
    entry = carry_root / work_dir.name
    record = _carried(entry, data_sha256)
    if record is None or (work_dir / SEGMENTER).is_file():
        return None
    atomic_write_bytes(
        work_dir / SEGMENTER, _read_carried(entry, SEGMENTER, record["sha256"], "train it again")
    )
    return record


def discard(carry_root: Path, work_folder: str) -> bool:
    """Remove what is carried for ``work_folder`` (its training state or its evaluations' records), as a forced
    rerun starts from nothing and must not get them back later; returns whether there was anything."""
    entry = carry_root / work_folder
    if not entry.exists():
        return False
    shutil.rmtree(entry)
    return True


def evaluation_folders(work: Path) -> list[Path]:
    """The runner's evaluation output folders (``<row>-<hash>/<split>/``) under ``work`` with per-episode
    records; not those of the ``.previous`` folders that ``--force`` leaves."""
    return sorted(
        {
            p.parent
            for p in work.glob(f"*-*/*/{EPISODE_RECORDS}")
            if not p.parent.parent.name.endswith(".previous")
        }
    )


class Keeper:
    """Carries ``work_dir``'s state every ``every_s`` seconds while a training runs, and once when it ends, so
    a session cut off in the middle of a training leaves its latest resume point in the work tree::

        with Keeper(work_dir, carry_root, data_sha256):
            run_the_training()

    ``save_state=save_evaluation`` keeps an evaluation's records the same way (``work_dir`` its output folder).
    A failed save is logged with its reason and does not stop the run; the last save's record or error is in
    :attr:`record` / :attr:`error`."""

    def __init__(
        self,
        work_dir: Path,
        carry_root: Path,
        data_sha256: Optional[str],
        every_s: float = KEEP_EVERY_S,
        save_state: Callable[[Path, Path, Optional[str]], Optional[dict[str, Any]]] = save,
    ) -> None:
        if not every_s > 0:
            raise ValueError(
                f"the carry's save interval must be positive, got {every_s} s (--carry-every-min)"
            )
        self.work_dir, self.carry_root = work_dir, carry_root
        self.data_sha256, self.every_s, self.save_state = data_sha256, every_s, save_state
        self.record: Optional[dict[str, Any]] = None
        self.error: Optional[Exception] = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"carry {work_dir.name}", daemon=True)

    def save(self) -> None:
        try:
            self.record, self.error = self.save_state(self.work_dir, self.carry_root, self.data_sha256), None
        except (CarryError, OSError, RuntimeError) as err:  # a damaged or half-seen file: try again later
            self.error = err
            logger.warning(f"[carry] {self.work_dir.name}: not carried this time: {err}")

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            self.save()

    def __enter__(self) -> Keeper:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.save()


def training_folders(work: Path) -> list[Path]:
    """The experiment runner's training work folders (``model_<name>-<hash>``) under ``work``; not the
    ``.previous`` folders that ``--force`` leaves."""
    return sorted(
        p for p in work.glob("model_*-*") if (p / "checkpoints").is_dir() and p.suffix != ".previous"
    )


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, required=True, help="the runner's --work folder")
    p.add_argument(
        "--data-root", type=Path, required=True, help="the runner's --data-root (the dataset's hash)"
    )
    p.add_argument(
        "--carry",
        type=Path,
        required=True,
        help="where the states and evaluations are kept (in the repository)",
    )
    args = p.parse_args(argv)
    data = dataset_sha256(DataPaths(args.data_root.expanduser()).dataset_dir)
    for folder in training_folders(args.work.expanduser()):
        record = save(folder, args.carry, data)
        state = (
            "nothing to carry yet" if record is None else f"update {record['update']:,} ({record['file']})"
        )
        print(f"{folder.name}: {state}")
    for folder in sorted(args.work.expanduser().glob("segmenter-*")):
        if folder.suffix != ".previous" and save_segmenter(folder, args.carry, data) is not None:
            print(f"{folder.name}: {SEGMENTER}")
    for folder in evaluation_folders(args.work.expanduser()):
        record = save_evaluation(folder, args.carry, data)
        if record is not None:
            count = sum(int(f["records"]) for f in record["records"].values())
            print(f"{folder.parent.name}/{folder.name}: {count} episode records")
    return 0


if __name__ == "__main__":
    sys.exit(main())

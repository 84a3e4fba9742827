"""A compact LMDB store of training samples, written one chunk of whole episodes per transaction.

Layout (keys are ASCII):
- ``s/<episode>/<t:05d>``: one sample = a dict of numpy arrays, packed and zlib-compressed (uint8 maps compress
  ~20-50x: they are mostly void);
- ``e/<episode>``: per-episode arrays shared by its samples (instruction ids + mask, start pose, ...);
- ``d/<episode>``: the completion record ``{"num_samples": n, ...}`` (JSON), written in the *same* transaction as
  the episode's samples. A killed collection therefore leaves only complete episodes behind; a restart skips
  the episodes that have a ``d/`` record and redoes the rest;
- ``meta``: JSON about the store: what collected it, with which settings (the ``settings`` record: every
  setting its samples depend on, checked by :func:`check_store_settings` before a collection appends to the
  store and before training reads it).

LMDB grows its memory map on demand in steps of ``map_size_gb``. Opening a store checks that ``data.mdb`` holds
every page LMDB has written (a truncated copy would otherwise crash the reader with a bus error much later), and
every record is checked as it is read (zlib's checksum): damage is a :class:`StoreError` naming the store.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import zlib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import lmdb
import numpy as np

from habitat_extensions.conventions import DEFAULT_MAP

_HEADER = struct.Struct("<I")


class StoreError(ValueError):
    """A sample store that is damaged (truncated file, corrupted record) or whose settings differ from the
    config's."""


# LMDB refuses to open one environment twice in a process: read-only handles are shared per (pid, path).
_READONLY: dict[tuple[int, str], lmdb.Environment] = {}


def _drop_inherited_handles() -> None:
    """In a forked child (a DataLoader worker): LMDB handles must not cross a fork (LMDB's docs), and py-lmdb's
    "already open in this process" guard, inherited too, would refuse the child its own handle. The parent's
    read-only handles (no locks) are closed here, which unmaps them in this process only."""
    for key in [k for k in _READONLY if k[0] != os.getpid()]:
        with contextlib.suppress(lmdb.Error):
            _READONLY.pop(key).close()


os.register_at_fork(after_in_child=_drop_inherited_handles)


def pack_arrays(arrays: Mapping[str, np.ndarray], level: int = 3) -> bytes:
    """Arrays -> bytes: a JSON header (name, dtype, shape) followed by the raw buffers, zlib-compressed."""
    header, buffers = [], []
    for name, value in arrays.items():
        a = np.ascontiguousarray(value)  # (0-d arrays come back 1-d: the header keeps the real shape)
        header.append([name, a.dtype.str, list(np.shape(value))])
        buffers.append(a.tobytes())
    head = json.dumps(header).encode()
    return zlib.compress(_HEADER.pack(len(head)) + head + b"".join(buffers), level)


def unpack_arrays(blob: bytes) -> dict[str, np.ndarray]:
    raw = zlib.decompress(blob)
    (n,) = _HEADER.unpack_from(raw)
    header = json.loads(raw[_HEADER.size : _HEADER.size + n])
    offset = _HEADER.size + n
    out: dict[str, np.ndarray] = {}
    for name, dtype, shape in header:
        dt = np.dtype(dtype)
        count = int(np.prod(shape)) if shape else 1
        out[name] = np.frombuffer(raw, dtype=dt, count=count, offset=offset).reshape(tuple(shape)).copy()
        offset += count * dt.itemsize
    return out


def _open_lmdb(path: Path, **kwargs: Any) -> lmdb.Environment:
    try:
        return lmdb.open(str(path), **kwargs)
    except lmdb.Error as err:
        raise StoreError(f"sample store {path} cannot be opened (damaged data.mdb?): {err}") from err


def _check_pages(env: lmdb.Environment, path: Path) -> None:
    """data.mdb must hold every page up to the last one LMDB wrote; a shorter file is a truncated copy."""
    data = path / "data.mdb"
    if not data.is_file():
        return
    needed = (env.info()["last_pgno"] + 1) * env.stat()["psize"]
    size = data.stat().st_size
    if size < needed:
        env.close()
        raise StoreError(
            f"sample store {path} is damaged: data.mdb has {size} bytes, but its pages reach {needed} bytes "
            "(a truncated copy?); collect it again or restore it"
        )


def _json(raw: bytes, what: str, path: Path) -> Any:
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError) as err:
        raise StoreError(f"sample store {path} is damaged: {what} is not JSON ({err})") from err


def _unpack(blob: bytes, what: str, path: Path) -> dict[str, np.ndarray]:
    try:
        return unpack_arrays(blob)
    except (zlib.error, ValueError, struct.error, UnicodeDecodeError) as err:
        raise StoreError(f"sample store {path} is damaged: {what} cannot be decoded ({err})") from err


class SampleStore:
    """Read/write access to one LMDB store directory."""

    def __init__(
        self, path: str | Path, readonly: bool = False, map_size_gb: float = 1.0, compression_level: int = 3
    ) -> None:
        self.path = Path(path)
        self.readonly = readonly
        self.level = compression_level
        self._grow = int(map_size_gb * (1 << 30))
        if readonly:
            if not (self.path / "data.mdb").is_file():
                raise FileNotFoundError(
                    f"no sample store at {self.path} (data.mdb missing): collect data first"
                )
            key = (os.getpid(), str(self.path.resolve()))
            if key not in _READONLY:
                env = _open_lmdb(self.path, readonly=True, lock=False, readahead=False, max_readers=512)
                _check_pages(env, self.path)
                _READONLY[key] = env
            self.env = _READONLY[key]
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            self.env = _open_lmdb(self.path, map_size=self._grow, max_dbs=0, readahead=False)
            _check_pages(self.env, self.path)
            # Reopening an existing, larger store: start from its current size.
            current = self.env.info()["map_size"]
            used = (self.path / "data.mdb").stat().st_size if (self.path / "data.mdb").exists() else 0
            if used + self._grow > current:
                self.env.set_mapsize(used + self._grow)

    def close(self) -> None:
        if self.readonly:
            return  # shared handle (see _READONLY); it lives as long as the process
        self.env.close()
        # A read-only handle opened before this write would not see the new map size: drop it.
        _READONLY.pop((os.getpid(), str(self.path.resolve())), None)

    def __enter__(self) -> SampleStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- writing -------------------------------------------------------------------------------------------
    def write_episodes(
        self, episodes: Iterable[tuple[str, Mapping[str, np.ndarray], list[Mapping[str, np.ndarray]], dict]]
    ) -> int:
        """Write (key, episode arrays, samples, info) of whole episodes in ONE transaction; returns bytes written.

        The completion record ``d/<key>`` is part of that transaction, so a kill never leaves half an episode.
        """
        items: list[tuple[bytes, bytes]] = []
        for key, episode_arrays, samples, info in episodes:
            if "/" in key:
                raise ValueError(f"episode key {key!r} must not contain '/'")
            items.append((f"e/{key}".encode(), pack_arrays(episode_arrays, self.level)))
            sample_bytes = 0
            for t, sample in enumerate(samples):
                blob = pack_arrays(sample, self.level)
                sample_bytes += len(blob)
                items.append((f"s/{key}/{t:05d}".encode(), blob))
            record = {**info, "num_samples": len(samples), "sample_bytes": sample_bytes}
            items.append((f"d/{key}".encode(), json.dumps(record).encode()))
        while True:
            try:
                with self.env.begin(write=True) as txn:
                    for k, v in items:
                        txn.put(k, v)
                break
            except lmdb.MapFullError:
                self.env.set_mapsize(self.env.info()["map_size"] + self._grow)
        return sum(len(v) for _, v in items)

    def write_meta(self, meta: dict) -> None:
        with self.env.begin(write=True) as txn:
            txn.put(b"meta", json.dumps(meta).encode())

    # ---- reading -------------------------------------------------------------------------------------------
    def meta(self) -> dict:
        with self.env.begin() as txn:
            raw = txn.get(b"meta")
        return _json(raw, "the meta record", self.path) if raw else {}

    def completed(self) -> dict[str, dict]:
        """Completion records of every finished episode: key -> {"num_samples", "sample_bytes", ...}."""
        out: dict[str, dict] = {}
        with self.env.begin() as txn:
            cursor = txn.cursor()
            if cursor.set_range(b"d/"):
                for k, v in cursor:
                    if not k.startswith(b"d/"):
                        break
                    out[k[2:].decode()] = _json(
                        v, f"completion record {k.decode(errors='replace')}", self.path
                    )
        return out

    def index(self) -> list[tuple[str, int]]:
        """(episode key, step) of every stored sample of completed episodes, in a fixed (sorted) order."""
        return [(key, t) for key, rec in sorted(self.completed().items()) for t in range(rec["num_samples"])]

    def get_sample(self, key: str, t: int) -> dict[str, np.ndarray]:
        with self.env.begin() as txn:
            blob = txn.get(f"s/{key}/{t:05d}".encode())
        if blob is None:
            raise KeyError(f"sample {key}/{t} not in store {self.path}")
        return _unpack(blob, f"sample {key}/{t}", self.path)

    def get_episode(self, key: str) -> dict[str, np.ndarray]:
        with self.env.begin() as txn:
            blob = txn.get(f"e/{key}".encode())
        if blob is None:
            raise KeyError(f"episode {key} not in store {self.path}")
        return _unpack(blob, f"episode {key}", self.path)

    def bytes_per_sample(self) -> float:
        records = self.completed().values()
        n = sum(r["num_samples"] for r in records)
        return sum(r["sample_bytes"] for r in records) / max(n, 1)

    def __len__(self) -> int:
        return sum(r["num_samples"] for r in self.completed().values())


def store_geometry(meta: Mapping[str, Any]) -> dict[str, Any] | None:
    """The map geometry record of a store's meta (in its ``settings``; older stores record ``geometry`` beside
    them or only ``map_size``), or None for a store that records none."""
    settings = meta.get("settings") or {}
    if "geometry" in settings:
        return dict(settings["geometry"])
    if "geometry" in meta:
        return dict(meta["geometry"])
    if "map_size" not in meta:
        return None
    return {
        "size": int(meta["map_size"]),
        "cell_size": DEFAULT_MAP.cell_size,
        "heatmap_downsample": DEFAULT_MAP.heatmap_downsample,
    }


def describe(path: str | Path) -> dict[str, Any]:
    """Summary numbers of a store (episodes, samples, bytes per sample, size on disk)."""
    with SampleStore(path, readonly=True) as store:
        done = store.completed()
        return {
            "episodes": len(done),
            "samples": sum(r["num_samples"] for r in done.values()),
            "bytes_per_sample": store.bytes_per_sample(),
            "disk_bytes": (Path(path) / "data.mdb").stat().st_size,
        }


def check_store_settings(
    recorded: Mapping[str, Any] | None, expected: Mapping[str, Any], path: str | Path
) -> None:
    """A :class:`StoreError` naming every setting whose recorded value (a store's ``meta["settings"]``)
    differs from ``expected``; a store that records none (an older one) is not checked."""
    if not recorded:
        return
    differ = {k: (recorded[k], v) for k, v in expected.items() if k in recorded and recorded[k] != v}
    if differ:
        listed = "; ".join(f"{k}: store {a!r}, config {b!r}" for k, (a, b) in sorted(differ.items()))
        raise StoreError(
            f"sample store {path} was collected with other settings than this config's ({listed}): use another "
            "cm2.data.store_path, or the settings it was collected with"
        )

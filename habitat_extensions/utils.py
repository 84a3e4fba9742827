"""Small helpers shared across the project: config access, atomic file writes and output-folder locks."""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Union

PathLike = Union[str, os.PathLike]
logger = logging.getLogger(__name__)


def config_get(config: Any, key: str, default: Any) -> Any:
    """``config[key]`` or ``default``: an OmegaConf / dict config (``.get``) or a plain object (attribute)."""
    return config.get(key, default) if hasattr(config, "get") else getattr(config, key, default)


@contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one ``os.replace``.

    A reader, or a killed writer, never sees a partial file: the name appears only once the bytes are on disk.
    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def file_sha256(path: PathLike) -> str:
    """The sha256 of a file's bytes (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: PathLike, obj: Any, **dumps_kwargs: Any) -> Path:
    dumps_kwargs.setdefault("indent", 1)
    return atomic_write_text(path, json.dumps(obj, **dumps_kwargs) + "\n")


class FolderLockedError(RuntimeError):
    """Another live run holds the lock of an output folder."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def lock_file_of(folder: PathLike) -> Path:
    """Where the lock of an output folder lives: beside it (``.<name>.lock``), so the folder holds only outputs."""
    folder = Path(folder)
    return folder.parent / f".{folder.name}.lock"


@contextmanager
def folder_lock(lock_file: PathLike, what: str) -> Iterator[None]:
    """Hold an exclusive lock on ``lock_file`` (the lock of one output folder) for the duration.

    The lock is an ``flock`` on the file, so the kernel drops it when its holder dies: a killed run's lock is
    stale from that moment and the next run takes it over (and says so). While a live run holds it, another
    gets a :class:`FolderLockedError` naming ``what``, the holder's pid, host and start time. The file stays
    (removing it would race with a run opening it); a clean end empties it.
    """
    lock_file = Path(lock_file)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    handle = open(lock_file, "a+")
    try:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown holder"
            raise FolderLockedError(
                f"{what} is in use by another run ({holder}); wait for it to finish or stop it "
                f"(lock: {lock_file})"
            ) from None
        handle.seek(0)
        previous = handle.read().strip()
        if previous:
            pid = int(previous.split()[1]) if previous.startswith("pid ") else -1
            if pid != os.getpid() and not (pid > 0 and _pid_alive(pid)):
                logger.warning(f"{what}: taking over the stale lock of a run that stopped ({previous})")
        handle.seek(0)
        handle.truncate()
        handle.write(
            f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
        )
        handle.flush()
        try:
            yield
        finally:
            handle.seek(0)
            handle.truncate()  # a clean end leaves an empty file: a holder named in it was killed
    finally:
        handle.close()  # closing releases the flock


__all__ = [
    "FolderLockedError",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "config_get",
    "file_sha256",
    "folder_lock",
    "lock_file_of",
]

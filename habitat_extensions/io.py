"""Atomic, byte-reproducible reading and writing of ``.json.gz`` dataset files, with errors that name the file."""

from __future__ import annotations

import gzip
import io
import json
import os
import zlib
from pathlib import Path
from typing import Any, Optional, Union

from habitat_extensions.utils import atomic_write_bytes

PathLike = Union[str, "os.PathLike[str]"]


class DatasetError(ValueError):
    """A dataset file (or one episode in it) is missing, malformed or inconsistent."""

    def __init__(self, message: str, file: Optional[PathLike] = None, episode_id: Any = None) -> None:
        self.file = None if file is None else str(file)
        self.episode_id = episode_id
        where = []
        if self.file is not None:
            where.append(self.file)
        if episode_id is not None:
            where.append(f"episode {episode_id}")
        super().__init__(f"{': '.join(where)}: {message}" if where else message)


def json_gz_bytes(obj: Any, compresslevel: int = 6) -> bytes:
    """gzip'd JSON with a fixed header (no file name, mtime 0) so equal content gives equal bytes."""
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0, compresslevel=compresslevel) as gz:
        gz.write(json.dumps(obj).encode("utf-8"))
    return buf.getvalue()


def write_json_gz(path: PathLike, obj: Any, compresslevel: int = 6) -> Path:
    """Atomically write ``obj`` as ``.json.gz``."""
    return atomic_write_bytes(path, json_gz_bytes(obj, compresslevel))


def write_json(path: PathLike, obj: Any) -> Path:
    """Atomically write ``obj`` as indented, key-sorted JSON (manifests, benchmark results)."""
    return atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode("utf-8"))


def read_json_gz(path: PathLike) -> Any:
    """Load a ``.json.gz`` (or plain ``.json``) file; a missing or malformed file raises :class:`DatasetError`."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("file not found", file=path)
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rt", encoding="utf-8") as f:
                return json.load(f)
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as err:
        raise DatasetError(
            f"malformed JSON ({err.msg} at line {err.lineno} column {err.colno})", file=path
        ) from err
    except (OSError, EOFError, zlib.error, UnicodeDecodeError) as err:
        raise DatasetError(f"unreadable or truncated gzip file ({err})", file=path) from err

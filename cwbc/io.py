"""Result files: atomic writes (a file is either complete or absent, never half-written) and the one
JSON conversion every result uses."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "JsonLinesFile",
    "read_text",
    "write_text_atomic",
    "write_bytes_atomic",
    "save_npz_atomic",
    "to_jsonable",
    "write_json_atomic",
]


def read_text(path: str | os.PathLike[str], what: str = "file") -> str:
    """The UTF-8 text of ``path``; a missing, unreadable or non-UTF-8 file raises ``ValueError``
    naming ``what`` and the path (input files never end in a traceback)."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise ValueError(f"{what} {path} is a folder, not a file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file") from None
    except OSError as exc:
        raise ValueError(f"{what} {path} cannot be read: {exc.strerror}") from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; result files are ordinary files
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    write_bytes_atomic(path, text.encode("utf-8"))


def save_npz_atomic(path: str | os.PathLike[str], **arrays: ArrayLike) -> None:
    """``numpy.savez_compressed`` into ``path`` atomically."""
    buf = io.BytesIO()
    # the stub reads a ``**dict`` of arrays as possibly filling the keyword ``allow_pickle: bool``
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    write_bytes_atomic(path, buf.getvalue())


def to_jsonable(obj: object) -> Any:
    """Dataclasses, mappings, sequences, numpy arrays and scalars -> JSON-ready Python.

    Non-finite floats (NaN, inf) become None (JSON has no NaN); fields starting with ``_`` are
    left out; anything else unknown becomes its ``repr``.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj) if not f.name.startswith("_")
        }
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return repr(obj)


def write_json_atomic(path: str | os.PathLike[str], data: object, indent: int | None = 2) -> None:
    """``data`` (through :func:`to_jsonable`) as strict JSON (no NaN) into ``path``, atomically."""
    write_text_atomic(path, json.dumps(to_jsonable(data), indent=indent, allow_nan=False) + "\n")


class JsonLinesFile:
    """An append-only JSON-lines file: one record a line, flushed as it is written (a crash leaves
    every line written so far readable); thread-safe; ``path=None`` writes nothing.
    Subclasses turn their records into lines (:meth:`write_line`)."""

    def __init__(self, path: str | os.PathLike[str] | None) -> None:
        self.path = None if path is None else Path(path)
        self._lock = threading.Lock()
        self._fh: io.TextIOWrapper | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "w", encoding="utf-8", buffering=1)  # closed by close()

    @property
    def is_open(self) -> bool:
        return self._fh is not None

    def write_line(self, line: str) -> None:
        """Append ``line`` (no newline in it) and flush."""
        with self._lock:
            if self._fh is not None:
                self._fh.write(line + "\n")
                self._fh.flush()

    def close(self) -> None:
        """Flush, fsync and close (idempotent)."""
        with self._lock:
            if self._fh is not None:
                self._fh.flush()
                os.fsync(self._fh.fileno())
                self._fh.close()
                self._fh = None

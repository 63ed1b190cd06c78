"""Atomic writes: a results file is either the old one or the complete new one, never half."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_with(path, write) -> Path:
    """``write(f)`` into a temporary file next to ``path``, then renamed over it. A failed write
    (a full disk: OSError ENOSPC) leaves the old file and raises the OSError naming ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; results are meant to be shared
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and e.filename in (None, tmp):
            e.filename = str(path)  # the file the caller asked for, not the temporary one
        raise
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    return atomic_write_with(path, lambda f: f.write(data))


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_with(path, lambda f: f.write(text.encode()))


def atomic_write_json(path, obj) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def atomic_savez(path, arrays: dict, compress: bool = True) -> Path:
    save = np.savez_compressed if compress else np.savez
    return atomic_write_with(path, lambda f: save(f, **arrays))


def remove_stale(folder, names) -> list[str]:
    """Delete ``names`` (files in ``folder``) and the temporary files an interrupted atomic write
    left behind; return what was deleted."""
    folder = Path(folder)
    removed = []
    for path in [*(folder / n for n in names), *folder.glob(".*.tmp")]:
        if path.is_file() or path.is_symlink():
            path.unlink()
            removed.append(path.name)
    return removed

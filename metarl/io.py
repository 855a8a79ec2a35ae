"""Files metarl writes and reads: atomic saves, inter-process locks, artefacts loaded with a clear
error, and the cache of trained models and data sets keyed by a hash of their settings."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Callable, TypeVar

import torch
from filelock import FileLock

log = logging.getLogger(__name__)

T = TypeVar("T")


class BrokenArtefact(ValueError):
    """A checkpoint or data file that exists but cannot be used: truncated, corrupt, or of another kind."""


def atomic_save(obj, path: str | os.PathLike) -> None:
    """torch.save to a temporary file in the same folder, then rename (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def cache_lock(path: str | os.PathLike):
    """An inter-process lock beside a cached file (``.<name>.lock``): parallel sweep jobs that need
    the same CGAN or data set make it once."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(str(path.with_name(f".{path.name}.lock")))


def settings_hash(settings) -> str:
    """12 hex digits of the SHA-256 of ``settings`` (JSON-able: dicts, lists, dataclasses as dicts) as
    sorted JSON: the key in a cache entry's file name."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:12]


def file_hash(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_artefact(path: str | os.PathLike, what: str, keys: tuple[str, ...] = ()) -> dict:
    """``torch.load(path, weights_only=True)`` of a dict holding ``keys``; a missing file is a
    FileNotFoundError and an unreadable or foreign one a :class:`BrokenArtefact`, each naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        stored = torch.load(path, weights_only=True)
    except Exception as err:  # truncated zip, not a torch file, a pickle of other classes: all one answer
        raise BrokenArtefact(f"{path} is not a readable {what} ({type(err).__name__}: {err})") from err
    missing = [k for k in keys if not isinstance(stored, dict) or k not in stored]
    if missing:
        raise BrokenArtefact(f"{path} is not a {what}: it has no {missing}")
    return stored


def cached(path: str | os.PathLike, load: Callable[[Path], T | None], build: Callable[[], T], what: str) -> T:
    """The cache entry at ``path``: ``load(path)`` when the file is there and complete (``load``
    returns None for an entry to finish, e.g. a checkpoint to resume), else ``build()``, which writes
    it (atomically). One process builds while the others wait on the lock. An entry that fails to
    load (:class:`BrokenArtefact`) is removed and rebuilt, with a warning."""
    path = Path(path)
    with cache_lock(path):
        if path.is_file():
            try:
                value = load(path)
            except BrokenArtefact as err:
                log.warning("the cached %s is broken, rebuilding it: %s", what, err)
                path.unlink()
            else:
                if value is not None:
                    log.info("using the cached %s %s", what, path)
                    return value
        log.info("making the %s (cached at %s)", what, path)
        return build()

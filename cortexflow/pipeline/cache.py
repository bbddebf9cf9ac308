"""Content-addressed caching of step results, so that re-running a pipeline reuses finished work.

A step's key is the SHA-256 of a canonical encoding of its name, its parameters
and its inputs (arrays by their bytes, files by their content). Results are
dictionaries of numpy arrays stored as ``.npz`` (loaded with ``allow_pickle=False``,
so a cache never executes code) with a SHA-256 of their content, and published by an
atomic rename. An entry that does not read back, or whose checksum differs, is damaged:
it is removed and recomputed. A cache that cannot be written (full disk, read-only
directory) only costs the reuse: the run goes on.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..io.hdf5 import sha256
from ..utils import logger

__all__ = ["hash_key", "Cache"]


def _canonical(value):
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, Path):
        return {"file": value.name, "sha256": sha256(value)}
    if isinstance(value, np.ndarray):
        digest = hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()
        return {"array": digest, "shape": list(value.shape), "dtype": value.dtype.str}
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"hash_key: cannot hash a {type(value).__name__}; use dicts, lists, scalars, arrays or Paths")


_CHECKSUM = "__sha256__"


def _checksum(arrays) -> str:
    """SHA-256 of named arrays: names, dtypes, shapes and bytes."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def hash_key(*parts) -> str:
    """SHA-256 hex key of ``parts`` (dicts, lists, scalars, strings, numpy arrays, Paths to files).

    Examples
    --------
    >>> hash_key("levelset", {"spacing": 1.0}) == hash_key("levelset", {"spacing": 1.0})
    True
    >>> hash_key("levelset", {"spacing": 1.0}) == hash_key("levelset", {"spacing": 2.0})
    False
    """
    text = json.dumps(_canonical(list(parts)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


class Cache:
    """A directory of step results keyed by :func:`hash_key`.

    Parameters
    ----------
    directory : path-like or None
        Where results live; ``None`` disables caching (every lookup misses).

    Attributes
    ----------
    hits : list of str
        The steps whose results were found, in the order they were loaded.
    """

    def __init__(self, directory):
        self.directory = None if directory is None else Path(directory)
        self.hits = []

    def _file(self, step, key) -> Path:
        return self.directory / f"{step}-{key[:32]}.npz"

    def load(self, step, key):
        """The stored arrays of ``step`` under ``key``, or None (also for a damaged entry, which is removed)."""
        if self.directory is None:
            return None
        path = self._file(step, key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
            stored = str(arrays.pop(_CHECKSUM))
        except Exception as err:  # noqa: BLE001 - a damaged zip raises anything (BadZipFile, EOFError, zlib.error, ...)
            problem = f"unreadable ({type(err).__name__}: {err})"
        else:
            if stored == _checksum(arrays):
                self.hits.append(step)
                return arrays
            problem = "its checksum does not match its content"
        logger.warning("%s: damaged cache entry, %s; removed, recomputing", path, problem)
        path.unlink(missing_ok=True)
        return None

    def store(self, step, key, arrays):
        """Store a dict of arrays atomically, with their checksum; a failure to write only loses the reuse."""
        if self.directory is None:
            return
        path = self._file(step, key)
        tmp = path.with_name(path.name + ".tmp")
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as handle:
                np.savez(handle, **arrays, **{_CHECKSUM: np.array(_checksum(arrays))})
            os.replace(tmp, path)
        except OSError as err:
            tmp.unlink(missing_ok=True)
            logger.warning("%s: not cached (%s); the run goes on without it", path, err.strerror or err)

    def get_or_compute(self, step, key, compute):
        """``load(step, key)`` or else ``compute()`` (a dict of arrays), stored; returns (arrays, hit)."""
        found = self.load(step, key)
        if found is not None:
            return found, True
        arrays = compute()
        self.store(step, key, arrays)
        return arrays, False

"""Small helpers every layer shares: file digests, wall-clock medians, bounded caches."""

from __future__ import annotations

import hashlib
import statistics
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

V = TypeVar("V")
_MISSING = object()


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes, read in blocks."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def median_ms(fn: Callable[[], Any], repeats: int, warmup: int = 3) -> float:
    """Median wall time of ``fn()`` in milliseconds, after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


class OwnerCache:
    """Bounded per-owner caches: for each owner (held weakly), the latest ``size`` keys.

    ``get(owner, key, make)`` answers the kept value, or makes it (outside the lock, so a
    slow ``make`` never blocks other readers), keeps it and drops the least recently used
    key beyond ``size``. Safe across threads; an owner's entries go with the owner.

    Args:
        size: keys kept per owner.
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._owners: weakref.WeakKeyDictionary[Any, OrderedDict[Any, Any]] = \
            weakref.WeakKeyDictionary()
        self._lock = threading.Lock()

    def get(self, owner: Any, key: Any, make: Callable[[], V]) -> V:
        """The value of ``(owner, key)``, made by ``make()`` the first time."""
        with self._lock:
            kept = self._owners.setdefault(owner, OrderedDict())
            value = kept.get(key, _MISSING)
            if value is not _MISSING:
                kept.move_to_end(key)
                return value  # type: ignore[no-any-return]
        value = make()
        with self._lock:
            kept[key] = value
            kept.move_to_end(key)
            while len(kept) > self.size:
                kept.popitem(last=False)
        return value

    def forget(self, owner: Any) -> None:
        """Drop every value kept for ``owner``."""
        with self._lock:
            self._owners.pop(owner, None)

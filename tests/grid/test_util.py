"""The shared helpers: file digests and wall-clock medians."""

from __future__ import annotations

import hashlib
import time

import pytest

from grid.util import file_sha256, median_ms


def test_file_sha256_reads_every_block(tmp_path):
    data = bytes(range(256)) * 9000  # several 1 MiB blocks' worth, not a multiple
    path = tmp_path / "blob.bin"
    path.write_bytes(data)
    assert file_sha256(path) == hashlib.sha256(data).hexdigest()
    assert file_sha256(str(path)) == file_sha256(path)


def test_median_ms_counts_calls_and_measures_time():
    calls = []
    ms = median_ms(lambda: (calls.append(1), time.sleep(0.002)), repeats=5, warmup=2)
    assert len(calls) == 7
    assert 1.5 <= ms < 200


def test_owner_cache_keeps_the_latest_keys_per_owner():
    import gc

    from grid.util import OwnerCache

    class Owner:
        pass

    cache, made = OwnerCache(2), []

    def make(v):
        made.append(v)
        return v * 10

    a, b = Owner(), Owner()
    assert cache.get(a, 1, lambda: make(1)) == 10
    assert cache.get(a, 1, lambda: make(99)) == 10  # kept: not made again
    cache.get(a, 2, lambda: make(2))
    cache.get(a, 1, lambda: make(1))  # 1 is now the most recent
    cache.get(a, 3, lambda: make(3))  # drops 2, the least recent
    assert cache.get(a, 1, lambda: make(-1)) == 10
    assert cache.get(a, 2, lambda: make(2)) == 20 and made == [1, 2, 3, 2]
    assert cache.get(b, 1, lambda: make(7)) == 70  # another owner, its own entries

    def fail():
        raise RuntimeError("no")

    with pytest.raises(RuntimeError):
        cache.get(b, 5, fail)
    assert cache.get(b, 5, lambda: make(5)) == 50  # a failed make keeps nothing
    c = Owner()
    cache.get(c, 1, lambda: make(4))
    cache.forget(c)
    assert cache.get(c, 1, lambda: make(6)) == 60  # forgotten: made anew
    assert cache.get(b, 5, lambda: make(-5)) == 50  # the other owner's entries stay
    del a, c
    gc.collect()
    assert len(cache._owners) == 1  # an owner's entries go with it

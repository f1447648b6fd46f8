"""The shared helpers: file digests and wall-clock medians."""

from __future__ import annotations

import hashlib
import time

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

"""services.wire.allocator: freed megabyte buffers are reused, not re-faulted (issue 36)."""

from __future__ import annotations

import platform
import resource

import lz4.block
import numpy as np
import pytest

from services.wire.allocator import keep_freed_memory


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_megabyte_decodes_reuse_their_pages_after_keep_freed_memory():
    # A shuffled-float-like block: LZ4's output is a fresh 1 MB bytes object per call, as in
    # the codec. Without the thresholds every call touches ~256 new pages (measured ~600
    # faults per learner chunk); with them the heap hands the same pages back.
    raw = np.random.default_rng(0).integers(0, 4, size=1 << 20, dtype=np.uint8).tobytes()
    block = lz4.block.compress(raw, store_size=False)
    assert keep_freed_memory() is True
    assert keep_freed_memory() is True  # idempotent
    for _ in range(3):  # the heap grows to its working size once
        lz4.block.decompress(block, uncompressed_size=len(raw))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    calls = 50
    for _ in range(calls):
        assert len(lz4.block.decompress(block, uncompressed_size=len(raw))) == len(raw)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults / calls < 16, f"{faults / calls:.0f} minor page faults per 1 MB decode; expected the pages reused"

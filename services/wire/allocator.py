"""The C allocator of a process that receives chunks: keep freed megabyte buffers for reuse.

Every Submit allocates and frees a handful of buffers of about a megabyte (gRPC's receive
slices, the protobuf parse's bytes, LZ4's output, the decoded columns). glibc's malloc
serves a buffer above its mmap threshold (128 KiB at first, adjusted upwards only as far
as the largest buffer freed so far) from a fresh mapping and returns the top of a heap to
the kernel once more than the trim threshold is free (twice that threshold), so buffer
after buffer starts on untouched pages: ~600 page faults per 1 MB decode, which cost more
CPU than the LZ4 decode itself (measured, issue 36: `lz4.block.decompress` of a learner
chunk's observations 1.86 ms with 599 minor faults a call, 0.31 ms with none; the whole
decode of a 1,024 agent-step chunk 9.8 -> 5.6 us per agent-step).

`keep_freed_memory` raises both thresholds (mallopt), so freed buffers stay in the heap and
the next chunk reuses pages already mapped. The cost is memory the process keeps after a
peak: at most `TRIM_THRESHOLD` bytes free at the top of each heap, plus fragmentation;
a service's buffers are bounded anyway (InputLimits, BatchAssembler caps). Other C
libraries (musl, macOS) have no mallopt: there the call does nothing and says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

# mallopt parameters (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Buffers up to this size come from the heap (glibc's ceiling for it on 64-bit:
# DEFAULT_MMAP_THRESHOLD_MAX, 32 MiB; a larger value is refused): a chunk of the stage-1
# presets is about 1 MB; a rarer larger buffer is mapped as before.
MMAP_THRESHOLD = 32 << 20
# Free memory a heap keeps at its top before it is returned to the kernel: several rounds'
# worth of chunk buffers of one handler thread.
TRIM_THRESHOLD = 256 << 20

_done: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (module docstring); True when
    set (also on a second call), False where the C library has no mallopt."""
    global _done
    if _done is not None:
        return _done
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        log.info("allocator: the C library (%s) has no mallopt; chunk buffers are allocated as it does", name)
        _done = False
        return _done
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    if not ok:
        log.warning("allocator: mallopt refused the mmap / trim thresholds; chunk buffers start on fresh pages")
    _done = ok
    return _done

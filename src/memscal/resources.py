"""This process's memory: its resident size now and its peak, from /proc (Linux).

The peak is VmHWM, the high-water mark of this process's own address space. getrusage's
ru_maxrss is not: a process started from a large parent (a benchmark holding a simulated
drive) carries the parent's resident size over the exec, because Linux folds the old
address space's high-water mark into it.

The heap (glibc): a long calibration allocates and frees arrays of growing sizes (a
block's samples, a pass's per-interval arrays) between long-lived small objects (the
graph's factors). glibc's malloc serves allocations below its mmap threshold from the heap,
and raises that threshold up to 32 MB as large blocks are freed; the freed space between
live objects then stays resident. ``bound_heap`` holds the threshold at 128 kB (every large
array mapped on its own and unmapped when freed) and ``trim_heap`` returns free heap pages
to the kernel; both do nothing where the C library is not glibc.

Public names: rss_bytes, peak_rss_mb, bound_heap, trim_heap.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import resource

_M_MMAP_THRESHOLD = -3          # glibc mallopt parameter
#: Allocations from this size on are mapped on their own, bytes (glibc's initial value).
MMAP_THRESHOLD_BYTES = 128 * 1024


@functools.lru_cache(maxsize=1)
def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def bound_heap() -> bool:
    """Fix glibc's mmap threshold at MMAP_THRESHOLD_BYTES (see above); True where set."""
    libc = _libc()
    return bool(libc is not None and libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))


def trim_heap() -> None:
    """Give the heap's free pages back to the kernel (glibc malloc_trim)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


def rss_bytes() -> int:
    """Resident memory now, bytes (0 where /proc is not there)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


def peak_rss_mb() -> float:
    """Peak resident memory of this process, MB: VmHWM, else ru_maxrss (see above)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0    # Linux: kB

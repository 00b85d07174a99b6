"""This process's memory: its resident size now and its peak, from /proc (Linux).

The peak is VmHWM, the high-water mark of this process's own address space. getrusage's
ru_maxrss is not: a process started from a large parent (a benchmark holding a simulated
drive) carries the parent's resident size over the exec, because Linux folds the old
address space's high-water mark into it.

Public names: rss_bytes, peak_rss_mb.
"""

from __future__ import annotations

import os
import resource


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

"""memscal.resources: the peak is this process's own, also when a large parent started it
(what the benchmarks' children report)."""

import subprocess
import sys

import numpy as np

from memscal.resources import peak_rss_mb, rss_bytes


def test_the_peak_follows_what_this_process_touches():
    block = np.ones(80 * 2**20 // 8)           # 80 MB, every page written
    now_mb = rss_bytes() / 2**20
    assert now_mb >= 70
    assert peak_rss_mb() >= now_mb
    del block


def test_a_child_of_a_large_parent_reports_its_own_peak():
    """The parent holds 400 MB: the child's peak is its own interpreter's (getrusage's
    ru_maxrss of such a child carries the parent's resident size over the exec)."""
    held = np.ones(400 * 2**20 // 8)
    out = subprocess.run([sys.executable, "-c",
                          "from memscal.resources import peak_rss_mb; print(peak_rss_mb())"],
                         capture_output=True, text=True, check=True)
    assert float(out.stdout) < 150.0
    assert held[-1] == 1.0


_HEAP = r"""
import sys
import numpy as np
from memscal.resources import bound_heap, rss_bytes
if sys.argv[1] == "bound":
    assert bound_heap()
big = np.ones(8 * 2**20 // 8)
del big                                   # glibc's dynamic threshold rises to 8 MB here
keep, blocks = [], []
for i in range(60):
    blocks.append(np.ones(2**20 // 8))    # 1 MB each
    keep.append(np.ones(16))
before = rss_bytes()
del blocks
print((before - rss_bytes()) / 2**20)
"""


def test_with_the_heap_bounded_freed_arrays_leave_at_once():
    """After an 8-MB array is freed, sixty 1-MB arrays are freed: with bound_heap all
    60 MB leave the resident set (measured 60.2; without it, glibc 2.36 kept ~12 MB of
    them in its heap: 47.9 returned). In a fresh process (mallopt is process-wide)."""
    got = float(subprocess.run([sys.executable, "-c", _HEAP, "bound"], check=True,
                               capture_output=True, text=True).stdout)
    assert got >= 58.0

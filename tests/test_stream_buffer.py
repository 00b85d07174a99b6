"""The file-backed stream buffers and arena (memscal.graph.stream_buffer): contents kept
exactly through growth and release, and released pages no longer resident in this process
(read from /proc/self/smaps, the kernel's own account of each mapping)."""

from __future__ import annotations

import numpy as np
import pytest

from memscal.graph.stream_buffer import MappedArena, StreamBuffer
from memscal.io.records import ImuSamples


def _resident_mb(arrays) -> tuple[float, float]:
    """(resident, mapped) MB of this process's mappings that hold ``arrays``."""
    starts = [a.__array_interface__["data"][0] for a in arrays]
    rss = size = 0
    current = False
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()
            if head and "-" in head[0] and len(head) >= 5:      # a mapping's first line
                lo, hi = (int(x, 16) for x in head[0].split("-"))
                current = any(lo <= s < hi for s in starts)
            elif current and head[0] == "Rss:":
                rss += int(head[1])
            elif current and head[0] == "Size:":
                size += int(head[1])
    return rss / 1024, size / 1024


def _pieces(n: int, m: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    t = np.arange(n * m) * 0.005
    th, dv = rng.standard_normal((n * m, 3)), rng.standard_normal((n * m, 3))
    return t, th, dv, [ImuSamples(t[i * m:(i + 1) * m], th[i * m:(i + 1) * m],
                                  dv[i * m:(i + 1) * m]) for i in range(n)]


@pytest.mark.parametrize("hint", [0, 10 ** 6])
def test_the_buffer_holds_the_pieces_through_growth_and_release(hint):
    t, th, dv, pieces = _pieces(40, 25000)
    buf = StreamBuffer()
    buf.capacity_hint = hint
    for i, p in enumerate(pieces):
        buf.add(p)
        if i % 7 == 0:
            buf.release()
    got = buf.get()
    assert type(got.time_s) is np.ndarray          # no memmap subclass reaches the kernels
    np.testing.assert_array_equal(got.time_s, t)
    np.testing.assert_array_equal(got.dtheta_rad, th)
    np.testing.assert_array_equal(got.dvel_m_s, dv)


def _filled(seed: int):
    """A buffer of 1e6 samples (5000 s at 200 Hz, 56 MB), the dtheta written and the
    buffer's arrays."""
    _, th, _, pieces = _pieces(40, 25000, seed=seed)
    buf = StreamBuffer()
    buf.capacity_hint = 10 ** 6
    for p in pieces:
        buf.add(p)
    got = buf.get()
    return buf, th, got, (got.time_s, got.dtheta_rad, got.dvel_m_s)


def test_released_pages_leave_the_resident_set():
    """1e6 samples (56 MB) written: resident; released: under 1 MB of them stays
    resident, and reading a window maps that window alone."""
    buf, th, got, arrays = _filled(2)
    written, mapped = _resident_mb(arrays)
    assert mapped > 50 and written > 50
    buf.release()
    assert _resident_mb(arrays)[0] < 1.0
    window = got.dtheta_rad[500000:510000].copy()     # 240 kB
    np.testing.assert_array_equal(window, th[500000:510000])
    assert _resident_mb(arrays)[0] < 2.0


def test_the_arena_returns_what_was_put_after_growth_and_release():
    rng = np.random.default_rng(3)
    arena = MappedArena(capacity=100)
    blocks = [rng.standard_normal((rng.integers(1, 20), rng.integers(1, 70)))
              for _ in range(300)]
    handles = [arena.put(b) for b in blocks]
    arena.release()
    assert arena.segments > 3
    for h, b in zip(handles, blocks, strict=True):
        np.testing.assert_array_equal(arena.get(h, b.shape), b)


def test_consecutive_puts_into_one_segment_adjoin():
    arena = MappedArena(capacity=1000)
    a, b = np.arange(300.0).reshape(100, 3), np.arange(300.0, 600.0).reshape(100, 3)
    h = arena.put(a)
    arena.put(b)
    np.testing.assert_array_equal(arena.get(h, (200, 3)), np.vstack([a, b]))


def test_the_arena_releases_its_pages_and_keeps_its_contents():
    arena = MappedArena(capacity=4 * 10 ** 6)
    blocks = [np.full((1000, 100), float(i)) for i in range(40)]        # 0.8 MB each
    handles = [arena.put(b) for b in blocks]
    probe = [arena.get(handles[0], (1,))]
    assert _resident_mb(probe)[0] > 25
    arena.release()
    assert _resident_mb(probe)[0] < 0.1
    np.testing.assert_array_equal(arena.get(handles[3], (1000, 100)), blocks[3])


def test_a_full_temporary_disk_is_a_clear_error(tmp_path, monkeypatch):
    """TMPDIR on a 4 MB tmpfs: a buffer for 1e6 samples (56 MB) is refused with the folder
    and the remedy named, not killed by a SIGBUS at a write into the mapping."""
    import subprocess
    import tempfile

    from memscal.errors import MemscalError

    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"a full disk is simulated with a small tmpfs, which needs mount rights: "
                    f"{r.stderr.strip()}")
    try:
        monkeypatch.setenv("TMPDIR", str(mnt))
        monkeypatch.setattr(tempfile, "tempdir", None)      # read TMPDIR again
        buf = StreamBuffer()
        buf.capacity_hint = 10 ** 6
        with pytest.raises(MemscalError, match=f"no room .* in {mnt} .*TMPDIR"):
            buf.add(_pieces(1, 1000)[3][0])
        small = StreamBuffer()                 # what fits still works
        small.add(_pieces(1, 1000)[3][0])
        assert small.get().time_s.size == 1000
        del small, buf                         # their mappings keep the tmpfs busy
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)

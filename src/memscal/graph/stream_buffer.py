"""The smoother's copy of a streamed record type (MEMS, reference, reference IMU samples),
kept in an unlinked temporary file mapped into memory, so that the process's resident
memory holds only the pages in use, not the drive.

Every pass over the log (the streaming chunks, each full relinearization) reads the samples
around one chunk at a time. ``release()`` after each gives the pages back to the kernel
(``madvise(MADV_DONTNEED)``): they stay in the page cache, which the kernel writes to the
file and reclaims under pressure, and the next read maps them again (a minor page fault).
The file takes the stream's size on disk (~150 MB per hour of a 200-Hz MEMS unit with a
100-Hz reference and its IMU), reserved when it is made (no room is a MemscalError naming
the folder, not a SIGBUS at a later write), in the folder ``TMPDIR`` names, and disappears
with the buffer.

The eliminations' conditionals (memscal.graph.elimination) are kept the same way, in a
MappedArena.

Public names: StreamBuffer, MappedArena, release_pages.
"""

from __future__ import annotations

import mmap
import os
import tempfile

import numpy as np

from memscal.errors import MemscalError

#: Samples copied per step when a buffer grows (bounds the pages mapped while copying).
_COPY_BLOCK = 1 << 18


def _mapped(shape: tuple[int, ...], dtype) -> np.memmap:
    """A zero-filled array of ``shape`` in an unlinked temporary file, its blocks reserved
    on disk."""
    nbytes = max(int(np.prod(shape)) * np.dtype(dtype).itemsize, 1)
    with tempfile.TemporaryFile(prefix="memscal-stream-") as f:
        try:
            # the blocks now: on a full disk a write into the mapping would be a SIGBUS
            os.posix_fallocate(f.fileno(), 0, nbytes)
        except OSError as exc:
            raise MemscalError(
                f"no room for {nbytes / 1e6:.1f} MB of the smoother's temporary files in "
                f"{tempfile.gettempdir()} ({exc.strerror}): they take ~190 MB per hour of "
                f"log; set TMPDIR to a disk with space") from None
        # the mapping keeps the file alive after the descriptor closes
        return np.memmap(f, dtype=dtype, mode="r+", shape=shape)


def _release(arr: np.memmap | None) -> None:
    """Unmap every page of a file-backed array (the kernel skips what is not mapped: 3 us
    for a 1-GB mapping with nothing resident, measured)."""
    mm = getattr(arr, "_mmap", None)
    if mm is not None:
        mm.madvise(mmap.MADV_DONTNEED)


def _grown(buf: np.memmap, used: int, need: int) -> np.memmap:
    """A larger copy (twice, or ``need`` rows) of ``buf``'s first ``used`` rows, copied a
    block at a time with both mappings released after each."""
    grown = _mapped((max(2 * buf.shape[0], need), *buf.shape[1:]), buf.dtype)
    for a in range(0, used, _COPY_BLOCK):
        b = min(a + _COPY_BLOCK, used)
        grown[a:b] = buf[a:b]
        _release(buf)
        _release(grown)
    return grown


def release_pages(arr) -> None:
    """Unmap the pages of the file-backed array that ``arr`` is a view of (nothing for an
    array in ordinary memory)."""
    while isinstance(arr, np.ndarray) and not isinstance(arr, np.memmap):
        arr = arr.base
    _release(arr)


class StreamBuffer:
    """Appends streamed records (consecutive pieces of one stream) into file-backed arrays
    that grow by doubling (amortized O(1)); ``get()`` is the record of everything so far
    (views of the arrays)."""

    def __init__(self):
        self._arrays: dict | None = None
        self._type = None
        self.n = 0
        self._view = None
        self.capacity_hint = 0
        self.last_raw_time: float | None = None     # of the pieces given to Smoother.add

    def add(self, rec) -> None:
        if rec is None or len(rec) == 0:
            return
        fields = dict(rec.__dict__)
        m = len(rec)
        if self._arrays is None:
            self._type = type(rec)
            cap = max(2 * m, 1024, self.capacity_hint)
            self._arrays = {k: None if v is None else _mapped((cap, *v.shape[1:]), v.dtype)
                            for k, v in fields.items()}
        for k, v in fields.items():
            buf = self._arrays[k]
            if buf is None or v is None:
                self._arrays[k] = None
                continue
            if self.n + m > buf.shape[0]:
                self._arrays[k] = buf = _grown(buf, self.n, self.n + m)
            buf[self.n:self.n + m] = v
        self.n += m
        self._view = None

    def get(self):
        if self._arrays is None:
            return None
        if self._view is None:
            # plain ndarray views (the compiled kernels take no ndarray subclasses)
            self._view = self._type(**{k: None if v is None else np.asarray(v[:self.n])
                                       for k, v in self._arrays.items()})
        return self._view

    def release(self) -> None:
        """Unmap every page of the arrays from this process (their contents stay)."""
        for arr in (self._arrays or {}).values():
            _release(arr)


class MappedArena:
    """Append-only float64 storage in unlinked temporary files: ``put`` an array, ``get``
    it back by the returned handle and its shape (a view). It grows by segments (each twice
    the last, or the array's size), so nothing is copied; consecutive puts into one
    segment adjoin."""

    def __init__(self, capacity: int = 1 << 16):
        self._segments = [_mapped((max(int(capacity), 1),), np.float64)]
        self._used = 0                  # in the last segment

    def allocate(self, shape: tuple[int, ...]) -> tuple[tuple[int, int], np.ndarray]:
        """Room for an array of ``shape``: its handle and a writable view of it."""
        size = int(np.prod(shape))
        seg = self._segments[-1]
        if self._used + size > seg.shape[0]:
            seg = _mapped((max(2 * seg.shape[0], size),), np.float64)
            self._segments.append(seg)
            self._used = 0
        off = self._used
        self._used += size
        return (len(self._segments) - 1, off), np.asarray(seg[off:off + size]).reshape(shape)

    def put(self, a: np.ndarray) -> tuple[int, int]:
        a = np.asarray(a, np.float64)
        handle, view = self.allocate(a.shape)
        view[...] = a
        return handle

    def get(self, handle: tuple[int, int], shape: tuple[int, ...]) -> np.ndarray:
        i, off = handle
        return np.asarray(self._segments[i][off:off + int(np.prod(shape))]).reshape(shape)

    @property
    def segments(self) -> int:
        return len(self._segments)

    def release(self) -> None:
        """Unmap every page from this process (the contents stay)."""
        for seg in self._segments:
            _release(seg)

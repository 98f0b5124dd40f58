"""Lock-free shared memory between the device loop and the solver: seqlocks and a trace ring.

Nothing here ever blocks. A :class:`Seqlock` has exactly one writer, which never waits, and any
number of readers, which retry a bounded number of times while a write is in progress and otherwise
keep the last good snapshot (so the 1 kHz loop never waits on the solver, nor the solver on it).

Protocol (Lamport / Linux ``seqlock_t``)::

    writer:  seq <- seq + 1 (odd: writing);  payload <- values;  seq <- seq + 1 (even: stable)
    reader:  s1 <- seq;  if s1 odd: retry;  copy payload;  s2 <- seq;  if s1 != s2: retry

Memory ordering: the sequence word is an aligned 8-byte store and load through a ``memoryview``
cast to ``"Q"`` (one ``memcpy`` of 8 bytes: a single instruction, atomic on x86-64; ``struct.pack_into``
must not be used for it, because it first zeroes its target and a reader could see the transient 0),
and x86-64 is total-store-order, so the writer's three stores become visible in program order and the
reader's loads are not reordered either; CPython performs each ``struct.pack_into`` /
``unpack_from`` as a separate C call, which the C compiler cannot reorder across. On weakly ordered
CPUs (aarch64) a seqlock needs explicit fences that pure Python cannot issue; :func:`check_platform`
says so. The payload is copied with ``struct`` (one C call, no NumPy temporaries: about 1 us).

Clock: every time stamp is ``time.perf_counter_ns()``, which on Linux is ``CLOCK_MONOTONIC``, one
clock for every process on the machine, so ages computed across processes are meaningful.
"""

from __future__ import annotations

import platform
import struct
import warnings
from multiprocessing import shared_memory

__all__ = ["Seqlock", "SharedBlock", "TraceRing", "check_platform", "CACHE_LINE"]

CACHE_LINE = 64
_SEQ = struct.Struct("<Q")


def _word(buf, offset: int, fmt: str = "Q") -> memoryview:
    """An 8-byte word of ``buf`` whose item reads and writes are single aligned loads and stores."""
    return memoryview(buf)[offset:offset + 8].cast(fmt)


def check_platform() -> bool:
    """True on x86-64 (total store order); warn once elsewhere that the seqlock relies on it."""
    machine = platform.machine().lower()
    ok = machine in ("x86_64", "amd64", "i386", "i686")
    if not ok:
        warnings.warn(f"warp_rheo.haptics: the seqlock relies on x86 store ordering; on {machine} torn reads "
                      "are possible (no Python-level memory fences)", RuntimeWarning, stacklevel=2)
    return ok


def _align(n: int) -> int:
    return (n + CACHE_LINE - 1) // CACHE_LINE * CACHE_LINE


class Seqlock:
    """One single-writer record in a shared buffer: ``[seq: u64][payload: struct fmt]``.

    Args:
        buf: the shared buffer (``SharedMemory.buf``).
        offset: byte offset of the record, a multiple of 8 (the layout puts each on its own cache line).
        fmt: little-endian ``struct`` format of the payload without the byte-order prefix, e.g. ``"qq3d"``.
        fields: names of the payload values, for :meth:`read_dict` and documentation.
    """

    def __init__(self, buf, offset: int, fmt: str, fields: tuple[str, ...] = ()):
        if offset % 8:
            raise ValueError("a seqlock record must be 8-byte aligned")
        self._buf = buf
        self._off = offset
        self._payload = struct.Struct("<" + fmt)
        self.fields = tuple(fields)
        self.size = _align(_SEQ.size + self._payload.size)
        self._word = _word(buf, offset)
        self._seq = self._word[0] & ~1  # writer's copy; a record is created zeroed
        self._last = None  # reader's last good snapshot
        self.retries = 0  # reads that had to retry (a writer was mid-write): observability only
        self.failures = 0  # reads that gave up and returned the previous snapshot

    @staticmethod
    def nbytes(fmt: str) -> int:
        return _align(_SEQ.size + struct.calcsize("<" + fmt))

    # -- writer (exactly one per record) -------------------------------------------------------
    def write(self, *values) -> int:
        """Publish ``values``; returns the record's new version (number of writes so far). Never waits."""
        s = self._seq + 1
        w = self._word
        w[0] = s  # odd: a write is in progress
        self._payload.pack_into(self._buf, self._off + 8, *values)
        w[0] = s + 1  # even: stable
        self._seq = s + 1
        return (s + 1) >> 1

    # -- readers ---------------------------------------------------------------------------------
    def read(self, max_tries: int = 100):
        """The latest consistent ``(version, values)``; ``(0, None)`` before the first write.

        Retries at most ``max_tries`` times while a write is in progress (a write takes about a
        microsecond), then returns the previous snapshot: a reader never waits on a writer.
        """
        buf, off, unpack, w = self._buf, self._off + 8, self._payload.unpack_from, self._word
        for attempt in range(max_tries):
            s1 = w[0]
            if not s1 & 1:
                values = unpack(buf, off)
                if w[0] == s1:
                    if attempt:
                        self.retries += 1
                    if s1 == 0:
                        return 0, None
                    self._last = (s1 >> 1, values)
                    return self._last
        self.failures += 1
        return self._last if self._last is not None else (0, None)

    def read_dict(self) -> dict | None:
        version, values = self.read()
        if values is None:
            return None
        out = dict(zip(self.fields, values, strict=False))
        out["version"] = version
        return out

    def read_unchecked(self):
        """The payload without the sequence check: may be torn. For tests that show the check matters."""
        return self._payload.unpack_from(self._buf, self._off + 8)

    def release(self) -> None:
        """Drop this record's view of the buffer (before the segment is closed)."""
        self._word.release()


class SharedBlock:
    """One shared-memory segment holding named seqlock records and plain 8-byte cells.

    The creating side (``create=True``) owns the segment and unlinks it in :meth:`close`; others
    attach by ``name`` with the same ``layout``. ``layout`` maps a record name to its ``(fmt, fields)``
    (a seqlock record) or to ``None`` (a plain int64 cell with one writer, for flags such as "stop").
    """

    def __init__(self, layout: dict[str, tuple[str, tuple[str, ...]] | None], name: str | None = None,
                 create: bool = False):
        self.layout = layout
        offsets, size = {}, 0
        for key, spec in layout.items():
            offsets[key] = size
            size += CACHE_LINE if spec is None else Seqlock.nbytes(spec[0])
        self._offsets = offsets
        self._owner = create
        self.shm = shared_memory.SharedMemory(name=name, create=create, size=max(size, CACHE_LINE) if create else 0)
        if create:
            self.shm.buf[:size] = bytes(size)
        self.name = self.shm.name
        self.records = {k: Seqlock(self.shm.buf, offsets[k], spec[0], spec[1])
                        for k, spec in layout.items() if spec is not None}
        self._cells = {k: _word(self.shm.buf, offsets[k], "q") for k, spec in layout.items() if spec is None}

    def __getitem__(self, key: str) -> Seqlock:
        return self.records[key]

    def set_cell(self, key: str, value: int) -> None:
        self._cells[key][0] = int(value)

    def cell(self, key: str) -> int:
        return self._cells[key][0]

    def close(self) -> None:
        """Detach; the owner also unlinks the segment. Safe to call twice."""
        if self.shm is None:
            return
        for rec in self.records.values():
            rec.release()
        for w in self._cells.values():
            w.release()
        self.records, self._cells = {}, {}
        try:
            self.shm.close()
        except BufferError:  # a caller still holds a view; unlink anyway below
            pass
        if self._owner:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
        self.shm = None


class TraceRing:
    """A single-writer ring of float64 rows in shared memory, read after (or during) a run.

    Layout: ``[count: i64][pad to 64 B][rows: capacity x ncols float64]``. The writer fills row
    ``count % capacity`` and then increments ``count``, so a reader sees only whole rows (x86 store
    order again); a row being overwritten while read is possible only for rows ``capacity`` old.
    """

    def __init__(self, columns: tuple[str, ...], capacity: int, name: str | None = None, create: bool = False):
        import numpy as np

        self.columns = tuple(columns)
        self.capacity = int(capacity)
        ncols = len(self.columns)
        size = CACHE_LINE + self.capacity * ncols * 8
        self._owner = create
        self.shm = shared_memory.SharedMemory(name=name, create=create, size=size if create else 0)
        self.name = self.shm.name
        self.rows = np.ndarray((self.capacity, ncols), dtype=np.float64, buffer=self.shm.buf, offset=CACHE_LINE)
        self._row_struct = struct.Struct(f"<{ncols}d")
        self._count_word = _word(self.shm.buf, 0, "q")
        if create:
            self._count_word[0] = 0
        self._count = self._count_word[0]

    @property
    def count(self) -> int:
        return self._count_word[0]

    def append(self, values) -> None:
        """Write one row (a sequence of ``len(columns)`` numbers). Writer only; never waits."""
        i = self._count % self.capacity
        self._row_struct.pack_into(self.shm.buf, CACHE_LINE + i * self._row_struct.size, *values)
        self._count += 1
        self._count_word[0] = self._count

    def snapshot(self):
        """A copy of the rows written so far, oldest first (the last ``capacity`` if it wrapped)."""
        import numpy as np

        n = self.count
        if n <= self.capacity:
            return self.rows[:n].copy()
        i = n % self.capacity
        return np.concatenate([self.rows[i:], self.rows[:i]])

    def close(self) -> None:
        if self.shm is None:
            return
        self.rows = None
        self._count_word.release()
        try:
            self.shm.close()
        except BufferError:
            pass
        if self._owner:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
        self.shm = None

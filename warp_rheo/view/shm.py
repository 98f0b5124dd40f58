"""The frame block: the solver's process writes the state arrays of one frame into shared memory, the viewer's
process reads them, without locks (a seqlock).

Layout (:class:`FrameBlock`): a header of ``HEADER_INTS`` int64 and ``HEADER_FLOATS`` float64 cells, then each
field's array, 64-byte aligned, in the dtype and shape the writer declared. The writer makes the sequence number
odd, copies the arrays, then makes it even again; a reader copies the arrays between two reads of the sequence
number and keeps the copy only where both reads are the same even number, so it never keeps a torn frame (it
retries; the writer writes at most at the view's rate, a few tens of microseconds each). The other header cells
are single int64 / float64 stores (atomic on the machines Warp runs on): the viewer's client count, the parent's
stop request, the live run's status.

No Warp and no viser here: both processes import it.
"""

from __future__ import annotations

import time
from multiprocessing import shared_memory

import numpy as np

__all__ = ["FrameBlock", "HEADER_INTS", "HEADER_FLOATS", "SEQ", "GENERATION", "CLIENTS", "STOP", "PLAYING",
           "ALWAYS", "FRAMES", "STEPS_PER_SECOND", "WRITTEN_AT"]

HEADER_INTS = 16
HEADER_FLOATS = 8
# int64 cells
SEQ, GENERATION, CLIENTS, STOP, PLAYING, ALWAYS, FRAMES = range(7)
# float64 cells
STEPS_PER_SECOND, WRITTEN_AT = range(2)
_ALIGN = 64


def _layout(fields: dict) -> tuple[dict, int]:
    """name -> (offset, shape, dtype) and the total size in bytes, for ``fields``: name -> (shape, dtype)."""
    off = HEADER_INTS * 8 + HEADER_FLOATS * 8
    out = {}
    for name, (shape, dtype) in fields.items():
        off = -(-off // _ALIGN) * _ALIGN
        dt = np.dtype(dtype)
        shape = tuple(int(x) for x in shape)
        out[name] = (off, shape, dt.str)
        off += int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    return out, max(off, 1)


class FrameBlock:
    """One frame's arrays in shared memory. ``FrameBlock(fields)`` creates a block (``fields``: name ->
    (shape, dtype)); ``FrameBlock(fields, name=block.name)`` attaches to it (the other process). ``spec()`` is
    what the other side needs: ``FrameBlock(**spec)``."""

    def __init__(self, fields: dict, name: str | None = None):
        self.fields = {k: (tuple(int(x) for x in s), np.dtype(d).str) for k, (s, d) in fields.items()}
        layout, size = _layout(self.fields)
        self.owner = name is None
        self.shm = shared_memory.SharedMemory(name=name, create=self.owner, size=size if self.owner else 0)
        if not self.owner and self.shm.size < size:
            raise ValueError(f"shared memory block {name} has {self.shm.size} bytes, the layout needs {size}")
        buf = self.shm.buf
        self.ints = np.ndarray((HEADER_INTS,), np.int64, buf, 0)
        self.floats = np.ndarray((HEADER_FLOATS,), np.float64, buf, HEADER_INTS * 8)
        self.arrays = {k: np.ndarray(shape, np.dtype(dt), buf, off) for k, (off, shape, dt) in layout.items()}
        if self.owner:
            self.ints[:] = 0
            self.floats[:] = 0.0
        self._last = -1

    @property
    def name(self) -> str:
        return self.shm.name

    def spec(self) -> dict:
        return {"fields": self.fields, "name": self.name}

    # ---- the writer (the solver's process) --------------------------------------------------------------
    def write(self, arrays: dict, generation: int | None = None) -> int:
        """Copy ``arrays`` (name -> array of the declared shape) in as one frame; returns its sequence number."""
        h = self.ints
        seq = int(h[SEQ]) + 1
        h[SEQ] = seq  # odd: a write is under way
        for k, a in arrays.items():
            np.copyto(self.arrays[k], a, casting="same_kind")
        if generation is not None:
            h[GENERATION] = generation
        h[FRAMES] += 1
        self.floats[WRITTEN_AT] = time.time()
        h[SEQ] = seq + 1  # even: the frame is whole
        return seq + 1

    # ---- the reader (the viewer's process) --------------------------------------------------------------
    def read(self, only_new: bool = True, tries: int = 100) -> tuple[int, int, dict] | None:
        """``(seq, generation, copies of the arrays)`` of the latest whole frame; None if no frame was written yet,
        or (``only_new``) none since the last read, or a write kept it busy ``tries`` times."""
        h = self.ints
        for _ in range(tries):
            s1 = int(h[SEQ])
            if s1 == 0 or (only_new and s1 == self._last):
                return None
            if s1 & 1:
                time.sleep(1e-4)
                continue
            gen = int(h[GENERATION])
            out = {k: a.copy() for k, a in self.arrays.items()}
            if int(h[SEQ]) == s1:
                self._last = s1
                return s1, gen, out
        return None

    def close(self) -> None:
        """Detach (and, for the block's creator, remove it)."""
        self.ints = self.floats = None
        self.arrays = {}
        try:
            self.shm.close()
        except BufferError:  # a caller still holds a view of it; removed with the process
            pass
        if self.owner:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass

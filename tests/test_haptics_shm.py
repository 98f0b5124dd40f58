"""Lock-free shared memory of the haptic bridge: seqlock consistency, never waiting, cleanup."""

import multiprocessing as mp
import time

import pytest

from warp_rheo.haptics.shm import Seqlock, SharedBlock, TraceRing

WIDE = 64  # payload doubles: wide enough that an unchecked copy can catch a write half done
LAYOUT = {"stop": None, "rec": ("q" + "d" * WIDE, ())}


def _hammer(block_name: str, seconds: float) -> None:
    """Writer process: publish (k, k, k, ..., k) as fast as possible, k = 1, 2, 3, ..."""
    block = SharedBlock(LAYOUT, name=block_name)
    rec = block["rec"]
    end = time.perf_counter() + seconds
    k = 0
    try:
        while time.perf_counter() < end and not block.cell("stop"):
            k += 1
            rec.write(k, *([float(k)] * WIDE))
    finally:
        block.close()


def test_seqlock_has_no_torn_reads_under_concurrent_writes():
    block = SharedBlock(LAYOUT, create=True)
    proc = None
    try:
        proc = mp.get_context("spawn").Process(target=_hammer, args=(block.name, 1.5), daemon=True)
        proc.start()
        rec = block["rec"]
        deadline = time.perf_counter() + 20.0
        while rec.read()[1] is None and time.perf_counter() < deadline:  # writer started
            time.sleep(0.001)
        reads, torn_unchecked, last_version, last_k = 0, 0, 0, 0
        while proc.is_alive() and reads < 300_000 and time.perf_counter() < deadline:
            version, values = rec.read()
            assert values is not None
            k = values[0]
            assert all(v == float(k) for v in values[1:]), "seqlock returned a torn record"
            assert version >= last_version and k >= last_k, "went back in time"
            last_version, last_k = version, k
            raw = rec.read_unchecked()
            torn_unchecked += any(v != raw[1] for v in raw[2:])
            reads += 1
        assert reads > 1000 and last_k > 1000, "the writer and the reader should have overlapped"
        # informational: how often the same copy without the sequence check was torn
        print(f"{reads} checked reads, {torn_unchecked} unchecked reads torn, {rec.retries} retries")
    finally:
        block.set_cell("stop", 1)
        if proc is not None:
            proc.join(10)
            if proc.is_alive():
                proc.kill()
        block.close()


def test_reader_never_waits_on_a_writer_that_died_mid_write():
    block = SharedBlock(LAYOUT, create=True)
    try:
        rec = block["rec"]
        rec.write(7, *([7.0] * WIDE))
        assert rec.read()[1][0] == 7
        # a writer killed between its two sequence stores leaves the sequence odd forever
        word = memoryview(block.shm.buf)[64:72].cast("Q")
        word[0] += 1
        word.release()
        reader = Seqlock(block.shm.buf, 64, "q" + "d" * WIDE)
        t0 = time.perf_counter()
        assert reader.read(max_tries=1000) == (0, None)  # nothing good seen yet: no data, no wait
        assert time.perf_counter() - t0 < 1.0
        reader.release()
        assert rec.read()[1][0] == 7  # a reader that saw a good snapshot keeps it
        assert rec.failures >= 1
    finally:
        block.close()


def test_versions_count_writes_and_start_at_zero():
    block = SharedBlock({"a": ("qd", ("n", "x"))}, create=True)
    try:
        rec = block["a"]
        assert rec.read() == (0, None)
        for i in range(1, 6):
            assert rec.write(i, i * 0.5) == i
        assert rec.read() == (5, (5, 2.5))
        assert rec.read_dict() == {"n": 5, "x": 2.5, "version": 5}
    finally:
        block.close()


def test_trace_ring_keeps_the_newest_rows_in_order():
    ring = TraceRing(("a", "b"), capacity=4, create=True)
    try:
        for i in range(10):
            ring.append((i, -i))
        rows = ring.snapshot()
        assert rows[:, 0].tolist() == [6, 7, 8, 9]
        assert rows[:, 1].tolist() == [-6, -7, -8, -9]
    finally:
        ring.close()


def test_closing_the_owner_unlinks_the_segment():
    block = SharedBlock(LAYOUT, create=True)
    name = block.name
    other = SharedBlock(LAYOUT, name=name)
    other.close()  # a non-owner only detaches
    SharedBlock(LAYOUT, name=name).close()
    block.close()
    block.close()  # twice is fine
    with pytest.raises(FileNotFoundError):
        SharedBlock(LAYOUT, name=name)

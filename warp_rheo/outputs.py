"""One writer per output folder, no stale results, no truncated file that looks complete.

* :class:`OutputFolder` takes the folder's lock file ``.warp_rheo.lock`` (``O_CREAT | O_EXCL``, holding the
  writer's PID and host): a second run into the same folder is refused with one line (:class:`FolderBusyError`,
  exit code 2); a lock whose process is dead is taken over. The same process may take it again (``paper``
  runs its two runs inside its own lock).
* :meth:`OutputFolder.clean` removes the result files of an earlier run before this one writes anything, so a
  reader never takes last run's ``sphere.csv`` for this one's: the fixed names this package writes
  (:data:`RESULT_PATTERNS`) and the files a previous ``summary.json`` lists under ``"outputs"`` (its USD
  stages). Nothing else in the folder is touched (a scene or a stage given as the run's input is kept).
* :func:`atomic_path` writes to a temporary name in the same folder and renames it (``os.replace``) when the
  write completed, so a file under its final name is always complete; an interrupted or failed write leaves
  at most a hidden ``.*.partial`` file. A full disk or any other ``OSError`` is one line
  (:class:`~warp_rheo.io.OutputError`, exit code 2), and the partial file is removed.
* :class:`CsvStream` appends rows as they are computed to the partial file and renames it at :meth:`close`.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
from pathlib import Path

import numpy as np

from .errors import OutputError

__all__ = ["OutputFolder", "FolderBusyError", "atomic_path", "atomic_write_text", "CsvStream", "LOCK_NAME",
           "RESULT_PATTERNS", "os_error_message"]

LOCK_NAME = ".warp_rheo.lock"
PARTIAL_SUFFIX = ".partial"
# result files of `run` and `paper` (the sweep adds its own patterns through OutputFolder(extra_patterns=...))
RESULT_PATTERNS = ("sphere.csv", "summary.json", "sphere_texture.csv", "sphere_notexture.csv",
                   "summary_texture.json", "summary_notexture.json", "paper_xy.png", "paper_summary.json",
                   f".*{PARTIAL_SUFFIX}", f".*{PARTIAL_SUFFIX}.*", ".warp_rheo-partial-*")



def ensure_dir(path: str | Path) -> Path:
    """``path`` as a writable folder (created if missing); OutputError naming the problem otherwise."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create output folder {path}: {e.strerror}") from None
    if not path.is_dir():
        raise OutputError(f"output path {path} is not a folder")
    probe = path / ".warp_rheo_write_test"
    try:
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise OutputError(f"output folder {path} is not writable: {e.strerror}") from None
    return path

class FolderBusyError(OutputError):
    """Another live process writes into this output folder."""


def os_error_message(path, e: OSError) -> str:
    """One line for an OSError while writing ``path``; a full disk says so."""
    why = "the disk is full" if e.errno in (errno.ENOSPC, errno.EDQUOT) else (e.strerror or str(e))
    return f"cannot write {path}: {why}"


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


_held: dict[str, int] = {}  # lock paths this process holds -> nesting depth


class OutputFolder:
    """The lock of one output folder (a context manager), and the cleaning of an earlier run's results.

    Args:
        path: the folder (created if missing).
        extra_patterns: more glob patterns of result files that :meth:`clean` removes.
    """

    def __init__(self, path: str | Path, extra_patterns: tuple[str, ...] = ()):
        self.path = ensure_dir(path)
        self.lock_path = self.path / LOCK_NAME
        self.patterns = RESULT_PATTERNS + tuple(extra_patterns)
        self._key = str(self.lock_path.resolve())

    # ---- the lock --------------------------------------------------------------------------------------
    def acquire(self) -> OutputFolder:
        if self._key in _held:
            _held[self._key] += 1
            return self
        me = f"{os.getpid()} {socket.gethostname()}\n"
        for _ in range(3):
            try:
                fd = os.open(self.lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder is None:  # dead, or unreadable garbage: take it over
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(self.lock_path)
                    continue
                pid, host = holder
                raise FolderBusyError(f"output folder {self.path} is in use by another warp-rheo run (PID {pid}"
                                      f"{'' if host == socket.gethostname() else ' on ' + host}, lock "
                                      f"{self.lock_path}); wait for it to finish or choose another --out") from None
            except OSError as e:
                raise OutputError(os_error_message(self.lock_path, e)) from None
            try:
                os.write(fd, me.encode())
            except OSError as e:
                os.close(fd)
                with contextlib.suppress(OSError):
                    os.unlink(self.lock_path)
                raise OutputError(os_error_message(self.lock_path, e)) from None
            os.close(fd)
            _held[self._key] = 1
            return self
        raise FolderBusyError(f"output folder {self.path}: could not take its lock {self.lock_path}")

    def _holder(self) -> tuple[int, str] | None:
        """(pid, host) of a live holder of the lock file, None if it is stale."""
        try:
            text = self.lock_path.read_text().split()
        except FileNotFoundError:
            return None
        except OSError:
            return (-1, "?")
        try:
            pid, host = int(text[0]), text[1]
        except (IndexError, ValueError):
            # being written this very moment by its creator, or garbage: garbage if it stays so
            import time

            time.sleep(0.05)
            try:
                text = self.lock_path.read_text().split()
                pid, host = int(text[0]), text[1]
            except (OSError, IndexError, ValueError):
                return None
        if host != socket.gethostname():
            return (pid, host)  # another machine's process (a shared file system): cannot tell, assume alive
        return (pid, host) if _pid_alive(pid) else None

    def release(self) -> None:
        depth = _held.get(self._key, 0)
        if depth > 1:
            _held[self._key] = depth - 1
            return
        _held.pop(self._key, None)
        if depth:
            with contextlib.suppress(OSError):
                os.unlink(self.lock_path)

    def __enter__(self) -> OutputFolder:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    # ---- stale results -----------------------------------------------------------------------------------
    def stale_files(self, keep=()) -> list[Path]:
        """Result files of an earlier run in this folder (not ``keep``, the run's inputs)."""
        import json

        keep = {Path(k).resolve() for k in keep}
        found: set[Path] = set()
        for pat in self.patterns:
            found.update(p for p in self.path.glob(pat) if p.name != LOCK_NAME)
        for name in ("summary.json", "paper_summary.json", "summary_texture.json", "summary_notexture.json"):
            try:
                listed = json.loads((self.path / name).read_text()).get("outputs", [])
            except (OSError, ValueError, AttributeError):
                continue
            for f in listed if isinstance(listed, list) else []:
                p = (self.path / str(f)) if not Path(str(f)).is_absolute() else Path(str(f))
                if p.parent.resolve() == self.path.resolve():  # only files of this folder
                    found.add(p)
        return sorted(p for p in found if (p.is_file() or p.is_dir()) and p.resolve() not in keep)

    def clean(self, keep=()) -> list[Path]:
        """Remove :meth:`stale_files`; return what was removed."""
        import shutil

        removed = []
        for p in self.stale_files(keep):
            try:
                shutil.rmtree(p) if p.is_dir() else p.unlink()
            except FileNotFoundError:
                continue
            except OSError as e:
                raise OutputError(f"output folder {self.path}: cannot remove the earlier run's {p.name} "
                                  f"({e.strerror}); remove it or choose another --out") from None
            removed.append(p)
        return removed


def partial_name(path: Path) -> Path:
    """The hidden temporary name of ``path`` in its folder; the suffix stays last (USD picks its format by it)."""
    return path.with_name(f".{path.stem}.{os.getpid()}{PARTIAL_SUFFIX}{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path next to ``path``; rename it to ``path`` if the block completes, remove it if not.

    An ``OSError`` inside the block (a full disk) becomes an :class:`~warp_rheo.io.OutputError` naming ``path``.
    """
    path = Path(path)
    tmp = partial_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OutputError(os_error_message(path, e)) from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


class CsvStream:
    """Rows appended to ``.<name>.<pid>.partial.csv`` as they are computed; :meth:`close` renames it to ``path``.

    Every write ends in a complete row (``np.savetxt`` of whole rows, then a flush), so what the partial file
    holds after an interrupt is whole rows; it is renamed only by :meth:`close`.
    """

    def __init__(self, path: str | Path, header: str, fmt: list[str]):
        self.path = Path(path)
        self.tmp = partial_name(self.path)
        self.fmt = fmt
        self.header = header
        self.rows = 0
        try:
            self._f = open(self.tmp, "w")
            self._f.write(header + "\n")
        except OSError as e:
            self._fail(e)

    def _fail(self, e: OSError):
        f, self._f = getattr(self, "_f", None), None
        with contextlib.suppress(OSError):
            if f is not None:
                f.close()
            self.tmp.unlink()
        raise OutputError(os_error_message(self.path, e)) from None

    def write(self, rows: np.ndarray) -> None:
        if not len(rows):
            return
        try:
            np.savetxt(self._f, rows, delimiter=",", fmt=self.fmt)
            self._f.flush()
        except OSError as e:
            self._fail(e)
        self.rows += len(rows)

    def rewrite(self, rows: np.ndarray) -> None:
        """Start the partial file again with only ``rows`` (a run that keeps fewer rows than it streamed)."""
        try:
            self._f.seek(0)
            self._f.truncate()
            self._f.write(self.header + "\n")
        except OSError as e:
            self._fail(e)
        self.rows = 0
        self.write(rows)

    def close(self) -> Path:
        """Flush, sync and rename to the final name; returns it."""
        if self._f is None:
            return self.path
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            self._f = None
            os.replace(self.tmp, self.path)
        except OSError as e:
            self._fail(e)
        return self.path

    def abort(self) -> None:
        """Remove the partial file (nothing of it is kept)."""
        f, self._f = self._f, None
        with contextlib.suppress(OSError):
            if f is not None:
                f.close()
            self.tmp.unlink()

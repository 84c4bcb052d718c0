"""Files of the experiments: atomic writes, checked ``.npz`` reads, and a fault hook for tests.

- :func:`atomic_write`: a file appears whole or not at all (a temporary file beside it, fsynced,
  then renamed), with the mode ``open()`` gives a new file (0644 under the usual umask; the
  temporary file of ``tempfile.mkstemp`` is 0600).
- :func:`remove_stale_temporaries`: the temporary files a killed writer left behind;
  ``atomic_write`` runs it on every folder it first writes into, so each store (a reproduction's
  folders, a sweep's cells, a re-planning run's, the figures) is cleaned on the next run.
- :func:`read_npz`: every array of an ``.npz`` file, or :class:`UnreadableFile` naming the file.
- :func:`fault_point`: does nothing unless the environment variable ``EXPERIMENTS_FAULT`` names
  the point; the fault tests (``tests/experiments_tests/test_files.py``) use it to kill a run at a chosen place.
"""
from __future__ import annotations

import os
import signal
import tempfile
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

FAULT_ENV = "EXPERIMENTS_FAULT"  # "<point>" or "<point>:<n>" (the n-th time the point is reached)
FAULT_SIGNAL_ENV = "EXPERIMENTS_FAULT_SIGNAL"  # a signal name without "SIG" (default KILL)
_TEMP_SUFFIX = ".tmp"
# what numpy raises on a truncated, corrupted or foreign file
_NPZ_ERRORS = (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error)
_fault_hits: dict = {}


class FileError(ValueError):
    """A file that cannot be used as it is; the message names it and says what to do."""


class UnreadableFile(FileError):
    """A file that is not a readable ``.npz`` of the expected kind (truncated, corrupted, foreign)."""

    def __init__(self, path, reason: str, advice: str = ""):
        self.path, self.reason = Path(path), reason
        super().__init__(f"{path}: {reason}" + (f"; {advice}" if advice else ""))


class FileWarning(UserWarning):
    """A file was set aside and its content is recomputed (it was only a cache)."""


def warn(message: str) -> None:
    """Warn about a file (a :class:`FileWarning`; ``python -m experiments`` prints it on one line)."""
    warnings.warn(message, FileWarning, stacklevel=2)


def new_file_mode() -> int:
    """The mode ``open()`` gives a new file: ``0o666`` less the process's umask."""
    mask = os.umask(0o022)  # the umask can only be read by setting it: set it back at once
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(path: Path, write) -> None:
    """Write ``path`` through ``write(binary file)``: whole or not at all, fsynced, mode of a new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.parent.resolve() not in _CLEANED:  # the first write of this process into the folder
        remove_stale_temporaries(path.parent)
    # the writer's pid in the name tells remove_stale_temporaries whose file it is
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{path.name}.{os.getpid()}.", suffix=_TEMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, new_file_mode())
        fault_point("write")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (where the platform allows opening a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _writer_alive(pid: int) -> bool:
    if os.name != "posix":
        return True  # no cheap test elsewhere: keep the file
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_CLEANED: set = set()  # folders this process has cleaned (atomic_write cleans each on its first write)


def remove_stale_temporaries(folder: Path) -> list:
    """Delete the temporary files of :func:`atomic_write` in ``folder`` whose writer is no longer
    running (it was killed before its rename); returns their paths. Files of live writers (another
    run into the same folder) and files of any other naming are left alone."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    _CLEANED.add(folder.resolve())
    for p in folder.glob(f"*{_TEMP_SUFFIX}"):
        parts = p.name.split(".")
        pid = parts[-3] if len(parts) >= 4 else ""
        if pid.isdigit() and int(pid) != os.getpid() and not _writer_alive(int(pid)):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def read_npz(path: Path, required=(), advice: str = "") -> dict:
    """Every array of the ``.npz`` file at ``path``, read now and checked against the archive's CRCs.

    Raises :class:`UnreadableFile` (naming the file, followed by ``advice``) when it is truncated,
    corrupted, not an ``.npz`` archive or lacks one of the ``required`` arrays.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()  # reads every member: numpy alone may not reach a member's checksum
    except _NPZ_ERRORS as err:
        raise UnreadableFile(path, f"not a readable .npz file ({type(err).__name__}: {err})", advice) from None
    if bad is not None:
        raise UnreadableFile(path, f"a corrupted .npz file (member {bad} fails its checksum)", advice)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except _NPZ_ERRORS as err:
        raise UnreadableFile(path, f"not an .npz file of arrays ({type(err).__name__}: {err})", advice) from None
    missing = [k for k in required if k not in arrays]
    if missing:
        raise UnreadableFile(path, f"an .npz file without {missing}: not a file of this kind", advice)
    return arrays


def fault_point(name: str) -> None:
    """Send this process a signal at the named point when ``EXPERIMENTS_FAULT`` asks for it.

    ``EXPERIMENTS_FAULT=<name>`` or ``<name>:<n>`` stops the process the first (n-th) time it
    reaches the point, with SIGKILL or the signal ``EXPERIMENTS_FAULT_SIGNAL`` names (e.g. ``INT``
    for a Ctrl-C). Points: ``dataset`` (a data set drawn, not yet saved), ``write`` (a file written
    to its temporary name, not yet renamed), ``band`` (a band computed, not yet saved), ``slsqp``
    (an SLSQP sample appended), ``report`` (summary.md written, summary.json not yet). Unset, it
    does nothing; it exists for the fault tests.
    """
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    point, _, nth = spec.partition(":")
    if point != name:
        return
    _fault_hits[name] = _fault_hits.get(name, 0) + 1
    if _fault_hits[name] == int(nth or 1):
        sig = getattr(signal, "SIG" + os.environ.get(FAULT_SIGNAL_ENV, "KILL").upper().removeprefix("SIG"))
        if sig == signal.SIGINT:
            # a process started in the background by a shell without job control ignores SIGINT
            # (and Python then installs no KeyboardInterrupt handler): restore Ctrl-C's handler
            signal.signal(signal.SIGINT, signal.default_int_handler)
        os.kill(os.getpid(), sig)

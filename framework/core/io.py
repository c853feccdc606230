"""Atomic file writes: a crash, a kill or a full disk never leaves a half-written output behind.

A writer works on a temporary beside its target, named ``.<target name>.<pid>-<random>.tmp``
(plus the target's suffix), flushes it to disk and renames it onto the target, then flushes the
folder so the rename itself survives a power cut. A writer killed before the rename leaves its
temporary behind; the next writer of the same target removes it (only when the process named in
it is gone, so two live writers never delete each other's work).

A full disk is named as such ("no space left on <folder>"): at start-up, an output folder with
less than ``MIN_FREE_BYTES`` free (or less than what the run will write, :func:`require_space`)
is refused, and a write that fails with ``ENOSPC`` is one line, not an ``OSError`` traceback.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import re
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from framework.core.errors import ConfigError, InputError

#: free space below which a folder counts as full: a job writes its config and log first
MIN_FREE_BYTES = 2 ** 20


def temp_prefix(path: Path) -> str:
    """The start of every temporary name of ``path``'s writers (this process's pid included)."""
    return f".{path.name}.{os.getpid()}-"


def remove_orphans(path: Path) -> None:
    """Delete temporaries of ``path`` left by writers that no longer run (files or folders)."""
    pattern = re.compile(re.escape(f".{path.name}.") + r"(\d+)-[^/]*\.tmp")
    try:
        names = os.listdir(path.parent)
    except OSError:
        return
    for name in names:
        match = pattern.match(name)
        if match is None or _alive(int(match.group(1))):
            continue
        orphan = path.parent / name
        if orphan.is_dir() and not orphan.is_symlink():
            shutil.rmtree(orphan, ignore_errors=True)
        else:
            try:
                orphan.unlink()
            except OSError:
                pass


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. another user's process
        return True
    return True


def fsync_path(path: Path) -> None:
    """Flush a file's (or a folder's entries') data to disk."""
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: "str | os.PathLike[str]") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_orphans(path)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path), suffix=".tmp" + path.suffix,
                               dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    try:
        yield Path(tmp)
        fsync_path(Path(tmp))
        os.replace(tmp, path)
        fsync_path(path.parent)
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        raise no_space(path) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def atomic_dir(path: "str | os.PathLike[str]") -> Iterator[Path]:
    """Yield a new temporary folder beside ``path``; on success it replaces ``path`` whole.

    Its files are flushed to disk first, so a reader finds the old folder or the complete new
    one, even after a kill or a power cut. The caller decides whether ``path`` may be replaced.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_orphans(path)
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(path), suffix=".tmp", dir=path.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700
        yield tmp
        for written in [*tmp.rglob("*"), tmp]:
            fsync_path(written)
        replace_dir(tmp, path)
    except OSError as err:  # any file of the folder (dataset.json, a PNG) on a full disk
        if err.errno != errno.ENOSPC:
            raise
        raise no_space(path) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def replace_dir(tmp: Path, target: Path) -> None:
    """Move the finished folder ``tmp`` onto ``target``, replacing a folder there.

    On Linux the two are swapped in one step (``renameat2(RENAME_EXCHANGE)``), so a reader or a
    kill finds the old folder or the new one at ``target``, never neither; where that call is
    missing the old folder is first moved aside, which leaves a moment without ``target``.
    """
    if not target.exists():
        os.rename(tmp, target)
    elif not _exchange(tmp, target):
        old = tmp.with_name(f"{tmp.name}-old")
        os.rename(target, old)
        os.rename(tmp, target)
        tmp = old
    fsync_path(target.parent)
    shutil.rmtree(tmp, ignore_errors=True)  # the old folder, after an exchange or a move


def _exchange(a: Path, b: Path) -> bool:
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                          ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def no_space(path: Path) -> InputError:
    """The one-line error of a write to ``path`` that found its disk full."""
    return InputError(f"no space left on {path.parent}: {path.name} was not written (the "
                      "previous one, if any, is intact); free some space and run again")


def _mib(nbytes: float) -> str:
    return f"{nbytes / 2 ** 20:.3g} MiB"


def require_space(setting: str, folder: "str | os.PathLike[str]", nbytes: float,
                  what: str) -> None:
    """Refuse, before the work, a folder whose disk cannot hold ``nbytes`` (``what``): the write
    would otherwise fail after it (a checkpoint after all the training steps)."""
    existing = _nearest_existing(Path(folder))
    free = shutil.disk_usage(existing).free
    if free < nbytes:
        raise ConfigError(f"{setting}: no space left on {existing}: {what} needs "
                          f"{_mib(nbytes)}, {_mib(free)} are free")


def _nearest_existing(folder: Path) -> Path:
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def require_writable(setting: str, folder: "str | os.PathLike[str]") -> None:
    """Refuse, with one line naming ``setting``, a folder that files cannot be written into.

    Why: the failure would otherwise come after the work (preprocessing, training), or as a
    traceback from the library that makes the folder. The nearest existing folder is probed by
    creating a file in it, which also catches read-only mounts that permission bits do not show.
    """
    folder = Path(folder)
    existing = _nearest_existing(folder)
    if not existing.is_dir():
        raise ConfigError(f"{setting}: {folder} cannot be created: {existing} is a file, not a "
                          "folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".roundtable-write-check-", dir=existing)
    except OSError as err:
        raise ConfigError(f"{setting}: {folder} cannot be written ({err.strerror} in "
                          f"{existing}); choose a writable location") from None
    os.close(fd)
    os.unlink(probe)
    require_space(setting, folder, MIN_FREE_BYTES, "a job's first files")


def write_text(path: "str | os.PathLike[str]", text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: "str | os.PathLike[str]", data: Any) -> None:
    write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")

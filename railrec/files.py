"""The files railrec reads and rewrites: regular files only, rewrites that keep identity.

Reading (:func:`open_regular`, :func:`read_regular`): a path must name a regular file
(after following symlinks). A FIFO, a device (``/dev/zero``), a socket or a directory
named ``*.mcap`` is a one-line error, never a hang; the open uses ``O_NONBLOCK`` so a
FIFO without a writer cannot block. Missing files, broken symlinks, symlink loops and
permission errors have their own messages.

Rewriting (:func:`rewrite_target`, :func:`keep_identity`), used by :func:`atomic_output`
and every other crash-safe write:

- a **symlink** is followed: the target is rewritten (temp file in the target's
  directory, renamed over the target) and the link stays a link;
- a **read-only** file (no write permission bit at all, e.g. 0444, or not writable by
  this user) is refused: a rewrite would otherwise replace a file its owner protected;
- the new file gets the old one's **mode**, and its **owner and group** where the
  process may set them (root; or the group, for a member of it);
- **hard links** are split: the rename gives the path a new inode, the other names
  keep the old content (a hard-linked snapshot stays a snapshot); logged as a warning;
- a file **deleted or replaced** while its writer held the lock is not brought back:
  :func:`same_file` compares ``st_dev``/``st_ino`` just before the rename.

Crash-safe writing (:func:`atomic_output`: temp file, fsync, rename, directory fsync;
:func:`commit_deferred`/:func:`discard_deferred`: a group made durable with one ``syncfs``)
and locking (:func:`file_lock`: ``flock`` that survives the rename of a rewrite). Every file
railrec writes goes through :func:`atomic_output` (``railrec.mcapio`` re-exports it).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import os
import stat
import time
from pathlib import Path
from typing import Callable, Iterator

from railrec.errors import LockedError, PassageFormatError, RailrecError
from railrec.log import logger

ErrorType = Callable[..., RailrecError]


class FileGoneError(RailrecError):
    """The file was deleted or replaced by another one while railrec was rewriting it."""


#: the message of :class:`FileGoneError` (batch outcomes of such files carry it too)
GONE = ("gone: the file was deleted or replaced while railrec held its lock; the new "
        "content is discarded, the path is left as it is")


def kind_of(mode: int) -> str:
    """Human name of a non-regular file type (``a FIFO``, ``a directory``, ...)."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISREG(mode):
        return "a regular file"
    return "not a regular file"


def _missing_message(path: str, what: str) -> str:
    if os.path.islink(path):
        return f"broken symlink (its target {os.readlink(path)!r} does not exist)"
    return f"{what} not found"


def open_regular(path: str | Path, error: ErrorType = RailrecError, *,
                 what: str = "file", missing: str | None = None) -> int:
    """Open ``path`` read-only and return the fd; a regular file only (one-line errors).

    Parameters
    ----------
    path : str or Path — the file (symlinks are followed)
    error : RailrecError subclass — the error type to raise (``error(message, path)``)
    what : str — the noun of the "not found" message ("file", "CSV file", ...)
    missing : str, optional — the whole message for a path that does not exist
    """
    p = os.fspath(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        if missing is not None and not os.path.islink(p):
            raise error(missing, path) from None
        raise error(_missing_message(p, what), path) from None
    except PermissionError:
        raise error("permission denied (cannot read the file)", path) from None
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise error("symlink loop (too many levels of symbolic links)", path) from None
        if err.errno == errno.ENOTDIR:
            raise error(f"{what} not found (a parent is not a directory)", path) from None
        raise error(f"cannot read: {err.strerror or err}", path) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            if stat.S_ISDIR(st.st_mode):
                raise error("is a directory, not a file", path)
            raise error(f"not a regular file: it is {kind_of(st.st_mode)}", path)
        return fd
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | Path, error: ErrorType = RailrecError, *, what: str = "file",
                 missing: str | None = None, limit: int | None = None) -> bytes:
    """All bytes of a regular file (see :func:`open_regular`); ``limit`` bounds its size."""
    fd = open_regular(path, error, what=what, missing=missing)
    with os.fdopen(fd, "rb") as f:
        try:
            if limit is not None and os.fstat(fd).st_size > limit:
                raise error(f"file is larger than {limit} bytes", path)
            return f.read()
        except OSError as err:
            raise error(f"cannot read: {err.strerror or err}", path) from None


def rewrite_target(path: str | Path, error: ErrorType = RailrecError, *, warn: bool = True
                   ) -> tuple[Path, os.stat_result | None]:
    """Where a crash-safe write of ``path`` goes, and the stat of the file it replaces.

    Follows a symlink to its target (the link is kept). Refuses a non-regular existing
    target and a read-only one. Returns ``(real_path, stat or None if it does not exist)``.
    ``warn``: log a warning for a hard-linked file (off for a pre-check).
    """
    path = Path(path)
    real = path
    if path.is_symlink():
        try:
            real = Path(os.path.realpath(path, strict=True))
        except FileNotFoundError:
            raise error(_missing_message(str(path), "file") + "; not written", path) from None
        except OSError as err:
            if err.errno == errno.ELOOP:
                raise error("symlink loop (too many levels of symbolic links); not written",
                            path) from None
            raise error(f"cannot resolve the symlink: {err.strerror or err}", path) from None
    try:
        st = os.stat(real)
    except FileNotFoundError:
        return real, None
    except OSError as err:
        raise error(f"cannot write: {err.strerror or err}", path) from None
    if stat.S_ISDIR(st.st_mode):
        raise error("output path is a directory", path)
    if not stat.S_ISREG(st.st_mode):
        raise error(f"not a regular file: it is {kind_of(st.st_mode)}; not written", path)
    if not st.st_mode & 0o222 or not os.access(real, os.W_OK):
        raise error(f"read-only file (mode {stat.S_IMODE(st.st_mode):04o}, owner uid "
                    f"{st.st_uid}): not rewritten; make it writable (chmod u+w) to let "
                    "railrec change it", path)
    if st.st_nlink > 1 and warn:
        logger.warning("%s has %d hard links: the rewrite replaces this name only, the other "
                       "links keep the old content", path, st.st_nlink)
    return real, st


def keep_identity(fd: int, old: os.stat_result | None) -> None:
    """Give the new file (open as ``fd``) the mode, owner and group of the file it replaces.

    Owner and group are set where the process may (root; the group for a member); the
    mode always (set last: ``chown`` clears set-id bits).
    """
    if old is None:
        return
    if (old.st_uid, old.st_gid) != (os.geteuid(), os.getegid()):
        try:
            os.fchown(fd, old.st_uid, old.st_gid)
        except PermissionError:
            try:
                os.fchown(fd, -1, old.st_gid)
            except PermissionError:
                pass
    os.fchmod(fd, stat.S_IMODE(old.st_mode))


def keep_identity_of(path: str | Path, old: os.stat_result | None) -> None:
    """:func:`keep_identity` for a file given by path (a finished temp file)."""
    if old is None:
        return
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        keep_identity(fd, old)
    finally:
        os.close(fd)


def same_file(path: str | Path, expect: os.stat_result) -> bool:
    """True if ``path`` still names the file ``expect`` describes (same device and inode)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    return (st.st_dev, st.st_ino) == (expect.st_dev, expect.st_ino)


def check_same_file(path: str | Path, expect: os.stat_result | None) -> None:
    """Raise :class:`FileGoneError` if ``path`` no longer names the locked file ``expect``."""
    if expect is not None and not same_file(path, expect):
        raise FileGoneError(GONE, path)


# ================================================================ atomic files
#: prefix of the hidden temp files of :func:`atomic_output` (never matches ``*.mcap``)
TMP_PREFIX = ".railrec-tmp-"


@contextlib.contextmanager
def atomic_output(path: str | Path, *, defer: list | None = None,
                  expect: os.stat_result | None = None) -> Iterator[io.BufferedWriter]:
    """Write to a hidden temp file next to ``path``; fsync and rename into place on success.

    On any exception the temp file is removed and an existing ``path`` is untouched.
    With ``defer`` (a list), the flushed temp file is appended as ``(tmp, path, expect)``
    instead of being synced and renamed; :func:`commit_deferred` then makes a whole group
    durable with one filesystem sync before renaming (the old file stays in place until then).

    The rules of :mod:`railrec.files` apply: a symlink is followed (its target is
    rewritten), a read-only or non-regular existing file is refused, the new file keeps the
    old one's mode (and owner/group where allowed). ``expect`` (the ``os.fstat`` of the
    locked file, see :func:`file_lock`): if ``path`` no longer names that file just before
    the rename (deleted or replaced meanwhile), nothing is renamed and
    :class:`~railrec.files.FileGoneError` is raised.
    """
    path, old = rewrite_target(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise RailrecError("output directory does not exist", directory)
    tmp = directory / f"{TMP_PREFIX}{path.name}.{os.getpid()}.{time.monotonic_ns()}"
    try:
        if old is None:
            f = open(tmp, "xb")
        else:  # private until it gets the old file's mode
            f = os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC,
                                  0o600), "wb")
    except OSError as err:
        raise RailrecError(f"cannot write: {err.strerror}", path) from None
    try:
        yield f
        f.flush()
        keep_identity(f.fileno(), old)
        if defer is not None:
            f.close()
            defer.append((tmp, path, expect))
            return
        os.fsync(f.fileno())
        f.close()
        check_same_file(path, expect)
        os.replace(tmp, path)
        _remove_dead_temps(directory, path.name)
    except OSError as err:
        _close_quietly(f)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if err.errno == errno.ENOSPC:
            raise RailrecError("cannot write: the disk is full (no space left on device); "
                               "nothing was written", path) from None
        raise RailrecError(f"cannot write: {err.strerror or err}", path) from None
    except BaseException:
        _close_quietly(f)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(directory)


def _close_quietly(f: io.BufferedWriter) -> None:
    """Close a temp file that is being discarded (its buffered bytes may not fit: ENOSPC;
    the descriptor is closed all the same)."""
    with contextlib.suppress(OSError):
        f.close()


def _remove_dead_temps(directory: Path, name: str) -> None:
    """Remove temp files of earlier writes of ``name`` whose writer process is gone.

    A killed writer (SIGKILL, power loss) leaves ``.railrec-tmp-<name>.<pid>.<ns>``; the
    next successful write of the same file removes it. A live pid (or a reused one) keeps
    its file: this never touches a write in progress. Batch runs clean whole archives.
    """
    prefix = f"{TMP_PREFIX}{name}."
    try:
        entries = [e.name for e in os.scandir(directory) if e.name.startswith(prefix)]
    except OSError:
        return
    for entry in entries:
        pid_text, _, ns = entry[len(prefix):].partition(".")
        if not (pid_text.isdigit() and ns.isdigit()) or int(pid_text) == os.getpid():
            continue
        try:
            os.kill(int(pid_text), 0)
            continue  # alive (or not ours to judge)
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError, ValueError):
            continue
        with contextlib.suppress(OSError):
            os.unlink(directory / entry)
            logger.info("removed the temporary file %s of an interrupted write", directory / entry)


def _syncfs(path: Path) -> bool:
    """Flush the whole filesystem holding ``path`` (Linux ``syncfs``); False if unavailable."""
    try:
        import ctypes  # lazy: only a batch group commit needs libc's syncfs

        libc = ctypes.CDLL(None, use_errno=True)
        fd = os.open(path, os.O_RDONLY)
        try:
            return libc.syncfs(fd) == 0
        finally:
            os.close(fd)
    except (OSError, AttributeError):
        return False


def commit_deferred(staged: list[tuple[Path, Path, "os.stat_result | None"]]) -> list[Path]:
    """Make deferred temp files durable (one ``syncfs`` per filesystem), then rename them.

    A crash before the rename leaves the old files intact (and stale temp files that
    ``railrec batch`` removes); after it, every renamed file is complete on disk. A target
    that no longer names the file locked when it was staged (deleted or replaced meanwhile)
    is not renamed onto: its temp file is removed and its path is returned (``gone``).
    """
    if not staged:
        return []
    by_dev: dict[int, list[Path]] = {}
    for tmp, *_ in staged:
        by_dev.setdefault(os.stat(tmp).st_dev, []).append(tmp)
    for tmps in by_dev.values():
        if not _syncfs(tmps[0]):
            for t in tmps:
                fd = os.open(t, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
    gone: list[Path] = []
    for tmp, path, *rest in staged:
        expect = rest[0] if rest else None
        if expect is not None and not same_file(path, expect):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            gone.append(path)
            continue
        os.replace(tmp, path)
    for d in {path.parent for _, path, *_ in staged}:
        _fsync_dir(d)
    staged.clear()
    return gone


def discard_deferred(staged: list[tuple[Path, Path, "os.stat_result | None"]]) -> None:
    """Remove deferred temp files that will not be committed."""
    for tmp, *_ in staged:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    staged.clear()


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def file_lock(path: str | Path, timeout_s: float = 60.0) -> Iterator[os.stat_result]:
    """Exclusive advisory lock on a passage file (``flock`` on the file itself).

    Because rewrites replace the file's inode, the lock is re-taken if the
    path was replaced while waiting. Raises ``LockedError`` after ``timeout_s``.
    Yields the ``os.fstat`` of the locked file: pass it as ``expect`` to a rewrite so a
    file deleted meanwhile stays deleted. Regular files only (see :mod:`railrec.files`).
    """
    path = Path(path)
    deadline = time.monotonic() + timeout_s
    while True:
        fd = open_regular(path, PassageFormatError)
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as err:
                    if err.errno not in (errno.EAGAIN, errno.EACCES):
                        raise
                    if time.monotonic() > deadline:
                        raise LockedError(f"locked by another process for {timeout_s:g} s",
                                          path) from None
                    time.sleep(0.01)
            held = os.fstat(fd)
            if same_file(path, held):
                yield held
                return
        finally:
            os.close(fd)  # releases the lock


__all__ = ["GONE", "FileGoneError", "check_same_file", "keep_identity", "keep_identity_of", "kind_of", "open_regular",
           "read_regular", "rewrite_target", "same_file",
           "TMP_PREFIX", "atomic_output", "commit_deferred", "discard_deferred", "file_lock"]

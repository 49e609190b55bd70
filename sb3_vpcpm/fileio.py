"""Durable, atomic file writes shared by every part of the package (datasets, artifacts, runs, hub downloads).

A reader sees either the old file (or folder) or the complete new one, never a half-written one: data goes to
a temporary name in the same folder (``os.replace`` is atomic only within one file system), is fsynced, then
renamed into place, and the folder is fsynced so the rename itself survives a crash.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import socket
import stat
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import filelock

from sb3_vpcpm.errors import FolderInUseError, InvalidRecordError, WriteError

#: Suffix of temporary files: loaders never count a file that ends with it.
TEMP_SUFFIX = ".tmp"
# mkstemp creates files readable by their owner only; written files should get the usual permissions.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


#: Largest JSON record (``run.json``, a ``config.json``, a manifest) read whole: the package's own are a few KB.
MAX_RECORD_BYTES = 1 << 20


def read_record(path: str | os.PathLike[str], limit: int = MAX_RECORD_BYTES) -> Any:
    """The JSON value of the record at ``path``, its size checked before it is read (a ``ValueError`` for more
    than ``limit`` bytes, a file that is not a regular one, or JSON that does not parse; ``OSError`` as opening
    it raises). At most ``limit + 1`` bytes are ever read, even from a file that grows meanwhile."""
    raw = read_bounded(path, limit, "a record")
    try:
        return parse_json(raw, path)
    except ValueError as exc:
        raise InvalidRecordError(f"{exc}: refused.") from None


def parse_json(raw: bytes, source: str | os.PathLike[str]) -> Any:
    """The JSON value of ``raw`` (the bytes of ``source``), or a ``ValueError`` naming ``source``: not JSON, or
    nested deeper than :data:`MAX_JSON_DEPTH` (then no code walks it)."""
    try:
        record = json.loads(raw)
    except RecursionError:
        raise InvalidRecordError(f"{source} is nested deeper than JSON is read here") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise InvalidRecordError(f"{source} is not valid JSON ({type(exc).__name__}: {str(exc)[:200]})") from None
    if json_depth(record) > MAX_JSON_DEPTH:
        raise InvalidRecordError(
            f"{source} is nested more than {MAX_JSON_DEPTH} levels deep, which no file of this package "
            "is")
    return record


def read_bounded(path: str | os.PathLike[str], limit: int, what: str = "the file") -> bytes:
    """The bytes of the regular file at ``path``, at most ``limit`` of them: the one rule for reading a file
    someone else may have made (a ``ValueError`` for a larger file, a FIFO, a device such as ``/dev/zero`` behind
    a link, a folder; ``OSError`` as opening it raises). At most ``limit + 1`` bytes are ever read, even from a
    file that grows meanwhile.

    :param what: what the file is, for the message ("a record", "a sweep spec")
    """
    path = Path(path)
    # O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer
    with open(os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)), "rb") as file:
        info = os.fstat(file.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise InvalidRecordError(f"{path} is not a regular file: refused.")
        if info.st_size > limit:
            raise InvalidRecordError(
                f"{path} is {info.st_size:,} bytes, more than the {limit:,} {what} may have: refused.")
        raw = file.read(limit + 1)
    if len(raw) > limit:
        raise InvalidRecordError(f"{path} is more than the {limit:,} bytes {what} may have: refused.")
    return raw


#: Deepest nesting of the JSON records this package reads (its own are at most 6 deep): deeper ones are refused
#: before any code walks them.
MAX_JSON_DEPTH = 32


def json_depth(value: Any) -> int:
    """How deeply ``value`` (parsed JSON) nests lists and objects, found without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list)):
            deepest = max(deepest, depth)
            stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def declared_format(path: str | os.PathLike[str]) -> Any:
    """The ``"format"`` the JSON record at ``path`` declares (bounded as :func:`read_record` reads), None for
    anything else: a missing, unreadable, oversized or malformed file. How a folder is recognised as one this
    package wrote (a run, an agent, an artifact) before anything in it is replaced or read."""
    try:
        record = read_record(path)
    except (OSError, ValueError):
        return None
    return record.get("format") if isinstance(record, dict) else None


def resolved(path: str | os.PathLike[str], *, strict: bool = False) -> Path:
    """``Path(path).resolve(strict=strict)``, a symlink loop refused as a ``ValueError`` naming it (Python raises
    ``RuntimeError`` for one before 3.13, ``OSError`` after)."""
    try:
        return Path(path).resolve(strict=strict)
    except RuntimeError:
        raise InvalidRecordError(f"{path} is a symlink loop: refused.") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise InvalidRecordError(f"{path} is a symlink loop: refused.") from None
        raise


def fsync_dir(folder: str | os.PathLike[str]) -> None:
    """Make renames in ``folder`` durable (a no-op where a directory cannot be opened)."""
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


@contextlib.contextmanager
def naming(path: str | os.PathLike[str]) -> Iterator[None]:
    """Re-raise an ``OSError`` that names no file (a full disk: ``[Errno 28] No space left on device``) with
    ``path`` in it, so that the one-line message says where."""
    try:
        yield
    except OSError as exc:
        if exc.filename is None and exc.errno is not None:
            raise WriteError(exc.errno, f"{exc.strerror} (while writing)", os.fspath(path)) from exc
        raise


def fsync_write(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` and fsync it (for files inside a staging folder that is renamed later)."""
    with naming(path), open(path, "wb") as file:
        file.write(data)
        file.flush()
        os.fsync(file.fileno())


def fsync_tree(folder: str | os.PathLike[str]) -> None:
    """fsync every file under ``folder`` and every folder in it (before the folder is renamed into place)."""
    for root, _, files in os.walk(folder):
        for name in files:
            with naming(os.path.join(root, name)), open(os.path.join(root, name), "rb") as file:
                os.fsync(file.fileno())
        fsync_dir(root)


def _owner() -> str:
    """This process in a staging folder's name: a hash of where its pid means this process (the host, its boot and
    its pid namespace: containers that share a host name do not share pids), and the pid."""
    where = [socket.gethostname()]
    for name in ("/proc/sys/kernel/random/boot_id", "/proc/self/ns/pid"):
        try:  # Linux; elsewhere the host name alone
            where.append(open(name).read().strip() if name.endswith("boot_id") else str(os.stat(name).st_ino))
        except OSError:
            pass
    return f"{hashlib.sha256(' '.join(where).encode()).hexdigest()[:8]}-{os.getpid()}"


_OWNER = _owner()
os.register_at_fork(after_in_child=lambda: globals().update(_OWNER=_owner()))


#: The tail of a staging folder's name: the owner (:func:`_owner`) and a random part.
_STAGING_OWNER = re.compile(r"(?P<where>[0-9a-f]{8})-(?P<pid>[0-9]{1,10})-[0-9a-f]{12}")


def _alive(pid: int) -> bool:
    if not 0 < pid < 2**31:
        return True  # not a pid of this system: nothing to tell it by
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def stale_leftovers(path: str | os.PathLike[str]) -> list[Path]:
    """The folders that writers of ``path`` killed mid-write left next to it, which no one will finish: staging
    folders (:func:`staging_dir`) of a process of this host that is gone, and, once ``path`` is in place, the
    previous folders :func:`swap_in` set aside (``.NAME.old-*``; while ``path`` is missing they are what a crash
    between its two renames left, and are kept for recovery). Another host's, or a live process's, are kept."""
    path = Path(path)
    host = _OWNER.split("-")[0]
    found = []
    for leftover in path.parent.glob(f".{path.name}.tmp-*"):
        owner = _STAGING_OWNER.fullmatch(leftover.name.removeprefix(f".{path.name}.tmp-"))
        if owner and owner["where"] == host and not _alive(int(owner["pid"])):
            found.append(leftover)
    if path.exists():
        found.extend(set_aside(path))
    return found


def staging_dir(path: str | os.PathLike[str]) -> Path:
    """A fresh hidden folder next to ``path`` to build its replacement in (then :func:`swap_in`).

    Made like any folder (mode 0777 under the process's umask, inheriting a setgid parent's group and default
    ACLs), not 0700 as ``tempfile.mkdtemp`` would: the rename into place keeps the mode, and a shared install or
    another user must be able to read the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for leftover in stale_leftovers(path):  # what a killed writer of this path left
        shutil.rmtree(leftover, ignore_errors=True)
    while True:
        staging = path.parent / f".{path.name}.tmp-{_OWNER}-{uuid.uuid4().hex[:12]}"
        try:
            os.mkdir(staging, 0o777)
        except FileExistsError:
            continue
        return staging


def lock_path(folder: str | os.PathLike[str]) -> Path:
    """The lock file of a job's folder: ``.NAME.lock`` next to it (outside it, so it can be taken before the
    folder exists and is never mistaken for the job's output), for the folder's resolved path (``.``, ``..`` and
    symlinked aliases of one folder share one lock)."""
    folder = Path(folder).resolve()
    return folder.parent / f".{folder.name}.lock"


_LOCKS: dict[str, filelock.FileLock] = {}
#: The device and inode of the file each held lock locked (``on_acquired`` records it).
_LOCKED: dict[str, tuple[int, int]] = {}
#: Tries to take a lock whose file changed meanwhile (its holder ended and removed it) before it counts as taken.
_LOCK_ATTEMPTS = 5


def _identity(path: Path) -> tuple[int, int] | None:
    """The device and inode of the file at ``path`` now, None where there is none."""
    try:
        info = os.stat(path)
    except OSError:
        return None
    return info.st_dev, info.st_ino
os.register_at_fork(after_in_child=_LOCKS.clear)  # a forked child holds nothing of its parent's


def _holder_record(job: str, key: str) -> Callable[[int], None]:
    """Write who holds the lock into the locked file itself (pid, host, job), for a contender's message, and note
    which file was locked (:data:`_LOCKED`)."""
    record = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "job": job}).encode()

    def write(fd: int) -> None:
        info = os.fstat(fd)
        _LOCKED[key] = (info.st_dev, info.st_ino)
        with contextlib.suppress(OSError):  # a diagnostic: never a reason to fail the job
            os.ftruncate(fd, 0)
            os.pwrite(fd, record, 0)

    return write


def _holder_text(path: Path) -> str:
    try:
        holder = json.loads(path.read_text())
        pid, host, job = int(holder["pid"]), str(holder["host"]), str(holder["job"])
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"
    if pid == os.getpid() and host == socket.gethostname():
        return f"another thread of this process (a {job} job)"
    return f"a {job} job (pid {pid} on {host})"


@contextlib.contextmanager
def exclusive(folder: str | os.PathLike[str], job: str) -> Iterator[None]:
    """Hold ``folder``'s lock for a job that writes it, or raise :class:`FolderInUseError` at once.

    Two processes resuming (or one overwriting) the folder another is writing would interleave its checkpoints,
    metrics and files. The lock is an OS file lock (``filelock``, flock on Linux) on :func:`lock_path`, which the
    system drops when its process ends however it ends, so a killed job leaves nothing to clean up (on a local
    disk; an NFS server keeps a dead client's lock until its lease ends, about 90 s). It is re-entrant within a
    thread (a job's steps take it again); the holder's pid, host and job are written in the lock file, which goes
    when the job's last hold ends.

    :param folder: the folder the job writes
    :param job: the job's name, for another's message (``"collect"``, ``"pretrain"``, ``"train"``)
    """
    path = lock_path(folder)
    path.parent.mkdir(parents=True, exist_ok=True)
    key = str(path)
    if key not in _LOCKS:
        _LOCKS[key] = filelock.FileLock(path, timeout=0, fallback_to_soft=False,
                                        on_acquired=_holder_record(job, key))
    lock = _LOCKS[key]
    for attempt in range(_LOCK_ATTEMPTS):
        before = _identity(path)
        try:
            lock.acquire()
        except filelock.Timeout:
            # The holder unlinked the lock file as it ended (see below) between our open and our lock: the file we
            # locked has no name any more, so filelock refused it. The lock is free: try again on the path.
            if attempt + 1 < _LOCK_ATTEMPTS and _identity(path) != before:
                continue
            raise FolderInUseError(
                f"{folder} is in use by {_holder_text(path)} now. Wait for it to finish or stop it, then run this "
                f"again: it resumes. (Its lock, {path.name}, goes with its process; deleting it would let a second "
                "writer in.)"
            ) from None
        if lock.lock_counter > 1 or _LOCKED.get(key) == _identity(path):
            break
        # What we locked is no longer the file at the path (its holder removed it as it ended, and on NFS an open
        # file is renamed rather than removed, so filelock cannot tell): let go, and lock the path's file.
        lock.release()
    else:
        raise FolderInUseError(f"{folder}: its lock file {path.name} kept changing while it was being taken; run "
                               "this again.")
    try:
        yield
    finally:
        if lock.lock_counter == 1:
            # The last hold ends: the lock file goes, unlinked while still locked, so that a finished job leaves
            # nothing behind. A contender that opened it before locks a file with no links left, which filelock
            # refuses: it tries again on the path (above).
            if _LOCKED.get(key) == _identity(path):  # ours: the file we locked is the one at the path
                with contextlib.suppress(OSError):
                    path.unlink()
        lock.release()


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically; the temporary file starts with a dot and ends with ``.tmp``."""
    path = Path(path)
    with naming(path):
        _atomic_write_bytes(path, data)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as file:
            os.fchmod(file.fileno(), 0o666 & ~_UMASK)
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def swap_in(staging: str | os.PathLike[str], path: str | os.PathLike[str]) -> None:
    """Replace the folder ``path`` by the complete folder ``staging`` (same parent), keeping the old one until
    the new one is in place."""
    staging, path = Path(staging), Path(path)
    if not path.exists():
        os.rename(staging, path)
        fsync_dir(path.parent)
        return
    aside = path.with_name(f".{path.name}.old-{uuid.uuid4().hex[:8]}")
    os.rename(path, aside)
    try:
        os.rename(staging, path)
    except BaseException:
        os.rename(aside, path)
        raise
    fsync_dir(path.parent)
    shutil.rmtree(aside, ignore_errors=True)


def set_aside(path: str | os.PathLike[str]) -> list[Path]:
    """The folders :func:`swap_in` set aside for ``path`` (``.NAME.old-*``), that a crash between its two renames
    (or a failed delete) left behind."""
    path = Path(path)
    return list(path.parent.glob(f".{path.name}.old-*"))


def recover_swapped(path: str | os.PathLike[str], rank: Callable[[Path], Any]) -> bool:
    """Put back the folder :func:`swap_in` had set aside, where a crash came between its two renames (``path``
    missing, ``.NAME.old-*`` next to it); True if one was put back.

    :param rank: of a set-aside folder, a sortable rank (the highest is put back), or None where it is not usable
        (a half-deleted leftover of an earlier swap)
    """
    path = Path(path)
    if path.exists():
        return False
    ranked = [(r, p) for p in set_aside(path) if (r := rank(p)) is not None]
    if not ranked:
        return False
    os.rename(max(ranked, key=lambda item: item[0])[1], path)
    fsync_dir(path.parent)
    return True


def write_leftovers(folder: str | os.PathLike[str], names: tuple[str, ...]) -> list[Path]:
    """What interrupted writes of ``names`` in ``folder`` left behind: staging folders (:func:`staging_dir`),
    folders set aside by :func:`swap_in` and temporary files of :func:`atomic_write_bytes`."""
    folder = Path(folder)
    found: list[Path] = []
    for name in names:
        for pattern in (f".{name}.tmp-*", f".{name}.old-*", f".{name}.*{TEMP_SUFFIX}"):
            found.extend(p for p in folder.glob(pattern) if p not in found)
    return found


def remove(path: Path) -> None:
    """Delete a file, a link or a folder tree."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)

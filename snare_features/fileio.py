"""Small files written and read safely: the one atomic-write helper of the project, JSON that cannot
crash the reader, clean-up of temp files a killed writer left behind, and the one owner lock (one writer
of a run directory or a store group at a time).

Everything a run directory, a store or a benchmark folder holds is written through `atomic_write`, so
a kill at any instant leaves the old file or the new one, never a torn one; and everything read from
disk goes through `read_json`, so a junk or hostile file is one clear error naming it.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import stat
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

from snare_features.errors import BadInputError, LockedError

TEMP_MARK = ".tmp-"


def temp_path(path: Path) -> Path:
    """A hidden sibling unique to this process and thread, keeping the suffix (savefig and PIL pick the
    format from it): two writers of one file never share a temp name."""
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{threading.get_ident()}{path.suffix}")


def is_temp(name: str) -> bool:
    """Whether a file name is one of `temp_path`'s (a write not yet renamed into place): listings skip it."""
    return name.startswith(".") and TEMP_MARK in name


def atomic_write(path: str | Path, data: bytes | Callable[[Path], Any], durable: bool = True) -> Path:
    """Write `data` (bytes, or a function that writes the given temp path) to a temp file in the same
    folder, fsync it, then `os.replace` it over `path`: readers see the old file or the new one. The temp
    file is removed if writing fails (disk full, Ctrl-C). ``durable=False`` skips the fsync, for files whose
    readers check that they are whole (a power cut may leave one empty, never a kill: the rename still waits for
    the write)."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        if isinstance(data, (bytes, bytearray, memoryview)):
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                if durable:
                    os.fsync(f.fileno())
        else:
            data(tmp)
            if durable:
                with open(tmp, "rb") as f:
                    os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Delete temp files in `folder` left by writers that are gone (kill -9 between write and rename).
    A temp file of a live process on this host is kept: it may still be renamed into place."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for tmp in folder.glob(f".*{TEMP_MARK}*"):
        pid_part = tmp.name.split(TEMP_MARK, 1)[1].split("-", 1)[0].split(".", 1)[0]
        if pid_part.isdigit() and not pid_alive(int(pid_part)):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def pid_alive(pid: int) -> bool:
    """Whether a process of this host with that pid still runs."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# -- output folders -------------------------------------------------------------------------------------------
MARKER = ".snare-feat.json"  # in every output folder snare-feat made: writing into it (and replacing) is ours


def claim_folder(path: str | Path, what: str, made_by: str, ours: Callable[[Path], bool] | None = None) -> Path:
    """The one rule for output folders: write only into a folder that is new, empty, or one snare-feat made (it
    holds MARKER, written here when the folder is new or empty). `ours` also recognises outputs written before
    the marker (a run's config.json, a sweep's sweep.json). Anything else is refused, naming the folder: nothing
    of someone else's is overwritten or deleted."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise BadInputError(f"{folder}: is a file, not a folder; {what} needs a folder (give a new one)")
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / MARKER).is_file() or (ours is not None and ours(folder)):
        return folder
    if any(folder.iterdir()):
        raise BadInputError(f"{folder}: not empty and not made by snare-feat (no {MARKER} in it), so {what} is not "
                            "written there (nothing in it is replaced or removed); give a new or empty folder")
    atomic_write(folder / MARKER, (json.dumps({"made_by": made_by}) + "\n").encode())  # the same bytes every time
    return folder


def made_by(folder: str | Path) -> str | None:
    """Which snare-feat command made `folder` (its MARKER), None when none did (or the marker is junk)."""
    try:
        marker = read_json(Path(folder) / MARKER, "folder marker")
    except BadInputError:
        return None
    return marker.get("made_by") if isinstance(marker, dict) and isinstance(marker.get("made_by"), str) else None


def output_file(path: str | Path, what: str) -> Path:
    """A file the user named for `what` (a prediction file, a picture): its folder is made when missing; a folder
    (or anything but a regular file) at that path is refused, naming the path the user gave."""
    out = Path(path)
    if out.is_dir():
        raise BadInputError(f"{out}: is a folder; {what} is one file: give its file name")
    if out.exists() and not out.is_file():
        raise BadInputError(f"{out}: not a regular file; give a file name for {what}")
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def plain_name(value: Any, where: str) -> str:
    """`value` (read from a store, a run or a benchmark file, so untrusted) as one path component: a non-empty
    string without '/', '\\' or NUL, not '.' or '..' and at most 200 characters; anything else is refused, naming
    `where` (the file or group and the attribute), before it can become part of a path."""
    if (not isinstance(value, str) or not value or value in (".", "..") or len(value) > 200
            or any(c in value for c in "/\\\0")):
        raise BadInputError(f"{where}: {str(value)[:80]!r} is not a plain name (one path component: no '/', "
                            "'\\', NUL, '.' or '..'), so it is not used as a file or folder name")
    return value


def private_temp_dir(name: str) -> Path:
    """`<tmp>/<name>-<uid>`, a folder only this user can enter (created 0700). One that is a symlink, belongs to
    someone else or was left open to others is refused (another user could have planted files in it); one of
    ours that others could write is recreated empty first."""
    import shutil
    import stat
    import tempfile

    uid = os.getuid() if hasattr(os, "getuid") else None
    folder = Path(tempfile.gettempdir()) / f"{name}-{uid if uid is not None else 0}"
    for _ in range(3):
        try:
            os.mkdir(folder, 0o700)
            return folder
        except FileExistsError:
            pass
        info = os.lstat(folder)
        if stat.S_ISLNK(info.st_mode) or not stat.S_ISDIR(info.st_mode):
            raise BadInputError(f"{folder}: not a folder of ours (a symlink or a file someone put there); remove "
                                "it or set TMPDIR to a private folder")
        if uid is None or (info.st_uid == uid and not info.st_mode & 0o077):
            return folder
        if info.st_uid != uid:
            raise BadInputError(f"{folder}: belongs to uid {info.st_uid}, not to you; remove it or set TMPDIR to a "
                                "private folder")
        shutil.rmtree(folder)  # ours, but others could write into it: start again, private
    raise BadInputError(f"{folder}: could not make a private folder there; set TMPDIR to a private folder")


def parse_json(raw: bytes | str, where: str) -> Any:
    """JSON text -> value; junk, non-UTF-8, integers beyond json's digit limit and nesting deep enough to
    exhaust the parser's recursion all become one BadInputError naming `where`."""
    try:
        return json.loads(raw)
    except ValueError as err:  # JSONDecodeError, UnicodeDecodeError, json's 4300-digit integer limit
        raise BadInputError(f"{where}: not valid JSON ({err})") from None
    except RecursionError:
        raise BadInputError(f"{where}: JSON nested too deeply to read") from None
    except MemoryError:
        raise BadInputError(f"{where}: JSON too large to hold in memory") from None


# Largest JSON file read: json.loads holds about 5 times a file's bytes as Python objects (measured on SNARE's
# test.json), so a 1 GiB file takes ~5 GB; SNARE's largest, train.json, is ~7 MB.
MAX_JSON_BYTES = 1 << 30


def read_json(path: str | Path, what: str = "file", max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Read a JSON file; missing, a folder, over `max_bytes`, unreadable or junk: one BadInputError naming it."""
    return parse_json(read_bytes(path, what, max_bytes), str(path))


def read_bytes(path: str | Path, what: str, max_bytes: int | None = None) -> bytes:
    """A file's bytes; missing, a folder, not a regular file, over `max_bytes` (checked from its size, before
    reading) or unreadable: one BadInputError naming the file and `what` it is."""
    path = Path(path)
    try:
        with open_regular(path, what) as f:
            size = os.fstat(f.fileno()).st_size
            if max_bytes is not None and size > max_bytes:
                raise BadInputError(f"{path}: {what} of {size:,} bytes, over the {max_bytes:,} read into memory")
            return f.read()
    except MemoryError:
        raise BadInputError(f"{path}: {what} too large to read into memory") from None
    except FileNotFoundError:
        raise BadInputError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise BadInputError(f"{path}: is a folder, expected a {what}") from None
    except OSError as err:
        raise BadInputError(f"{path}: cannot read {what} ({err.strerror or err})") from None


_SPECIAL_FILES = ((stat.S_ISFIFO, "named pipe (FIFO)"), (stat.S_ISCHR, "character device"),
                  (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket"))


def _check_regular(path: Path, mode: int, what: str) -> None:
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
    if not stat.S_ISREG(mode):
        kind = next((name for test, name in _SPECIAL_FILES if test(mode)), "special file")
        raise BadInputError(f"{path}: is a {kind}, not a regular file (the {what} must be one)")


def open_regular(path: str | Path, what: str) -> BinaryIO:
    """`path` opened for reading only if it is a regular file (or a symlink to one): reading a FIFO named like a
    view blocks forever, a device never ends. Checked before opening (a device is not even opened) and again on
    the descriptor, opened non-blocking (a FIFO swapped in between cannot block the open). A missing file or a
    folder raise FileNotFoundError / IsADirectoryError, for the caller's own message."""
    path = Path(path)
    _check_regular(path, os.stat(path).st_mode, what)
    nonblocking = getattr(os, "O_NONBLOCK", 0)
    f = open(path, "rb", opener=lambda p, flags: os.open(p, flags | nonblocking | getattr(os, "O_NOCTTY", 0)))
    try:
        _check_regular(path, os.fstat(f.fileno()).st_mode, what)
        if nonblocking:
            os.set_blocking(f.fileno(), True)
    except BaseException:
        f.close()
        raise
    return f


# -- locks ----------------------------------------------------------------------------------------------------
# Local paths: an flock (filelock's FileLock). The kernel holds it for the process and drops it when the process
# dies, so a killed writer's lock is free at once and a recycled pid can never keep it; the file's content, the
# owner record, only names the holder in messages. Other fsspec filesystems (no flock): an atomic create-if-absent
# of the lock file holding the owner and a lease, renewed while held; an expired lease (or a dead owner on this
# host) is taken over by exactly one process, through a second create-if-absent named after the stale lease.
LOCAL_WAIT_S = 0.1  # how long a local acquire retries (a holder releasing at that instant is not a refusal)
LEASE_S = 60.0  # a non-local lock's lease; the holder renews it every LEASE_S / 3
BREAK_MARK = ".break-"


def process_started(pid: int) -> float | None:
    """When process `pid` of this host started (psutil's create_time), None when there is none: a pid and its
    start time name one process, where a pid alone may have been reused."""
    import psutil

    try:
        return psutil.Process(pid).create_time()
    except (psutil.NoSuchProcess, psutil.ZombieProcess, psutil.AccessDenied, ValueError):
        return None


def _me() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(), "started": process_started(os.getpid()),
            "since": time.strftime("%Y-%m-%d %H:%M:%S")}


def _is_local(fs: Any) -> bool:
    from fsspec.implementations.local import LocalFileSystem

    return fs is None or isinstance(fs, LocalFileSystem)


@contextmanager
def owner_lock(path: str, what: str, fs: Any = None) -> Iterator[None]:
    """Exclusive right to write `what` while the block runs, held through the lock file `path` (which names its
    owner: pid, host, process start time). Held by another process: a LockedError naming it. A lock left by a
    killed process is free (local paths: the kernel dropped it) or taken over when its lease has run out (other
    fsspec filesystems). A second `owner_lock` of the same path in this process is refused too."""
    if _is_local(fs):
        with _local_lock(path, what):
            yield
    else:
        with _lease_lock(path, what, fs):
            yield


@contextmanager
def _local_lock(path: str, what: str) -> Iterator[None]:
    from filelock import FileLock, Timeout

    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    held: list[os.stat_result] = []

    def record_owner(fd: int) -> None:  # called with the locked descriptor: name the owner in the file
        data = json.dumps(_me()).encode()
        os.pwrite(fd, data, 0)
        os.ftruncate(fd, len(data))
        held.append(os.fstat(fd))

    lock = FileLock(path, timeout=LOCAL_WAIT_S, poll_interval=0.02, on_acquired=record_owner)
    try:
        lock.acquire()
    except Timeout:
        owner = _lock_owner(None, path)
        raise LockedError(f"{what} is being written by {_describe(owner)}; wait for it to finish") from None
    try:
        yield
    finally:
        try:  # unlinked while still held: a waiter that opened this file sees it gone and opens the next one
            if held and os.path.samestat(os.lstat(path), held[0]):
                os.unlink(path)
        except FileNotFoundError:
            pass
        finally:
            lock.release()


@contextmanager
def _lease_lock(path: str, what: str, fs: Any) -> Iterator[None]:
    fs.makedirs(path.rsplit("/", 1)[0], exist_ok=True)
    me = {**_me(), "token": uuid.uuid4().hex}
    _take_lease(fs, path, what, me)
    stop = threading.Event()
    renewer = threading.Thread(target=_renew, args=(fs, path, me, stop), daemon=True, name=f"lease {path}")
    renewer.start()
    try:
        yield
    finally:
        stop.set()
        renewer.join()
        if (_lock_owner(fs, path) or {}).get("token") == me["token"]:
            fs.rm(path)


def _lease(me: dict[str, Any]) -> bytes:
    return json.dumps({**me, "expires": time.time() + LEASE_S}).encode()


def _take_lease(fs: Any, path: str, what: str, me: dict[str, Any]) -> None:
    """Create `path` if absent; a stale lock (lease run out, or a dead owner of this host) is taken over by the
    one process that creates its break file (`path.break-<its token>`) first; every other one is refused."""
    if _create(fs, path, _lease(me)):
        return
    owner = _lock_owner(fs, path)
    if owner is None or _owner_alive(owner):
        raise LockedError(_lease_refusal(what, path, owner))
    breaker = f"{path}{BREAK_MARK}{owner.get('token') or 'untokened'}"
    if not _create(fs, breaker, _lease(me)):
        raise LockedError(f"{what}: another process is taking over the stale lock {path} (its owner, "
                          f"{_describe(owner)}, is gone); try again")
    try:
        if (_lock_owner(fs, path) or {}).get("token") != owner.get("token"):
            raise LockedError(_lease_refusal(what, path, _lock_owner(fs, path)))
        fs.rm(path)
        if not _create(fs, path, _lease(me)):
            raise LockedError(_lease_refusal(what, path, _lock_owner(fs, path)))
    finally:
        fs.rm(breaker)


def _create(fs: Any, path: str, data: bytes) -> bool:
    """Create `path` holding `data` if no file is there (atomically); False when one is."""
    try:
        with fs.open(path, "xb") as f:
            f.write(data)
    except FileExistsError:
        return False
    return True


def _renew(fs: Any, path: str, me: dict[str, Any], stop: threading.Event) -> None:
    """Extend the lease every LEASE_S / 3 while the lock is held and still ours."""
    while not stop.wait(LEASE_S / 3):
        try:
            if (_lock_owner(fs, path) or {}).get("token") != me["token"]:
                return
            fs.pipe_file(path, _lease(me))
        except Exception:  # a failed renewal is retried; the lease outlives two of them
            continue


def _lease_refusal(what: str, path: str, owner: dict[str, Any] | None) -> str:
    """Who holds it, and how to break it when that process is gone: wait for the lease, or delete the file."""
    expires = owner.get("expires") if owner else None
    if isinstance(expires, (int, float)):
        until = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(expires))
        gone = f"its lease runs out at {until} unless renewed, or delete {path}"
    else:
        gone = f"delete {path}"
    return f"{what} is being written by {_describe(owner)}; wait for it to finish (if that process is gone, {gone})"


def _describe(owner: dict[str, Any] | None) -> str:
    return f"pid {owner['pid']} on {owner['host']} since {owner['since']}" if owner else "another process"


def lock_holder(path: str, fs: Any = None) -> str | None:
    """Who holds the lock at `path` ("pid P on HOST since T"), or None when no live process does."""
    owner = _lock_owner(None if _is_local(fs) else fs, path)
    if owner is None or not _owner_alive(owner):
        return None
    return _describe(owner)


def _lock_owner(fs: Any, path: str) -> dict[str, Any] | None:
    """The owner a lock file names; None while it is being written (or unreadable, or absent)."""
    try:
        raw = Path(path).read_bytes() if fs is None else fs.cat_file(path)
        owner = parse_json(raw, path)
    except (OSError, BadInputError):
        return None
    return owner if isinstance(owner, dict) and {"pid", "host", "since"} <= set(owner) else None


def _owner_alive(owner: dict[str, Any]) -> bool:
    """Whether the process a lock names still holds it: its lease (when it has one) has not run out, and, on
    this host, the process with that pid is the one that started at the recorded time (a pid reused by
    another process does not count). Owners on other hosts are alive until their lease runs out."""
    expires = owner.get("expires")
    if isinstance(expires, (int, float)) and not isinstance(expires, bool) and expires < time.time():
        return False
    if owner.get("host") != socket.gethostname():
        return True
    pid, started = owner.get("pid"), owner.get("started")
    if not isinstance(pid, int) or isinstance(pid, bool) or not isinstance(started, (int, float)):
        return False  # no start time: not written by a live holder of this version
    now = process_started(pid)
    return now is not None and abs(now - started) < 0.01

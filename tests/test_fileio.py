"""fileio: the owner lock of run directories and store groups (local flock; lease on other filesystems)."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import fsspec
import pytest
from fsspec.implementations.dirfs import DirFileSystem

from snare_features import fileio
from snare_features.errors import BadInputError, LockedError
from snare_features.fileio import (
    MARKER,
    claim_folder,
    lock_holder,
    made_by,
    output_file,
    owner_lock,
    process_started,
)

CONTENDERS, ROUNDS = 6, 100


def lock_place(kind: str, tmp_path: Path) -> tuple[str, object]:
    """A lock path and its filesystem: a local path (flock), or the same folder through a filesystem that is not
    the local one (the lease protocol of object stores, on real files that real processes share)."""
    if kind == "local":
        return str(tmp_path / "locks" / "x.lock"), None
    return "locks/x.lock", DirFileSystem(path=str(tmp_path), fs=fsspec.filesystem("file"))


def real_path(kind: str, tmp_path: Path) -> Path:
    return tmp_path / "locks" / "x.lock"


def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def plant(path: Path, pid: int, started: float | None, **extra: object) -> None:
    """A lock file as a holder that is gone left it (kill -9)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"pid": pid, "host": socket.gethostname(), "since": "2024-01-01 00:00:00", "started": started, **extra}
    path.write_text(json.dumps(record))


def contend(kind: str, tmp_path: Path, barrier, results) -> None:
    path, fs = lock_place(kind, tmp_path)
    for r in range(ROUNDS):
        barrier.wait()  # a stale lock is in place
        try:
            with owner_lock(path, "the thing", fs):
                barrier.wait()  # every contender has tried while this one holds it
                outcome = "held"
        except LockedError:
            barrier.wait()
            outcome = "refused"
        except Exception as err:  # what must never happen: an error that is not a refusal
            barrier.wait()
            outcome = f"{type(err).__name__}: {err}"
        results.put((r, outcome))
        barrier.wait()  # released before the next stale lock is planted


@pytest.mark.parametrize("kind", ["local", "lease"])
def test_processes_racing_for_a_stale_lock_give_one_holder_and_refusals(kind: str, tmp_path: Path) -> None:
    """Each round a killed holder's lock is in place and CONTENDERS processes take it at once: exactly one holds
    it, every other one is refused (before: two holders in some rounds, FileNotFoundError in others)."""
    ctx = multiprocessing.get_context("fork")
    barrier, results = ctx.Barrier(CONTENDERS + 1, timeout=120), ctx.Queue()
    procs = [ctx.Process(target=contend, args=(kind, tmp_path, barrier, results)) for _ in range(CONTENDERS)]
    for p in procs:
        p.start()
    gone = dead_pid()
    for _ in range(ROUNDS):
        plant(real_path(kind, tmp_path), gone, time.time() - 1000)
        barrier.wait()
        barrier.wait()
        barrier.wait()
    outcomes: dict[int, list[str]] = {}
    for _ in range(CONTENDERS * ROUNDS):
        r, outcome = results.get(timeout=60)
        outcomes.setdefault(r, []).append(outcome)
    for p in procs:
        p.join(timeout=60)
    bad = {r: o for r, o in outcomes.items() if sorted(o) != ["held"] + ["refused"] * (CONTENDERS - 1)}
    assert not bad, f"{len(bad)} of {ROUNDS} rounds without exactly one holder: {list(bad.items())[:3]}"


@pytest.mark.parametrize("kind", ["local", "lease"])
def test_a_recycled_pid_does_not_keep_a_dead_owners_lock(kind: str, tmp_path: Path) -> None:
    """The lock of a killed holder whose pid now belongs to another live process is free: the pid's process
    started at another time than the one recorded."""
    unrelated = subprocess.Popen(["sleep", "60"])
    try:
        plant(real_path(kind, tmp_path), unrelated.pid, process_started(unrelated.pid) - 100)
        path, fs = lock_place(kind, tmp_path)
        assert lock_holder(path, fs) is None
        with owner_lock(path, "the thing", fs):
            assert lock_holder(path, fs) == f"pid {os.getpid()} on {socket.gethostname()} since " \
                                            f"{json.loads(real_path(kind, tmp_path).read_text())['since']}"
    finally:
        unrelated.kill()
        unrelated.wait()


@pytest.mark.parametrize("kind", ["local", "lease"])
def test_a_held_lock_is_refused_naming_its_owner_and_freed_on_release(kind: str, tmp_path: Path) -> None:
    path, fs = lock_place(kind, tmp_path)
    with owner_lock(path, "the thing", fs):
        with pytest.raises(LockedError, match=f"the thing is being written by pid {os.getpid()} on "):
            with owner_lock(path, "the thing", fs):
                pass
    assert not real_path(kind, tmp_path).exists() and lock_holder(path, fs) is None
    with owner_lock(path, "the thing", fs):
        pass


HOLD = """
import sys, time
from snare_features.fileio import owner_lock
with owner_lock(sys.argv[1], "the thing"):
    print("held", flush=True)
    time.sleep(120)
"""


def test_a_killed_holders_local_lock_is_free_at_once(tmp_path: Path) -> None:
    path = str(tmp_path / "x.lock")
    holder = subprocess.Popen([sys.executable, "-c", HOLD, path], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline() == "held\n"
    assert lock_holder(path) == f"pid {holder.pid} on {socket.gethostname()} since " \
                                f"{json.loads(Path(path).read_text())['since']}"
    with pytest.raises(LockedError, match=f"pid {holder.pid}"):
        with owner_lock(path, "the thing"):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert lock_holder(path) is None
    with owner_lock(path, "the thing"):
        pass


def test_an_expired_lease_is_taken_over_and_a_live_one_says_how_to_break_it(tmp_path: Path) -> None:
    fs = fsspec.filesystem("memory")
    path = f"/{tmp_path.name}/x.lock"
    fs.pipe_file(path, json.dumps({"pid": 1, "host": "elsewhere", "since": "then", "token": "t",
                                   "expires": time.time() + 600}).encode())
    with pytest.raises(LockedError) as err:
        with owner_lock(path, "the thing", fs):
            pass
    assert "pid 1 on elsewhere since then" in str(err.value) and "lease runs out at" in str(err.value)
    assert f"delete {path}" in str(err.value)
    fs.pipe_file(path, json.dumps({"pid": 1, "host": "elsewhere", "since": "then", "token": "t",
                                   "expires": time.time() - 1}).encode())
    assert lock_holder(path, fs) is None
    with owner_lock(path, "the thing", fs):
        assert json.loads(fs.cat_file(path))["pid"] == os.getpid()
    assert not fs.exists(path) and not fs.glob(f"/{tmp_path.name}/*")


def test_a_held_lease_is_renewed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fileio, "LEASE_S", 0.6)
    fs = fsspec.filesystem("memory")
    path = f"/{tmp_path.name}/x.lock"
    with owner_lock(path, "the thing", fs):
        first = json.loads(fs.cat_file(path))["expires"]
        deadline = time.time() + 60
        while json.loads(fs.cat_file(path))["expires"] == first and time.time() < deadline:
            time.sleep(0.05)
        assert json.loads(fs.cat_file(path))["expires"] > first


# -- output folders -------------------------------------------------------------------------------------------
def test_a_new_or_empty_output_folder_is_claimed_with_a_marker(tmp_path: Path) -> None:
    new, empty = tmp_path / "a" / "new", tmp_path / "empty"
    empty.mkdir()
    for folder in (new, empty):
        assert claim_folder(folder, "a thing", "test") == folder
        assert made_by(folder) == "test" and [p.name for p in folder.iterdir()] == [MARKER]
    (new / "written.txt").write_text("ours")
    assert claim_folder(new, "a thing", "test") == new  # ours: written into again


def test_a_folder_that_is_not_ours_is_refused_and_left_as_it_is(tmp_path: Path) -> None:
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "best.pt").write_bytes(b"a user's weights")
    with pytest.raises(BadInputError, match=f"{theirs}: not empty and not made by snare-feat"):
        claim_folder(theirs, "a thing", "test")
    assert [p.name for p in theirs.iterdir()] == ["best.pt"]
    assert claim_folder(theirs, "a thing", "test", ours=lambda f: (f / "best.pt").exists()) == theirs
    (tmp_path / "file").write_text("x")
    with pytest.raises(BadInputError, match="is a file, not a folder"):
        claim_folder(tmp_path / "file", "a thing", "test")


def test_an_output_file_that_is_a_folder_is_refused_naming_it(tmp_path: Path) -> None:
    with pytest.raises(BadInputError, match=f"^{tmp_path}: is a folder; the picture is one file"):
        output_file(tmp_path, "the picture")
    assert output_file(tmp_path / "sub" / "x.png", "the picture") == tmp_path / "sub" / "x.png"
    assert (tmp_path / "sub").is_dir()


def test_an_atomic_write_is_fsynced_unless_its_readers_check_it_is_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Both kinds of data are fsynced before the rename by default; ``durable=False`` (rendered views, whose
    ``is_complete`` check catches what a power cut leaves) writes the same file without."""
    synced: list[int] = []
    real_fsync = os.fsync
    monkeypatch.setattr(fileio.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    for durable, expected in ((True, 2), (False, 0)):
        synced.clear()
        fileio.atomic_write(tmp_path / "a.bin", b"abc", durable=durable)
        fileio.atomic_write(tmp_path / "b.bin", lambda tmp: Path(tmp).write_bytes(b"xyz"), durable=durable)
        assert len(synced) == expected
        assert (tmp_path / "a.bin").read_bytes() == b"abc" and (tmp_path / "b.bin").read_bytes() == b"xyz"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.bin"]  # no temp file left

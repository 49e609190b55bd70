"""Files and folders a user's disk can hold: records of any size read within their bound, what killed writers
leave removed by the next writer, the next step a failed pretraining advises being one that works."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import tracemalloc
from pathlib import Path

import pytest
from click.testing import CliRunner

from sb3_vpcpm.agent_format import is_agent_folder
from sb3_vpcpm.cli import main
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.fileio import MAX_RECORD_BYTES, declared_format, exclusive, lock_path, read_record, staging_dir
from sb3_vpcpm.training import is_run_folder, load_trained

try:
    from conftest import random_dataset
except ImportError:  # tests/ imported as a package
    from tests.conftest import random_dataset


def _sparse(path: Path, size: int, head: bytes = b'{"format": "sb3_vpcpm-run", "x": "') -> Path:
    """A file of ``size`` bytes that takes no disk: a JSON start, then a hole of zeros."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as file:
        file.write(head)
        file.truncate(size)
    return path


def _peak_bytes(function) -> int:
    tracemalloc.start()
    try:
        function()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("name", ["run.json", "config.json"])
def test_an_oversized_record_is_refused_without_reading_it(tmp_path, name):
    # 256 MiB here (the report's case was 3 GB: 34 s and 6.6 GB before the size check): reading it whole would
    # allocate it at least once.
    folder = tmp_path / "folder"
    _sparse(folder / name, 256 << 20)
    checks = [lambda: declared_format(folder / name), lambda: is_run_folder(folder), lambda: is_agent_folder(folder)]
    for check in checks:
        peak = _peak_bytes(check)
        assert peak < 4 * MAX_RECORD_BYTES, f"{peak:,} bytes allocated to look at a {256 << 20:,}-byte file"
    assert declared_format(folder / name) is None and not is_run_folder(folder) and not is_agent_folder(folder)
    with pytest.raises(VPCPMError, match="more than the 1,048,576 a record may have"):
        read_record(folder / name)
    # evaluate's loader: a run folder is recognised by its run.json, an agent folder's config.json is checked
    with pytest.raises(FileNotFoundError if name == "run.json" else ValueError,
                       match="not a run folder, an agent folder" if name == "run.json" else "more than the"):
        load_trained(folder)


def test_a_record_that_is_a_fifo_or_a_folder_is_not_read(tmp_path):
    import signal

    os.mkfifo(tmp_path / "run.json")  # opening a FIFO for reading would block until a writer came

    def hung(*_):
        raise AssertionError("reading a FIFO record blocked")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(10)
    try:
        assert not is_run_folder(tmp_path)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    (tmp_path / "agent" / "config.json").mkdir(parents=True)
    assert not is_agent_folder(tmp_path / "agent")


KILLED_WRITER = """
import os, sys
from sb3_vpcpm.fileio import staging_dir
staging = staging_dir(sys.argv[1])
(staging / "policy.safetensors").write_bytes(b"half")
os._exit(9)  # killed mid-write: nothing cleans up
"""


def test_what_a_killed_writer_left_is_removed_by_the_next_writer(tmp_path):
    out = tmp_path / "agent"
    subprocess.run([sys.executable, "-c", KILLED_WRITER, str(out)], check=False)
    left = list(tmp_path.glob(".agent.tmp-*"))
    assert len(left) == 1
    for odd in (".agent.tmp-²", f".agent.tmp-{left[0].name.split('-')[1]}-{10**30}-{'0' * 12}"):
        (tmp_path / odd).mkdir()  # not a staging folder this package names: kept, and no crash
    live = staging_dir(out)  # this process's own, still being written: kept by the next one
    out.mkdir()
    (tmp_path / ".agent.old-1234abcd").mkdir()  # set aside by a swap that was killed before deleting it
    again = staging_dir(out)
    assert not left[0].exists(), "the killed writer's staging folder was left"
    assert live.is_dir() and again.is_dir() and not (tmp_path / ".agent.old-1234abcd").exists()
    assert all((tmp_path / odd).is_dir() for odd in (".agent.tmp-²",)), "a folder it did not name was removed"


def test_a_set_aside_folder_is_kept_while_it_is_the_only_copy(tmp_path):
    out = tmp_path / "agent"
    (tmp_path / ".agent.old-1234abcd").mkdir()  # a crash between swap_in's two renames: out is missing
    staging_dir(out)
    assert (tmp_path / ".agent.old-1234abcd").is_dir()


def test_a_finished_job_leaves_no_lock_file(tmp_path):
    folder = tmp_path / "run"
    with exclusive(folder, "train"):
        with exclusive(folder, "train"):  # re-entered by a step of the same job
            pass
        assert lock_path(folder).exists(), "held: the lock is there"
    assert not lock_path(folder).exists()
    with exclusive(folder, "train"):  # and it can be taken again
        assert lock_path(folder).exists()


def test_a_pretraining_stopped_before_its_first_checkpoint_advises_what_works(tmp_path, monkeypatch):
    data = random_dataset(tmp_path / "data")
    out = tmp_path / "encoder"
    args = ["pretrain", "--data", str(data), "--out", str(out), "--iterations", "2", "--batch-size", "8",
            "--image-size", "40", "--no-progress"]
    real = os.fsync

    def full_at_the_first_checkpoint(fd):
        real(fd)
        if "checkpoint-" in os.readlink(f"/proc/self/fd/{fd}"):  # after its logs, before any checkpoint
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full_at_the_first_checkpoint)
    first = CliRunner().invoke(main, args)
    assert first.exit_code == 1 and "No space left" in first.output, first.output
    monkeypatch.undo()
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and "--overwrite" in again.output and "--resume)" not in again.output, again.output
    resumed = CliRunner().invoke(main, [*args, "--resume"])
    assert resumed.exit_code == 1 and "--overwrite" in resumed.output and "drop --resume" not in resumed.output, \
        resumed.output
    assert CliRunner().invoke(main, [*args, "--overwrite"]).exit_code == 0


def _first_acquire(folder: Path, monkeypatch, first) -> list:
    """The folder's lock with its first acquisition replaced by ``first(real_acquire)``; the list of calls."""
    from sb3_vpcpm import fileio

    with exclusive(folder, "train"):
        pass
    lock = fileio._LOCKS[str(lock_path(folder))]
    real, calls = lock.acquire, []

    def acquire(*args, **kwargs):
        calls.append(1)
        return first(lambda: real(*args, **kwargs)) if len(calls) == 1 else real(*args, **kwargs)

    monkeypatch.setattr(lock, "acquire", acquire)
    return calls


def test_a_lock_freed_while_it_was_being_taken_is_taken(tmp_path, monkeypatch):
    # The order a contender can meet: it opens the lock file, the holder unlinks it and releases as its job ends,
    # then the contender's flock succeeds on a file with no name, which filelock refuses (Timeout). Not in use.
    import filelock

    folder = tmp_path / "run"

    def raced(real):
        lock_path(folder).unlink()  # the holder's last act, as the contender locks
        raise filelock.Timeout(str(lock_path(folder)))

    calls = _first_acquire(folder, monkeypatch, raced)
    lock_path(folder).touch()  # the holder's lock file, when the contender comes
    with exclusive(folder, "train"):
        assert len(calls) == 2


def test_a_lock_another_holds_is_refused_at_once(tmp_path):
    import threading

    from sb3_vpcpm.fileio import FolderInUseError

    folder, held, done = tmp_path / "run", threading.Event(), threading.Event()

    def hold():
        with exclusive(folder, "collect"):
            held.set()
            done.wait(30)

    thread = threading.Thread(target=hold)
    thread.start()
    try:
        assert held.wait(30)
        with pytest.raises(FolderInUseError, match="in use by"):
            with exclusive(folder, "train"):
                pass
    finally:
        done.set()
        thread.join()
    assert not lock_path(folder).exists()


def test_a_lock_whose_file_was_replaced_as_it_was_taken_is_taken_again(tmp_path, monkeypatch):
    # What NFS does to an open file that its holder removes (it renames it, so filelock sees links left): the
    # contender locks the old file while the path names a new one. It must not hold that: it locks the path's.
    from sb3_vpcpm import fileio

    folder = tmp_path / "run"

    def replaced(real):
        held = real()
        (tmp_path / "new").write_text("")
        os.replace(tmp_path / "new", lock_path(folder))
        return held

    calls = _first_acquire(folder, monkeypatch, replaced)
    with exclusive(folder, "train"):
        assert len(calls) == 2
        assert fileio._LOCKED[str(lock_path(folder))] == fileio._identity(lock_path(folder))

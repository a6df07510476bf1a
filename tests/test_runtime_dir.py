"""The runtime directory is trusted only when safe (issue 16, item 14): the lock is never
followed through a symlink nor truncated when it is not ours, and a directory others can
write to, or another user owns, is refused before anything is bound.

The daemon's own refusals are run for real (`piezod run` in a subprocess); the finer cases
call RuntimeLock in this process, the code the daemon runs first in `serve()`."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from piezod.daemon.runtime_dir import DIR_MODE, LOCK_NAME, RuntimeDirError, RuntimeLock
from helpers import RATE, piezod_cli

ROOT = os.geteuid() == 0
OTHER_UID = 65534            # nobody


def _run(rd: Path):
    """`piezod run --sim` on `rd`: it must refuse, so it must end by itself."""
    return piezod_cli("run", "--sim", "--rate", RATE, "--runtime-dir", rd, timeout=30)


def _private(path: Path) -> Path:
    path.mkdir(mode=0o700)
    os.chmod(path, 0o700)
    return path


def _nothing_bound(rd: Path) -> None:
    assert not (rd / "command.sock").exists() and not (rd / "telemetry.sock").exists()


def test_a_symlink_planted_at_the_lock_is_refused_and_its_target_unchanged(tmp_path):
    rd = _private(tmp_path / "rt")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    os.symlink(victim, rd / LOCK_NAME)
    r = _run(rd)
    assert r.returncode == 2, r.stderr
    assert f"refusing the lock {rd / LOCK_NAME}" in r.stderr and "symlink" in r.stderr
    assert "Traceback" not in r.stderr
    assert victim.read_text() == "precious\n"
    _nothing_bound(rd)


def test_a_world_writable_directory_is_refused_with_what_was_found(tmp_path):
    rd = _private(tmp_path / "rt")
    os.chmod(rd, 0o777)
    r = _run(rd)
    assert r.returncode == 2, r.stderr
    assert f"refusing runtime directory {rd}" in r.stderr
    assert "mode 0777" in r.stderr and "writable by others" in r.stderr
    assert "must be a directory owned by this daemon's user" in r.stderr
    assert not (rd / LOCK_NAME).exists()
    _nothing_bound(rd)


def test_the_directory_is_refused_before_the_hardware_is_opened(tmp_path):
    # an apt configuration whose devices do not exist: the refusal names the directory, not
    # the devices, so the daemon did not reach for the hardware first
    rd = _private(tmp_path / "rt")
    os.chmod(rd, 0o777)
    cfg = tmp_path / "apt.toml"
    cfg.write_text(f'[daemon]\nbackend = "apt"\nruntime_dir = "{rd}"\n[apt]\n'
                   f'kpz101 = "{tmp_path}/no-kpz"\nksg101 = "{tmp_path}/no-ksg"\n')
    r = piezod_cli("run", "--config", cfg, timeout=30)
    assert r.returncode == 2, r.stderr
    assert f"refusing runtime directory {rd}" in r.stderr
    assert "no-kpz" not in r.stderr and "Traceback" not in r.stderr


@pytest.mark.skipif(not ROOT, reason="making a directory owned by another user needs root")
def test_a_directory_of_another_user_is_refused(tmp_path):
    rd = _private(tmp_path / "rt")
    os.chown(rd, OTHER_UID, -1)
    r = _run(rd)
    assert r.returncode == 2, r.stderr
    assert f"refusing runtime directory {rd}: owned by another user" in r.stderr
    assert f"uid {OTHER_UID}" in r.stderr and "mode 0700" in r.stderr
    assert not (rd / LOCK_NAME).exists()
    _nothing_bound(rd)


def test_a_symlink_as_the_directory_is_refused_not_resolved(tmp_path):
    real = _private(tmp_path / "real")
    link = tmp_path / "rt"
    os.symlink(real, link)
    with pytest.raises(RuntimeDirError, match="it is a symlink"):
        RuntimeLock(link)
    assert list(real.iterdir()) == []


def test_a_missing_directory_is_made_private_and_locked_with_the_pid(tmp_path):
    rd = tmp_path / "a" / "rt"
    lock = RuntimeLock(rd)
    try:
        mode = stat.S_IMODE(os.lstat(rd).st_mode)
        assert mode == DIR_MODE & ~_umask() and not mode & 0o027
        assert (rd / LOCK_NAME).read_text() == f"{os.getpid()}\n"
        with pytest.raises(RuntimeDirError, match="another piezod holds"):
            RuntimeLock(rd)
    finally:
        lock.release()


def test_group_access_owned_by_us_is_fine_world_access_never(tmp_path):
    rd = _private(tmp_path / "rt")
    for mode in (0o700, 0o750, 0o770, 0o755):
        os.chmod(rd, mode)
        RuntimeLock(rd).release()
    for mode in (0o777, 0o1777, 0o703):
        os.chmod(rd, mode)
        with pytest.raises(RuntimeDirError, match=f"mode {mode:04o}"):
            RuntimeLock(rd)


def test_a_parent_anyone_may_rename_in_is_refused_a_sticky_one_is_not(tmp_path):
    parent = _private(tmp_path / "shared")
    rd = _private(parent / "rt")
    os.chmod(parent, 0o777)
    with pytest.raises(RuntimeDirError, match="writable by others without the sticky bit"):
        RuntimeLock(rd)
    os.chmod(parent, 0o1777)                  # as /tmp: only the owner may rename rt
    RuntimeLock(rd).release()


def test_a_stale_lock_of_ours_is_reused_a_hard_link_is_not(tmp_path):
    rd = _private(tmp_path / "rt")
    (rd / LOCK_NAME).write_text("12345\n" * 100)          # a previous run's
    RuntimeLock(rd).release()
    assert (rd / LOCK_NAME).read_text() == f"{os.getpid()}\n"
    os.unlink(rd / LOCK_NAME)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    os.link(victim, rd / LOCK_NAME)
    with pytest.raises(RuntimeDirError, match="2 hard links"):
        RuntimeLock(rd)
    assert victim.read_text() == "precious\n"


@pytest.mark.skipif(not ROOT, reason="a file owned by another user needs root to make")
def test_a_lock_file_of_another_user_is_not_truncated(tmp_path):
    rd = _private(tmp_path / "rt")
    lock = rd / LOCK_NAME
    lock.write_text("theirs\n")
    os.chown(lock, OTHER_UID, -1)
    with pytest.raises(RuntimeDirError, match=f"owned by uid {OTHER_UID}"):
        RuntimeLock(rd)
    assert lock.read_text() == "theirs\n"


def test_a_fifo_at_the_lock_is_refused_without_blocking(tmp_path):
    rd = _private(tmp_path / "rt")
    os.mkfifo(rd / LOCK_NAME)
    with pytest.raises(RuntimeDirError, match="not a regular file"):
        RuntimeLock(rd)


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old

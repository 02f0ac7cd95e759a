"""The run-folder lock (ssconv_jax/common/filelock.py); a second process and a killed holder
are exercised through ``ssconv-jax train`` in tests/cli/test_faults.py."""

import fcntl
import json
import os

import pytest

from ssconv_jax.common.filelock import LOCK_FILE, FolderLockedError, folder_lock, lock_holder


def test_lock_names_its_holder_is_reentrant_and_cleans_up(tmp_path):
    folder = tmp_path / "run"
    with folder_lock(folder):
        holder = lock_holder(folder)
        assert holder["pid"] == os.getpid() and holder["host"]
        with folder_lock(folder):  # the same process again (a driver around the training loop)
            assert (folder / LOCK_FILE).exists()
        assert (folder / LOCK_FILE).exists()  # still held by the outer block
    assert not folder.exists()  # it created the folder and left it empty: removed
    folder.mkdir()
    (folder / "kept").write_text("x")
    with folder_lock(folder):
        pass
    assert sorted(os.listdir(folder)) == ["kept"]


def test_a_held_lock_refuses_naming_the_pid(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    # another open file description holding the flock stands for another process
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, json.dumps({"pid": 4242, "host": "elsewhere", "since": 0}).encode())
        with pytest.raises(FolderLockedError, match="pid 4242 on elsewhere") as info:
            with folder_lock(folder):
                pass
        assert info.value.pid == 4242
        assert (folder / LOCK_FILE).exists()  # the holder's file is left alone
    finally:
        os.close(fd)
    with pytest.warns(UserWarning, match="took over the lock of pid 4242"), folder_lock(folder):
        assert lock_holder(folder)["pid"] == os.getpid()

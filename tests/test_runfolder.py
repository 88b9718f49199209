"""``torchrl_sc.lab.runfolder``: one holder per run folder, released when the holder ends; a
filesystem without locks warns instead of failing; a reader never sees a half-written line."""

from __future__ import annotations

import errno
import os
import re
import socket

import pytest

from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.lab import runfolder
from torchrl_sc.lab.runfolder import complete_lines, hold_run_lock, run_lock_holder


def test_a_second_holder_is_refused_until_the_first_lets_go(tmp_path):
    with hold_run_lock(tmp_path, "resume"):
        assert run_lock_holder(tmp_path) == os.getpid()
        assert (tmp_path / runfolder.LOCK_NAME).read_text() == f"{os.getpid()} {socket.gethostname()}"
        with (
            pytest.raises(
                ConfigError,
                match=rf"^resume: '{re.escape(str(tmp_path))}' is being trained by another process \(pid {os.getpid()}\)",
            ),
            hold_run_lock(tmp_path, "resume"),
        ):
            pass  # pragma: no cover
    assert run_lock_holder(tmp_path) is None
    with hold_run_lock(tmp_path, "run_dir"):  # free again
        pass
    assert run_lock_holder(tmp_path / "absent") is None


def test_a_filesystem_without_locks_warns_and_goes_on(tmp_path, monkeypatch):
    def flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(runfolder.fcntl, "flock", flock)
    warned = pytest.warns(RuntimeWarning, match="cannot lock .*No locks available.*it is not locked")
    with warned, hold_run_lock(tmp_path, "run_dir"):
        assert run_lock_holder(tmp_path) is None


def test_complete_lines_drops_only_an_unfinished_last_line():
    assert complete_lines("a,b\n1,2\n3,4") == "a,b\n1,2\n"
    assert complete_lines("a,b\r\n1,2\r\n") == "a,b\r\n1,2\r\n"
    assert complete_lines("no newline yet") == ""

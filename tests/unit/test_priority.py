"""A niced process in a session of its own must rank below the services under autogroup scheduling."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from shared.priority import follow_nice, parse_autogroup


def test_the_autogroup_line_is_read_and_anything_else_is_none():
    assert parse_autogroup("/autogroup-780 nice 0\n") == 0
    assert parse_autogroup("/autogroup-1 nice 19") == 19
    assert parse_autogroup("") is None and parse_autogroup("/autogroup-1 nice x") is None


def _child(*, nice: int, own_session: bool) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                            preexec_fn=(lambda: os.nice(nice)) if nice else None, start_new_session=own_session)


def _fake_proc(tmp_path, pid: int, line: str):
    (tmp_path / str(pid)).mkdir()
    (tmp_path / str(pid) / "autogroup").write_text(line)
    return tmp_path / str(pid) / "autogroup"


@pytest.mark.parametrize(("nice", "own_session", "before", "after"), [
    (7, True, "/autogroup-5 nice 0\n", "7"),  # a niced session leader: its session follows it
    (7, False, "/autogroup-5 nice 0\n", "/autogroup-5 nice 0\n"),  # it shares a session (a shell's): left alone
    (0, True, "/autogroup-5 nice 0\n", "/autogroup-5 nice 0\n"),  # not niced: nothing to follow
    (7, True, "/autogroup-5 nice 10\n", "/autogroup-5 nice 10\n"),  # already nicer: never raised
])
def test_a_niced_session_leader_gives_its_autogroup_its_nice_and_nothing_else_changes(tmp_path, nice, own_session,
                                                                                      before, after):
    p = _child(nice=nice, own_session=own_session)
    try:
        path = _fake_proc(tmp_path, p.pid, before)
        assert follow_nice(p.pid, proc=tmp_path) == (nice if after != before else None)
        assert path.read_text() == after
    finally:
        p.kill()
        p.wait(10)


def test_on_this_kernel_a_niced_session_leader_ends_up_in_a_niced_autogroup(tmp_path):
    p = _child(nice=5, own_session=True)
    try:
        group = f"/proc/{p.pid}/autogroup"
        if not os.path.exists(group):
            pytest.skip("this kernel has no autogroup scheduling: nice alone ranks processes")
        follow_nice(p.pid)
        assert parse_autogroup(open(group).read()) == 5
    finally:
        p.kill()
        p.wait(10)


def test_a_process_that_is_gone_is_not_an_error():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait(10)
    assert follow_nice(p.pid) is None

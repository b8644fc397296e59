"""Teleop's pure parts: key handling, escape sequences split across reads, scripted lines."""

from __future__ import annotations

import io
import threading

import pytest

from services.actuation import teleop as tele


def test_keys_step_clip_level_and_quit():
    t = tele.Teleop()
    for k in ["\x1b[C", "\x1b[C", "w", "W"]:
        t.key(k)
    assert t.action == [0.2, 0.2]
    for _ in range(30):
        t.key("a")
    assert t.action == [-1.0, 0.2]  # clipped to the action box
    t.key(" ")
    assert t.action == [0.0, 0.0] and not t.quit
    t.key("x")  # unknown keys do nothing
    assert t.action == [0.0, 0.0]
    t.key("q")
    assert t.quit


def test_key_reader_keeps_arrow_sequences_whole_across_reads():
    r = tele.KeyReader()
    assert r.feed("a\x1b") == ["a"]
    assert r.feed("[") == []
    assert r.feed("Dq") == ["\x1b[D", "q"]


def test_parse_line_forms_and_errors():
    assert tele.parse_line("0.2 -0.1") == ("set", (0.2, -0.1), None)
    assert tele.parse_line("0.2, -0.1, 1.5  # tilt") == ("set", (0.2, -0.1), 1.5)
    assert tele.parse_line("level")[:2] == ("set", (0.0, 0.0))
    assert tele.parse_line("   ")[0] == "skip" and tele.parse_line("q")[0] == "quit"
    for bad in ("left", "1 2 3 4", "nan 0", "0 0 -1"):
        with pytest.raises(tele.LineError):
            tele.parse_line(bad)


def test_scripted_lines_publish_at_the_rate_and_stop_at_end_of_input():
    sent = []
    err = io.StringIO()
    stdin = io.StringIO("0.5 0 0.3\nbogus\n0 -0.5 0.2\n")
    rc = tele.run(sent.append, 50.0, threading.Event(), stdin=stdin, out=err)
    assert rc == 0 and "bogus" in err.getvalue()
    first = [a for a in sent if a == (0.5, 0.0)]
    second = [a for a in sent if a == (0.0, -0.5)]
    assert 3 <= len(first) <= 17 and 2 <= len(second) <= 12  # ~15 and ~10 at 50 Hz; never a burst
    assert sent.index((0.0, -0.5)) > sent.index((0.5, 0.0))

"""``mpitof.console``: the progress of a capture's frames and its summary lines.

The progress is drawn by tqdm.  On a terminal (a real pty here) it is a bar redrawn
in place; on anything else it must stay readable as plain lines, one per tenth of
the sweep, without carriage returns.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import os
import re
import select
import struct
import termios
import types

import mpitof
from mpitof.console import FrameProgress, format_stats, print_summary

BASE_HZ = 793_700.0


def events(total: int):
    for done in range(1, total + 1):
        frame = types.SimpleNamespace(frequency_index=done, frequency_hz=done * BASE_HZ)
        yield types.SimpleNamespace(done=done, frame=frame)


def test_progress_off_a_terminal_is_one_plain_line_per_tenth():
    out = io.StringIO()
    with FrameProgress(25, desc="capture", stream=out) as progress:
        for event in events(25):
            progress(event)
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert [int(re.search(r" (\d+)/25 frames", line).group(1)) for line in lines] == [
        3, 5, 8, 10, 13, 15, 18, 20, 23, 25,
    ]
    assert lines[-1].startswith("  capture: 100% 25/25 frames, n=25 f=19.8425 MHz, ")
    assert re.search(r"frames/s, ETA \d\d:\d\d$", lines[-1])


def test_progress_of_a_short_sweep_has_a_line_per_frame():
    out = io.StringIO()
    with FrameProgress(3, desc="resume", stream=out) as progress:
        for event in events(3):
            progress(event)
    assert [line.split(" frames")[0] for line in out.getvalue().splitlines()] == [
        "  resume:  33% 1/3",
        "  resume:  67% 2/3",
        "  resume: 100% 3/3",
    ]


def test_nothing_before_the_first_frame_nor_when_quiet():
    out = io.StringIO()
    FrameProgress(77, stream=out).close()  # a capture that failed before its first frame
    with FrameProgress(4, quiet=True, stream=out) as progress:
        for event in events(4):
            progress(event)
    assert out.getvalue() == ""


def test_progress_on_a_terminal_is_a_tqdm_bar():
    main, child = os.openpty()
    fcntl.ioctl(child, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # 24 rows, 100 columns
    try:
        with os.fdopen(child, "w", closefd=False) as terminal:
            with FrameProgress(5, desc="capture", stream=terminal) as progress:
                for event in events(5):
                    progress(event)
            terminal.flush()
        drawn = b""
        while not drawn.endswith(b"\n"):  # close() ends the bar with a newline
            assert select.select([main], [], [], 30)[0], drawn  # a guard against a hang only
            drawn += os.read(main, 1 << 16)
    finally:
        os.close(main)
        os.close(child)
    text = drawn.decode()
    assert "\r" in text  # redrawn in place
    final = text.replace("\r\n", "\n").split("\r")[-1]
    assert final.startswith("capture: 100%|") and "5/5" in final and "frame/s" in final and "n=5" in final


def test_summary_lines(tmp_path):
    path = tmp_path / "s.h5"
    with mpitof.open_camera("emulator://paper?seed=3&width=40&height=30") as cam:
        cam.sweep(frequencies="1,2,77", integration_time_us=47_000.0, path=path)
        stats = cam.stats
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        print_summary("data/s.h5", mpitof.load_sweep(path), 2, 0.5, stats)
    lines = out.getvalue().splitlines()
    assert lines[0] == "data/s.h5"
    assert re.fullmatch(
        r"captured 2 frame\(s\) in 0\.50 s \(4\.0 frames/s\); sweep: 3 frequencies, n=1\.\.77 "
        r"\(0\.79\d\d\.\.61\.1\d\d\d MHz\), integration 47 ms, source=emulator, status=complete",
        lines[1],
    ), lines[1]
    assert lines[2].startswith("link: frames=3, retries=0, ")
    assert format_stats(types.SimpleNamespace(a=1, b="x")) == "a=1, b=x"

"""What a capture prints, shared by ``mpitof capture`` and its daemon client.

:class:`FrameProgress` shows the frames of a sweep as they arrive and
:func:`print_summary` prints the lines that end a capture.  A direct capture
(:mod:`mpitof.cli.capture`) and one followed on the capture daemon
(:mod:`mpitof.daemon.follow`) both use them, so they print the same thing; this
module sits below both and imports neither.

tqdm draws the progress and works out the rate and the time left.  On a terminal it
is a bar redrawn in place.  On anything else (a log file, a CI job, a pipe) a bar
redrawn with carriage returns would be one unreadable line, so the same tqdm state
is printed as one plain line per tenth of the sweep instead.
"""

from __future__ import annotations

import functools
import math
import sys
from typing import Any, TextIO

#: One line of progress when stderr is not a terminal (tqdm's format fields).
LINE_FORMAT = "  {desc}: {percentage:3.0f}% {n_fmt}/{total_fmt} frames{postfix}, {rate_fmt}, ETA {remaining}"


class FrameProgress:
    """Progress of a sweep's frames, drawn by tqdm on ``stream`` (default stderr).

    Call it with each progress event (an object with ``done``, the frames done so
    far, and ``frame``, with ``frequency_index`` and ``frequency_hz``), and close it
    at the end.

    Parameters
    ----------
    total : int
        Frames this capture takes.
    quiet : bool, optional
        Print nothing.
    desc : str, optional
        What the frames are for (``"capture"``, ``"resume"``).
    stream : text file, optional
        Where to print (default ``sys.stderr``, looked up when built).

    Notes
    -----
    On a terminal: a tqdm bar, with the index and frequency of the latest frame.
    Otherwise: a line each time another tenth of ``total`` is done (every frame when
    there are fewer than ten), with the rate and the time left as tqdm computes them
    (frames so far over the time since the start); nothing before the first frame.
    """

    def __init__(self, total: int, *, quiet: bool = False, desc: str = "capture", stream: TextIO | None = None):
        self.total = int(total)
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.plain_lines = not quiet and not (isatty is not None and isatty())
        # In line mode tqdm only keeps the count and the clock: an infinite delay keeps
        # it from ever drawing, and the lines are printed here from its format_dict.
        self.bar = _bar_class()(
            total=self.total,
            desc=desc,
            unit="frame",
            file=self.stream,
            disable=quiet,
            dynamic_ncols=True,
            delay=math.inf if self.plain_lines else 0.0,
        )
        self._next_tenth = 1

    def __call__(self, event: Any) -> None:
        frame = event.frame
        self.bar.set_postfix_str(f"n={frame.frequency_index} f={frame.frequency_hz / 1e6:.4f} MHz", refresh=False)
        self.bar.update(event.done - self.bar.n)
        if self.plain_lines and 10 * event.done >= self._next_tenth * self.total:
            while 10 * event.done >= self._next_tenth * self.total:
                self._next_tenth += 1
            print(self.line(), file=self.stream)

    def set_total(self, total: int) -> None:
        """Change the frames this capture takes (an adaptive sweep's grow with each stage).

        In line mode the next line is printed at the next tenth of the new total.
        """
        self.total = int(total)
        self.bar.total = self.total
        self._next_tenth = int(10 * self.bar.n // max(self.total, 1)) + 1

    def line(self) -> str:
        """The progress so far as one line of text (:data:`LINE_FORMAT`)."""
        fields = {**self.bar.format_dict, "bar_format": LINE_FORMAT, "unit": " frames"}
        return self.bar.format_meter(**fields)

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> FrameProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@functools.cache
def _bar_class() -> Any:
    """tqdm without its monitor thread (imported on first use: ``mpitof --help`` stays light).

    The monitor only retunes the redraw interval of a bar that is rarely updated; a
    thread left running would also make a later ``fork`` (multiprocessing) unsafe.
    """
    from tqdm import tqdm

    class Bar(tqdm):
        monitor_interval = 0

    return Bar


def print_summary(path: Any, sweep: Any, captured_now: int, elapsed: float, stats: Any) -> None:
    """Print the file's path, a one-line summary of the sweep and the link counters.

    Parameters
    ----------
    path : path-like
        The sweep file, as the user should see it.
    sweep : Sweep
        The sweep as loaded from the file.
    captured_now : int
        Frames captured by this command (fewer than the sweep's on a resume).
    elapsed : float
        Seconds the capture took.
    stats : Stats or None
        The link counters of the capture (``frames``, ``retries``...); ``None``
        prints no ``link:`` line.
    """
    f_mhz = sweep.frequency_hz / 1e6
    print(str(path))
    print(
        f"captured {captured_now} frame(s) in {elapsed:.2f} s ({captured_now / max(elapsed, 1e-9):.1f} frames/s); "
        f"sweep: {len(sweep)} frequencies, n={sweep.frequency_index.min()}..{sweep.frequency_index.max()} "
        f"({f_mhz.min():.4f}..{f_mhz.max():.4f} MHz), "
        f"integration {sweep.integration_time_us[0] / 1000:g} ms, source={sweep.metadata.get('source')}, "
        f"status={sweep.status}"
    )
    if stats is not None:
        print("link: " + format_stats(stats))


def format_stats(stats: Any) -> str:
    """``key=value, ...`` of a :class:`~mpitof.driver.models.Stats` (or any object's fields)."""
    data = stats.model_dump() if hasattr(stats, "model_dump") else vars(stats)
    return ", ".join(f"{k}={v}" for k, v in data.items())

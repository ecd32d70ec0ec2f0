"""Crash safety of sweep files under kill -9 and a second writer, at seeded random points.

    python benchmarks/crash_safety.py               # 20 kill points, seed 0
    python benchmarks/crash_safety.py --points 5 --seed 3

Each point, with its own seeded random generator, runs real ``mpitof capture``
processes against the emulator on its real-time clock:

1. a capture starts (77 frequencies, 40 ms);
2. at a random moment of its first third, a second writer, ``mpitof capture
   --resume`` on the same file, runs: it must be refused (exit 4, naming the
   holder);
3. at a random moment over the capture and its final rewrite (but after the
   second writer's answer), the capture is killed with SIGKILL; about three
   points in ten aim at a rewrite instead (killed 0-30 ms after its temporary copy appears);
4. the file must open, and every frame on disk must equal the frame of an
   uninterrupted capture of the same seeded emulator, bit for bit;
5. unless the file was complete, a resume is started and killed too, at a random
   moment of its frames (or, aimed at a rewrite, 0-30 ms into its first one), and
   the file checked again;
6. a last resume must finish the file: complete, bit-identical, with no temporary
   copy and no lock file left beside it.

It prints one line per point and the counts; nothing is asserted here (the test
suite runs a few points of the same code in ``tests/test_crash_safety.py``).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: Where the mpitof that the subprocesses run lives (``--code``).
CODE = REPO
# The ideal board: the reference is taken on a simulated clock, and the real board's
# frames follow its temperature, hence its clock.
URL = "emulator://paper?seed=5&realtime=1&model=ideal"
FREQS = "1:77"
N_FRAMES = 77
T = "40ms"


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MPITOF_")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(CODE), os.environ.get("PYTHONPATH", "")) if p)
    env["XDG_CONFIG_HOME"] = "/nonexistent-mpitof"
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mpitof", *args]


def _start(cwd: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        _cli(*args), cwd=cwd, env=_env(), stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )


def _run(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        _cli(*args), cwd=cwd, env=_env(), stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300,
    )


def reference_frames() -> np.ndarray:
    """The frames of an uninterrupted capture (simulated clock: same frames, faster)."""
    import mpitof

    with mpitof.open_camera(URL.replace("&realtime=1", "")) as cam:
        return cam.sweep(frequencies=FREQS, integration_time_us=40_000).raw


@dataclass
class Point:
    """What happened at one kill point."""

    seed: int
    in_rewrite: bool = False
    killed_at_s: float = 0.0
    frames_before_kill: int = -1
    readable: bool = False
    identical: bool = False
    second_writer: str = ""
    resume_killed: bool = False
    readable_after_resume_kill: bool | None = None
    temporary_left: int = 0
    resume_temporary_left: int = 0
    resumed_identical: bool = False
    leftovers: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _check(path: Path, reference: np.ndarray) -> tuple[bool, bool, int]:
    """(readable, every frame identical to the reference, frames on disk)."""
    from mpitof.capture.sweep import load_sweep
    from mpitof.errors import StorageError

    if not path.exists():
        return True, True, 0  # killed before the file existed: nothing to lose
    try:
        sweep = load_sweep(path)
    except (StorageError, OSError, KeyError):
        return False, False, 0
    same = all(np.array_equal(raw, reference[n - 1]) for raw, n in zip(sweep.raw, sweep.frequency_index, strict=True))
    return True, same, len(sweep)


def _wait_for_rewrite(workdir: Path, proc: subprocess.Popen, delay: float) -> None:
    """Return ``delay`` seconds after a temporary copy appears (a rewrite started)."""
    while proc.poll() is None and not any(workdir.glob("run.h5.tmp-*")):
        time.sleep(0.0005)
    time.sleep(delay)


def _wait_for_file(path: Path, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not path.exists() and proc.poll() is None:
        time.sleep(0.005)


def run_point(seed: int, workdir: Path, reference: np.ndarray, capture_s: float) -> Point:
    """One kill point (see the module docstring); ``capture_s`` is how long an
    uninterrupted capture takes, from its first file on disk to its exit."""
    rng = np.random.default_rng(seed)
    point = Point(seed=seed)
    path = workdir / "run.h5"
    second_at = float(rng.uniform(0.0, 0.3)) * capture_s
    kill_at = float(rng.uniform(0.0, 1.1)) * capture_s
    resume_kill_after = float(rng.uniform(0.0, 1.0))
    point.in_rewrite = bool(rng.uniform() < 0.3)  # else anywhere
    rewrite_delay = float(rng.uniform(0.0, 0.03))
    capture = _start(workdir, "capture", "--no-daemon", "--device", URL, "-f", FREQS, "-t", T, "--no-solve", "-q", "-o", "run.h5")
    _wait_for_file(path, capture)
    start = time.monotonic()

    # A second writer while the capture runs.
    time.sleep(max(0.0, start + second_at - time.monotonic()))
    other = _run(workdir, "capture", "--resume", "run.h5", "--no-daemon", "--device", URL, "--no-solve", "-q")
    if other.returncode == 4 and "being written by pid" in other.stderr:
        point.second_writer = "refused"
    elif other.returncode == 4 and "already complete" in other.stderr:
        point.second_writer = "after the end"
    else:
        point.second_writer = f"exit {other.returncode}: {other.stderr.strip()}"

    # kill -9 at a random moment of the capture or its final rewrite.
    if point.in_rewrite:
        _wait_for_rewrite(workdir, capture, rewrite_delay)
    else:
        time.sleep(max(0.0, start + kill_at - time.monotonic()))
    point.killed_at_s = time.monotonic() - start
    if capture.poll() is None:
        capture.send_signal(signal.SIGKILL)
    else:
        point.notes.append("the capture had ended before the kill")
    capture.communicate(timeout=120)
    point.readable, point.identical, point.frames_before_kill = _check(path, reference)
    point.temporary_left = len(list(workdir.glob("run.h5.tmp-*")))

    # kill -9 the resume too, at a random moment of its rewrite or its frames.
    if path.exists() and _status(path) != "complete":
        point.resume_killed = True
        missing = N_FRAMES - point.frames_before_kill
        resumer = _start(workdir, "capture", "--resume", "run.h5", "--no-daemon", "--device", URL, "--no-solve", "-q")
        if point.in_rewrite:  # the resume's first rewrite (or its last)
            _wait_for_rewrite(workdir, resumer, rewrite_delay)
        else:
            time.sleep(resume_kill_after * (1.0 + capture_s * missing / N_FRAMES))
        if resumer.poll() is None:
            resumer.send_signal(signal.SIGKILL)
        else:
            point.notes.append("the resume had ended before its kill")
        resumer.communicate(timeout=120)
        readable, identical, _ = _check(path, reference)
        point.readable_after_resume_kill = readable and identical
        point.resume_temporary_left = len(list(workdir.glob("run.h5.tmp-*")))

    # The last resume finishes the file.
    if _status(path) != "complete":
        args = ("capture", "--resume", "run.h5") if path.exists() else ("capture", "-f", FREQS, "-t", T, "-o", "run.h5")
        done = _run(workdir, *args, "--no-daemon", "--device", URL, "--no-solve", "-q")
        if done.returncode != 0:
            point.notes.append(f"final resume: exit {done.returncode}: {done.stderr.strip()}")
    readable, identical, frames = _check(path, reference)
    point.resumed_identical = readable and identical and frames == N_FRAMES and _status(path) == "complete"
    point.leftovers = sorted(p.name for p in workdir.iterdir() if p.name != "run.h5")
    return point


def _status(path: Path) -> str:
    from mpitof.capture.store import read_status
    from mpitof.errors import StorageError

    try:
        return read_status(path)
    except (StorageError, OSError):
        return ""


def measure_capture_s(workdir: Path) -> float:
    """How long an uninterrupted capture runs once its file exists."""
    path = workdir / "run.h5"
    capture = _start(workdir, "capture", "--no-daemon", "--device", URL, "-f", FREQS, "-t", T, "--no-solve", "-q", "-o", "run.h5")
    _wait_for_file(path, capture)
    start = time.monotonic()
    capture.communicate(timeout=120)
    return time.monotonic() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="seed of the first point; point i uses seed + i")
    parser.add_argument(
        "--code", type=Path, default=REPO,
        help="run the mpitof package found in this directory (an older checkout, to compare); default: this one",
    )
    args = parser.parse_args()
    global CODE
    CODE = args.code.resolve()
    print(f"mpitof under test: {CODE}")
    reference = reference_frames()
    with tempfile.TemporaryDirectory(prefix="crash-") as tmp:
        base = Path(tmp)
        (base / "measure").mkdir()
        capture_s = measure_capture_s(base / "measure")
        print(f"uninterrupted capture of {N_FRAMES} frames: {capture_s:.2f} s from its file to its exit")
        points = []
        for i in range(args.points):
            workdir = base / f"p{i}"
            workdir.mkdir()
            p = run_point(args.seed + i, workdir, reference, capture_s)
            points.append(p)
            print(
                f"seed {p.seed:3d}: kill {'in a rewrite' if p.in_rewrite else 'anywhere'} at {p.killed_at_s:5.2f} s, {p.frames_before_kill:2d} frames on disk, "
                f"readable={p.readable}, identical={p.identical}, second writer: {p.second_writer}, "
                f"tmp copies left by the kill: {p.temporary_left}"
                + (
                    f", resume killed too (file then intact: {p.readable_after_resume_kill}, "
                    f"tmp copies: {p.resume_temporary_left})" if p.resume_killed else ""
                )
                + f", finished bit-identical: {p.resumed_identical}"
                + (f", leftovers: {p.leftovers}" if p.leftovers else "")
                + (f"  [{'; '.join(p.notes)}]" if p.notes else "")
            )
    n = len(points)
    print()
    print(f"kill points:                         {n} ({sum(p.in_rewrite for p in points)} aimed at a rewrite)")
    print(f"files readable after the kill:       {sum(p.readable for p in points)}/{n}")
    print(f"frames bit-identical after the kill: {sum(p.identical for p in points)}/{n}")
    print(f"second writer refused:               {sum(p.second_writer == 'refused' for p in points)}"
          f" (after the end: {sum(p.second_writer == 'after the end' for p in points)},"
          f" anything else: {sum(p.second_writer.startswith('exit') for p in points)})")
    killed = [p for p in points if p.resume_killed]
    print(f"resumes killed too, file intact:     {sum(bool(p.readable_after_resume_kill) for p in killed)}/{len(killed)}")
    print(f"kills that left a tmp copy:          {sum(p.temporary_left > 0 for p in points)} of the captures, "
          f"{sum(p.resume_temporary_left > 0 for p in killed)} of the resumes "
          f"(all removed by the next resume: {all(not p.leftovers for p in points)})")
    print(f"resumed to complete, bit-identical:  {sum(p.resumed_identical for p in points)}/{n}")
    print(f"points with files left beside:       {sum(bool(p.leftovers) for p in points)}")


if __name__ == "__main__":
    main()

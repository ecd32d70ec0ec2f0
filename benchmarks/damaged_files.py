"""How long a reader takes to refuse a truncated or damaged sweep file.

It captures a 77-frequency sweep from the emulator (and one whose capture is
killed with SIGKILL after 20 frames, which HDF5 leaves marked as open by its SWMR
writer), cuts each at 512 bytes, 100 KB and half its size, zeroes a few ranges of
the killed one's metadata, and times :func:`mpitof.load_sweep` on each, beside
loading the intact files in the same run.

Run::

    python benchmarks/damaged_files.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import h5py  # noqa: E402

import mpitof  # noqa: E402
from mpitof.capture.layout import open_sweep_file  # noqa: E402
from mpitof.errors import StorageError  # noqa: E402

KILLED = """
import os, signal, sys
import mpitof
def progress(p):
    if p.done == 20:
        os.kill(os.getpid(), signal.SIGKILL)
with mpitof.open_camera("emulator://paper?seed=1") as cam:
    cam.sweep(frequencies=77, integration_time_us=1000.0, path=sys.argv[1], progress=progress)
"""


def timed(path: Path, repeat: int) -> tuple[float, str]:
    best = float("inf")
    outcome = ""
    for _ in range(repeat):
        start = time.perf_counter()
        try:
            outcome = f"loaded {len(mpitof.load_sweep(path))} frames"
        except StorageError as exc:
            outcome = str(exc).split(": ", 2)[0]
        best = min(best, time.perf_counter() - start)
    return best, outcome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per file (the best is shown)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        with mpitof.open_camera("emulator://paper?seed=1") as cam:
            cam.sweep(frequencies=77, integration_time_us=1000.0, path=work / "complete.h5")
        subprocess.run([sys.executable, "-c", KILLED, str(work / "killed.h5")], check=False)
        files: dict[str, Path] = {}
        for kind in ("complete", "killed"):
            data = (work / f"{kind}.h5").read_bytes()
            files[f"{kind}, intact ({len(data)} B)"] = work / f"{kind}.h5"
            for label, size in (("512 B", 512), ("100 KB", 100_000), ("half", len(data) // 2)):
                path = work / f"{kind}-{size}.h5"
                path.write_bytes(data[:size])
                files[f"{kind}, cut at {label}"] = path
        data = bytearray((work / "killed.h5").read_bytes())
        for lo, hi in ((48, 2_000), (2_000, 6_000), (6_000, 14_000)):
            damaged = bytearray(data)
            damaged[lo:hi] = bytes(hi - lo)
            path = work / f"zeroed-{lo}.h5"
            path.write_bytes(bytes(damaged))
            files[f"killed, bytes {lo}..{hi} zeroed"] = path
        results = {name: timed(path, args.repeat) for name, path in files.items()}
        opening = {
            "h5py.File(path, 'r')": lambda: h5py.File(work / "complete.h5", "r").close(),
            "open_sweep_file (with check_layout)": lambda: open_sweep_file(work / "complete.h5").close(),
        }
        opened = {name: min(_seconds(f) for _ in range(20 * args.repeat)) for name, f in opening.items()}
    baseline = results[next(iter(results))][0]
    print(f"load_sweep, best of {args.repeat}; ratio to loading the intact 77-frame file")
    print(f"{'file':<36} {'seconds':>9} {'ratio':>7}  outcome")
    for name, (seconds, outcome) in results.items():
        print(f"{name:<36} {seconds:9.4f} {seconds / baseline:7.3f}  {outcome}")
    print()
    print("opening the intact 77-frame file, best of", 20 * args.repeat)
    plain = next(iter(opened.values()))
    for name, seconds in opened.items():
        print(f"{name:<36} {seconds:9.5f} {seconds / plain:7.1f}x")


def _seconds(action) -> float:  # noqa: ANN001 - a callable
    start = time.perf_counter()
    action()
    return time.perf_counter() - start


if __name__ == "__main__":
    main()

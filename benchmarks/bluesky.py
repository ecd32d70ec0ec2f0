"""The cost of Bluesky: ``bp.count([tof], num=3)`` against three direct sweeps.

    python benchmarks/bluesky.py [--quick] [--repeat 5]

For each case, in one run and interleaved, the same camera settings are timed two
ways, each sweep written to its own HDF5 file and decomposed (K = 2):

* **direct:** ``run_sweep`` then ``decompose_file``, three times, on a camera
  opened beforehand;
* **bluesky:** ``RE(bp.count([tof], num=3))`` with :class:`mpitof.bluesky.TofDetector`
  on the direct back end: staging, the documents (StreamResource and StreamDatum of
  five arrays per sweep, validated by event-model's composers), the read-back and
  the first-layer reading included.

The cases: the small frames the tests use (32 x 24, 9 frequencies, 2 ms on a
simulated clock: a sweep is ~0.1 s of computation, the worst case for a fixed
per-event cost); the same at the paper's 47 ms exposed in real time, as the camera
does; and the whole 160 x 120 sensor with 19 frequencies.  The figure is the
ratio of the best of ``--repeat`` rounds (the machine is shared and noisy; the
ratio of the medians is printed beside it).  Goal: at most 1.05.

A second table isolates what the detector adds per event besides the documents:
building its outcome (status, read-back values, shapes, first-layer depth) by
reading the sweep file back (``read_outcome``, as the daemon back end does) against
from the sweep and decomposition still in memory (``outcome_in_memory``, as the
direct back end does), best of 20 interleaved.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# This script is named like the package it measures: run as a script, its own
# directory comes first on sys.path and would shadow the bluesky package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

GOAL = 1.05
#: (label, URL, frequencies, integration time in µs).
SMALL = ("32 x 24, 9 freq.", "emulator://small-sheet?width=32&height=24&model=ideal&seed=1",
         "8,16,24,32,40,48,56,64,72", 2000.0)
#: The same at the paper's 47 ms, exposed in real time as on the camera.
REAL_TIME = ("32 x 24, 9 freq., 47 ms", "emulator://small-sheet?width=32&height=24&model=ideal&seed=1&realtime=1",
             "8,16,24,32,40,48,56,64,72", 47_000.0)
FULL = ("160 x 120, 19 freq.", "emulator://small-sheet?model=ideal&seed=1",
        ",".join(str(n) for n in range(4, 77, 4)), 2000.0)


def _direct(camera: Any, indices: list[int], t_us: float, directory: Path, tag: str) -> float:
    from mpitof.capture.decompose import decompose_file
    from mpitof.capture.sweep import run_sweep

    start = time.perf_counter()
    for i in range(3):
        path = directory / f"direct-{tag}-{i}.h5"
        run_sweep(camera, indices, t_us, path=path)
        decompose_file(path, max_components=2)
    return time.perf_counter() - start


def measure(case: tuple[str, str, str], repeat: int, directory: Path) -> dict[str, Any]:
    """Median wall times of three direct sweeps and of ``bp.count([tof], num=3)``."""
    import bluesky.plans as bp
    from bluesky import RunEngine
    from ophyd_async.core import init_devices

    import mpitof
    from mpitof.bluesky import DirectBackend, SweepSettings, TofDetector
    from mpitof.config import parse_frequencies

    label, url, spec, t_us = case
    indices = parse_frequencies(spec, max_index=77)
    frequencies = ",".join(str(n) for n in indices)
    RE = RunEngine(call_returns_result=True)
    backend = DirectBackend(url, directory / f"bluesky-{len(indices)}-{t_us:g}")
    with init_devices():
        tof = TofDetector(backend, SweepSettings(frequencies=frequencies, integration_time_us=t_us, max_components=2))
    camera = mpitof.open_camera(url)
    try:
        RE(bp.count([tof], num=1))  # warm both paths: imports, first solve
        _direct(camera, indices, t_us, directory, f"warm-{len(indices)}-{t_us:g}")
        direct, blue = [], []
        for r in range(repeat):
            direct.append(_direct(camera, indices, t_us, directory, f"{len(indices)}-{t_us:g}-{r}"))
            start = time.perf_counter()
            result = RE(bp.count([tof], num=3))
            blue.append(time.perf_counter() - start)
            assert result.exit_status == "success"
    finally:
        camera.close()
        backend.close()
    d, b = min(direct), min(blue)
    return {"case": label, "direct_s": d, "bluesky_s": b, "ratio": b / d,
            "median_ratio": statistics.median(blue) / statistics.median(direct)}


def measure_outcome(case: tuple[str, str, str, float], directory: Path, rounds: int = 20) -> dict[str, Any]:
    """Best times of building one sweep's outcome from its file and from memory."""
    import threading

    import numpy as np

    from mpitof.bluesky import DirectBackend, SweepSettings
    from mpitof.bluesky.backends import COUNTERS, outcome_in_memory, read_outcome
    from mpitof.capture.reader import load_sweep

    label, url, spec, t_us = case
    backend = DirectBackend(url, directory / f"outcome-{len(spec)}-{t_us:g}")
    try:
        settings = SweepSettings(frequencies=spec, integration_time_us=t_us, max_components=2)
        path = backend.capture(settings, threading.Event(), lambda done, total: None).path
        sweep = load_sweep(path)
        record = {name: sweep.decomposition[name] for name in ("depth", "amplitude", "depth_std")}
        record = {name: np.moveaxis(value, -1, 0) for name, value in record.items()}
        record["count"] = sweep.decomposition["count"]
        counters = {name: 0 for name in COUNTERS}
        from_file, in_memory = [], []
        for _ in range(rounds):
            start = time.perf_counter()
            read_outcome(path, counters)
            from_file.append(time.perf_counter() - start)
            start = time.perf_counter()
            outcome_in_memory(path, sweep, record, counters)
            in_memory.append(time.perf_counter() - start)
    finally:
        backend.close()
    return {"case": label, "file_ms": min(from_file) * 1e3, "memory_ms": min(in_memory) * 1e3}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the small case only, 3 rounds")
    parser.add_argument("--repeat", type=int, default=5, help="rounds per case (default 5)")
    args = parser.parse_args()
    cases = [SMALL] if args.quick else [SMALL, REAL_TIME, FULL]
    repeat = 3 if args.quick else args.repeat
    with tempfile.TemporaryDirectory(prefix="mpitof-bluesky-bench-") as tmp:
        rows = [measure(case, repeat, Path(tmp)) for case in cases]
        outcomes = [measure_outcome(case, Path(tmp)) for case in ([SMALL] if args.quick else [SMALL, FULL])]
    print(f"bp.count([tof], num=3) against three direct sweeps (best of {repeat}; goal <= {GOAL:.2f})")
    print(f"{'case':<22}{'direct [s]':>12}{'bluesky [s]':>13}{'ratio':>8}{'of medians':>12}  goal")
    for row in rows:
        ok = "met" if row["ratio"] <= GOAL else "missed"
        print(f"{row['case']:<22}{row['direct_s']:>12.3f}{row['bluesky_s']:>13.3f}{row['ratio']:>8.3f}"
              f"{row['median_ratio']:>12.3f}  {ok}")
    print()
    print("the detector's outcome of one sweep (best of 20)")
    print(f"{'case':<22}{'file read back [ms]':>21}{'in memory [ms]':>16}")
    for row in outcomes:
        print(f"{row['case']:<22}{row['file_ms']:>21.2f}{row['memory_ms']:>16.2f}")


if __name__ == "__main__":
    main()

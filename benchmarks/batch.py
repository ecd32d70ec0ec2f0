"""Decomposing an archive of sweeps on a Dask cluster: throughput, overhead, OMP.

    python benchmarks/batch.py [--quick] [--sweeps 40] [--runner dask|batch] [--archive DIR]

Writes an archive of emulated sweeps once into a temporary directory (160 x 120,
77 frequencies, the default realistic board, no calibration; ``--quick``: 12
sweeps of 80 x 60), then, in one run:

* **loop:** :func:`mpitof.capture.decompose.decompose_file` of every file, one
  after the other in this process (K = 3, noise from the raw counts);
* **1 worker** and **2 workers:** the same files as a batch of
  :func:`mpitof.cluster.task.solve_one` tasks (``force=True``) on a
  ``LocalCluster(n_workers=N, threads_per_worker=1, processes=True)`` through
  ``Client.map``;
* **OMP:** a few smaller sweeps (40 x 30, 77 frequencies: the paper's OMP takes
  about a minute for a whole frame) with ``method="omp"`` on 1 and on 2 workers.

Every solve is single-threaded: the solver's worker threads are capped at one in
each process (:data:`mpitof.solver.threads.DEFAULT_MAX_WORKERS`, set by
:func:`single_threaded` in this process and in every cluster worker), and BLAS at
one thread under it (the solver's own cap; Dask's nanny also starts its workers
with ``OMP_NUM_THREADS=1`` and ``OPENBLAS_NUM_THREADS=1``).  So the ratio of 2 to
1 workers measures the cluster, not the solver's threads.  The cluster's start
and a first task on each worker (imports, the solver's first call) are not timed;
the loop likewise decomposes one file before it is timed.  The workers run with
glibc's own malloc thresholds: Dask's default ``MALLOC_TRIM_THRESHOLD_=65536``
doubled the CPU time of a decomposition (``--dask-malloc-trim`` keeps it, to
compare).

It prints a table (seconds, sweeps per second, seconds per sweep) and the goals:
at least 1.7x the throughput on 2 workers, at most 10 % overhead at 1 worker over
the loop.  The machine has two cores: anything else running on it shows in the
2-worker figure.

Rendering the realistic board takes the emulator several seconds a sweep, so the
archive holds ``--distinct`` captured sweeps (each its own seed) and copies of
them up to ``--sweeps`` files: a copy costs the solver what the original does.
``--archive DIR`` keeps the archive there and uses the files already in it.

A runner is one function ``runner(paths, params, workers) -> list[FileResult]``
(:data:`RUNNERS`): ``dask`` is ``Client.map`` on a fresh ``LocalCluster``;
``batch`` is :func:`mpitof.cluster.batch.run_batch` (its time includes starting
its embedded cluster).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import mpitof
from mpitof.cluster.task import FileResult, SolveParams, solve_one

#: A runner decomposes ``paths`` with ``params`` on ``workers`` processes; returns one result per file.
Runner = Callable[[Sequence[Path], SolveParams, int], list[FileResult]]

GOAL_SPEEDUP = 1.7
GOAL_OVERHEAD = 0.10
T_US = 47_000.0
SCENES = ("paper", "edges", "small-sheet", "corner")


def single_threaded() -> int:
    """Cap the solver of this process at one worker thread (BLAS at one under it); return the pid."""
    from mpitof.solver import threads

    threads.DEFAULT_MAX_WORKERS = 1
    _import_solver()
    return os.getpid()


def _import_solver() -> None:
    """Import the solver now (a worker's first task would otherwise pay for it)."""
    import mpitof.capture.decompose  # noqa: F401
    import mpitof.solver  # noqa: F401


# --------------------------------------------------------------------------- the archive


def write_archive(
    directory: Path, count: int, *, distinct: int, width: int, height: int, frequencies: int = 77, prefix: str = "sweep"
) -> list[Path]:
    """``count`` sweep files in ``directory``: ``distinct`` captures and copies of them (kept if already there)."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = [directory / f"{prefix}-{i:03d}.h5" for i in range(count)]
    originals = paths[: max(1, min(distinct, count))]
    for i, path in enumerate(originals):
        if path.exists():
            continue
        scene = SCENES[i % len(SCENES)]
        url = f"emulator://{scene}?seed={i + 1}&width={width}&height={height}"
        start = time.perf_counter()
        with mpitof.open_camera(url) as cam:
            cam.sweep(frequencies=frequencies, integration_time_us=T_US, path=str(path))
        print(f"  captured {path.name} ({scene}, {width}x{height}x{frequencies}) in {time.perf_counter() - start:.1f} s",
              flush=True)
    for i, path in enumerate(paths[len(originals):], start=len(originals)):
        if not path.exists():
            shutil.copyfile(originals[i % len(originals)], path)
    return paths


# --------------------------------------------------------------------------- runners


def loop_runner(paths: Sequence[Path], params: SolveParams, workers: int = 1) -> list[FileResult]:
    """Decompose the files one after the other in this process (``workers`` is ignored)."""
    from mpitof.capture.decompose import decompose_file

    single_threaded()
    out = []
    for path in paths:
        start = time.perf_counter()
        decompose_file(path, max_components=params.max_components, method=params.method,
                       noise_sigma=params.noise_sigma, harmonics=params.harmonics, amplitudes=params.amplitudes)
        out.append(FileResult(str(path), "done", seconds=time.perf_counter() - start))
    return out


def dask_runner(paths: Sequence[Path], params: SolveParams, workers: int) -> list[FileResult]:
    """``Client.map(solve_one, paths)`` on a fresh ``LocalCluster`` of ``workers`` processes."""
    from mpitof.cluster import require_distributed

    distributed = require_distributed()
    import dask

    with dask.config.set(_worker_environ()), distributed.LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0", host="127.0.0.1"
    ) as cluster, distributed.Client(cluster) as client:
        client.wait_for_workers(workers)
        client.run(single_threaded)
        # One untimed task per worker on the first file, so that no timed task pays a first call.
        addresses = sorted(client.scheduler_info()["workers"])
        client.gather([client.submit(solve_one, str(paths[i % len(paths)]), params, force=True, pure=False,
                                     workers=[address], allow_other_workers=False)
                       for i, address in enumerate(addresses)])
        start = time.perf_counter()
        futures = client.map(solve_one, [str(p) for p in paths], params=params, force=True, pure=False)
        results: list[FileResult] = client.gather(futures)
        elapsed = time.perf_counter() - start
    _ELAPSED["last"] = elapsed
    return results


#: Keep Dask's ``MALLOC_TRIM_THRESHOLD_=65536`` in its worker processes (``--dask-malloc-trim``).
KEEP_MALLOC_TRIM = {"value": False}


def _worker_environ() -> dict[str, Any]:
    """The Dask config for the benchmark's workers: glibc's own malloc thresholds unless asked otherwise.

    Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536``.  Setting
    it turns glibc's dynamic mmap threshold off, so every large numpy array of the
    solver is mapped and unmapped afresh: the same decompositions took about twice
    the CPU time (most of it system time) in a worker as in this process.
    """
    if KEEP_MALLOC_TRIM["value"]:
        return {}
    return {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


def batch_runner(paths: Sequence[Path], params: SolveParams, workers: int) -> list[FileResult]:
    """:func:`mpitof.cluster.batch.run_batch` with an embedded cluster of ``workers`` processes."""

    from mpitof.cluster.batch import run_batch  # type: ignore[import-not-found, unused-ignore]

    start = time.perf_counter()
    # run_batch's embedded cluster already starts its workers without Dask's
    # MALLOC_TRIM_THRESHOLD_; a second dask.config.set of the same key around it
    # would leave Dask's configuration broken when both are undone.
    report = run_batch([str(p) for p in paths], params, workers=workers, force=True, progress=False)
    results = list(report.results)
    _ELAPSED["last"] = float(getattr(report, "elapsed_s", time.perf_counter() - start))
    return results


#: The runners ``--runner`` can choose; another one is one more entry.
RUNNERS: dict[str, Runner] = {"dask": dask_runner, "batch": batch_runner}

#: Wall time of the last run of a runner (set by the runner, read by :func:`timed`).
_ELAPSED: dict[str, float] = {}


def timed(runner: Runner, paths: Sequence[Path], params: SolveParams, workers: int) -> tuple[float, list[FileResult]]:
    """Run ``runner`` and return (wall seconds of its timed part, results); a failed file ends the benchmark."""
    _ELAPSED.pop("last", None)
    start = time.perf_counter()
    results = runner(paths, params, workers)
    elapsed = _ELAPSED.pop("last", time.perf_counter() - start)
    failed = [r for r in results if r.status == "failed"]
    if failed:
        raise SystemExit(f"{len(failed)} files failed, e.g. {failed[0].path}: {failed[0].reason}")
    return elapsed, results


def timed_loop(paths: Sequence[Path], params: SolveParams) -> float:
    """Wall seconds of :func:`loop_runner` over ``paths``, after one untimed file."""
    loop_runner(paths[:1], params)  # untimed first call
    start = time.perf_counter()
    loop_runner(paths, params)
    return time.perf_counter() - start


# --------------------------------------------------------------------------- main


def measure(directory: Path, *, quick: bool, sweeps: int | None, distinct: int, runner: Runner,
            omp_files: int | None) -> dict[str, Any]:
    """Every figure of the benchmark, as a dict (also printed by :func:`main`)."""
    width, height = (80, 60) if quick else (160, 120)
    count = sweeps or (12 if quick else 40)
    print(f"archive: {count} sweeps of {width}x{height}x77 in {directory}", flush=True)
    paths = write_archive(directory / "auto", count, distinct=distinct, width=width, height=height)
    params = SolveParams(max_components=3, method="auto")
    loop_s = timed_loop(paths, params)
    print(f"  loop: {loop_s:.1f} s", flush=True)
    one_s, _ = timed(runner, paths, params, 1)
    print(f"  1 worker: {one_s:.1f} s", flush=True)
    two_s, results = timed(runner, paths, params, 2)
    print(f"  2 workers: {two_s:.1f} s", flush=True)
    pids = {r.pid for r in results}
    busy = sum(r.seconds for r in results) / two_s  # tasks running at once, on average

    n_omp = omp_files or (2 if quick else 4)
    ow, oh = (20, 15) if quick else (40, 30)
    omp_paths = write_archive(directory / "omp", n_omp, distinct=n_omp, width=ow, height=oh, prefix="omp")
    omp = SolveParams(max_components=3, method="omp")
    omp_one, _ = timed(runner, omp_paths, omp, 1)
    print(f"  OMP 1 worker: {omp_one:.1f} s", flush=True)
    omp_two, _ = timed(runner, omp_paths, omp, 2)
    print(f"  OMP 2 workers: {omp_two:.1f} s", flush=True)
    return {
        "sweeps": count, "frame": f"{width}x{height}x77", "loop_s": loop_s, "one_s": one_s, "two_s": two_s,
        "speedup": one_s / two_s, "overhead": one_s / loop_s - 1.0, "workers_seen": len(pids), "busy": busy,
        "omp_sweeps": n_omp, "omp_frame": f"{ow}x{oh}x77", "omp_one_s": omp_one, "omp_two_s": omp_two,
        "omp_speedup": omp_one / omp_two,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="12 sweeps of 80x60, OMP on 2 of 20x15")
    parser.add_argument("--sweeps", type=int, help="sweeps in the archive (default 40, --quick 12)")
    parser.add_argument("--distinct", type=int, default=4, help="captured sweeps; the rest are copies (default 4)")
    parser.add_argument("--omp-files", type=int, help="OMP sweeps (default 4, --quick 2)")
    parser.add_argument("--runner", choices=sorted(RUNNERS), default="dask", help="how the batch runs (default dask)")
    parser.add_argument("--archive", type=Path, help="keep the archive here (and reuse what is in it)")
    parser.add_argument("--dask-malloc-trim", action="store_true",
                        help="keep Dask's MALLOC_TRIM_THRESHOLD_=65536 in its workers (default: glibc's own)")
    args = parser.parse_args(argv)
    KEEP_MALLOC_TRIM["value"] = args.dask_malloc_trim
    with tempfile.TemporaryDirectory(prefix="mpitof-batch-") as scratch:
        directory = args.archive or Path(scratch)
        f = measure(directory, quick=args.quick, sweeps=args.sweeps, distinct=args.distinct,
                    runner=RUNNERS[args.runner], omp_files=args.omp_files)
    load = os.getloadavg()[0]
    n = f["sweeps"]
    rows = [
        ("loop, decompose_file", f["loop_s"], n),
        (f"{args.runner}, 1 worker", f["one_s"], n),
        (f"{args.runner}, 2 workers", f["two_s"], n),
        (f"OMP {f['omp_frame']}, 1 worker", f["omp_one_s"], f["omp_sweeps"]),
        (f"OMP {f['omp_frame']}, 2 workers", f["omp_two_s"], f["omp_sweeps"]),
    ]
    print()
    print(f"{n} sweeps of {f['frame']} (K = 3, realistic board, no calibration); "
          f"{f['omp_sweeps']} for OMP; every solve single-threaded; load average {load:.1f}")
    print(f"{'run':<30} {'seconds':>8} {'sweeps/s':>9} {'s/sweep':>8}")
    for name, seconds, files in rows:
        print(f"{name:<30} {seconds:8.2f} {files / seconds:9.3f} {seconds / files:8.2f}")
    speed_ok = f["speedup"] >= GOAL_SPEEDUP
    over_ok = f["overhead"] <= GOAL_OVERHEAD
    print(f"throughput, 2 workers / 1 worker: {f['speedup']:.2f}x (goal >= {GOAL_SPEEDUP}x: "
          f"{'met' if speed_ok else 'NOT met'}; {f['workers_seen']} worker processes did the 2-worker run, "
          f"{f['busy']:.2f} tasks at once on average: a ratio below that is the machine's other load)")
    print(f"overhead at 1 worker over the loop: {100 * f['overhead']:+.1f} % (goal <= {100 * GOAL_OVERHEAD:.0f} %: "
          f"{'met' if over_ok else 'NOT met'})")
    print(f"OMP, time per sweep: {f['omp_one_s'] / f['omp_sweeps']:.2f} s on 1 worker, "
          f"{f['omp_two_s'] / f['omp_sweeps']:.2f} s on 2 ({f['omp_speedup']:.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

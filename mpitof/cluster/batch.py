"""Decomposing many sweep files on Dask distributed: :func:`run_batch`.

Each file is one task, :func:`solve_task` (:func:`mpitof.cluster.task.solve_one`
with one solver thread), run on a worker process of an embedded ``LocalCluster``
or of a running scheduler's cluster (:mod:`mpitof.cluster.connect`).  A file is
either untouched or fully decomposed (``decompose_file`` writes a copy and renames
it over the original, under the file's lock); a file already decomposed with the
same parameters and calibration is skipped unless ``force``; a file that cannot be
decomposed is reported with its reason and the others go on; a worker that dies is
replaced and its task given to another.  A temporary copy or lock file left by a
killed worker is removed by the next writer of that file.  The run ends with a
summary table, printed and written as CSV (:func:`write_summary`).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime
import glob
import os
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from mpitof.cluster.task import FileResult, SolveParams, solve_one
from mpitof.errors import MpitofError, SettingError, StorageError

__all__ = ["BatchReport", "collect_files", "run_batch", "solve_task", "summary_lines", "write_summary"]

#: Statuses of a file in a batch: the three of :class:`FileResult`, and ``cancelled``
#: for a file whose task had not finished when the batch was stopped (untouched).
STATUSES = ("done", "skipped", "failed", "cancelled")


@dataclasses.dataclass(frozen=True)
class BatchReport:
    """How a batch ended.

    Attributes
    ----------
    results : tuple of FileResult
        One per file, in the order of the input.
    elapsed_s : float
        Wall time from connecting to the last result.
    workers : int
        Worker processes the cluster had when the batch started.
    summary_path : Path or None
        The CSV summary written, or None (not asked for, or not writable).
    """

    results: tuple[FileResult, ...]
    elapsed_s: float
    workers: int
    summary_path: Path | None = None

    @property
    def done(self) -> list[FileResult]:
        """Files decomposed by this batch."""
        return [r for r in self.results if r.status == "done"]

    @property
    def skipped(self) -> list[FileResult]:
        """Files that already held a decomposition with the same fingerprint."""
        return [r for r in self.results if r.status == "skipped"]

    @property
    def failed(self) -> list[FileResult]:
        """Files that could not be decomposed (each with its reason)."""
        return [r for r in self.results if r.status == "failed"]

    @property
    def cancelled(self) -> list[FileResult]:
        """Files left untouched because the batch was stopped first."""
        return [r for r in self.results if r.status == "cancelled"]


def is_glob(spec: str) -> bool:
    """Whether ``spec`` is a glob: it has ``*``, ``?`` or ``[`` and names no existing path
    (a file may have such characters in its name)."""
    return any(ch in spec for ch in "*?[") and not os.path.lexists(os.path.expanduser(spec))


def collect_files(specs: Sequence[str]) -> list[Path]:
    """The sweep files that files, directories and globs name, each once, in order.

    A directory stands for the ``*.h5`` files under it, recursively (sorted); a
    spec with ``*``, ``?`` or ``[`` that is not itself an existing path is a glob
    (``**`` recursive), also sorted.  A
    file is kept whatever its suffix.  Paths are made absolute, since the workers
    of a cluster open them by name (they must see the same file system).

    Raises
    ------
    SettingError
        If a spec matches no file (one line naming it), or no spec is given.
    """
    if not specs:
        raise SettingError("no sweep files given: name files, directories or globs")
    out: list[Path] = []
    seen: set[Path] = set()
    for spec in specs:
        path = Path(spec).expanduser()
        if is_glob(spec):
            found = [Path(p) for p in sorted(glob.glob(os.path.expanduser(spec), recursive=True))]
            found = [p for p in found if p.is_file()]
            what = "the glob"
        elif path.is_dir():
            found = sorted(p for p in path.rglob("*.h5") if p.is_file() and not p.name.startswith("."))
            what = "the directory (no *.h5 file under it)"
        elif path.is_file():
            found = [path]
            what = ""
        else:
            raise SettingError(f"{spec}: no such file or directory; give sweep files, directories or globs")
        if not found:
            raise SettingError(f"{spec}: {what} matches no sweep file; check the path or quote the glob")
        for p in found:
            p = p.resolve()
            if p not in seen:
                seen.add(p)
                out.append(p)
    return out


_calibrations: dict[str, Any] = {}


def solve_task(path: str, params: SolveParams, force: bool = False) -> FileResult:
    """One file of a batch, as a worker runs it: :func:`solve_one` with one solver thread.

    The calibration is loaded once per worker process and kept; one that cannot be
    loaded is left to :func:`solve_one`, which reports the reason for the file.
    """
    cal = None
    if params.calibration is not None:
        cal = _calibrations.get(params.calibration)
        if cal is None:
            from mpitof.calibration import load_calibration

            with contextlib.suppress(MpitofError, OSError):
                cal = _calibrations[params.calibration] = load_calibration(params.calibration)
    return solve_one(path, params, force=force, calibration=cal, solver_workers=1)


def _bands(client: Any, files: list[str], workers: int, split: int | None) -> dict[str, int]:
    """How many bands of rows each file is split into (1: decomposed whole by one worker)."""
    if split is not None:
        return {f: max(1, int(split)) for f in files}
    from mpitof.cluster.split import blocks_for

    limits = [int(w.get("memory_limit") or 0) for w in client.scheduler_info().get("workers", {}).values()]
    limit = min((m for m in limits if m > 0), default=0)
    if limit <= 0:  # workers without a memory limit: every file fits
        return {}
    out = {}
    for f in files:
        try:
            out[f] = blocks_for(f, workers, limit)
        except (MpitofError, OSError):
            out[f] = 1  # a file that cannot be read is reported by its own task
    return out


def _preload() -> None:
    """Import what a task needs, once per worker process, before the first file."""
    import mpitof.capture.decompose  # noqa: F401
    import mpitof.solver  # noqa: F401


def _failure_reason(exc: BaseException) -> str:
    """One line for a task that raised instead of returning (a worker lost too often, a bug)."""
    name = type(exc).__name__
    if name == "KilledWorker":
        return "the worker running it died each time it was tried (distributed.scheduler.allowed-failures)"
    text = str(exc).strip().splitlines()
    return f"{name}: {text[0]}" if text else name


def run_batch(
    paths: Iterable[str | os.PathLike[str]],
    params: SolveParams,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    force: bool = False,
    progress: bool = True,
    summary: str | os.PathLike[str] | None = None,
    connect_timeout_s: float = 10.0,
    stop: threading.Event | None = None,
    split: int | None = None,
) -> BatchReport:
    """Decompose every file on a Dask cluster; return how each ended.

    Parameters
    ----------
    paths : iterable of path-like
        Sweep files (:func:`collect_files` expands directories and globs).
    params : SolveParams
        What every file is decomposed with; ``params.calibration`` is checked
        here, before any task starts.
    scheduler : str, optional
        A running scheduler (``tcp://HOST:8786``); None starts an embedded
        ``LocalCluster`` of ``workers`` processes.
    workers : int, optional
        Worker processes of the embedded cluster (default: the cores).
    force : bool
        Decompose also the files already decomposed alike.
    progress : bool
        Show a progress bar (files, pixels per second, ETA) on stderr.
    summary : path-like, optional
        Where to write the CSV summary: a file, or a directory for
        ``solve-summary-YYYYMMDD-HHMMSS.csv``.  None writes nothing; one that
        cannot be written is said in one line on stderr (``summary_path`` None).
    connect_timeout_s : float
        How long ``scheduler`` has to answer.
    stop : threading.Event, optional
        Set from another thread to stop: the tasks not finished are cancelled
        (their files are left untouched or fully decomposed) and reported as
        ``cancelled``.
    split : int, optional
        Bands of rows to split every file into across the workers
        (:func:`mpitof.cluster.split.solve_split`; 1: never split).  Default: a file
        is split only when it is larger than a worker's share of memory
        (:func:`mpitof.cluster.split.blocks_for`).  Split files are decomposed one
        at a time, beside the whole-file tasks.

    Returns
    -------
    BatchReport

    Raises
    ------
    ConfigError
        If Dask distributed is not installed.
    SchedulerUnreachable
        If ``scheduler`` does not answer within ``connect_timeout_s``.
    CalibrationError
        If ``params.calibration`` cannot be loaded.
    KeyboardInterrupt
        On Ctrl-C, after cancelling every task not finished.
    """
    from mpitof.cluster import require_distributed
    from mpitof.cluster.connect import connect

    require_distributed()
    files = [str(Path(p).resolve()) for p in paths]
    if params.calibration is not None:
        from mpitof.calibration import load_calibration

        load_calibration(params.calibration)  # a bad calibration fails once, here, not per file
        params = dataclasses.replace(params, calibration=str(Path(params.calibration).resolve()))
    results: dict[str, FileResult] = {}
    start = time.perf_counter()
    with connect(scheduler, workers=workers, timeout_s=connect_timeout_s) as (client, n_workers):
        client.run(_preload)  # the solver's imports, so that a file's time is its solve
        bands = _bands(client, files, n_workers, split)
        futures: dict[Any, str] = {
            client.submit(solve_task, f, params, force, key=f"mpitof-solve-{i}-{f}", pure=False, retries=0): f
            for i, f in enumerate(files)
            if bands.get(f, 1) <= 1
        }
        splitter = None
        if any(b > 1 for b in bands.values()):
            from concurrent.futures import ThreadPoolExecutor

            from mpitof.cluster.split import solve_split

            splitter = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mpitof-split")
            for f in files:
                if bands.get(f, 1) > 1:
                    futures[splitter.submit(solve_split, client, f, params, blocks=bands[f], force=force)] = f
        bar = _progress_bar(len(files), progress)
        pixels = 0
        pending = set(futures)
        try:
            while pending:
                if stop is not None and stop.is_set():
                    break
                finished = {f for f in pending if f.done()}
                if not finished:
                    time.sleep(0.05)
                    continue
                pending -= finished
                for fut in finished:
                    path = futures[fut]
                    if not hasattr(fut, "status"):  # a split file, decomposed by solve_split here
                        exc = fut.exception()
                        res = fut.result() if exc is None else FileResult(path, "failed", _failure_reason(exc))
                    elif fut.status == "finished":
                        res = fut.result()
                    else:
                        exc = fut.exception()
                        res = FileResult(path, "failed", _failure_reason(exc) if exc else "cancelled by the cluster")
                    results[path] = res
                    pixels += res.pixels
                    if bar is not None:
                        seconds = max(time.perf_counter() - start, 1e-9)
                        bar.set_postfix_str(f"{pixels / seconds:,.0f} px/s", refresh=False)
                        bar.update(1)
        except KeyboardInterrupt:
            client.cancel([f for f in pending if hasattr(f, "status")])
            if splitter is not None:
                splitter.shutdown(wait=False, cancel_futures=True)
            if bar is not None:
                bar.close()
            done = sum(r.status in ("done", "skipped") for r in results.values())
            print(
                f"mpitof: interrupted: {done} of {len(files)} files decomposed, the others untouched; "
                "run the same command again to finish the rest",
                file=sys.stderr,
            )
            raise
        if pending:
            client.cancel([f for f in pending if hasattr(f, "status")])
        if splitter is not None:
            splitter.shutdown(wait=True, cancel_futures=True)
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - start
    ordered = tuple(results.get(f) or FileResult(f, "cancelled", "the batch was stopped first") for f in files)
    report = BatchReport(ordered, elapsed, n_workers)
    if summary is not None:
        try:
            report = dataclasses.replace(report, summary_path=write_summary(report, summary))
        except StorageError as exc:  # the files are decomposed: say so, and go on to the table
            print(f"mpitof: {exc}", file=sys.stderr)
    return report


def _progress_bar(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="file", desc="solve", file=sys.stderr, dynamic_ncols=True, leave=True)


def common_directory(paths: Sequence[str | os.PathLike[str]]) -> Path:
    """The deepest directory that holds every one of ``paths`` (the archive's root)."""
    parents = [str(Path(p).resolve().parent) for p in paths]
    return Path(os.path.commonpath(parents)) if parents else Path.cwd()


def write_summary(report: BatchReport, where: str | os.PathLike[str]) -> Path:
    """Write the batch's summary as CSV (file, status, seconds, pixels, reason); return its path.

    ``where`` is a file, or an existing directory for ``solve-summary-YYYYMMDD-HHMMSS.csv``.

    Raises
    ------
    StorageError
        If it cannot be written.
    """
    target = Path(where)
    if target.is_dir():
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        target = target / f"solve-summary-{stamp}.csv"
    try:
        with open(target, "w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(["file", "status", "seconds", "pixels", "reason"])
            for r in report.results:
                writer.writerow([r.path, r.status, f"{r.seconds:.3f}", r.pixels, r.reason])
    except OSError as exc:
        raise StorageError(
            f"cannot write the summary {target}: {exc.strerror or exc}; give another place with --summary"
        ) from None
    return target


def summary_lines(report: BatchReport) -> list[str]:
    """The summary table as text: one row per file, then the totals."""
    root = common_directory([r.path for r in report.results]) if report.results else Path.cwd()

    def name(path: str) -> str:
        try:
            return str(Path(path).relative_to(root))
        except ValueError:
            return path

    names = [name(r.path) for r in report.results]
    width = max([len("sweep"), *(len(n) for n in names)])
    lines = [f"{'sweep':<{width}}  {'status':<9}  {'seconds':>8}  {'pixels':>8}  reason"]
    for n, r in zip(names, report.results, strict=True):
        lines.append(f"{n:<{width}}  {r.status:<9}  {r.seconds:8.2f}  {r.pixels:8d}  {r.reason}".rstrip())
    rate = len(report.results) / report.elapsed_s if report.elapsed_s > 0 else 0.0
    counts = ", ".join(
        f"{sum(r.status == s for r in report.results)} {s}"
        for s in STATUSES
        if s != "cancelled" or report.cancelled
    )
    lines.append(
        f"{len(report.results)} files: {counts} in {report.elapsed_s:.1f} s on "
        f"{report.workers} worker{'s' if report.workers != 1 else ''} ({rate:.2f} sweeps/s)"
    )
    return lines

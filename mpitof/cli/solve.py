"""``mpitof solve FILE...``: decompose sweep files into per-pixel paths.

One file without ``--scheduler``/``--workers``/``--summary`` is decomposed in this
process, as always.  Several files, a directory or a glob run as a batch on Dask
distributed (:func:`mpitof.cluster.batch.run_batch`): an embedded ``LocalCluster``
of worker processes, or a running scheduler's cluster.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mpitof.cli.common import add_model_options

EPILOG = """\
Several files, directories (their *.h5 sweep files, recursively) or globs are a
batch, run on Dask distributed (pip install 'mpitof[cluster]'): an embedded cluster
of --workers processes on this machine (default: the cores), or the cluster of
--scheduler tcp://HOST:8786, whose workers must see the files at the same paths.
A file already decomposed with the same parameters and calibration is skipped
(--force redoes it); every file is left untouched or fully decomposed, so running
the same command again after a Ctrl-C or a crash finishes the rest.  The summary
table is printed and written as CSV into the inputs' common directory (or --summary).
See docs/cluster.md.

exit codes: 0 every file done or skipped, 2 bad flags/config/calibration or a
spec that matches nothing, 3 no scheduler (or no worker) answers within
--connect-timeout, 4 file error (one file), 5 solver error (one file), 7 Dask not
installed, 8 some files of a batch could not be decomposed (the summary names each
with its reason; the others are done), 130 interrupted (every file untouched or
fully decomposed).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "solve",
        help="decompose sweep files into per-pixel depths",
        description="Decompose every pixel of complete sweeps into up to K "
        "depth/amplitude paths and write /entry/decomposition into each file.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="complete HDF5 sweep files, directories or globs")
    p.add_argument("--config", metavar="FILE", help="config file ([solver] section)")
    p.add_argument("--max-components", "-k", type=int, metavar="K", help="most paths per pixel (default 3)")
    p.add_argument(
        "--method",
        choices=("auto", "omp"),
        help="auto: off-grid refinement at the CRB (default); omp: the paper's grid OMP (slow)",
    )
    p.add_argument("--noise-sigma", type=float, metavar="COUNTS", help="phasor noise sigma (default: estimated)")
    add_model_options(p)
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="calibration file from mpitof calibrate (default: [solver] calibration, $MPITOF_CALIBRATION)",
    )
    batch = p.add_argument_group("batches (Dask distributed)")
    batch.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://HOST:8786")
    batch.add_argument(
        "--workers", type=int, metavar="N", help="worker processes of the embedded cluster (default: the cores)"
    )
    batch.add_argument(
        "--force", action="store_true", help="decompose also files already decomposed with the same parameters"
    )
    batch.add_argument(
        "--summary", metavar="PATH", help="CSV summary file or directory (default: the inputs' common directory)"
    )
    batch.add_argument(
        "--connect-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="how long --scheduler has to answer (default 10)",
    )
    batch.add_argument(
        "--split",
        metavar="N",
        help="split every file into N bands of rows across the workers (default auto: only files larger "
        "than a worker's share of memory; 1: never)",
    )
    batch.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpitof.cli.common import config_from_args
    from mpitof.cluster.batch import is_glob

    config = config_from_args(args)
    single = (
        len(args.files) == 1
        and not is_glob(args.files[0])
        and not Path(args.files[0]).is_dir()
        and args.scheduler is None
        and args.workers is None
        and args.summary is None
        and args.split is None
    )
    if single:
        return _run_one(args, config)
    return _run_batch(args, config)


def _run_one(args: argparse.Namespace, config: object) -> int:
    from mpitof.capture.decompose import decompose_file
    from mpitof.cli.common import components_for

    path = args.files[0]
    k = components_for(
        config,  # type: ignore[arg-type]
        _frequency_count(path),
        explicit=args.max_components is not None,
        no_solve="capture more",
    )
    solver = config.solver  # type: ignore[attr-defined]
    summary = decompose_file(
        path,
        max_components=k,
        method=solver.method,
        noise_sigma=solver.noise_sigma,
        calibration=solver.calibration,
        harmonics=solver.harmonics,
        amplitudes=solver.amplitudes,
    )
    print(path)
    if solver.calibration is not None:
        print(f"calibration: {solver.calibration}")
    for line in summary.lines():
        print(line)
    return 0


def _run_batch(args: argparse.Namespace, config: object) -> int:
    from mpitof.cli import exitcodes
    from mpitof.errors import SettingError
    from mpitof.extras import needs

    with needs("cluster", "mpitof solve of several files"):
        import distributed  # noqa: F401

    from mpitof.cluster.batch import collect_files, common_directory, run_batch, summary_lines
    from mpitof.cluster.task import SolveParams

    if args.connect_timeout <= 0:
        raise SettingError(f"--connect-timeout must be above 0 s, got {args.connect_timeout:g}")
    split = None
    if args.split is not None and args.split != "auto":
        try:
            split = int(args.split)
        except ValueError:
            split = 0
        if split < 1:
            raise SettingError(f"--split must be a whole number of bands >= 1, or auto; got {args.split!r}")
    files = collect_files(args.files)
    solver = config.solver  # type: ignore[attr-defined]
    params = SolveParams(
        max_components=int(solver.max_components),
        method=solver.method,
        noise_sigma=solver.noise_sigma,
        calibration=None if solver.calibration is None else str(solver.calibration),
        harmonics=solver.harmonics,
        amplitudes=solver.amplitudes,
    )
    report = run_batch(
        files,
        params,
        scheduler=args.scheduler,
        workers=args.workers,
        force=args.force,
        progress=not args.no_progress and sys.stderr.isatty(),
        summary=args.summary if args.summary is not None else common_directory(files),
        connect_timeout_s=args.connect_timeout,
        split=split,
    )
    for line in summary_lines(report):
        print(line)
    if report.summary_path is not None:
        print(f"summary: {report.summary_path}")
    if report.failed:
        print(
            f"mpitof: {len(report.failed)} of {len(report.results)} files could not be decomposed "
            "(reasons above); fix them and run the same command again",
            file=sys.stderr,
        )
        return exitcodes.BATCH_INCOMPLETE
    return exitcodes.OK


def _frequency_count(path: str) -> int:
    """Planned frequencies of the sweep file (read before anything is computed)."""
    from mpitof.capture.layout import open_sweep_file

    with open_sweep_file(path) as h5:
        return int(h5["entry/sweep/frequency_index"].shape[0])

"""``mpitof solve FILE``: decompose a sweep file into per-pixel paths."""

from __future__ import annotations

import argparse

from mpitof.cli.common import add_model_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "solve",
        help="decompose a sweep file into per-pixel depths",
        description="Decompose every pixel of a complete sweep into up to K "
        "depth/amplitude paths and write /entry/decomposition into the file.",
    )
    p.add_argument("file", metavar="FILE", help="a complete HDF5 sweep file")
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
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpitof.capture.decompose import decompose_file
    from mpitof.cli.common import components_for, config_from_args

    config = config_from_args(args)
    k = components_for(
        config, _frequency_count(args.file), explicit=args.max_components is not None, no_solve="capture more"
    )
    summary = decompose_file(
        args.file,
        max_components=k,
        method=config.solver.method,
        noise_sigma=config.solver.noise_sigma,
        calibration=config.solver.calibration,
        harmonics=config.solver.harmonics,
        amplitudes=config.solver.amplitudes,
    )
    print(args.file)
    if config.solver.calibration is not None:
        print(f"calibration: {config.solver.calibration}")
    for line in summary.lines():
        print(line)
    return 0


def _frequency_count(path: str) -> int:
    """Planned frequencies of the sweep file (read before anything is computed)."""
    from mpitof.capture.layout import open_sweep_file

    with open_sweep_file(path) as h5:
        return int(h5["entry/sweep/frequency_index"].shape[0])

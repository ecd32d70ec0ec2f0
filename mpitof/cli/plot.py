"""``mpitof plot FILE``: the paper's Fig. 2, 3 and 4 from a sweep file, as PNGs."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: The figures ``mpitof plot`` can draw, and what each shows.
FIGURES = {
    "fig2": "mixed depth and amplitude at one frequency (default 3*f0)",
    "fig3": "depth and amplitude map of each layer of the scene (paths grouped across pixels)",
    "fig4": "histogram of the mixed-pixel depths against the recovered depths of each layer",
}
#: The frequency index of the paper's Fig. 2 (omega = 3 omega_0).
MIXED_FREQUENCY_INDEX = 3


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plot",
        help="write the paper's Fig. 2/3/4 of a sweep file as PNGs",
        description="Draw a sweep file as the paper's figures: "
        + "; ".join(f"{k}: {v}" for k, v in FIGURES.items())
        + ".  Fig. 3 and 4 need a solved file (mpitof solve).  When the decomposition "
        "used a calibration, the mixed depths of Fig. 2 and 4 use it too.",
    )
    p.add_argument("file", metavar="FILE", help="an HDF5 sweep file")
    p.add_argument("-o", "--output", metavar="DIR", help="directory for the PNGs (default: beside FILE)")
    p.add_argument(
        "--figures",
        default=",".join(FIGURES),
        metavar="LIST",
        help=f"comma-separated figures to draw (default {','.join(FIGURES)})",
    )
    p.add_argument(
        "--frequency-index",
        type=int,
        metavar="N",
        help=f"frequency index n of the mixed view of Fig. 2 and 4 (default {MIXED_FREQUENCY_INDEX}, "
        "or the sweep's nearest)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpitof.errors import ConfigError

    figures = tuple(name.strip() for name in str(args.figures).split(",") if name.strip())
    unknown = [name for name in figures if name not in FIGURES]
    if unknown or not figures:
        raise ConfigError(f"--figures: unknown figure {unknown[0] if unknown else '(none)'!r}; choose from {', '.join(FIGURES)}")
    path = Path(args.file)
    out = Path(args.output) if args.output else path.parent
    for written in plot_file(path, out, figures=figures, frequency_index=args.frequency_index):
        print(written)
    return 0


def plot_file(
    path: str | Path,
    out: str | Path,
    *,
    figures: Sequence[str] = tuple(FIGURES),
    frequency_index: int | None = None,
) -> list[Path]:
    """Write the chosen figures of a sweep file as ``<stem>-<figure>.png`` in ``out``.

    Parameters
    ----------
    path : path-like
        A sweep file; Fig. 3 and 4 need its ``/entry/decomposition``.
    out : path-like
        Directory for the PNGs (created if needed).
    figures : sequence of str
        Any of ``"fig2"``, ``"fig3"``, ``"fig4"``.
    frequency_index : int, optional
        Index n of the mixed view (Fig. 2 and the mixed histogram of Fig. 4); it
        must be in the sweep.  Default: 3 (the paper's 3*f0), or the sweep's index
        nearest to it.

    Returns
    -------
    list of Path
        The PNG files written, in the order of ``figures``.

    Raises
    ------
    StorageError
        If the file is not a readable sweep or ``out`` cannot be created.
    ConfigError
        If ``frequency_index`` is not in the sweep.
    SolverError
        If Fig. 3 or 4 is asked for and the file has not been solved.
    """
    from mpitof import plots
    from mpitof.capture.output import prepare_directory
    from mpitof.capture.reader import load_sweep
    from mpitof.errors import ConfigError, SolverError
    from mpitof.plotinfo import FigureInfo
    from mpitof.solver import phasors

    path = Path(path)
    sweep = load_sweep(path)
    out = prepare_directory(Path(out))
    decomposition = sweep.decomposition
    if decomposition is None and any(name != "fig2" for name in figures):
        raise SolverError(f"{path} is not solved yet: run mpitof solve {path} first (or draw --figures fig2)")
    if frequency_index is None:
        nearest = np.argmin(np.abs(sweep.frequency_index - MIXED_FREQUENCY_INDEX))
        frequency_index = int(sweep.frequency_index[nearest])
    where = np.flatnonzero(sweep.frequency_index == int(frequency_index))
    if where.size == 0:
        raise ConfigError(
            f"--frequency-index {frequency_index}: not in the sweep, which has n="
            f"{int(sweep.frequency_index.min())}..{int(sweep.frequency_index.max())}"
        )
    i = int(where[0])
    f_hz = float(sweep.frequency_hz[i])
    z = phasors(sweep.raw[i : i + 1])[..., 0]
    h = _applied_response(decomposition, i)
    if h is not None:
        z = z / h
    stem = path.stem
    info = FigureInfo.from_sweep(sweep)
    layers = None
    if decomposition is not None:
        layers = plots.layers_of(
            decomposition["depth"], decomposition["amplitude"], decomposition.get("depth_std"), decomposition.get("misfit")
        )
    written: list[Path] = []
    for name in figures:
        target = out / f"{stem}-{name}.png"
        if name == "fig2":
            written.append(plots.plot_mixed(z, f_hz, target, roi=sweep.roi, info=info))
        elif name == "fig3":
            assert decomposition is not None
            written.extend(
                plots.plot_components(
                    decomposition["depth"], decomposition["amplitude"], decomposition["count"], target,
                    roi=sweep.roi, info=info, layers=layers,
                )
            )
        else:
            assert decomposition is not None
            written.append(
                plots.plot_histogram(plots.mixed_depth(z, f_hz), decomposition["depth"], target, info=info, layers=layers)
            )
    return written


def _applied_response(decomposition: dict | None, i: int) -> complex | None:
    """h(f) of frame ``i`` as recorded by a calibrated decomposition, else None."""
    if not decomposition:
        return None
    attrs = decomposition.get("attrs", {})
    if "calibration_phase_rad" not in attrs or not attrs.get("calibration"):
        return None
    amplitude = np.atleast_1d(attrs["calibration_amplitude"])
    phase = np.atleast_1d(attrs["calibration_phase_rad"])
    return complex(amplitude[i] * np.exp(1j * phase[i]))

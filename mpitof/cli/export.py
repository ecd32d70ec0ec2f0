"""``mpitof export FILE --format ply|png16|tiff|npy|csv``: point clouds and depth images of a solved sweep."""

from __future__ import annotations

import argparse

FORMAT_HELP = {
    "ply": "point cloud with amplitude, depth_std and sensor u, v per vertex (binary little-endian; --ascii)",
    "csv": "the same points as a table",
    "png16": "depth along the optical axis in mm, 16-bit grey PNG, 0 = no path",
    "tiff": "depth along the optical axis in metres, float32 TIFF, NaN = no path",
    "npy": "the same float32 array as NumPy .npy",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="write a solved sweep's layers as point clouds (PLY, CSV) or depth images (PNG16, TIFF, NPY)",
        description="Export each layer of a solved sweep file (the scene's surfaces, numbered from 1, "
        "nearest first) as one file: "
        + "; ".join(f"{k}: {v}" for k, v in FORMAT_HELP.items())
        + ".  Points use the lens intrinsics the file records (the board's, or the capture "
        "config's [device] lens); --lens, a --calibration with a lens, or [device] lens in "
        "--config win.",
    )
    p.add_argument("file", metavar="FILE", help="an HDF5 sweep file with a decomposition (mpitof solve)")
    p.add_argument("--format", required=True, choices=list(FORMAT_HELP), help="what to write")
    p.add_argument("--layer", type=int, metavar="K", help="only layer K (1 = nearest; default: every layer)")
    p.add_argument(
        "-o", "--output", metavar="OUT",
        help="a file name (one layer) or a directory (default: beside FILE, <stem>-layer<K>.<ext>)",
    )
    p.add_argument(
        "--lens", metavar="FX,FY,CX,CY[,K1,K2,K3]",
        help="lens intrinsics in sensor pixels, overriding the file's",
    )
    p.add_argument("--calibration", metavar="CAL", help="a calibration file whose lens overrides the file's")
    p.add_argument("--ascii", action="store_true", help="PLY: ASCII instead of binary little-endian")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpitof.cli.common import config_from_args
    from mpitof.export import export_file

    config = config_from_args(args)
    result = export_file(
        args.file,
        args.format,
        layer=args.layer,
        out=args.output,
        lens=args.lens,
        calibration=args.calibration,
        config_lens=config.device.lens,
        ascii=args.ascii,
    )
    if result.lens is None:
        print("no lens intrinsics recorded or given: depth images hold the range along each ray, not Z")
    else:
        print(f"lens ({result.lens_source}): {result.lens}")
    for path, k, n in zip(result.files, result.layers, result.points, strict=True):
        print(f"layer {k}: {n} points -> {path}")
    return 0

"""A flat wall in perspective, exported as a point cloud: is it flat?

    python benchmarks/export.py [--quick] [--distance 2.0] [--frequencies 77]

Captures the ``flat-perspective`` scene on the emulated board (ideal board and
``response=none``, so that the uncalibrated ranges are the true ones; the board's
own lens, protocol 1.3), decomposes it with K = 1, exports layer 1 as a PLY with
``mpitof export`` (in process) and fits a plane to the cloud (total least squares).
It prints, for the cloud with the lens model and for the cloud the same ranges give
without it (ranges taken as Z on a distortion-free pinhole of the same focal
length), the rms distance to the fitted plane against the median ``depth_std`` of
the points; and the export's time as a ratio of the solve's, both measured in this
run.

Goal: with the lens, rms <= median depth_std (flat to within its noise); without it,
many times more.  :func:`measure` returns the figures as a dict.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import mpitof
from mpitof.capture.decompose import decompose_file
from mpitof.cli.main import main as cli
from mpitof.driver.lens import Lens
from mpitof.export import plane_rms, read_ply


def measure(
    *,
    width: int = 160,
    height: int = 120,
    frequencies: int = 77,
    distance_m: float = 2.0,
    seed: int = 1,
    directory: str | Path | None = None,
) -> dict[str, Any]:
    """Capture, solve and export ``flat-perspective``; the planarity figures.

    Returns
    -------
    dict
        ``points``, ``median_depth_std_m``, ``rms_lens_m``, ``rms_no_lens_m``,
        ``solve_s``, ``export_s``, ``lens`` (the board's, as recorded).
    """
    work = Path(tempfile.mkdtemp(prefix="mpitof-export-", dir=directory))
    try:
        url = (
            f"emulator://flat-perspective?seed={seed}&width={width}&height={height}"
            f"&model=ideal&response=none&distance_m={distance_m}"
        )
        path = work / "wall.h5"
        with mpitof.open_camera(url) as cam:
            cam.sweep(frequencies=frequencies, integration_time_us=47_000, path=path)
        start = time.perf_counter()
        decompose_file(path, max_components=1)
        solve_s = time.perf_counter() - start
        start = time.perf_counter()
        if cli(["export", str(path), "--format", "ply", "--layer", "1", "-o", str(work / "wall.ply")]) != 0:
            raise RuntimeError("mpitof export failed")
        export_s = time.perf_counter() - start
        cloud = read_ply(work / "wall.ply")
        lens = Lens.model_validate(mpitof.load_sweep(path).metadata["device"]["lens"])
        with_lens = np.column_stack([cloud["x"], cloud["y"], cloud["z"]]).astype(np.float64)
        r = cloud["range"].astype(np.float64)
        x = (cloud["u"] - lens.cx) / lens.fx
        y = (cloud["v"] - lens.cy) / lens.fy
        no_lens = np.column_stack([r * x, r * y, r])
        return {
            "points": int(r.size),
            "median_depth_std_m": float(np.median(cloud["depth_std"])),
            "rms_lens_m": plane_rms(with_lens),
            "rms_no_lens_m": plane_rms(no_lens),
            "median_z_m": float(np.median(cloud["z"])),
            "solve_s": solve_s,
            "export_s": export_s,
            "lens": lens,
        }
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a 40 x 30 sensor and 20 frequencies")
    parser.add_argument("--distance", type=float, default=2.0, help="the wall's distance along the axis, m")
    parser.add_argument("--frequencies", type=int, default=77, help="frequencies 1..N (default 77)")
    args = parser.parse_args(argv)
    size = (40, 30) if args.quick else (160, 120)
    n = 20 if args.quick else args.frequencies
    m = measure(width=size[0], height=size[1], frequencies=n, distance_m=args.distance)
    sigma = m["median_depth_std_m"]
    print(f"flat-perspective, {size[0]} x {size[1]}, {n} frequencies, wall at {args.distance:g} m, K = 1")
    print(f"lens (board): {m['lens']}")
    print(f"{'cloud':<34} {'points':>7} {'rms to plane':>13} {'median std':>11} {'rms / std':>10}")
    for name, rms in (("with the lens model", m["rms_lens_m"]), ("ranges as Z (no lens model)", m["rms_no_lens_m"])):
        print(f"{name:<34} {m['points']:>7} {rms * 1e3:>10.2f} mm {sigma * 1e3:>8.2f} mm {rms / sigma:>10.2f}")
    print(f"median Z {m['median_z_m']:.4f} m; export {m['export_s'] * 1e3:.0f} ms = "
          f"{m['export_s'] / m['solve_s']:.2f}x the solve ({m['solve_s'] * 1e3:.0f} ms)")
    ok = m["rms_lens_m"] <= sigma and m["rms_no_lens_m"] > 10 * sigma
    print("goal (rms <= median depth_std with the lens, > 10x without):", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

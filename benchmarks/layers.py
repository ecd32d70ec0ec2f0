"""assign_layers on surfaces closer than the depth_std-based gap: layers found, and time.

    python benchmarks/layers.py [--quick] [--repeat 7]

Captures the ideal paper scene (32 x 24 with ``--quick``, else 160 x 120) over a
short sweep of 20 frequencies, whose paths have a median ``depth_std`` of about
0.27 m: the gap between layers (``GAP_STDS`` times that median, 2.2 m) is wider
than the 2 m between the sheet, the left sheet and the wall.  Prints, for that
decomposition and for a 77-frequency one (narrow gap), the layers
:func:`~mpitof.solver.layers.assign_layers` finds, the paths left in no layer, and
its time with the split of stacked runs against without it (the baseline, measured
in the same run; best of ``--repeat`` interleaved runs), as a ratio.

Goal: the short sweep gives the scene's three layers; the time ratio stays near 1.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import mpitof
from mpitof.capture.decompose import decompose_file
from mpitof.solver import layers as layers_module


def _maps(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    dec = mpitof.load_sweep(path).decomposition
    assert dec is not None
    return tuple(np.moveaxis(np.asarray(dec[k], dtype=np.float64), -1, 0) for k in ("depth", "amplitude", "depth_std"))  # type: ignore[return-value]


def _timed(maps: tuple[np.ndarray, ...], split: bool) -> tuple[float, layers_module.Layers]:
    original = layers_module._split_stacked
    if not split:
        layers_module._split_stacked = lambda bounds, *args: bounds  # type: ignore[assignment]
    try:
        started = time.perf_counter()
        result = layers_module.assign_layers(*maps)
        return time.perf_counter() - started, result
    finally:
        layers_module._split_stacked = original


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 32 x 24 sensor instead of 160 x 120")
    parser.add_argument("--repeat", type=int, default=7, help="interleaved timing runs (best of)")
    args = parser.parse_args()
    size = "&width=32&height=24" if args.quick else ""
    url = f"emulator://paper?seed=3&model=ideal{size}"
    with tempfile.TemporaryDirectory() as work:
        rows = []
        for count in (20, 77):
            path = Path(work) / f"f{count}.h5"
            with mpitof.open_camera(url) as camera:
                camera.sweep(frequencies=count, integration_time_us=47_000.0, path=path)
            decompose_file(path, max_components=3)
            maps = _maps(path)
            best = {True: np.inf, False: np.inf}
            found = {}
            for _ in range(args.repeat):
                for split in (False, True):
                    elapsed, result = _timed(maps, split)
                    best[split] = min(best[split], elapsed)
                    found[split] = result
            std = float(np.nanmedian(maps[2]))
            rows.append((count, std, found[False], found[True], best[False], best[True]))
    print(f"{'freqs':>5} {'med std m':>9} | {'layers before':<22} {'left out':>8} | {'layers now':<22} {'left out':>8} |"
          f" {'before ms':>9} {'now ms':>7} {'ratio':>6}")
    for count, std, before, now, t0, t1 in rows:
        print(f"{count:>5} {std:>9.3f} | {np.array2string(before.centre_m, precision=1):<22} "
              f"{int(before.unassigned.sum()):>8} | {np.array2string(now.centre_m, precision=1):<22} "
              f"{int(now.unassigned.sum()):>8} | {t0 * 1e3:>9.2f} {t1 * 1e3:>7.2f} {t1 / t0:>6.2f}")


if __name__ == "__main__":
    main()

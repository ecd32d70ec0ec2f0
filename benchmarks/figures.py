"""Layers across pixels on every shipped scene, and what the figures cost.

    python benchmarks/figures.py [--quick] [--seed 5]

On the realistic emulated board (``model=real``), calibrates against the flat wall
at 2 m with phase steps, as ``mpitof demo paper`` does, then captures each shipped
scene (paper, small-sheet, corner, flat, retro, edges, moving) and decomposes it
with and without that calibration.  For each it prints the layers
:func:`mpitof.solver.layers.assign_layers` finds (named by depth, with the pixels
each covers), the paths left in no layer, and the scene's true surfaces.

Speed, as ratios against the solve of the same file measured in the same run
(the machine is shared and noisy): ``assign_layers`` over the solve, and
``mpitof plot``'s three figures over the solve.

``--quick``: a 40 x 30 sensor and 21 frequencies instead of 160 x 120 and 77.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from mpitof.calibration import PhaseStepFrames, calibrate_phase_steps, calibrate_sweeps, save_calibration
from mpitof.calibration.capture import capture_calibration, capture_target
from mpitof.calibration.phasestep import DEFAULT_PHASE_STEPS
from mpitof.capture.decompose import decompose_file
from mpitof.capture.reader import load_sweep
from mpitof.cli.plot import plot_file
from mpitof.emulator.scene import Scene
from mpitof.plots import layers_of

SCENES = ("paper", "small-sheet", "corner", "flat", "retro", "edges", "moving")
T_US = 47_000.0


def measure(*, quick: bool = False, seed: int = 5, directory: Path | None = None) -> list[dict]:
    """Capture, solve and assign layers on every scene; return one row per (scene, calibration)."""
    size = "width=40&height=30" if quick else "width=160&height=120"
    indices = [1, 3, *range(5, 78, 4)] if quick else list(range(1, 78))
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        work = directory or Path(scratch)
        flat = capture_calibration(f"emulator://flat?distance_m=2&{size}&seed={seed}", indices, T_US,
                                   phase_steps=DEFAULT_PHASE_STEPS)
        cal, _ = calibrate_phase_steps(flat, 2.0) if isinstance(flat, PhaseStepFrames) else calibrate_sweeps([flat], [2.0])
        cal = save_calibration(cal, work / "cal.h5")
        for scene in SCENES:
            capture_target(f"emulator://{scene}?{size}&seed={seed}", indices, T_US, path=work / f"{scene}-raw.h5")
            shutil.copyfile(work / f"{scene}-raw.h5", work / f"{scene}-cal.h5")
            truth = sorted({round(layer.depth_m, 2) for layer in Scene.load(scene).layers})
            for kind, calibration in (("raw", None), ("cal", cal)):
                path = work / f"{scene}-{kind}.h5"
                summary = decompose_file(path, calibration=calibration)
                dec = load_sweep(path).decomposition
                start = time.perf_counter()
                layers = layers_of(dec["depth"], dec["amplitude"], dec.get("depth_std"), dec.get("misfit"))
                assign_s = time.perf_counter() - start
                start = time.perf_counter()
                plot_file(path, work / "png")
                plot_s = time.perf_counter() - start
                rows.append({
                    "scene": scene, "calibrated": calibration is not None, "truth_m": truth,
                    "layers": [(layers.label(i), layers.pixels(i)) for i in range(layers.count)],
                    "left_out": int(layers.unassigned.sum()),
                    "paths": int(np.isfinite(dec["depth"]).sum()),
                    "assign_ratio": assign_s / summary.solve_time_s,
                    "plot_ratio": plot_s / summary.solve_time_s,
                })
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="40 x 30 pixels, 21 frequencies")
    parser.add_argument("--seed", type=int, default=5, help="emulator noise seed (default 5)")
    args = parser.parse_args()
    rows = measure(quick=args.quick, seed=args.seed)
    print(f"{'scene':<12} {'cal':<4} {'scene surfaces':<22} {'layers found (pixels)':<84} "
          f"{'left out':>9} {'assign/solve':>12} {'plot/solve':>10}")
    for row in rows:
        found = ", ".join(f"{label.split(': ')[1]} ({px})" for label, px in row["layers"]) or "none"
        truth = "/".join(f"{d:.2f}" for d in row["truth_m"])
        print(f"{row['scene']:<12} {'yes' if row['calibrated'] else 'no':<4} {truth:<22} {found:<84} "
              f"{row['left_out']:>5}/{row['paths']:<5} {row['assign_ratio']:>11.3f}x {row['plot_ratio']:>9.2f}x")


if __name__ == "__main__":
    main()

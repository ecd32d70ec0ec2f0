"""A Bluesky plan on the emulator: scan the sheet of the small-sheet scene and watch
the recovered first-layer depth follow it.

    pip install 'mpitof[bluesky]'
    python examples/bluesky_sheet_scan.py [--out DIR] [--points 5]

It calibrates the emulated board on its flat target (the same board serial number
serves every scene), then runs ``bp.scan([tof], sheet, 0.3, 1.3, N)``: each point
moves the sheet in the live emulated scene, takes one sweep into one HDF5 file,
decomposes it with the calibration, and puts the median depth of the nearest layer
in the event.  It prints one line per point and the files the documents point at.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import bluesky.plans as bp
from bluesky import RunEngine
from ophyd_async.core import init_devices

from mpitof.bluesky import DirectBackend, SceneMotor, SweepSettings, TofDetector
from mpitof.cli.main import main as mpitof

SMALL = "width=40&height=30&model=ideal"
FREQUENCIES = "8,16,24,32,40,48,56,64,72"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="directory for the files (default: a new temporary one)")
    parser.add_argument("--points", type=int, default=5, help="scan points from 0.3 to 1.3 m")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="mpitof-bluesky-"))
    out.mkdir(parents=True, exist_ok=True)

    calibration = out / "calibration.h5"
    if not calibration.exists():
        code = mpitof(["calibrate", "-d", "2.0", "--phase-steps", "0", "-f", FREQUENCIES,
                       "--device", f"emulator://flat?{SMALL}", "-o", str(calibration), "-q"])
        if code:
            raise SystemExit(code)

    RE = RunEngine()
    rows: list[tuple[float, float]] = []

    def show(name: str, doc: dict) -> None:
        if name == "event":
            rows.append((doc["data"]["sheet_distance_m"], doc["data"]["tof-first_layer_depth_m"]))
            print(f"sheet at {rows[-1][0]:.3f} m: first layer at {rows[-1][1]:.4f} m")
        elif name == "stream_resource" and doc["data_key"] == "tof-raw":
            print(f"  {doc['uri']}")

    backend = DirectBackend(f"emulator://small-sheet?{SMALL}", out / "sweeps")
    settings = SweepSettings(frequencies=FREQUENCIES, integration_time_us=2000.0, max_components=2,
                             calibration=calibration)
    with init_devices():
        tof = TofDetector(backend, settings)
        sheet = SceneMotor(backend, "sheet_distance_m")
    RE(bp.scan([tof], sheet, 0.3, 1.3, args.points), show)
    worst = max(abs(depth - position) for position, depth in rows)
    print(f"largest difference: {worst * 1000:.1f} mm over {len(rows)} points; files in {out}")
    backend.close()


if __name__ == "__main__":
    main()

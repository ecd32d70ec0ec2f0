"""A scripted sweep: capture the same frequencies at several integration times.

Each integration time gets its own sweep file; a progress hook prints one line per
frame, and the script reports how the phasor SNR grows with integration time.

    python examples/integration_series.py                       # the emulator
    python examples/integration_series.py --device usb://1209:0001 --out /data/series
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import mpitof


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="emulator://paper?seed=3")
    parser.add_argument("--frequencies", default="1:20")
    parser.add_argument("--times-ms", default="5,10,20,40", help="integration times, ms, comma-separated")
    parser.add_argument("--out", default="series", help="output directory")
    args = parser.parse_args()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def progress(event: mpitof.SweepProgress) -> None:
        f = event.frame
        print(f"  [{event.done:2d}/{event.total}] n={f.frequency_index:2d} "
              f"{f.frequency_hz / 1e6:8.4f} MHz  t={f.integration_time_us / 1000:g} ms  T={f.temperature_c:.2f} C")

    with mpitof.open_camera(args.device) as cam:
        print(f"board {cam.info.serial_number}, firmware {cam.info.firmware_version}")
        for t_ms in (float(t) for t in args.times_ms.split(",")):
            path = out / f"series-{t_ms:g}ms.h5"
            if path.exists():
                path.unlink()
            print(f"{t_ms:g} ms -> {path}")
            sweep = cam.sweep(frequencies=args.frequencies, integration_time_us=t_ms * 1000, path=path, progress=progress)
            z = sweep.phasors()
            # Signal: mean phasor magnitude; noise: spread between neighbouring pixels.
            signal = np.abs(z).mean()
            noise = np.abs(np.diff(z, axis=1)).std() / np.sqrt(2)
            print(f"  mean |z| = {signal:.0f} counts, SNR ~ {20 * np.log10(signal / noise):.1f} dB")
        print(f"driver counters: {cam.stats}")


if __name__ == "__main__":
    main()

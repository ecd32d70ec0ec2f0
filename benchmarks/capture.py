"""Where the time of a capture goes: emulator, driver + transport, HDF5, compression.

    python benchmarks/capture.py              # 77 frequencies, simulated clock, then real time
    python benchmarks/capture.py --no-realtime

Each stage is timed separately in the same run (best of --repeat), then the whole
pipeline end to end:

1. emulator: the sensor model synthesising 77 frames (no protocol);
2. driver + in-process link: ``Camera.frames`` over the emulated board, minus (1);
3. HDF5 without compression: writing 77 ready frames through ``SweepWriter``;
4. gzip + shuffle: the same with the default compression, minus (3);
5. end to end: ``run_sweep`` to a file, as ``mpitof capture`` does;
6. real time: the emulator on its real-time clock at 47 ms, against 77 x 47 ms.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import mpitof
from mpitof.capture.store import SweepWriter
from mpitof.capture.sweep import run_sweep
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel

URL = "emulator://paper?seed=1"


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frequencies", type=int, default=77)
    parser.add_argument("--integration-ms", type=float, default=47.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-realtime", action="store_true")
    args = parser.parse_args()
    indices = list(range(1, args.frequencies + 1))
    t_us = args.integration_ms * 1000
    tmp = Path(tempfile.mkdtemp(prefix="mpitof-bench-"))

    with mpitof.open_camera(URL) as cam:
        freqs = [cam.set_frequency(n) for n in indices]
        frames = list(cam.frames(indices, t_us))
    sensor = SensorModel(Scene.load("paper"), seed=1)
    t_emulator = best(lambda: [sensor.render(f, t_us, frequency_index=n) for n, f in zip(indices, freqs, strict=True)], args.repeat)

    def driver() -> None:
        with mpitof.open_camera(URL) as cam:
            for _ in cam.frames(indices, t_us):
                pass

    t_driver = best(driver, args.repeat)
    counter = [0]

    def write(level: int) -> None:
        counter[0] += 1
        path = tmp / f"w{level}-{counter[0]}.h5"
        w = SweepWriter.create(
            path, frequency_indices=indices, integration_time_us=t_us, height=120, width=160,
            source="emulator", device={}, config={}, compression_level=level,
        )
        for fr in frames:
            w.write_frame(fr)
        w.finish("complete")

    t_plain = best(lambda: write(0), args.repeat)
    t_gzip = best(lambda: write(4), args.repeat)
    size_plain = (tmp / "w0-1.h5").stat().st_size
    size_gzip = (tmp / f"w4-{args.repeat + 1}.h5").stat().st_size

    def end_to_end() -> None:
        counter[0] += 1
        with mpitof.open_camera(URL) as cam:
            run_sweep(cam, indices, t_us, path=tmp / f"e2e-{counter[0]}.h5")

    t_total = best(end_to_end, args.repeat)
    n = len(indices)
    mb = n * frames[0].buckets.nbytes / 1e6
    print(f"capture of {n} frames ({mb:.1f} MB raw), {args.integration_ms:g} ms integration, simulated clock; best of {args.repeat}")
    print(f"{'stage':34s} {'seconds':>8s} {'ms/frame':>9s} {'share':>6s}")
    rows = [
        ("emulator (sensor synthesis)", t_emulator),
        ("driver + in-process link", t_driver - t_emulator),
        ("HDF5 write, uncompressed", t_plain),
        ("gzip+shuffle compression", t_gzip - t_plain),
    ]
    for name, t in rows:
        print(f"{name:34s} {t:8.3f} {1000 * t / n:9.2f} {100 * t / t_total:5.0f}%")
    print(f"{'end to end (run_sweep to file)':34s} {t_total:8.3f} {1000 * t_total / n:9.2f}  100%")
    print(f"file size: {size_gzip / 1e6:.1f} MB gzip vs {size_plain / 1e6:.1f} MB uncompressed "
          f"(ratio {size_plain / size_gzip:.2f})")

    if not args.no_realtime:
        with mpitof.open_camera(URL + "&realtime=1") as cam:
            start = time.perf_counter()
            run_sweep(cam, indices, t_us, path=tmp / "realtime.h5")
            wall = time.perf_counter() - start
        ideal = n * t_us / 1e6
        print(f"real-time clock: {wall:.3f} s for {n} x {args.integration_ms:g} ms = {ideal:.3f} s "
              f"of exposure -> {100 * (wall / ideal - 1):+.1f}% over")


if __name__ == "__main__":
    main()

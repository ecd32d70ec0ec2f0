"""Read a 77-frequency sweep from the emulator over each transport; print the rates.

For each path (in-process, pty through pyserial, TCP through ``socket://``, the
pyusb backend) it captures frames n = 1..77 at 47 ms with a simulated board clock
(exposures cost no wall-clock time), and prints:

- frames/s and MB/s of frame data (4 x 120 x 160 x 2 bytes per frame);
- the board's time per frame: protocol handling plus sensor rendering, spent
  in-process or on the server thread;
- the driver's own time per frame: everything the camera does outside transport
  calls (packet decoding, CRC checks, reassembly, copying into arrays);
- the link's time per frame: the rest, moving the bytes;

beside the time the sensor model alone needs to synthesise the same frames.

Run::

    python benchmarks/transport.py            # all paths, 77 frames
    python benchmarks/transport.py --frames 20 --paths pty,usb
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpitof.constants import BUCKETS, SENSOR_HEIGHT, SENSOR_WIDTH  # noqa: E402
from mpitof.driver import Camera  # noqa: E402
from mpitof.driver.transports.base import Transport  # noqa: E402
from mpitof.driver.transports.inprocess import InProcessTransport  # noqa: E402
from mpitof.driver.transports.serial_port import SerialTransport  # noqa: E402
from mpitof.driver.transports.usb_bulk import UsbTransport  # noqa: E402
from mpitof.emulator import make_board  # noqa: E402
from mpitof.emulator.serve import PtyServer, TcpServer  # noqa: E402
from mpitof.emulator.usb_backend import PRODUCT_ID, VENDOR_ID, EmulatedUsbBackend  # noqa: E402

FRAME_BYTES = BUCKETS * SENSOR_HEIGHT * SENSOR_WIDTH * 2
INTEGRATION_US = 47_000.0
PATHS = ("inprocess", "pty", "tcp", "usb")


class TimedLink:
    """Pass-through in front of the board that adds up the time spent inside it."""

    def __init__(self, board):
        self._board = board
        self.seconds = 0.0

    def write(self, data):
        start = time.perf_counter()
        try:
            return self._board.write(data)
        finally:
            self.seconds += time.perf_counter() - start

    def read(self, max_bytes):
        start = time.perf_counter()
        try:
            return self._board.read(max_bytes)
        finally:
            self.seconds += time.perf_counter() - start

    def reset(self):
        return self._board.reset()

    def __getattr__(self, name):  # clock, serial_number, ...
        return getattr(self._board, name)


class TimedTransport(Transport):
    """Pass-through transport that adds up the time spent in its calls."""

    def __init__(self, inner: Transport):
        self._inner = inner
        self.url = inner.url
        self.seconds = 0.0

    def _timed(self, call, *args):
        start = time.perf_counter()
        try:
            return call(*args)
        finally:
            self.seconds += time.perf_counter() - start

    def write(self, data):
        return self._timed(self._inner.write, data)

    def read_exact(self, n, timeout_s):
        return self._timed(self._inner.read_exact, n, timeout_s)

    def discard_input(self):
        return self._timed(self._inner.discard_input)

    def reconnect(self):
        return self._timed(self._inner.reconnect)

    def close(self):
        self._inner.close()


def open_path(path: str, link: TimedLink) -> Transport:
    if path == "inprocess":
        return InProcessTransport(link, url="emulator://paper")
    if path == "usb":
        backend = EmulatedUsbBackend(link, serial_number=link.serial_number)
        return UsbTransport(VENDOR_ID, PRODUCT_ID, backend=backend, url="emulator+usb://paper")
    server = PtyServer(link) if path == "pty" else TcpServer(link)
    port = server.path if path == "pty" else server.url
    return SerialTransport(port, url=f"emulator+{path}://paper", on_close=[server.close])


def render_time(seed: int, indices: list[int]) -> float:
    """Seconds the sensor model needs to synthesise the frames by itself."""
    sensor = make_board("paper", {"seed": str(seed)}).sensor
    f0 = 0.7937e6
    start = time.perf_counter()
    for n in indices:
        sensor.render(n * f0, INTEGRATION_US, frequency_index=n, exposure_number=0)
    return time.perf_counter() - start


def run_path(path: str, seed: int, indices: list[int]) -> dict[str, float]:
    link = TimedLink(make_board("paper", {"seed": str(seed)}))
    transport = TimedTransport(open_path(path, link))
    with Camera(transport) as camera:
        camera.set_integration_time(INTEGRATION_US)
        link.seconds = transport.seconds = 0.0
        start = time.perf_counter()
        count = sum(1 for _ in camera.frames(indices, INTEGRATION_US))
        total = time.perf_counter() - start
        stats = camera.stats
    assert count == len(indices) and stats.dropped_frames == 0 and stats.retries == 0, stats
    return {
        "total_s": total,
        "driver_s": total - transport.seconds,
        "board_s": link.seconds,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=77, help="frames per path, 1..77 (default 77)")
    parser.add_argument("--paths", default=",".join(PATHS), help=f"comma list of {', '.join(PATHS)}")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=3,
                        help="runs per path; the fastest is shown (the machine is shared)")
    args = parser.parse_args(argv)
    if not 1 <= args.frames <= 77:
        parser.error("--frames must be in 1..77")
    paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    unknown = sorted(set(paths) - set(PATHS))
    if unknown:
        parser.error(f"unknown path(s) {unknown}; choose from {', '.join(PATHS)}")
    indices = list(range(1, args.frames + 1))
    frames = len(indices)
    megabytes = frames * FRAME_BYTES / 1e6

    repeat = max(1, args.repeat)
    # Interleave the runs, so that load from other programs hits every row alike.
    best: dict[str, dict[str, float]] = {}
    render_s = float("inf")
    for _ in range(repeat):
        render_s = min(render_s, render_time(args.seed, indices))
        for path in paths:
            run = run_path(path, args.seed, indices)
            if path not in best or run["total_s"] < best[path]["total_s"]:
                best[path] = run
    print(f"{frames} frames of {FRAME_BYTES} bytes ({megabytes:.1f} MB) at {INTEGRATION_US:g} us, "
          f"simulated board clock; fastest of {repeat} runs")
    print(f"sensor render alone: {1e3 * render_s / frames:.1f} ms/frame")
    print()
    header = (f"{'path':<10} {'frames/s':>9} {'MB/s':>7} {'total ms/fr':>12} "
              f"{'board ms/fr':>12} {'driver ms/fr':>13} {'link ms/fr':>11}")
    print(header)
    print("-" * len(header))
    for path in paths:
        r = best[path]
        print(f"{path:<10} {frames / r['total_s']:>9.1f} {megabytes / r['total_s']:>7.1f} "
              f"{1e3 * r['total_s'] / frames:>12.1f} {1e3 * r['board_s'] / frames:>12.1f} "
              f"{1e3 * r['driver_s'] / frames:>13.2f} "
              f"{1e3 * (r['total_s'] - r['driver_s'] - r['board_s']) / frames:>11.2f}")
    print()
    print("board ms/fr: time inside the emulated board (protocol + sensor render); on the pty and")
    print("  TCP paths it runs on the server thread, which shares the GIL with the host side;")
    print("driver ms/fr: the camera's own work outside transport calls (decode, CRC, copy);")
    print("link ms/fr: the rest, i.e. moving the bytes (pyserial, pty, socket, pyusb, threads).")
    return 0


if __name__ == "__main__":
    sys.exit(main())

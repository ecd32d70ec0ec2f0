"""4 vs 8 buckets on the emulator: bytes per frame, capture time, noise, in one run.

For each bucket count it captures the same sweep on ``emulator://flat`` and prints:

- the frame's data bytes and the bytes on the wire per frame (both directions:
  TRIGGER, STATUS, READ_FRAME_HEADER and every READ_CHUNK with their replies);
- the board time per frame with a simulated clock (the exposure: N / 4
  integration times) and the host's wall time per frame for the same sweep;
- the wall time per frame with a real-time board clock (``realtime=1``);
- the phasor's noise (``estimate_noise_sigma``) relative to its amplitude, beside
  4 buckets at twice the integration time (the same exposure as 8 buckets).

Ratios are of the same run.  Run::

    python benchmarks/buckets.py                 # 20 frequencies, 20 ms
    python benchmarks/buckets.py --frames 10 --integration-ms 10
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from mpitof.capture.sweep import run_sweep  # noqa: E402
from mpitof.driver import Camera  # noqa: E402
from mpitof.driver.transports.inprocess import InProcessTransport  # noqa: E402
from mpitof.emulator import make_board  # noqa: E402
from mpitof.solver import estimate_noise_sigma  # noqa: E402


class CountingLink:
    """A board with a byte count on each direction (the in-process transport's peer)."""

    def __init__(self, board) -> None:  # noqa: ANN001 - a Board
        self.board = board
        self.clock = board.clock
        self.written = 0
        self.read_bytes = 0

    def write(self, data: bytes) -> None:
        self.written += len(data)
        self.board.write(data)

    def read(self, max_bytes: int) -> bytes:
        out = self.board.read(max_bytes)
        self.read_bytes += len(out)
        return out

    def reset(self) -> None:
        self.board.reset()


def simulated(buckets: int, indices: list[int], t_us: float) -> dict[str, float]:
    board = make_board("flat", {"seed": "7", "correlation": "square"})
    link = CountingLink(board)
    with Camera(InProcessTransport(link, url="emulator://flat")) as cam:
        cam.set_buckets(buckets)
        cam.set_integration_time(t_us)
        before = (link.written, link.read_bytes, board.uptime_s())
        start = time.perf_counter()
        sweep = run_sweep(cam, indices, t_us, buckets=buckets)
        wall = time.perf_counter() - start
    frames = len(indices)
    sigma = float(np.median(estimate_noise_sigma(sweep.raw)))
    amplitude = float(np.median(np.abs(sweep.phasors())))
    return {
        "data_bytes": float(sweep.raw[0].nbytes),
        "wire_bytes": (link.written - before[0] + link.read_bytes - before[1]) / frames,
        "board_s": (board.uptime_s() - before[2]) / frames,
        "wall_s": wall / frames,
        "noise": sigma / amplitude,
    }


def realtime(buckets: int, indices: list[int], t_us: float) -> float:
    board = make_board("flat", {"seed": "7", "realtime": "1"})
    with Camera(InProcessTransport(board, url="emulator://flat?realtime=1")) as cam:
        cam.set_buckets(buckets)
        list(cam.frames(indices[:1], t_us))  # warm up
        start = time.perf_counter()
        list(cam.frames(indices, t_us))
        return (time.perf_counter() - start) / len(indices)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frequencies n = 1..FRAMES (default 20)")
    parser.add_argument("--integration-ms", type=float, default=20.0, help="integration time (default 20 ms; 2T must not saturate)")
    parser.add_argument("--realtime-frames", type=int, default=5, help="frames with a real-time clock (default 5)")
    args = parser.parse_args()
    indices = list(range(1, args.frames + 1))
    t_us = args.integration_ms * 1000.0
    rows = {f"{n} buckets": simulated(n, indices, t_us) for n in (4, 8)}
    rows["4 buckets, 2T"] = simulated(4, indices, 2 * t_us)
    live = {n: realtime(n, indices[: args.realtime_frames], t_us) for n in (4, 8)}
    print(f"emulator://flat, square correlation, {len(indices)} frequencies, T = {args.integration_ms:g} ms")
    print(f"{'':16} {'data B':>8} {'wire B':>9} {'board s':>8} {'host s':>8} {'sigma/|z|':>10}")
    for name, r in rows.items():
        print(
            f"{name:16} {r['data_bytes']:8.0f} {r['wire_bytes']:9.0f} {r['board_s']:8.4f} "
            f"{r['wall_s']:8.4f} {r['noise']:10.5f}"
        )
    four, eight = rows["4 buckets"], rows["8 buckets"]
    print(
        f"8/4 ratios: data {eight['data_bytes'] / four['data_bytes']:.3f}, wire {eight['wire_bytes'] / four['wire_bytes']:.3f}, "
        f"board time {eight['board_s'] / four['board_s']:.3f}, host time {eight['wall_s'] / four['wall_s']:.3f}, "
        f"noise/amplitude {eight['noise'] / four['noise']:.3f} (4 buckets at 2T: "
        f"{rows['4 buckets, 2T']['noise'] / four['noise']:.3f})"
    )
    print(
        f"real-time clock, {args.realtime_frames} frames: {live[4]:.4f} s/frame (4), {live[8]:.4f} s/frame (8), "
        f"ratio {live[8] / live[4]:.3f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A quarter-area readout window against the whole sensor: bytes, disk and solve time.

    python benchmarks/roi.py [--url emulator+tcp://paper?seed=1] [--frequencies 77] [--repeat 3]

Captures the same sweep twice in one run over a real transport (the emulated board
behind a TCP socket by default; ``emulator+usb://...`` goes through pyusb), once of
the whole 160 x 120 sensor and once through the 80 x 60 window ``40:120,30:90``
(protocol 1.2's readout window, ``Camera.set_roi``), each into a sweep file, and
prints for both and their ratio:

* **bytes over the transport:** what the driver sent and received
  (``Camera.stats.bytes_sent + bytes_received``: every packet, requests,
  headers and CRCs included);
* **bytes on disk:** the sweep file's size (gzip-compressed raw, as
  ``mpitof capture`` writes it);
* **solve time:** ``decompose_sweep`` of the file (K = 3, noise from the raw
  counts), the best of ``--repeat`` interleaved runs.

Goal: at most 0.3x each.  :func:`measure` returns the figures as a dict, for
other benchmarks to call.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import mpitof
from mpitof.capture.decompose import decompose_sweep
from mpitof.capture.sweep import run_sweep

#: The quarter-area window of the 160 x 120 sensor, (x0, x1, y0, y1).
QUARTER = (40, 120, 30, 90)
#: The goal for every ratio, window over whole sensor.
GOAL = 0.3
T_US = 47_000.0


def measure(
    url: str = "emulator+tcp://paper?seed=1",
    frequencies: str = "77",
    *,
    roi: tuple[int, int, int, int] = QUARTER,
    repeat: int = 3,
    max_components: int = 3,
    directory: str | Path | None = None,
) -> dict[str, Any]:
    """Capture and solve the same sweep of the whole sensor and of ``roi``.

    Parameters
    ----------
    url : str
        The device (a real transport to the emulated board by default).
    frequencies : str
        The sweep's frequency plan (``mpitof capture -f``).
    roi : (int, int, int, int)
        The window, ``(x0, x1, y0, y1)``.
    repeat : int
        Solves of each file, interleaved; the best time counts.
    max_components : int
        K of the solves.
    directory : path-like, optional
        Where the two sweep files go (default: a temporary directory, removed).

    Returns
    -------
    dict
        ``full`` and ``window``, each with ``pixels``, ``frames``, ``bytes_sent``,
        ``bytes_received``, ``transport_bytes``, ``disk_bytes``, ``solve_s`` and
        ``capture_s`` (wall time of the capture); ``ratio`` with
        ``transport_bytes``, ``disk_bytes`` and ``solve_s`` (window over full);
        ``roi``, ``url``, ``frequencies`` and ``goal``.
    """
    with tempfile.TemporaryDirectory() as scratch:
        where = Path(directory) if directory is not None else Path(scratch)
        where.mkdir(parents=True, exist_ok=True)
        runs: dict[str, dict[str, Any]] = {}
        sweeps = {}
        for name, window in (("full", None), ("window", roi)):
            path = where / f"roi-{name}.h5"
            path.unlink(missing_ok=True)
            with mpitof.open_camera(url) as cam:
                from mpitof.config import parse_frequencies

                indices = parse_frequencies(frequencies, max_index=int(cam.info.max_frequency_index))
                cam.set_roi(window)
                before = cam.stats
                start = time.perf_counter()
                run_sweep(cam, indices, T_US, path=path)
                capture_s = time.perf_counter() - start
                after = cam.stats
                pixels = cam.info.width * cam.info.height if window is None else (
                    (window[1] - window[0]) * (window[3] - window[2])
                )
            sent = after.bytes_sent - before.bytes_sent
            received = after.bytes_received - before.bytes_received
            runs[name] = {
                "pixels": int(pixels),
                "frames": len(indices),
                "bytes_sent": int(sent),
                "bytes_received": int(received),
                "transport_bytes": int(sent + received),
                "disk_bytes": int(path.stat().st_size),
                "capture_s": capture_s,
                "solve_s": float("inf"),
            }
            sweeps[name] = mpitof.load_sweep(path)
        for _ in range(max(1, int(repeat))):
            for name, sweep in sweeps.items():
                _, seconds = decompose_sweep(sweep, max_components=max_components)
                runs[name]["solve_s"] = min(runs[name]["solve_s"], seconds)
    full, part = runs["full"], runs["window"]
    ratio = {key: part[key] / full[key] for key in ("transport_bytes", "disk_bytes", "solve_s")}
    return {
        "full": full, "window": part, "ratio": ratio, "roi": tuple(roi), "url": url,
        "frequencies": frequencies, "goal": GOAL,
    }


def table(figures: dict[str, Any]) -> list[str]:
    """The figures of :func:`measure` as the lines of a table."""
    full, part, ratio = figures["full"], figures["window"], figures["ratio"]
    x0, x1, y0, y1 = figures["roi"]
    lines = [
        f"readout window x {x0}:{x1}, y {y0}:{y1} ({part['pixels']} pixels) against the whole sensor "
        f"({full['pixels']} pixels); {full['frames']} frames at {T_US / 1000:g} ms over {figures['url']}",
        f"{'':<24}{'whole sensor':>16}{'window':>16}{'ratio':>10}{'goal':>8}",
    ]
    rows = (
        ("bytes over the link", "transport_bytes", "{:,}"),
        ("bytes on disk", "disk_bytes", "{:,}"),
        ("solve time, s", "solve_s", "{:.3f}"),
    )
    for label, key, form in rows:
        verdict = "ok" if ratio[key] <= figures["goal"] else "MISSED"
        lines.append(
            f"{label:<24}{form.format(full[key]):>16}{form.format(part[key]):>16}"
            f"{ratio[key]:>9.3f}x{'<= ' + format(figures['goal'], 'g'):>8}  {verdict}"
        )
    lines.append(  # simulated exposures: what is left is rendering and the link, on a shared machine
        f"{'capture wall time, s':<24}{full['capture_s']:>16.2f}{part['capture_s']:>16.2f}"
        f"{part['capture_s'] / full['capture_s']:>9.3f}x  (no goal)"
    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="emulator+tcp://paper?seed=1", help="device URL (a real transport)")
    parser.add_argument("--frequencies", "-f", default="77", help="frequency plan (default 77)")
    parser.add_argument("--repeat", type=int, default=3, help="interleaved solves of each file; the best counts")
    args = parser.parse_args()
    for line in table(measure(args.url, args.frequencies, repeat=args.repeat)):
        print(line)


if __name__ == "__main__":
    main()

"""The viewer's figures: frame delay from the daemon to the page, bytes per frame, and
the sweep's wall time with and without a page attached.

    python benchmarks/viewer.py [--url emulator://paper?seed=1&realtime=1] [--repeat 3] [--quick] [--clicks]

Starts a capture daemon (solver off, so that only the capture is timed) and an
``mpitof view`` front on it, and a headless Chromium (Debian's ``chromium``, driven
by Playwright).  Then, ``--repeat`` times and interleaved (A B B A ...), one 77-frame sweep with no
page open and one with the page attached.  For the latter the page records, for
every frame, ``Date.now()`` once it has drawn it minus the daemon's stamp taken when
the frame reached the capture thread's progress callback (one clock: same machine),
and the size of the event's data.  Printed:

* **delay daemon -> page**, median and p95 over every frame of the attached sweeps;
* **bytes per frame**: the event's ``data`` (JSON with the 8-bit amplitude and
  phase images in base64), and the whole SSE event;
* **sweep wall time** (the daemon's ``capture_time_s``), median of each kind, and
  their ratio (goal: within 5 %).

The emulated board runs in real time (``realtime=1``: a 47 ms exposure takes 47 ms,
as on the camera), so the sweep's pace is the board's and not how much CPU the
simulation gets on a shared machine.  ``--quick``: a 32 x 24 sensor and one repeat.

Then the cost of the decomposition view and the pixel inspector on one solved file
(the whole sensor, 77 frequencies, K = 3; 32 x 24 with ``--quick``), in this
process, as the daemon's and ``mpitof view FILE.h5``'s routes compute them (the
payload and its JSON): the **first click** (the page opens: the layer payload,
then one pixel, from a cold cache) against a **second click** (another pixel,
and the layer payload again, as "Show" asks for it), median over ``--rounds``,
and their ratio.  ``--clicks``: this part alone.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: The sweep wall times with and without a page may differ by at most this share.
GOAL = 0.05
FREQUENCIES = "1:77"
T_US = 47_000.0


def _config(directory: Path, url: str) -> Path:
    path = directory / "daemon.toml"
    path.write_text(
        "\n".join(
            [
                "[device]", f'url = "{url}"',
                "[sweep]", f'frequencies = "{FREQUENCIES}"', f"integration_time_us = {T_US}",
                "[solver]", "enabled = false",
                "[daemon]", f'socket_directory = "{directory / "run"}"', f'lock_directory = "{directory / "lock"}"',
                f'data_root = "{directory / "data"}"',
            ]
        )
        + "\n"
    )
    return path


def _wait_socket(path: Path, proc: subprocess.Popen, log: Path) -> None:
    from mpitof.daemon.client import probe_socket

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the daemon exited: {log.read_text()[-2000:]}")
        if path.is_socket() and probe_socket(path) == "accepting":
            return
        time.sleep(0.05)
    raise SystemExit("the daemon did not come up")


def _cpu_s(pid: int) -> float:
    """CPU time (user + system, every thread) of process ``pid`` so far, seconds."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _sweep(client: Any) -> dict[str, Any]:
    job = client.submit({"frequencies": FREQUENCIES, "integration_time_us": T_US, "solve": False})
    while True:
        info = client.sweep(job["id"])
        if info["state"] in ("done", "cancelled", "failed", "interrupted"):
            if info["state"] != "done":
                raise SystemExit(f"sweep {job['id']} ended {info['state']}: {info.get('error')}")
            return info["runs"][-1]
        time.sleep(0.05)


def measure(url: str, *, repeat: int = 3) -> dict[str, Any]:
    """Run the interleaved sweeps and return the figures (see the module docstring)."""
    from playwright.sync_api import sync_playwright

    from mpitof.daemon.client import DaemonClient

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("no chromium on PATH: apt-get install chromium")
    directory = Path(tempfile.mkdtemp(prefix="mpvb-", dir="/tmp"))
    procs: list[subprocess.Popen] = []
    try:
        config = _config(directory, url)
        log = directory / "daemon.log"
        with log.open("ab") as err:
            daemon = subprocess.Popen(
                [sys.executable, "-m", "mpitof", "daemon", "--config", str(config)],
                cwd=directory, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
            )
        procs.append(daemon)
        socket = directory / "run" / "mpitof.sock"
        _wait_socket(socket, daemon, log)
        front = subprocess.Popen(
            [sys.executable, "-m", "mpitof", "view", "--socket", str(socket)],
            cwd=directory, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )
        procs.append(front)
        assert front.stdout is not None
        page_url = front.stdout.readline().split()[1]
        without: list[float] = []
        attached: list[float] = []
        cpu: dict[bool, list[float]] = {False: [], True: []}
        frames: list[dict[str, Any]] = []
        with DaemonClient(socket, timeout_s=30) as client, sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
            _sweep(client)  # warm-up: the camera is opened, the first file written
            # A B B A ...: a drift of the machine's load over the run falls on both kinds alike.
            order = [kind for i in range(max(1, repeat)) for kind in ((0, 1) if i % 2 == 0 else (1, 0))]
            for with_page in order:
                if not with_page:
                    before = _cpu_s(daemon.pid)
                    without.append(float(_sweep(client)["capture_time_s"]))
                    cpu[False].append(_cpu_s(daemon.pid) - before)
                    continue
                page = browser.new_page()
                page.goto(page_url)
                page.wait_for_function("document.getElementById('connection').textContent === 'live'")
                before = _cpu_s(daemon.pid)
                run = _sweep(client)
                cpu[True].append(_cpu_s(daemon.pid) - before)
                page.wait_for_function(f"window.mpitofViewer.frames.length >= {run['frames_done']}", timeout=60_000)
                attached.append(float(run["capture_time_s"]))
                frames.extend(page.evaluate("window.mpitofViewer.frames"))
                page.close()
            browser.close()
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
        shutil.rmtree(directory, ignore_errors=True)
    delays = sorted(f["delay_ms"] for f in frames)
    data_bytes = statistics.median(f["bytes"] for f in frames)
    # The SSE framing around the data line: "id: N\nevent: frame\ndata: " and "\n\n".
    event_bytes = data_bytes + len("id: 1000\nevent: frame\ndata: \n\n")
    without_s, attached_s = statistics.median(without), statistics.median(attached)
    return {
        "url": url,
        "frames": len(frames),
        "delay_ms_median": statistics.median(delays),
        "delay_ms_p95": delays[min(len(delays) - 1, round(0.95 * (len(delays) - 1)))],
        "delay_ms_max": delays[-1],
        "data_bytes": data_bytes,
        "event_bytes": event_bytes,
        "without_s": without_s,
        "attached_s": attached_s,
        "without_all": without,
        "attached_all": attached,
        "ratio": attached_s / without_s,
        "cpu_without_s": statistics.median(cpu[False]),
        "cpu_attached_s": statistics.median(cpu[True]),
    }


def measure_clicks(url: str, *, rounds: int = 5) -> dict[str, Any]:
    """Capture and solve one file, then time first and second clicks on it (module docstring)."""
    import json

    import mpitof
    from mpitof.capture.decompose import decompose_file
    from mpitof.capture.sweep import run_sweep
    from mpitof.viewer import data

    directory = Path(tempfile.mkdtemp(prefix="mpvc-", dir="/tmp"))
    try:
        path = directory / "sweep.h5"
        with mpitof.open_camera(url.replace("realtime=1", "realtime=0")) as camera:
            run_sweep(camera, list(range(1, 78)), T_US, path=path)
        decompose_file(path, max_components=3)
        layers = data.layers_payload(path)
        width, height = layers["width"], layers["height"]
        pixels = [(int(width * (k + 1) / (2 * rounds + 2)), int(height * (k + 1) / (2 * rounds + 2)))
                  for k in range(2 * rounds)]

        def click(x: int, y: int, *, with_layers: bool) -> float:
            start = time.perf_counter()
            if with_layers:
                json.dumps(data.layers_payload(path))
            json.dumps(data.pixel_payload(path, x, y))
            return time.perf_counter() - start

        first, second_pixel, second_layers = [], [], []
        for k in range(rounds):
            data.clear_cache()
            first.append(click(*pixels[2 * k], with_layers=True))
            second_pixel.append(click(*pixels[2 * k + 1], with_layers=False))
            start = time.perf_counter()
            json.dumps(data.layers_payload(path))
            second_layers.append(time.perf_counter() - start)
        size = path.stat().st_size
    finally:
        data.clear_cache()
        shutil.rmtree(directory, ignore_errors=True)
    first_s, pixel_s, layers_s = (statistics.median(v) for v in (first, second_pixel, second_layers))
    return {
        "url": url, "width": width, "height": height, "rounds": rounds, "file_bytes": size,
        "first_s": first_s, "second_pixel_s": pixel_s, "second_layers_s": layers_s,
        "pixel_ratio": pixel_s / first_s, "layers_ratio": layers_s / first_s,
    }


def clicks_table(f: dict[str, Any]) -> list[str]:
    """The figures of :func:`measure_clicks` as the lines of a table."""
    return [
        f"clicks on one solved {f['width']}x{f['height']} file, 77 frequencies, K = 3 "
        f"({f['file_bytes'] / 1e6:.1f} MB), median of {f['rounds']} rounds",
        f"{'':<44}{'ms':>10}{'vs first':>10}",
        f"{'first click (layer payload + a pixel, cold)':<44}{1000 * f['first_s']:>10.2f}{1.0:>9.3f}x",
        f"{'second click (another pixel)':<44}{1000 * f['second_pixel_s']:>10.2f}{f['pixel_ratio']:>9.4f}x",
        f"{'layer payload again (Show)':<44}{1000 * f['second_layers_s']:>10.2f}{f['layers_ratio']:>9.4f}x",
    ]


def table(f: dict[str, Any]) -> list[str]:
    """The figures of :func:`measure` as the lines of a table."""
    verdict = "ok" if abs(f["ratio"] - 1.0) <= GOAL else "MISSED"
    return [
        f"viewer on {f['url']}: {len(f['attached_all'])} sweeps of 77 frames at {T_US / 1000:g} ms with a "
        f"page attached, interleaved with as many without",
        f"{'delay daemon -> page, ms':<34}{'median':>10}{'p95':>10}{'max':>10}",
        f"{'':<34}{f['delay_ms_median']:>10.1f}{f['delay_ms_p95']:>10.1f}{f['delay_ms_max']:>10.1f}"
        f"   over {f['frames']} frames",
        f"{'bytes per frame':<34}{f['data_bytes']:>10,.0f} data{f['event_bytes']:>10,.0f} SSE event",
        f"{'sweep wall time, s':<34}{'without':>10}{'attached':>10}{'ratio':>10}{'goal':>8}",
        f"{'':<34}{f['without_s']:>10.3f}{f['attached_s']:>10.3f}{f['ratio']:>9.3f}x"
        f"{'1 ± ' + format(GOAL, 'g'):>8}  {verdict}",
        "  each: without " + ", ".join(f"{v:.3f}" for v in f["without_all"])
        + "; attached " + ", ".join(f"{v:.3f}" for v in f["attached_all"]),
        f"{'daemon CPU per sweep, s':<34}{f['cpu_without_s']:>10.3f}{f['cpu_attached_s']:>10.3f}"
        f"{f['cpu_attached_s'] / f['cpu_without_s']:>9.3f}x  (the daemon's own cost of the stream; no goal)",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default=None, help="device URL (default: the emulated board, whole sensor)")
    parser.add_argument("--repeat", type=int, default=None, help="sweeps of each kind, interleaved (default 3; --quick 1)")
    parser.add_argument("--quick", action="store_true", help="a 32x24 sensor and one repeat")
    parser.add_argument("--clicks", action="store_true", help="only the first and second clicks on a solved file")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of first and second clicks (default 5)")
    args = parser.parse_args()
    url = args.url or (
        "emulator://paper?width=32&height=24&seed=1&realtime=1" if args.quick else "emulator://paper?seed=1&realtime=1"
    )
    repeat = args.repeat if args.repeat is not None else (1 if args.quick else 3)
    if not args.clicks:
        for line in table(measure(url, repeat=repeat)):
            print(line)
    for line in clicks_table(measure_clicks(url, rounds=max(1, args.rounds))):
        print(line)


if __name__ == "__main__":
    main()

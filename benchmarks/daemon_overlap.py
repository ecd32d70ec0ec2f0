"""Capture and decomposition overlap in the daemon.

Starts a real ``mpitof daemon`` on the real-time emulator (a 47 ms exposure takes
47 ms), submits one plan of N sweeps, and measures the wall time until the last
sweep is decomposed.  With the solver in its own process, N sweeps should take
about N x (capture time) plus one decomposition, not N x (capture + solve).

    python benchmarks/daemon_overlap.py                    # 4 sweeps of 77 frequencies, 47 ms, K=3
    python benchmarks/daemon_overlap.py --sweeps 3 --baseline   # also time 3 direct captures in a row

Prints the figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mpitof.daemon.client import DaemonClient, probe_socket  # noqa: E402


def write_config(directory: Path, args: argparse.Namespace) -> Path:
    config = directory / "daemon.toml"
    config.write_text(
        f"""[device]
url = "emulator://paper?seed=1&realtime=1"
[sweep]
frequencies = "{args.frequencies}"
integration_time_us = {args.integration_time_ms * 1000.0}
[solver]
enabled = true
max_components = {args.max_components}
[daemon]
socket_directory = "{directory / 'run'}"
data_root = "{directory / 'data'}"
"""
    )
    return config


def environment() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MPITOF_")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


def start(directory: Path, config: Path) -> subprocess.Popen:
    log = (directory / "daemon.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpitof", "daemon", "--config", str(config)],
        cwd=directory, env=environment(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
    )
    sock = directory / "run" / "mpitof.sock"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"daemon exited: {(directory / 'daemon.log').read_text()}")
        if sock.is_socket() and probe_socket(sock) == "accepting":
            with DaemonClient(sock) as client:
                status = client.status()
                if status["solver"]["worker_pid"] and status["device"]["connected"]:
                    time.sleep(2.0)  # let the worker finish importing the solver
                    return proc
        time.sleep(0.1)
    proc.kill()
    raise SystemExit("the daemon did not come up")


def run_daemon(directory: Path, args: argparse.Namespace) -> dict:
    config = write_config(directory, args)
    proc = start(directory, config)
    sock = directory / "run" / "mpitof.sock"
    try:
        with DaemonClient(sock, timeout_s=30) as client:
            t0 = time.perf_counter()
            job = client.submit({"repeat": args.sweeps, "output": "overlap/"})
            while True:
                job = client.sweep(job["id"])
                runs = job["runs"]
                if job["state"] == "done" and all(r["solve"]["state"] in ("done", "failed") for r in runs):
                    break
                time.sleep(0.05)
            total = time.perf_counter() - t0
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    return {
        "total_s": total,
        "capture_s": [r["capture_time_s"] for r in runs],
        "solve_s": [r["solve"]["time_s"] for r in runs],
        "solves_failed": sum(r["solve"]["state"] != "done" for r in runs),
    }


def run_baseline(directory: Path, args: argparse.Namespace) -> float:
    """N direct captures, each decomposed before the next starts (what the CLI alone does)."""
    out = directory / "baseline"
    out.mkdir()
    t0 = time.perf_counter()
    for i in range(args.sweeps):
        subprocess.run(
            [
                sys.executable, "-m", "mpitof", "capture", "--no-daemon", "-q",
                "--device", "emulator://paper?seed=1&realtime=1", "-f", args.frequencies,
                "-t", f"{args.integration_time_ms}ms", "--max-components", str(args.max_components),
                "-o", str(out / f"b{i}.h5"),
            ],
            env=environment(), check=True, capture_output=True, cwd=directory,
        )
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sweeps", type=int, default=4, help="sweeps in the plan (default 4)")
    parser.add_argument("--frequencies", default="77", help="frequency spec (default 77)")
    parser.add_argument("--integration-time-ms", type=float, default=47.0, help="integration time, ms (default 47)")
    parser.add_argument("--max-components", type=int, default=3, help="K (default 3)")
    parser.add_argument("--baseline", action="store_true", help="also time N direct captures in a row")
    args = parser.parse_args()
    directory = Path(tempfile.mkdtemp(prefix="mpd-bench-", dir="/tmp"))
    try:
        result = run_daemon(directory, args)
        baseline = run_baseline(directory, args) if args.baseline else None
    finally:
        shutil.rmtree(directory, ignore_errors=True)
    capture = statistics.mean(result["capture_s"])
    solve = statistics.mean(result["solve_s"])
    n = args.sweeps
    print(f"daemon overlap: {n} sweeps of {args.frequencies} frequencies at {args.integration_time_ms:g} ms, "
          f"K={args.max_components}, real-time emulator")
    print(f"  capture per sweep    {capture:7.2f} s   (each: {', '.join(f'{c:.2f}' for c in result['capture_s'])})")
    print(f"  solve per sweep      {solve:7.2f} s   (in the worker; each: {', '.join(f'{s:.2f}' for s in result['solve_s'])})")
    print(f"  N x capture          {n * capture:7.2f} s")
    print(f"  N x (capture+solve)  {n * (capture + solve):7.2f} s")
    print(f"  measured, submit to last decomposition {result['total_s']:7.2f} s "
          f"(= N x capture + {result['total_s'] - n * capture:.2f} s)")
    if baseline is not None:
        print(f"  baseline: {n} x 'mpitof capture --no-daemon' in a row {baseline:7.2f} s")
    print(json.dumps({"sweeps": n, "capture_s": capture, "solve_s": solve, "total_s": result["total_s"],
                      "baseline_s": baseline, "solves_failed": result["solves_failed"]}))


if __name__ == "__main__":
    main()

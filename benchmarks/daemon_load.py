"""Load on the daemon's socket while sweeps run.

Starts a real ``mpitof daemon`` (real-time emulator, short sweeps, solver on) and
runs N concurrent clients for S seconds; each loops over ``GET /v1/status``,
``GET /v1/sweeps/{id}`` of its last sweep and, now and then, ``POST /v1/sweeps``.
Then it waits for every accepted sweep to finish and checks that each one produced
exactly one complete file: none lost, none duplicated.  The daemon's resident memory
is sampled all along.

    python benchmarks/daemon_load.py                 # 20 clients, 60 s
    python benchmarks/daemon_load.py --seconds 10    # a quick run

Prints latency percentiles, request counts, failures (any answer other than 2xx
or the documented 429 queue_full), sweeps lost or duplicated, and RSS at start
and end.  Asserts nothing.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from daemon_overlap import start  # noqa: E402

from mpitof.capture.sweep import load_sweep  # noqa: E402
from mpitof.daemon.client import DaemonClient  # noqa: E402


def rss_mb(pid: int) -> float:
    """Resident set size of a process, MiB (from /proc)."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


class Client(threading.Thread):
    """One client: status polls, progress polls, and a submission now and then."""

    def __init__(self, number: int, sock: Path, until: float, submit_share: float):
        super().__init__(daemon=True)
        self.number = number
        self.until = until
        self.submit_share = submit_share
        self.http = httpx.Client(transport=httpx.HTTPTransport(uds=str(sock)), base_url="http://localhost", timeout=30)
        self.latency: dict[str, list[float]] = collections.defaultdict(list)
        self.codes: collections.Counter[tuple[str, int]] = collections.Counter()
        self.failures: list[str] = []
        self.accepted: dict[int, str] = {}
        self.rng = random.Random(number)

    def call(self, kind: str, method: str, url: str, **kwargs) -> httpx.Response | None:
        start = time.perf_counter()
        try:
            response = self.http.request(method, url, **kwargs)
        except httpx.HTTPError as exc:
            self.failures.append(f"{kind}: {type(exc).__name__}: {exc}")
            return None
        self.latency[kind].append(time.perf_counter() - start)
        self.codes[(kind, response.status_code)] += 1
        if response.status_code >= 400:
            code = response.json().get("error", {}).get("code") if response.headers.get("content-type", "").startswith("application/json") else None
            if not (response.status_code == 429 and code == "queue_full"):
                self.failures.append(f"{kind}: {response.status_code} {response.text[:200]}")
        return response

    def run(self) -> None:
        seq = 0
        last: int | None = None
        while time.monotonic() < self.until:
            roll = self.rng.random()
            if roll < self.submit_share:
                seq += 1
                label = f"c{self.number}-{seq}"
                response = self.call("submit", "POST", "/v1/sweeps", json={"label": label})
                if response is not None and response.status_code == 202:
                    job = response.json()
                    self.accepted[job["id"]] = label
                    last = job["id"]
            elif roll < 0.5 and last is not None:
                self.call("sweep", "GET", f"/v1/sweeps/{last}")
            else:
                self.call("status", "GET", "/v1/status")
        self.http.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="load duration (default 60)")
    parser.add_argument("--clients", type=int, default=20, help="concurrent clients (default 20)")
    parser.add_argument("--submit-share", type=float, default=0.05, help="share of requests that submit (default 0.05)")
    args = parser.parse_args()
    directory = Path(tempfile.mkdtemp(prefix="mpd-load-", dir="/tmp"))
    config = directory / "daemon.toml"
    config.write_text(
        f"""[device]
url = "emulator://paper?seed=1&realtime=1"
[sweep]
frequencies = "5"
integration_time_us = 10000.0
[solver]
enabled = true
max_components = 1
[daemon]
socket_directory = "{directory / 'run'}"
data_root = "{directory / 'data'}"
queue_size = 16
history_size = 100000
"""
    )
    proc = start(directory, config)
    sock = directory / "run" / "mpitof.sock"
    try:
        rss: list[tuple[float, float]] = [(0.0, rss_mb(proc.pid))]
        t0 = time.monotonic()
        until = t0 + args.seconds
        clients = [Client(i, sock, until, args.submit_share) for i in range(args.clients)]
        for c in clients:
            c.start()
        while any(c.is_alive() for c in clients):
            time.sleep(1.0)
            rss.append((time.monotonic() - t0, rss_mb(proc.pid)))
        for c in clients:
            c.join()
        accepted = {job_id: label for c in clients for job_id, label in c.accepted.items()}
        with DaemonClient(sock, timeout_s=60) as client:
            drain_start = time.monotonic()
            while True:
                listing = client.sweeps(limit=10000)["sweeps"]
                pending = [j for j in listing if j["state"] not in ("done", "failed", "cancelled", "interrupted")
                           or any(r["solve"]["state"] in ("pending", "running") for r in j["runs"])]
                if not pending:
                    break
                time.sleep(0.5)
            drain_s = time.monotonic() - drain_start
            rss.append((time.monotonic() - t0, rss_mb(proc.pid)))
            status = client.status()
        by_id = {j["id"]: j for j in listing}
        lost = [i for i in accepted if i not in by_id or by_id[i]["state"] != "done"]
        extra = [i for i in by_id if i not in accepted]
        paths = [r["path"] for i in accepted if i in by_id for r in by_id[i]["runs"]]
        duplicated = len(paths) - len(set(paths))
        labels_ok = all(by_id[i]["label"] == label for i, label in accepted.items() if i in by_id)
        files = sorted((directory / "data").glob("*.h5"))
        incomplete_files = [f for f in files if not load_sweep(f).complete]
        solved = sum(r["solve"]["state"] == "done" for i in accepted if i in by_id for r in by_id[i]["runs"])
    finally:
        proc.terminate()
        proc.wait(60)
        shutil.rmtree(directory, ignore_errors=True)

    latency = collections.defaultdict(list)
    codes: collections.Counter = collections.Counter()
    failures = []
    for c in clients:
        for kind, values in c.latency.items():
            latency[kind].extend(values)
            latency["all"].extend(values)
        codes.update(c.codes)
        failures.extend(c.failures)
    print(f"daemon load: {args.clients} clients for {args.seconds:g} s (sweeps of 5 frequencies at 10 ms, "
          f"real-time emulator, K=1 decompositions)")
    print("  latency (ms)      count     p50     p95     p99     max")
    for kind in ("status", "sweep", "submit", "all"):
        v = latency[kind]
        if v:
            print(f"  {kind:<12} {len(v):10d} {percentile(v, 50) * 1e3:7.2f} {percentile(v, 95) * 1e3:7.2f} "
                  f"{percentile(v, 99) * 1e3:7.2f} {max(v) * 1e3:7.2f}")
    total = sum(len(latency[k]) for k in ("status", "sweep", "submit"))
    print(f"  requests: {total} in {args.seconds:g} s ({total / args.seconds:.0f}/s); by answer: "
          + ", ".join(f"{k} {c}={n}" for (k, c), n in sorted(codes.items())))
    print(f"  failures other than the documented 429 queue_full: {len(failures)}"
          + (f" (first: {failures[0]})" if failures else ""))
    print(f"  sweeps: {len(accepted)} accepted, {len(accepted) - len(lost)} done, {len(lost)} lost, "
          f"{duplicated} duplicated, {len(extra)} unexpected, labels match: {labels_ok}; "
          f"{len(files)} files ({len(incomplete_files)} incomplete), {solved} decomposed; "
          f"queue drained {drain_s:.1f} s after the load")
    print(f"  daemon RSS: start {rss[0][1]:.1f} MiB, end {rss[-1][1]:.1f} MiB, max {max(r for _, r in rss):.1f} MiB"
          f" (samples every 1 s: {', '.join(f'{r:.0f}' for _, r in rss[:: max(1, len(rss) // 12)])})")
    print(f"  daemon counters: frames {status['frames_total']}, sweeps {status['sweeps_total']}, "
          f"driver retries {status['driver']['retries']}")
    print(json.dumps({
        "requests": total, "failures": len(failures), "accepted": len(accepted), "lost": len(lost),
        "duplicated": duplicated, "p50_ms": percentile(latency["all"], 50) * 1e3,
        "p95_ms": percentile(latency["all"], 95) * 1e3, "p99_ms": percentile(latency["all"], 99) * 1e3,
        "rss_start_mb": rss[0][1], "rss_end_mb": rss[-1][1],
    }))


if __name__ == "__main__":
    main()

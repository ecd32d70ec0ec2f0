"""Authorised requests to the capture daemon while slow and idle connections flood it.

A real ``mpitof daemon`` (in-process emulator) is started with ``RLIMIT_NOFILE`` at
1024, as systemd gives a service by default, with its TCP listener on loopback.
Then, for ``--seconds``:

* ``--tcp`` unauthenticated TCP connections (default 1100) send part of a request
  head and nothing more; each one the daemon closes is opened again 0.2 s later;
* ``--unix`` Unix-socket connections (default 300) connect and send nothing, and
  are opened again the same way;
* an authorised client sends ``GET /v1/status`` over the Unix socket, a new
  connection each time, every ``--every`` seconds, and times it (connect to last
  byte).

The same authorised requests are timed without the flood first, as the baseline of
the same run.  It prints p50/p99/max latency with and without the flood, failed
requests, and the daemon's stderr lines that are not JSON.  ``--unbounded`` also
runs the flood against a daemon whose limits are opened wide (timeouts of 600 s,
caps of 100000 connections), for comparison.

    python benchmarks/daemon_flood.py [--seconds 15] [--tcp 1100] [--unix 300] [--unbounded]

Loopback only; the loops are bounded in count and time.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PARTIAL_HEAD = b"GET /v1/status HTTP/1.1\r\nHost: localhost\r\nX-Slow: "


def write_config(directory: Path, *, unbounded: bool) -> Path:
    token = directory / "token"
    token.write_text("flood-benchmark-token-0123456789\n")
    os.chmod(token, 0o600)
    limits = (
        ["header_timeout_s = 600.0", "body_timeout_s = 600.0", "max_connections_unix = 100000",
         "max_connections_tcp = 100000"]
        if unbounded
        else []
    )
    path = directory / "daemon.toml"
    path.write_text(
        "\n".join(
            [
                "[device]",
                'url = "emulator://paper?seed=1"',
                "[sweep]",
                'frequencies = "4"',
                "integration_time_us = 1000.0",
                "[solver]",
                "enabled = false",
                "[daemon]",
                f'socket_directory = "{directory / "run"}"',
                f'lock_directory = "{directory / "lock"}"',
                f'data_root = "{directory / "data"}"',
                "tcp_enabled = true",
                "tcp_port = 0",
                f'tcp_token_file = "{token}"',
                *limits,
            ]
        )
        + "\n"
    )
    return path


def start_daemon(directory: Path, config: Path) -> tuple[subprocess.Popen, Path, int]:
    def limit_fds() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))

    log = (directory / "daemon.log").open("wb")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpitof", "daemon", "--config", str(config)],
        cwd=directory, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log, env=env,
        preexec_fn=limit_fds,
    )
    sock = directory / "run" / "mpitof.sock"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the daemon exited:\n{(directory / 'daemon.log').read_text()}")
        port = None
        for line in (directory / "daemon.log").read_text(errors="replace").splitlines():
            if '"tcp_listening"' in line:
                port = json.loads(line)["port"]
        if port and sock.is_socket() and request(sock)[0] == 200:
            return proc, sock, port
        time.sleep(0.1)
    proc.kill()
    raise SystemExit("the daemon did not come up")


def request(sock_path: Path, timeout_s: float = 10.0) -> tuple[int, float]:
    """One authorised ``GET /v1/status`` on a new Unix connection: (status, seconds)."""
    start = time.perf_counter()
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    try:
        s.connect(str(sock_path))
        s.sendall(b"GET /v1/status HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        status = int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/1.1 ") else 0
    except OSError:
        status = 0
    finally:
        s.close()
    return status, time.perf_counter() - start


class Flood:
    """Keeps ``tcp`` partial-head TCP and ``unix`` idle Unix connections open, re-opening
    (after 0.2 s) each one the daemon closes."""

    def __init__(self, port: int, sock_path: Path, tcp: int, unix: int):
        self.targets = [("unix", str(sock_path))] * unix + [("tcp", port)] * tcp
        self.stop = threading.Event()
        self.opened = {"tcp": 0, "unix": 0}
        self.closed_by_daemon = {"tcp": 0, "unix": 0}
        self.answers: dict[str, int] = {}
        self.connect_errors: dict[str, int] = {}
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _open(self, kind: str, where) -> socket.socket | None:
        try:
            if kind == "tcp":
                s = socket.create_connection(("127.0.0.1", where), timeout=2)
                s.sendall(PARTIAL_HEAD)
            else:
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.settimeout(2)
                s.connect(where)
            s.setblocking(False)
        except OSError as exc:
            key = f"{kind} {type(exc).__name__}"
            self.connect_errors[key] = self.connect_errors.get(key, 0) + 1
            return None
        self.opened[kind] += 1
        return s

    def _run(self) -> None:
        selector = selectors.DefaultSelector()
        pending: list[tuple[float, int]] = [(0.0, i) for i in range(len(self.targets))]
        while not self.stop.is_set():
            now = time.monotonic()
            due = [p for p in pending if p[0] <= now]
            pending = [p for p in pending if p[0] > now]
            for _, i in due:
                kind, where = self.targets[i]
                s = self._open(kind, where)
                if s is None:
                    pending.append((now + 0.2, i))
                else:
                    selector.register(s, selectors.EVENT_READ, i)
            for key, _ in selector.select(timeout=0.05):
                s, i = key.fileobj, key.data
                try:
                    data = s.recv(4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                kind = self.targets[i][0]
                if data.startswith(b"HTTP/1.1 "):
                    status = data.split(b" ", 2)[1].decode()
                    self.answers[f"{kind} {status}"] = self.answers.get(f"{kind} {status}", 0) + 1
                selector.unregister(s)
                s.close()
                self.closed_by_daemon[kind] += 1
                pending.append((time.monotonic() + 0.2, i))
        for key in list(selector.get_map().values()):
            key.fileobj.close()
        selector.close()


def timed_requests(sock_path: Path, seconds: float, every: float) -> tuple[list[float], int]:
    latencies, failures = [], 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        status, took = request(sock_path)
        if status == 200:
            latencies.append(took)
        else:
            failures += 1
        time.sleep(every)
    return latencies, failures


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def run(args: argparse.Namespace, *, unbounded: bool) -> dict:
    directory = Path(tempfile.mkdtemp(prefix="mpflood-", dir="/tmp"))
    proc = None
    try:
        config = write_config(directory, unbounded=unbounded)
        proc, sock_path, port = start_daemon(directory, config)
        baseline, base_failed = timed_requests(sock_path, args.baseline_seconds, args.every)
        flood = Flood(port, sock_path, args.tcp, args.unix)
        flood.thread.start()
        ramp_end = time.monotonic() + args.ramp
        while time.monotonic() < ramp_end and sum(flood.opened.values()) < args.tcp + args.unix:
            time.sleep(0.05)  # every flood connection tried once (at most --ramp seconds)
        ramp = args.ramp - (ramp_end - time.monotonic())
        during, failed = timed_requests(sock_path, args.seconds, args.every)
        flood.stop.set()
        flood.thread.join()
        fds = len(os.listdir(f"/proc/{proc.pid}/fd"))
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
        lines = (directory / "daemon.log").read_bytes().splitlines()
        non_json = 0
        events: dict[str, int] = {}
        loop_errors = []
        for line in lines:
            try:
                record = json.loads(line)
                event = record["event"]
                events[event] = events.get(event, 0) + 1
                if event == "event_loop_error":
                    loop_errors.append(f"{record.get('message')}: {record.get('error')} (+{record.get('suppressed')})")
            except (ValueError, KeyError, TypeError):
                non_json += 1
        return {
            "baseline": baseline, "baseline_failed": base_failed, "during": during, "failed": failed,
            "flood": flood, "exit": code, "stderr_lines": len(lines), "stderr_bytes": sum(map(len, lines)),
            "non_json": non_json, "events": events, "fds_after_flood": fds, "loop_errors": loop_errors,
            "ramp": ramp,
        }
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        shutil.rmtree(directory, ignore_errors=True)


def report(name: str, r: dict) -> None:
    b, d = r["baseline"], r["during"]
    print(f"== {name}")
    print(
        f"  baseline   n={len(b):4d} failed={r['baseline_failed']:3d}  p50={percentile(b, .5) * 1e3:8.2f} ms  "
        f"p99={percentile(b, .99) * 1e3:8.2f} ms  max={max(b, default=float('nan')) * 1e3:8.2f} ms"
    )
    print(
        f"  flood      n={len(d):4d} failed={r['failed']:3d}  p50={percentile(d, .5) * 1e3:8.2f} ms  "
        f"p99={percentile(d, .99) * 1e3:8.2f} ms  max={max(d, default=float('nan')) * 1e3:8.2f} ms"
    )
    if b and d:
        print(
            f"  ratio flood/baseline: p50 {percentile(d, .5) / percentile(b, .5):.2f}x, "
            f"p99 {percentile(d, .99) / percentile(b, .99):.2f}x"
        )
    f = r["flood"]
    print(f"  ramp {r['ramp']:.1f} s until every flood connection was tried once")
    print(f"  flood connections opened {f.opened}, closed by the daemon {f.closed_by_daemon}, answers {f.answers}, "
          f"connect errors {f.connect_errors}")
    print(f"  daemon fds after the flood {r['fds_after_flood']}; exit code {r['exit']}")
    print(f"  stderr: {r['stderr_lines']} lines, {r['stderr_bytes']} bytes, {r['non_json']} not JSON")
    interesting = {k: v for k, v in r["events"].items() if k in (
        "connections_refused", "event_loop_error", "connection_caps_reduced", "request_failed", "log")}
    print(f"  log events {interesting}")
    for line in r["loop_errors"][:5]:
        print(f"  event loop error: {line}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=15.0, help="flood duration (after the ramp)")
    parser.add_argument("--baseline-seconds", type=float, default=5.0)
    parser.add_argument("--ramp", type=float, default=8.0, help="most seconds for the flood to build up before timing")
    parser.add_argument("--every", type=float, default=0.02, help="pause between authorised requests")
    parser.add_argument("--tcp", type=int, default=1100)
    parser.add_argument("--unix", type=int, default=300)
    parser.add_argument("--unbounded", action="store_true", help="also flood a daemon with its limits opened wide")
    args = parser.parse_args()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = args.tcp + args.unix + 256
    if soft < need:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(need, hard), hard))
    print(f"flood: {args.tcp} partial-head TCP + {args.unix} idle Unix connections for {args.seconds:g} s; "
          f"daemon RLIMIT_NOFILE 1024; authorised GET /v1/status on the Unix socket every {args.every:g} s")
    report("default limits", run(args, unbounded=False))
    if args.unbounded:
        report("limits opened wide (600 s timeouts, caps 100000, then fitted under the descriptor limit)", run(args, unbounded=True))


if __name__ == "__main__":
    main()

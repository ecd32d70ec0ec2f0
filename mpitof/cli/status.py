"""``mpitof status``: what the capture daemon is doing (a client of its socket)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from mpitof.cli.common import config_from_args

EPILOG = """\
examples:
  mpitof status                      # the daemon of the configured socket directory
  mpitof status --json               # the raw GET /v1/status answer
  mpitof status --socket /run/mpitof/mpitof.sock

exit codes: 0 done, 2 bad config, 3 no daemon answers, 6 the daemon refused you,
7 the [daemon] extra is not installed.
"""


def add_client_flags(parser: argparse.ArgumentParser) -> None:
    """``--config``, ``--socket`` and ``--json``, shared by the daemon's clients."""
    parser.add_argument("--config", metavar="FILE", help="config file naming [daemon] socket_directory")
    parser.add_argument("--socket", metavar="PATH", help="the daemon's socket (default: from the config)")
    parser.add_argument("--json", action="store_true", help="print the daemon's JSON answer")


def connect(args: argparse.Namespace):
    """A :class:`~mpitof.daemon.client.DaemonClient` for the socket the flags or config name.

    Raises
    ------
    DaemonError
        If no daemon listens there.
    """
    from mpitof.daemon.client import DaemonClient, socket_path
    from mpitof.errors import DaemonError

    path = Path(args.socket) if args.socket else socket_path(config_from_args(args))
    if not path.is_socket():
        raise DaemonError(f"no capture daemon at {path} (start it with: mpitof daemon, or systemctl start mpitof)")
    return DaemonClient(path)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "status",
        help="show the capture daemon's status",
        description="Show the capture daemon's device, queue, solver and driver counters.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_client_flags(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with connect(args) as client:
        status = client.status()
    if args.json:
        print(json.dumps(status, indent=2))
        return 0
    for line in format_status(status):
        print(line)
    return 0


def format_status(s: dict[str, Any]) -> list[str]:
    """Human-readable lines of a ``GET /v1/status`` answer."""
    dev, queue, solver = s["device"], s["queue"], s["solver"]
    if dev["connected"]:
        device = (
            f"{dev['url']}: connected, {dev['source']}, serial {dev['serial_number']}, "
            f"firmware {dev['firmware_version']} (re-opened {dev['reopens']} times)"
        )
    else:
        device = f"{dev['url']}: not connected" + (f" ({dev['error']})" if dev.get("error") else "")
    q = f"{queue['depth']} waiting of {queue['capacity']}"
    if queue["current"] is not None:
        q += f", capturing sweep {queue['current']}"
    if queue["paused"]:
        q += f"; PAUSED ({queue['pause_reason']})"
    sweeps = ", ".join(f"{k}={v}" for k, v in sorted(s["sweeps_total"].items())) or "none yet"
    lines = [
        f"mpitof daemon {s['version']}, pid {s['pid']}, up {s['uptime_s']:.0f} s, {s['state']}",
        f"  socket     {s['socket']}",
        f"  data root  {s['data_root']}",
        f"  device     {device}",
        f"  queue      {q}",
        f"  solver     worker pid {solver['worker_pid']}, {solver['backlog']} to solve, {solver['done']} done, "
        f"{solver['failed']} failed, {solver['seconds_total']:.1f} s in total",
        f"  frames     {s['frames_total']} captured; sweeps: {sweeps}",
        "  driver     " + ", ".join(f"{k}={v}" for k, v in s["driver"].items()),
    ]
    for item in s.get("incomplete", []):
        lines.append(
            f"  incomplete {item['path']} ({item['status']}, {item['missing']} frames missing): {item['action']}"
            + ("" if item["action"] == "resumed" else f"; {item['hint']}")
        )
    return lines

"""``mpitof daemon``: run the capture daemon in the foreground (for systemd)."""

from __future__ import annotations

import argparse

from mpitof.cli.common import add_config_flags, config_from_args

EPILOG = """\
The daemon owns the device, queues sweep plans submitted over its Unix socket
([daemon] socket_directory/mpitof.sock), writes each sweep under [daemon] data_root
and decomposes each completed sweep in a worker process while the next is captured.
Logs are JSON lines on stderr.  See docs/daemon.md.

examples:
  mpitof daemon --config /etc/mpitof/config.toml
  curl --unix-socket /run/mpitof/mpitof.sock http://localhost/v1/status

exit codes: 0 stopped by SIGTERM/SIGINT, 2 bad config, 3 another daemon owns the
device or the socket, 4 data root or state directory not writable, 7 the [daemon]
extra is not installed.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "daemon",
        help="run the capture daemon (queue, capture, decompose) in the foreground",
        description="Run the capture daemon in the foreground: it owns the board, serves an "
        "HTTP+JSON API on a Unix socket, queues sweeps and decomposes each completed sweep "
        "while the next is captured.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_flags(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpitof.daemon.server import run_daemon

    return run_daemon(config_from_args(args))

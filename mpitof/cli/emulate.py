"""``mpitof emulate``: run the emulated board stand-alone on a pty or a TCP port.

It prints one line on stdout, the path or URL to open (a pty path such as
``/dev/pts/7``, or ``socket://127.0.0.1:7001``), then serves until SIGINT or
SIGTERM and exits 0.  Any tool can then open it as if it were the board::

    $ mpitof emulate --tcp 7001 &
    socket://127.0.0.1:7001
    $ mpitof info --device socket://127.0.0.1:7001
"""

from __future__ import annotations

import argparse
import errno
import signal
import sys
import threading
from typing import Any

from mpitof.errors import ConfigError, DeviceError

_EPILOG = """\
examples:
  mpitof emulate                          # on a new pty; prints its path
  mpitof emulate --tcp 7001 --seed 3      # on socket://127.0.0.1:7001
  mpitof emulate --realtime --faults flip # real exposure times, injected bit flips

exit codes: 0 stopped by SIGINT/SIGTERM, 2 bad flags, 3 the server failed
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "emulate",
        help="run the emulated board on a pty or TCP port",
        description="Serve the emulated board (scene physics, registers, PLL, faults) "
        "on a pseudo-terminal or a TCP port until SIGINT/SIGTERM.  Prints the pty "
        "path or the socket:// URL to open on one line of stdout.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scene", default="paper", help="scene name in configs/scenes (default: paper)")
    p.add_argument(
        "--seed", type=int, default=None, help="noise seed, for reproducible frames (default: drawn at random, and printed)"
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (default)")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on this TCP port (0: a free one)")
    p.add_argument("--host", default="127.0.0.1", help="address for --tcp (default: 127.0.0.1)")
    p.add_argument("--realtime", action="store_true",
                   help="exposures take their real integration time (default: instant)")
    p.add_argument("--faults", metavar="SPEC", default=None,
                   help="faults to inject, in the emulator's 'faults' option syntax")
    p.add_argument("--option", "-o", metavar="KEY=VALUE", action="append", default=[],
                   help="any other emulator option, as in an emulator:// URL query (repeatable)")
    p.set_defaults(func=run)


def board_options(args: argparse.Namespace) -> dict[str, str]:
    """The emulator options the flags ask for, as an ``emulator://`` query would give them."""
    options: dict[str, str] = {}
    for item in args.option:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--option expects KEY=VALUE, got {item!r}")
        options[key] = value
    if args.seed is not None:
        options["seed"] = str(args.seed)
    if args.realtime:
        options["realtime"] = "1"
    if args.faults:
        options["faults"] = args.faults
    return options


def _serve(args: argparse.Namespace, board: Any):
    from mpitof.emulator.serve import PtyServer, TcpServer

    if args.tcp is None:
        server = PtyServer(board)
        return server, server.path
    if not 0 <= args.tcp <= 65535:
        raise ConfigError(f"--tcp PORT must be in 0..65535, got {args.tcp}")
    try:
        server = TcpServer(board, host=args.host, port=args.tcp)
    except OSError as exc:
        reason = "in use" if exc.errno == errno.EADDRINUSE else str(exc)
        raise ConfigError(f"cannot listen on {args.host}:{args.tcp}: {reason}") from exc
    return server, server.url


def run(args: argparse.Namespace) -> int:
    from mpitof.emulator import make_board, seed_of

    board = make_board(args.scene, board_options(args))
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    server = None
    try:
        server, where = _serve(args, board)
        print(where, flush=True)
        print(f"mpitof emulate: emulated board (scene {args.scene!r}, seed {seed_of(board)}) on {where}; "
              "SIGINT or SIGTERM stops it", file=sys.stderr, flush=True)
        while not stop.wait(0.2):
            if not server.running:
                raise DeviceError(f"the emulator server stopped: {server.error!r}")
    finally:
        if server is not None:
            server.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0

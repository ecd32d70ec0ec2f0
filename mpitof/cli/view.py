"""``mpitof view``: the browser viewer, on a loopback HTTP front with a token.

``mpitof view`` serves the page for the capture daemon of the configured socket
(live frames, each decomposition, the pixel inspector, the queue's controls);
``mpitof view FILE.h5`` serves one recorded, solved file without a daemon.  It
prints the URL to open, with a random token, as Jupyter does.
"""

from __future__ import annotations

import argparse
import secrets
import socket
import sys
from pathlib import Path
from typing import Any

from mpitof.cli.common import config_from_args

EPILOG = """\
examples:
  mpitof view                        # the capture daemon of the configured socket
  mpitof view --open                 # ... and open the page in the browser
  mpitof view captures/sweep-20260101-0001.h5   # a recorded, solved file, no daemon
  mpitof view --port 8765            # a fixed port instead of a random one
  mpitof view --host 0.0.0.0 --allow-remote     # other machines too (token in clear text)

Every request needs the token of the printed URL; stop with Ctrl-C.
exit codes: 0 stopped, 2 bad flags or config, 3 no daemon answers, 4 (file) not solved,
7 the [daemon] extra is not installed.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "view",
        help="the browser viewer of the capture daemon or of a sweep file",
        description="Serve the viewer page on a loopback HTTP front with a random token: live frames, "
        "decompositions, the pixel inspector and the queue of the capture daemon, or one recorded file.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", nargs="?", metavar="FILE.h5", help="a solved sweep file to show instead of the daemon")
    p.add_argument("--config", metavar="FILE", help="config file naming [daemon] socket_directory")
    p.add_argument("--socket", metavar="PATH", help="the daemon's socket (default: from the config)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=0, help="port to listen on (default: a random free one)")
    p.add_argument(
        "--allow-remote", action="store_true",
        help="allow a --host that is not loopback (the token and the data then cross the network in clear text)",
    )
    p.add_argument("--open", action="store_true", help="open the page in the web browser")
    p.set_defaults(func=run)


def listen_socket(host: str, port: int, *, allow_remote: bool) -> socket.socket:
    """A bound, listening TCP socket for the front.

    Raises
    ------
    ConfigError
        If ``host`` is not loopback and ``allow_remote`` is not given, or the address
        cannot be bound.
    """
    from mpitof.daemon.sockets import is_loopback
    from mpitof.errors import ConfigError

    if not (0 <= port <= 65535):
        raise ConfigError(f"--port {port}: give 0 (a random free port) or 1..65535")
    if not is_loopback(host):
        if not allow_remote:
            raise ConfigError(
                f"--host {host} is not a loopback address: the viewer would be reachable from other machines; "
                "add --allow-remote to mean it, or leave --host out"
            )
        print(
            f"mpitof view: warning: listening on {host}, beyond this machine; the token and the data cross "
            "the network in clear text (an SSH tunnel to 127.0.0.1 is safer)",
            file=sys.stderr,
        )
    try:
        infos = socket.getaddrinfo(host.strip("[]"), port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ConfigError(f"--host {host}: {exc.strerror}; give an IP address or a host name") from None
    family, _, _, _, address = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot listen on {host}:{port}: {exc.strerror}; choose another --port") from None
    sock.listen(64)
    return sock


def page_url(sock: socket.socket, host: str, token: str) -> str:
    """The URL to open: the bound address and port, with the token."""
    port = sock.getsockname()[1]
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    if ":" in shown and not shown.startswith("["):
        shown = f"[{shown}]"
    return f"http://{shown}:{port}/?token={token}"


def build_app(args: argparse.Namespace, token: str) -> tuple[Any, str]:
    """The front's ASGI app for the flags, and what it shows (for the printed line).

    Raises
    ------
    DaemonError
        If no daemon answers on the socket (live mode).
    SolverError, SettingError
        If the file is not a solved sweep (file mode).
    """
    from mpitof.errors import DaemonError
    from mpitof.viewer.front import file_app, live_app

    if args.file:
        path = Path(args.file).expanduser().resolve()
        return file_app(path, token), f"file {path}"
    from mpitof.daemon.client import probe_socket, socket_path

    sock_path = Path(args.socket) if args.socket else socket_path(config_from_args(args))
    if not sock_path.is_socket() or probe_socket(sock_path) != "accepting":
        raise DaemonError(
            f"no capture daemon at {sock_path} (start it with: mpitof daemon), or give a sweep file: mpitof view FILE.h5"
        )
    return live_app(sock_path, token), f"the capture daemon at {sock_path}"


def run(args: argparse.Namespace) -> int:
    from mpitof.extras import needs

    with needs("daemon", "mpitof view"):
        import uvicorn

    token = secrets.token_urlsafe(24)
    app, what = build_app(args, token)
    sock = listen_socket(args.host, args.port, allow_remote=args.allow_remote)
    url = page_url(sock, args.host, token)
    print(f"mpitof view: serving {what}", file=sys.stderr)
    print(f"open {url}", flush=True)
    if args.open:
        import webbrowser

        webbrowser.open(url)
    server = uvicorn.Server(
        uvicorn.Config(
            app, log_level="warning", access_log=False, lifespan="off", ws="none",
            timeout_graceful_shutdown=1, server_header=False,
        )
    )
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
    return 0

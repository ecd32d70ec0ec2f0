"""Entry point of the ``mpitof`` command.

Each subcommand lives in its own module ``mpitof.cli.<name>`` that provides
``register(subparsers)``; the parser it adds sets ``func`` to a callable taking the
parsed arguments and returning an exit code.  Errors from the :mod:`mpitof.errors`
tree are printed as one line on stderr and mapped to the exit codes of
:mod:`mpitof.cli.exitcodes`; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

from mpitof import __version__, errors
from mpitof.cli import exitcodes

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS = ("capture", "info", "inspect", "solve", "calibrate", "plot", "demo", "emulate", "daemon", "status", "queue")

_EXIT_FOR = (
    (errors.CaptureInterrupted, exitcodes.INTERRUPTED),
    (errors.ConfigError, exitcodes.USAGE),
    (errors.SettingError, exitcodes.USAGE),
    (errors.DeviceError, exitcodes.DEVICE),
    (errors.StorageError, exitcodes.STORAGE),
    (errors.SolverError, exitcodes.SOLVER),
    (errors.CalibrationError, exitcodes.USAGE),
    (errors.DaemonRefused, exitcodes.DAEMON_REFUSED),
    (errors.DaemonError, exitcodes.DEVICE),
    (errors.MpitofError, exitcodes.FAILURE),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mpitof",
        description="Multi-frequency time-of-flight camera: capture sweeps, "
        "emulate the board, decompose multi-path interference.",
    )
    parser.add_argument("--version", action="version", version=f"mpitof {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks instead of one-line errors"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"mpitof.cli.{name}")
        except ModuleNotFoundError as exc:  # command not built in this tree
            if exc.name != f"mpitof.cli.{name}":
                raise
            continue
        module.register(sub)
    return parser


def exit_code_for(exc: BaseException) -> int:
    """Return the exit code that the CLI uses for ``exc``."""
    for cls, code in _EXIT_FOR:
        if isinstance(exc, cls):
            return code
    return exitcodes.FAILURE


#: errno values of a full disk or a file size limit.
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _say(line: str) -> None:
    """Print one line on stderr; a stderr that cannot be written (full disk, closed
    pipe) must not stop the exit path, so its error is swallowed."""
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def _leave(code: int) -> int:
    """Return ``code``, or end the process at once with it after a failed write.

    After a failed write HDF5 holds metadata it cannot flush; freeing it at
    interpreter exit can crash.  Everything that could reach the disk is there.
    """
    from mpitof.capture.store import damaged_handles

    if damaged_handles():
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    return code


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return exitcodes.USAGE
    try:
        return _leave(int(args.func(args) or 0))
    except errors.MpitofError as exc:
        if args.debug:
            raise
        _say(f"mpitof {args.command}: error: {exc}")
        return _leave(exit_code_for(exc))
    except KeyboardInterrupt:
        _say(f"mpitof {args.command}: interrupted")
        return _leave(exitcodes.INTERRUPTED)
    except BrokenPipeError:  # output piped into e.g. `head`, which stopped reading
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return _leave(exitcodes.OK)
    except OSError as exc:
        if exc.errno not in _DISK_FULL or args.debug:
            raise
        # The output (stdout redirected to a file, the progress lines) hit a full disk.
        _say(f"mpitof {args.command}: error: cannot write the output: {os.strerror(exc.errno)}")
        return _leave(exitcodes.STORAGE)
    except BaseException:
        from mpitof.capture.store import damaged_handles

        if not damaged_handles():
            raise
        try:  # a bug after a failed write: show it, then leave without freeing HDF5
            import traceback

            traceback.print_exc()
        except (OSError, ValueError):
            pass
        return _leave(exitcodes.FAILURE)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

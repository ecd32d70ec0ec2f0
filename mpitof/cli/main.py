"""Entry point of the ``mpitof`` command.

Each subcommand lives in its own module ``mpitof.cli.<name>`` that provides
``register(subparsers)``; the parser it adds sets ``func`` to a callable taking the
parsed arguments and returning an exit code.  Errors from the :mod:`mpitof.errors`
tree are printed as one line on stderr and mapped to the exit codes of
:mod:`mpitof.cli.exitcodes`; ``--debug`` shows the traceback instead.  A command
whose optional dependency is missing says which extra to install, in one line
(:mod:`mpitof.extras`).

From its first line :func:`main` turns SIGTERM, like SIGINT, into
:class:`KeyboardInterrupt` (honouring :mod:`mpitof.interrupts` critical sections),
so that every phase ends with one line and exit code 130.  ``--debug`` and
``--config`` are accepted before and after the subcommand.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import signal
import sys
import threading

from mpitof import __version__, errors, extras, interrupts
from mpitof.cli import exitcodes

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS = (
    "capture", "info", "inspect", "solve", "calibrate", "plot", "export", "demo", "emulate", "devices", "daemon",
    "status", "queue", "view",
)

_EXIT_FOR = (
    (extras.MissingExtra, exitcodes.MISSING_EXTRA),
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
    """The ``mpitof`` parser with every subcommand.

    ``--debug`` and ``--config`` are accepted before and after the subcommand's
    name; numeric options read ASCII digits only.
    """
    parser = argparse.ArgumentParser(
        prog="mpitof",
        description="Multi-frequency time-of-flight camera: capture sweeps, "
        "emulate the board, decompose multi-path interference.",
    )
    parser.add_argument("--version", action="version", version=f"mpitof {__version__}")
    _add_debug_flag(parser)
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=argparse.SUPPRESS,
        help="config file (also accepted after the command)",
    )
    parser.set_defaults(debug=False, config=None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"mpitof.cli.{name}")
        except ModuleNotFoundError as exc:  # command not built in this tree
            if exc.name != f"mpitof.cli.{name}":
                raise
            continue
        module.register(sub)
    for subparser in sub.choices.values():
        _harmonise(subparser)
    _ascii_numbers(parser)
    return parser


def _add_debug_flag(parser: argparse.ArgumentParser) -> None:
    # SUPPRESS: a subcommand's unset flag must not overwrite one given before it.
    parser.add_argument(
        "--debug",
        action="store_true",
        default=argparse.SUPPRESS,
        help="show full tracebacks instead of one-line errors",
    )


def _harmonise(parser: argparse.ArgumentParser) -> None:
    """Give a subcommand ``--debug``, and leave ``--config`` unset unless given."""
    options = {s for action in parser._actions for s in action.option_strings}
    if "--debug" not in options:
        _add_debug_flag(parser)
    for action in parser._actions:
        if "--config" in action.option_strings:
            action.default = argparse.SUPPRESS


def _ascii_numbers(parser: argparse.ArgumentParser) -> None:
    """Make every ``type=int`` / ``type=float`` option read ASCII digits only.

    ``int('٣')`` is 3 and ``float('1_0')`` is 10.0 in Python; a flag is refused
    instead (exit 2 with argparse's one line).
    """
    from mpitof.config import ascii_float, ascii_int

    for action in parser._actions:
        if action.type is int:
            action.type = _named(ascii_int, "integer")
        elif action.type is float:
            action.type = _named(ascii_float, "number")
        if isinstance(action, argparse._SubParsersAction):
            for subparser in action.choices.values():
                _ascii_numbers(subparser)


def _named(convert, name: str):
    def parse(text: str):
        try:
            return convert(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = name
    return parse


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
    from mpitof.capture.files import damaged_handles

    if damaged_handles():
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    return code


def main(argv: list[str] | None = None) -> int:
    """Run the command; return its exit code (the README's table)."""
    # From here on SIGTERM is a Ctrl-C: every phase (start-up, device open, capture,
    # solve) ends with one line and exit code 130, never the default action.
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, interrupts.raise_interrupt) for sig in _SIGNALS} if in_main_thread else {}
    previous_hook, sys.unraisablehook = sys.unraisablehook, interrupts.unraisable_hook
    try:
        code = _main(argv)
    finally:
        interrupts.acknowledge()
        sys.unraisablehook = previous_hook
        for sig, handler in previous.items():
            if handler is not None:  # None: installed outside Python, cannot be restored
                signal.signal(sig, handler)
    if code == exitcodes.INTERRUPTED and argv is None:
        # CPython may have noted the KeyboardInterrupt as unhandled (in a C-level
        # call that saw it pass) and would then end the process by SIGINT instead
        # of exit status 130.  Every file is closed by now: leave with the status.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _main(argv: list[str] | None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        interrupts.acknowledge()
        _say(f"mpitof: interrupted ({interrupts.signal_name()})")
        return exitcodes.INTERRUPTED
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return exitcodes.USAGE
    try:
        return _leave(int(args.func(args) or 0))
    except extras.MissingExtra as exc:
        if args.debug:
            raise
        _say(f"mpitof {args.command} {exc.requirement}")
        return _leave(exitcodes.MISSING_EXTRA)
    except ModuleNotFoundError as exc:
        missing = extras.missing_extra(exc, f"mpitof {args.command}")
        if missing is None or args.debug:
            raise
        _say(str(missing))  # an optional module imported outside extras.needs
        return _leave(exitcodes.MISSING_EXTRA)
    except errors.MpitofError as exc:
        if args.debug:
            raise
        _say(f"mpitof {args.command}: error: {exc}")
        return _leave(exit_code_for(exc))
    except KeyboardInterrupt:
        interrupts.acknowledge()
        _say(f"mpitof {args.command}: interrupted ({interrupts.signal_name()})")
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
        from mpitof.capture.files import damaged_handles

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

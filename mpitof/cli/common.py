"""Pieces shared by the CLI commands: config flags and device resolution."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from mpitof.config import Config, load_config, parse_integration_time
from mpitof.errors import ConfigError, SettingError


def add_config_flags(parser: argparse.ArgumentParser, *, sweep: bool = False) -> None:
    """Add ``--config`` and ``--device`` (and with ``sweep``, the sweep flags)."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="config file (default: $MPITOF_CONFIG, ./mpitof.toml, "
        "~/.config/mpitof/config.toml, /etc/mpitof/config.toml)",
    )
    parser.add_argument(
        "--device",
        metavar="URL",
        help="device URL, e.g. usb://1209:0001, serial:///dev/ttyUSB0, "
        "emulator://paper (default: config, $MPITOF_DEVICE, else the emulator)",
    )
    if sweep:
        parser.add_argument(
            "--frequencies",
            "-f",
            metavar="SPEC",
            help="frequency indices n (f = n*f0): a count N (1..N), a range 3:40 or a list 1,2,5,9",
        )
        parser.add_argument(
            "--integration-time",
            "-t",
            metavar="TIME",
            help="integration time per frame, e.g. 47ms, 47000us, 0.047s; a bare number is "
            "microseconds (-t 47 is 47 us, not 47 ms); auto: chosen from a short pre-exposure so that "
            "the 99.9th-percentile bucket is at most 80%% of full scale",
        )


def add_model_options(p: argparse.ArgumentParser) -> None:
    """The solver-model flags that ``solve`` and ``capture`` share."""
    p.add_argument(
        "--harmonics",
        choices=("auto", "on", "off"),
        help="harmonic atoms from the calibration: auto (default: when it measured them), on (require), off",
    )
    p.add_argument(
        "--amplitudes",
        choices=("auto", "complex", "physical"),
        help="amplitude model: auto (default: physical when calibrated), complex, physical (real, >= 0)",
    )


def config_from_args(args: argparse.Namespace) -> Config:
    """Load the effective config, with flags taking precedence over everything."""
    overrides: dict[str, dict[str, Any]] = {}
    # ``is not None``: an empty flag (``-f ''``) is refused, never the default.
    if getattr(args, "device", None) is not None:
        overrides.setdefault("device", {})["url"] = args.device
    if getattr(args, "frequencies", None) is not None:
        overrides.setdefault("sweep", {})["frequencies"] = args.frequencies
    if getattr(args, "integration_time", None) is not None:
        t_us = parse_integration_time(args.integration_time)
        overrides.setdefault("sweep", {})["integration_time_us"] = t_us
        if t_us != "auto":  # a time on the command line overrides a file's "auto"
            overrides["sweep"]["auto_exposure"] = False
    if getattr(args, "buckets", None) is not None:
        overrides.setdefault("sweep", {})["buckets"] = args.buckets
    if getattr(args, "phase_shift", None) is not None:
        overrides.setdefault("sweep", {})["phase_shift_steps"] = args.phase_shift
    if getattr(args, "roi", None) is not None:
        overrides.setdefault("sweep", {})["roi"] = args.roi
    if getattr(args, "max_components", None) is not None:
        overrides.setdefault("solver", {})["max_components"] = args.max_components
    if getattr(args, "noise_sigma", None) is not None:
        overrides.setdefault("solver", {})["noise_sigma"] = args.noise_sigma
    if getattr(args, "method", None):
        overrides.setdefault("solver", {})["method"] = args.method
    if getattr(args, "harmonics", None):
        overrides.setdefault("solver", {})["harmonics"] = args.harmonics
    if getattr(args, "amplitudes", None):
        overrides.setdefault("solver", {})["amplitudes"] = args.amplitudes
    if getattr(args, "calibration", None) is not None:
        if not args.calibration.strip():
            raise ConfigError("--calibration is empty; give a calibration file")
        overrides.setdefault("solver", {})["calibration"] = args.calibration
    return load_config(getattr(args, "config", None), overrides=overrides)


def components_for(config: Config, n_frequencies: int, *, explicit: bool, no_solve: str) -> int:
    """The most paths per pixel to decompose ``n_frequencies`` into.

    K paths need 2K+1 frequencies.  A K that came from a flag (``explicit``) and
    cannot be met is refused; the configured or default K is lowered to what the
    frequencies allow, with a one-line notice on stderr.

    Parameters
    ----------
    no_solve : str
        How to go without decomposing, for the message (e.g. ``"pass --no-solve"``).

    Raises
    ------
    SettingError
        If K was given explicitly and needs more frequencies, or if there are fewer
        than 3 frequencies (not even one path can be fitted).
    """
    k = int(config.solver.max_components)
    n = int(n_frequencies)
    if n >= 2 * k + 1:
        return k
    most = (n - 1) // 2
    if most < 1:
        raise SettingError(
            f"{n} frequencies cannot be decomposed: one path needs 3 (2K+1); "
            f"add frequencies or {no_solve}"
        )
    if explicit:
        raise SettingError(
            f"--max-components {k} needs at least {2 * k + 1} frequencies (2K+1), the sweep has {n}; "
            f"use --max-components {most} or add frequencies"
        )
    print(
        f"mpitof: {n} frequencies allow at most {most} path{'s' if most > 1 else ''} per pixel "
        f"(K paths need 2K+1 frequencies); decomposing with K={most} instead of {k}",
        file=sys.stderr,
    )
    return most


def announce_device(config: Config, *, quiet: bool = False) -> None:
    """Say plainly when the emulator stands in because no device is configured."""
    if not config.device_configured and not quiet:
        print(
            f"mpitof: no device configured; using the built-in emulator ({config.device_url}). "
            "Files will record source=emulator. Use --device URL or [device] url for the board.",
            file=sys.stderr,
        )



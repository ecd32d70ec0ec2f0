"""``mpitof devices``: list the boards plugged in, and the emulator URLs."""

from __future__ import annotations

import argparse
import json

from mpitof.config import parse_time_s


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "devices",
        help="list the boards plugged in (USB, serial) and the emulator URLs",
        description="List the USB boards (VID:PID, serial number, bus and address), the serial "
        "ports that answer IDENTIFY, and the emulator's scenes, each with the URL that opens it "
        "(--device URL).  A board present but not accessible is listed with the udev rule to "
        "install.  Nothing is claimed; each serial port gets one IDENTIFY with a short timeout.",
    )
    p.add_argument("--json", action="store_true", help="print the list as JSON")
    p.add_argument(
        "--port", action="append", default=[], metavar="PORT",
        help="also probe this port or URL (a pty, serial://..., socket://host:port); repeatable",
    )
    p.add_argument(
        "--timeout", default=None, metavar="SECONDS",
        help="how long each serial port has to answer IDENTIFY: 0.5, 0.5s or 500ms (default 0.3 s)",
    )
    p.add_argument("--no-emulators", action="store_true", help="leave the emulator URLs out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpitof.driver.discovery import DEFAULT_PROBE_TIMEOUT_S, discover
    from mpitof.errors import ConfigError

    timeout_s = DEFAULT_PROBE_TIMEOUT_S
    if args.timeout is not None:
        try:  # 0.5, 0.5s or 500ms, as the other time options take them
            timeout_s = parse_time_s(str(args.timeout))
        except ConfigError:
            raise ConfigError(f"--timeout {args.timeout!r}: expected seconds, e.g. --timeout 0.5 or 500ms") from None
        if not 0.0 < timeout_s <= 10.0:
            raise ConfigError(f"--timeout {args.timeout!r}: must be > 0 and at most 10 s")
    found = discover(extra_ports=args.port, probe_timeout_s=timeout_s, emulators=not args.no_emulators)
    if args.json:
        print(json.dumps(found.to_json(), indent=2))
    else:
        print(format_table(found))
    return 0


def format_table(found) -> str:  # noqa: ANN001 - a Discovery
    """The discovery as a table: one row per device, then the ports skipped and the notes."""
    rows = [("KIND", "URL", "SERIAL", "WHERE", "WHAT")]
    for d in found.devices:
        if d.kind == "usb":
            where = f"{d.vid_pid} bus {d.bus:03d} addr {d.address:03d}"
        else:
            where = d.port or ""
        what = d.description
        if d.firmware_version:
            what += f", firmware {d.firmware_version}"
        if not d.accessible:
            what = (what + "; NOT ACCESSIBLE").lstrip("; ")
        rows.append((d.kind, d.url, d.serial_number or "-", where or "-", what or "-"))
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row[:4], widths, strict=True)) + "  " + row[4]
             for row in rows]
    if len(rows) == 1:
        lines.append("(nothing found)")
    for d in found.devices:
        if not d.accessible:
            lines.append(f"{d.url}: {d.note}")
    for port, reason in found.skipped:
        lines.append(f"not a board: {port}: {reason}")
    lines.extend(found.notes)
    return "\n".join(line.rstrip() for line in lines)

"""``mpitof info``: print the board's identity and limits."""

from __future__ import annotations

import argparse
import json
import sys

#: The device ``info`` talks to when none is given.
DEFAULT_DEVICE_URL = "emulator://paper"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info",
        help="print the board's identity and limits",
        description="Identify the board: firmware and protocol version, serial number, "
        "sensor geometry, base frequency, highest frequency index, integration-time "
        "limits, ADC bits.",
    )
    p.add_argument(
        "--device",
        metavar="URL",
        help=f"device URL (docs/urls.md), e.g. usb://1209:0001 (default: {DEFAULT_DEVICE_URL})",
    )
    p.add_argument("--json", action="store_true", help="print the identity as JSON")
    p.set_defaults(func=run)


def resolve_device(args: argparse.Namespace) -> tuple[str, bool]:
    """Return the device URL to use and whether it is the default rather than chosen."""
    if args.device:
        return args.device, False
    return DEFAULT_DEVICE_URL, True


def is_emulator(url: str) -> bool:
    """True when the URL names the built-in emulator rather than a board."""
    return url.strip().lower().startswith("emulator")


def run(args: argparse.Namespace) -> int:
    import mpitof

    url, defaulted = resolve_device(args)
    if defaulted:
        print(f"mpitof info: no --device given; asking the built-in emulator ({url}), "
              "not a real board", file=sys.stderr)
    with mpitof.open_camera(url) as camera:
        identity = camera.info.model_dump(mode="json")
    emulated = bool(identity.get("is_emulator")) or is_emulator(url)
    if args.json:
        print(json.dumps({"device": url, "emulator": emulated, **identity}, indent=2))
        return 0
    kind = "the emulator, not a real board" if emulated else "a board"
    print(f"device: {url} ({kind})")
    width = max(len(name) for name in identity)
    for name, value in identity.items():
        print(f"{name:<{width}} : {value}")
    return 0

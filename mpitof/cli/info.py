"""``mpitof info``: print the board's identity and limits."""

from __future__ import annotations

import argparse
import json

from mpitof.cli.common import add_config_flags, announce_device, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info",
        help="print the board's identity and limits",
        description="Identify the board: firmware and protocol version, serial number, "
        "sensor geometry, base frequency, highest frequency index, integration-time "
        "limits, ADC bits.",
    )
    add_config_flags(p)
    p.add_argument("--json", action="store_true", help="print the identity as JSON")
    p.set_defaults(func=run)


def is_emulator(url: str) -> bool:
    """True when the URL names the built-in emulator rather than a board."""
    return url.strip().lower().startswith("emulator")


def run(args: argparse.Namespace) -> int:
    import mpitof

    config = config_from_args(args)
    announce_device(config)
    url = config.device_url
    with mpitof.open_camera(url, timeout_s=config.device.timeout_s, retries=config.device.retries) as camera:
        identity = camera.info.model_dump(mode="json")
        url = camera.url  # an emulator's URL names the seed it drew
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

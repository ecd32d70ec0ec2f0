"""Shared test options and fixtures.

``--device-url URL`` adds a real board to the contract suite (pymeasure's
``--device-address`` idea): every test that takes the ``contract_url`` fixture runs
against each emulated transport path and, given the option, against ``URL`` too.
Tests marked ``hardware`` are skipped without the option.

``-m "not slow"`` is the fast subset (under a minute on a quiet 2-core machine). A
test is marked ``slow`` when it takes more than about half a second there and either
a faster test of the subset runs the same code path (every seed, parameter or
transport after the first; CLI subprocesses whose check also runs in process), or
it is one of the multi-second end-to-end scenarios only the full suite runs (daemon
crashes and restarts, floods, full disks, the demo). The subset still touches every
part: driver, emulator, each transport (pty, TCP, USB backend), store, solver, a
live daemon and the CLI. A module that is slow as a whole says so in
``pytestmark = pytest.mark.slow``, with the reason beside it.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

#: One URL per transport path to the emulator; the contract suite runs on each.
EMULATED_URLS = {
    "inprocess": "emulator://paper?seed=1",
    "pty": "emulator+pty://paper?seed=1",
    "tcp": "emulator+tcp://paper?seed=1",
    "usb": "emulator+usb://paper?seed=1",
}


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--device-url",
        metavar="URL",
        default=None,
        help="also run the contract suite against a real board at URL "
        "(e.g. usb://1209:0001 or serial:///dev/ttyUSB0); tests marked 'hardware' need it",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--device-url"):
        return
    skip = pytest.mark.skip(reason="needs a real board: pass --device-url URL")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "contract_url" not in metafunc.fixturenames:
        return
    params = [pytest.param(url, id=name) for name, url in EMULATED_URLS.items()]
    real = metafunc.config.getoption("--device-url")
    params.append(pytest.param(real, id="hardware", marks=pytest.mark.hardware))
    # Module scope: a module-scoped fixture (one camera per transport) may use it.
    metafunc.parametrize("contract_url", params, scope="module")


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A directory with a short path (Unix socket paths are limited to 107 bytes).

    Daemons that :func:`test_daemon.start_daemon` started in it and that still run
    are killed at teardown.
    """
    path = Path(tempfile.mkdtemp(prefix="mpd-", dir="/tmp"))
    try:
        yield path
    finally:
        from test_daemon import reap_daemons  # the daemon harness, imported only where used

        reap_daemons(path)
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="session")
def device_url(request: pytest.FixtureRequest) -> str | None:
    """The real board's URL from ``--device-url``, or None."""
    return request.config.getoption("--device-url")


class LoopbackLink:
    """A board-like byte pipe that sends back what it receives (a cable loopback).

    It has the emulator's interface, ``write``/``read``/``reset`` and an
    ``on_disconnect`` slot, so transports and servers can be tested byte for byte
    without the board's protocol.
    """

    def __init__(self) -> None:
        self._queue = bytearray()
        self.received = 0
        self.resets = 0
        self.on_disconnect = None

    def write(self, data: bytes) -> None:
        self.received += len(data)
        self._queue += data

    def read(self, max_bytes: int) -> bytes:
        out = bytes(self._queue[:max_bytes])
        del self._queue[:max_bytes]
        return out

    def reset(self) -> None:
        self.resets += 1
        self._queue.clear()


@pytest.fixture
def loopback() -> LoopbackLink:
    """A fresh :class:`LoopbackLink`."""
    return LoopbackLink()

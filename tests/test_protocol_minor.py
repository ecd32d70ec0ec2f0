"""Protocol 1.1 as a minor version: what it adds, and a 1.0 board still working.

The emulated board speaks 1.1 by default and 1.0 with ``firmware=1.0.0``.  A 1.1
host tells the two apart from IDENTIFY alone, talks to a 1.0 board exactly as a
1.0 host does for a 4-bucket unshifted sweep, and refuses a phase shift or 8
buckets on it in one line, before anything is captured.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import mpitof
from mpitof.capture.sweep import run_sweep
from mpitof.emulator import make_board
from mpitof.errors import SettingError
from mpitof.protocol import (
    MINOR_1_REGISTERS,
    BoardFlag,
    ErrorCode,
    ErrorReply,
    FrameHeader,
    IdentifyReply,
    PacketType,
    Register,
    RegisterAddress,
    RegisterValue,
    bucket_counts,
    bucket_mask,
    encode_packet,
)
from mpitof.protocol.framing import Decoder

OLD = "emulator://flat?seed=4&firmware=1.0.0"
NEW = "emulator://flat?seed=4&firmware=1.1.0"
NEEDS = "board firmware speaks protocol 1.0; {} needs 1.1 — update the firmware"


def ask(board, ptype, payload=b"", seq=1):
    board.write(encode_packet(ptype, seq, payload))
    (packet,) = list(Decoder().feed(board.read(1 << 20)))
    return packet


def identify(board) -> IdentifyReply:
    return IdentifyReply.unpack(ask(board, PacketType.IDENTIFY).payload)


# -- the codec ------------------------------------------------------------------------------


@given(st.lists(st.sampled_from(range(1, 17)), min_size=1, unique=True))
def test_bucket_mask_round_trip(counts):
    assert bucket_counts(bucket_mask(counts)) == tuple(sorted(counts))


def test_a_zero_mask_means_the_board_samples_its_fixed_count():
    assert bucket_counts(0) == (4,) and bucket_counts(0, 8) == (8,)


@given(st.integers(0, 0xFFFF), st.integers(0, 0xFFFF))
def test_identify_and_header_carry_the_new_fields(mask, steps):
    reply = dataclasses.replace(IdentifyReply.unpack(bytes(64)), bucket_counts=mask)
    packed = reply.pack()
    assert len(packed) == 64 and int.from_bytes(packed[34:36], "little") == mask
    assert IdentifyReply.unpack(packed) == reply
    shifted = dataclasses.replace(FrameHeader.unpack(bytes(64)), phase_shift_steps=steps)
    assert int.from_bytes(shifted.pack()[62:64], "little") == steps
    assert FrameHeader.unpack(shifted.pack()) == shifted


# -- the two boards -------------------------------------------------------------------------


def test_a_1_1_board_declares_what_it_adds():
    info = identify(make_board("flat", {"seed": "1", "firmware": "1.1.0"}))
    assert (info.protocol_major, info.protocol_minor) == (1, 1)
    assert info.flags == BoardFlag.EMULATOR | BoardFlag.PHASE_SHIFT | BoardFlag.BUCKETS
    assert bucket_counts(info.bucket_counts) == (4, 8) and info.buckets == 4


def test_a_1_0_board_declares_nothing_new_and_has_no_new_registers():
    board = make_board("flat", {"seed": "1", "firmware": "1.0.0"})
    info = identify(board)
    assert (info.protocol_minor, info.flags, info.bucket_counts, info.buckets) == (0, BoardFlag.EMULATOR, 0, 4)
    raw = ask(board, PacketType.IDENTIFY).payload
    assert raw[34:36] == b"\0\0"  # reserved in 1.0
    version = RegisterValue.unpack(ask(board, PacketType.READ_REG, RegisterAddress(Register.PROTOCOL_VERSION).pack()).payload)
    assert version.value == 0x0100
    for seq, address in enumerate(sorted(MINOR_1_REGISTERS), start=2):
        for ptype, payload in (
            (PacketType.READ_REG, RegisterAddress(address).pack()),
            (PacketType.WRITE_REG, RegisterValue(address, 0).pack()),
        ):
            reply = ask(board, ptype, payload, seq)
            assert reply.type == PacketType.ERROR
            assert ErrorReply.unpack(reply.payload).code == ErrorCode.BAD_ADDRESS


def test_the_host_tells_the_boards_apart_from_identify():
    with mpitof.open_camera(OLD) as old, mpitof.open_camera(NEW) as new:
        assert (old.info.protocol_version, old.info.phase_shift, old.info.bucket_counts) == ("1.0", False, (4,))
        assert (new.info.protocol_version, new.info.phase_shift, new.info.bucket_counts) == ("1.1", True, (4, 8))
        assert not old.info.buckets_settable and new.info.buckets_settable


# -- a 1.1 host and a 1.0 board -------------------------------------------------------------


def test_a_1_0_board_captures_a_4_bucket_sweep_as_before(tmp_path):
    """No 1.1 request reaches it, and the frames are those of the same board's 1.1 firmware."""
    sweeps = {}
    for url in (OLD, NEW):
        with mpitof.open_camera(url) as cam:
            sweeps[url] = run_sweep(cam, [3, 9, 20], 2000.0, path=tmp_path / f"{len(sweeps)}.h5", buckets=4,
                                    phase_shift_steps=0)
            counters = cam.transport.board.counters
            if url == OLD:
                assert counters["WRITE_REG"] == 0 and counters["READ_REG"] == 0
                assert not any(k.startswith("error_") for k in counters)
    old, new = sweeps[OLD], sweeps[NEW]
    assert old.raw.shape == (3, 4, 120, 160) and np.array_equal(old.raw, new.raw)
    assert old.phase_shift_steps.tolist() == [0, 0, 0]
    loaded = mpitof.load_sweep(tmp_path / "0.h5")
    assert loaded.buckets == 4 and loaded.metadata["device"]["protocol_version"] == "1.0"


@pytest.mark.parametrize(
    ("kwargs", "feature"),
    [({"buckets": 8}, "8-bucket sampling"), ({"phase_shift_steps": 12}, "phase shift")],
)
def test_a_1_0_board_refuses_the_new_settings_before_capturing(tmp_path, kwargs, feature):
    path = tmp_path / "refused.h5"
    with mpitof.open_camera(OLD) as cam:
        with pytest.raises(SettingError) as refused:
            run_sweep(cam, [3, 5], 2000.0, path=path, **kwargs)
        assert str(refused.value) == NEEDS.format(feature)
        assert cam.transport.board.exposures_started == 0
        assert cam.transport.board.counters["WRITE_REG"] == 0  # nothing was sent
    assert not path.exists()


def test_a_1_0_board_takes_4_buckets_and_no_shift_without_a_request():
    with mpitof.open_camera(OLD) as cam:
        assert cam.set_buckets(4) == 4 and cam.set_phase_shift(0) == (0, 0.0)
        assert cam.phase_steps_per_period == 0
        cam.set_frequency(3)
        assert cam.phase_steps_per_period == 0  # no phase shift on this board
        assert cam.transport.board.counters["WRITE_REG"] == 0


def _mpitof(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mpitof", *args], capture_output=True, text=True, timeout=120, check=False
    )


@pytest.mark.parametrize(
    ("url", "flags", "message"),
    [
        (OLD, ["--buckets", "8"], NEEDS.format("8-bucket sampling")),
        # The others only after the first: the same CLI path, one subprocess each.
        pytest.param(OLD, ["--phase-shift", "3"], NEEDS.format("phase shift"), marks=pytest.mark.slow),
        pytest.param(NEW, ["--buckets", "6"], "6 buckets not allowed (allowed: 4, 8)", marks=pytest.mark.slow),
        pytest.param(
            NEW, ["--phase-shift", "5000"],
            "phase shift 5000 steps is beyond the PLL's reach at n=3 (0..2015 steps of 2pi/2016)",
            marks=pytest.mark.slow,
        ),
    ],
)
def test_the_cli_refuses_in_one_line(tmp_path, url, flags, message):
    out = tmp_path / "x.h5"
    done = _mpitof("capture", "--device", url, "-f", "3,5", "-t", "1ms", "--no-solve", "--no-daemon", "-q",
                   "-o", str(out), *flags)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert lines == [f"mpitof capture: error: {message}"], done.stderr
    assert "Traceback" not in done.stderr and not out.exists()


def test_info_shows_what_the_board_can_do():
    for url, expected in ((NEW, (True, [4, 8], "1.1")), (OLD, (False, [4], "1.0"))):
        done = _mpitof("info", "--json", "--device", url)
        assert done.returncode == 0, done.stderr
        shown = json.loads(done.stdout)
        assert (shown["phase_shift"], shown["bucket_counts"], shown["protocol_version"]) == expected

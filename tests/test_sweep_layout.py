"""Crafted sweep files: every layout rule of ``docs/file-format.md`` ("Validation")
is checked when a file is opened, and ``inspect``, ``solve``, ``plot`` and
``mpitof.load_sweep`` each answer one line (exit 4, :class:`InvalidSweepFile`).

Each case starts from a real, solved capture and changes one thing with h5py.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mpitof
from mpitof.capture.decompose import decompose_file
from mpitof.cli.main import main
from mpitof.errors import InvalidSweepFile, StorageError

F = 9  # frequency slots of the base file
H, W = 30, 40  # its (small) sensor


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A real capture of F frequencies, solved with K = 3."""
    path = tmp_path_factory.mktemp("layout") / "base.h5"
    with mpitof.open_camera(f"emulator://paper?seed=4&width={W}&height={H}") as cam:
        cam.sweep(frequencies=F, integration_time_us=1000.0, path=path)
    decompose_file(path, max_components=3, noise_sigma=30.0)
    return path


def replace(group: h5py.Group, name: str, **kwargs) -> None:
    del group[name]
    group.create_dataset(name, **kwargs)


def resize(name: str, length: int) -> Callable[[h5py.File], None]:
    def change(h5: h5py.File) -> None:
        sweep = h5["entry/sweep"]
        old = sweep[name][...]
        replace(sweep, name, data=np.resize(old, length))

    return change


def delete(path: str) -> Callable[[h5py.File], None]:
    def change(h5: h5py.File) -> None:
        del h5[path]

    return change


def set_attr(path: str, name: str, value) -> Callable[[h5py.File], None]:  # noqa: ANN001
    def change(h5: h5py.File) -> None:
        h5[path].attrs[name] = value

    return change


def raw_of_shape(shape: tuple[int, ...], dtype: str = "u2") -> Callable[[h5py.File], None]:
    def change(h5: h5py.File) -> None:
        sweep = h5["entry/sweep"]
        del h5["entry/raw_frames/raw"]
        chunks = (1, *shape[1:]) if len(shape) == 4 and shape[0] else None
        replace(sweep, "raw", shape=shape, dtype=dtype, chunks=chunks, maxshape=None if chunks is None else shape)

    return change


def soft_link_loop(h5: h5py.File) -> None:
    sweep = h5["entry/sweep"]
    del h5["entry/raw_frames/raw"]
    del sweep["raw"]
    sweep["raw"] = h5py.SoftLink("/entry/sweep/loop")
    sweep["loop"] = h5py.SoftLink("/entry/sweep/raw")


def string_frequency(h5: h5py.File) -> None:
    replace(h5["entry/sweep"], "frequency_hz", data=np.array([b"61 MHz"] * F))


def nan_frequency(h5: h5py.File) -> None:
    h5["entry/sweep/frequency_hz"][3] = np.nan


def wrong_decomposition(shape: tuple[int, ...], name: str = "depth", dtype: str = "f4") -> Callable[[h5py.File], None]:
    def change(h5: h5py.File) -> None:
        replace(h5["entry/decomposition"], name, shape=shape, dtype=dtype)

    return change


def negative_index(h5: h5py.File) -> None:
    h5["entry/sweep/frequency_index"][2] = -3


def external_link(h5: h5py.File) -> None:
    h5["entry/sweep/host_time_elsewhere"] = h5py.ExternalLink("/etc/other.h5", "/data")


def external_raw(h5: h5py.File) -> None:
    del h5["entry/raw_frames/raw"]
    del h5["entry/sweep/raw"]
    h5["entry/sweep/raw"] = h5py.ExternalLink("/tmp/elsewhere.h5", "/raw")


def hard_link_cycle_and_calibration(h5: h5py.File) -> None:
    h5["entry/sweep/again"] = h5["entry"]  # a group linked into its own child: walks must end
    h5["entry/decomposition"].attrs["calibration"] = "cal.h5"
    h5["entry/decomposition"].attrs["calibration_amplitude"] = np.ones(F - 2)
    h5["entry/decomposition"].attrs["calibration_phase_rad"] = np.zeros(F - 2)


#: id -> (change, what the message names)
CASES: dict[str, tuple[Callable[[h5py.File], None], str]] = {
    # the thirteen reported
    "captured-short": (resize("captured", F - 1), "captured has shape (8,), but raw has 9 slots"),
    "captured-long": (resize("captured", F + 4), "captured has shape (13,), but raw has 9 slots"),
    "captured-missing": (delete("entry/sweep/captured"), "/entry/sweep/captured is missing"),
    "frequency_index-short": (resize("frequency_index", 2), "frequency_index has shape (2,), but raw has 9"),
    "frequency_index-long": (resize("frequency_index", 40), "frequency_index has shape (40,), but raw has 9"),
    "frequency_index-missing": (delete("entry/sweep/frequency_index"), "/entry/sweep/frequency_index is missing"),
    "raw-F0": (raw_of_shape((0, 4, H, W)), "raw has 0 frequency slots; a sweep has 1..77"),
    "raw-2**40": (raw_of_shape((2**40, 4, 120, 160)), "raw has 1099511627776 frequency slots"),
    "soft-link-loop": (soft_link_loop, "/entry/sweep/raw is a soft link to /entry/sweep/loop"),
    "frequency_hz-string": (string_frequency, "frequency_hz has type |S6, not floating point"),
    "frequency_hz-nan": (nan_frequency, "captured slot 3 (n=4) has frequency_hz nan"),
    "raw-3d": (raw_of_shape((F, 4, H * W)), "raw has shape (9, 4, 1200), not (F, N, H, W)"),
    "decomposition-shape": (wrong_decomposition((H, W, 3)), "depth has shape (30, 40, 3), not (K, 30, 40)"),
    # the three asked for besides
    "file_format-2": (set_attr("entry", "file_format", 2), "/entry@file_format is 2; this mpitof reads format 1"),
    "negative-index": (negative_index, "frequency index -3 is outside 1..77"),
    "external-link": (external_link, "host_time_elsewhere is an external link to /etc/other.h5"),
    # their neighbours
    "external-raw": (external_raw, "/entry/sweep/raw is an external link to /tmp/elsewhere.h5"),
    "file_format-text": (set_attr("entry", "file_format", "1"), "/entry@file_format is '1'"),
    "file_format-missing": (
        lambda h5: h5["entry"].attrs.__delitem__("file_format"), "/entry@file_format is missing"
    ),
    "raw-float": (raw_of_shape((F, 4, H, W), "f4"), "raw has type float32, not uint16"),
    "raw-3-buckets": (raw_of_shape((F, 3, H, W)), "raw has 3 buckets per frame, not 4 or 8"),
    "raw-beyond-sensor": (raw_of_shape((F, 4, 121, W)), "frames are 121 x 40 pixels; the sensor has at most 120 x 160"),
    "raw-78-slots": (raw_of_shape((78, 4, H, W)), "raw has 78 frequency slots"),
    "index-78": (lambda h5: h5["entry/sweep/frequency_index"].__setitem__(0, 78), "frequency index 78 is outside"),
    "index-repeated": (lambda h5: h5["entry/sweep/frequency_index"].__setitem__(0, 2), "repeats an index"),
    "captured-2": (lambda h5: h5["entry/sweep/captured"].__setitem__(0, 2), "values other than 0 and 1"),
    "frequency_hz-negative": (lambda h5: h5["entry/sweep/frequency_hz"].__setitem__(0, -1.0), "has frequency_hz -1.0"),
    "temperature-missing": (delete("entry/sweep/temperature_c"), "/entry/sweep/temperature_c is missing"),
    "timestamp-2d": (
        lambda h5: replace(h5["entry/sweep"], "timestamp", data=np.zeros((F, 2))), "timestamp has shape (9, 2)"
    ),
    "sweep-is-dataset": (
        lambda h5: (delete("entry/sweep")(h5), h5["entry"].create_dataset("sweep", data=1)),
        "/entry/sweep is a dataset, not a group",
    ),
    "status-unknown": (set_attr("entry", "status", "finished"), "/entry@status is 'finished'"),
    "status-number": (set_attr("entry", "status", 3), "/entry@status is not a string"),
    "device-not-object": (set_attr("entry", "device", "[1, 2]"), "/entry@device is not a JSON object"),
    "config-not-json": (set_attr("entry", "config", "{oops"), "/entry@config is not JSON"),
    "resumed-number": (set_attr("entry", "resumed", 5), "/entry@resumed is not a list of times"),
    "integration-nan": (set_attr("entry", "planned_integration_time_us", np.nan), "planned_integration_time_us is nan"),
    "count-shape": (wrong_decomposition((W, H), "count", "u1"), "count has shape (40, 30), not (30, 40)"),
    "amplitude-other-k": (wrong_decomposition((2, H, W), "amplitude"), "amplitude has 2 components, depth has 3"),
    "depth-missing": (delete("entry/decomposition/depth"), "/entry/decomposition/depth is missing"),
    "calibration-attrs": (hard_link_cycle_and_calibration, "calibration_amplitude is not 9 numbers"),
    "devices-not-list": (set_attr("entry", "devices", '{"serial_number": "x"}'), "/entry@devices is not a JSON list"),
    "device_index-outside": (
        lambda h5: h5["entry/sweep/device_index"].__setitem__(0, 5), "device_index names a device outside"
    ),
    "device_index-short": (resize("device_index", F - 1), "device_index has type int16 and shape (8,)"),
}


def crafted(base: Path, directory: Path, case: str) -> Path:
    path = directory / f"{case}.h5"
    shutil.copyfile(base, path)
    with h5py.File(path, "r+") as h5:
        CASES[case][0](h5)
    return path


def test_the_base_file_is_valid(base, capsys):
    sweep = mpitof.load_sweep(base)
    assert len(sweep) == F and sweep.decomposition["depth"].shape == (H, W, 3)
    assert main(["inspect", str(base)]) == 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", list(CASES))
def test_crafted_file_is_refused_with_one_line(base, case, tmp_path, capsys):
    path = crafted(base, tmp_path, case)
    expected = f"not a valid sweep file: {path}: "
    with pytest.raises(InvalidSweepFile) as info:
        mpitof.load_sweep(path)
    message = str(info.value)
    assert message.startswith(expected) and CASES[case][1] in message, message
    assert "\n" not in message
    for command in (["inspect"], ["solve", "-k", "3"], ["plot", "-o", str(tmp_path)]):
        assert main([*command, str(path)]) == 4, command
        captured = capsys.readouterr()
        assert captured.err == f"mpitof {command[0]}: error: {message}\n", captured.err
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.tmp-*"))


def test_resume_of_a_crafted_file_is_refused_before_it_is_touched(base, tmp_path):
    from mpitof.capture.store import SweepWriter

    path = crafted(base, tmp_path, "captured-short")
    before = path.read_bytes()
    with h5py.File(path, "r+") as h5:
        h5["entry"].attrs["status"] = "aborted"
    before = path.read_bytes()
    with pytest.raises(InvalidSweepFile, match="captured has shape"):
        SweepWriter.resume(path)
    assert path.read_bytes() == before and not list(tmp_path.glob("*.tmp-*"))


#: Changes a mutation can make to one dataset of a valid file.
MUTATIONS = ("delete", "truncate", "extend", "retype-string", "retype-float", "scalar", "to-group")
TARGETS = (
    "entry/sweep/raw", "entry/sweep/captured", "entry/sweep/frequency_index", "entry/sweep/frequency_hz",
    "entry/sweep/integration_time_us", "entry/sweep/frame_counter", "entry/sweep/timestamp",
    "entry/sweep/temperature_c", "entry/decomposition/depth", "entry/decomposition/amplitude",
    "entry/decomposition/count", "entry/decomposition/depth_std", "entry/decomposition/residual",
)

FLOAT_TARGETS = (
    "entry/sweep/frequency_hz", "entry/sweep/integration_time_us", "entry/sweep/timestamp",
    "entry/sweep/temperature_c", "entry/decomposition/depth", "entry/decomposition/amplitude",
    "entry/decomposition/depth_std", "entry/decomposition/residual",
)


def mutate(h5: h5py.File, target: str, mutation: str, size: int) -> None:
    group_name, name = target.rsplit("/", 1)
    group = h5[group_name]
    data = group[name][...]
    if target == "entry/sweep/raw":
        del h5["entry/raw_frames/raw"]
    del group[name]
    if mutation == "delete":
        return
    if mutation == "truncate":
        group.create_dataset(name, data=data[: size % max(len(data), 1)])
    elif mutation == "extend":
        group.create_dataset(name, data=np.concatenate([data] * (2 + size % 3)))
    elif mutation == "retype-string":
        group.create_dataset(name, data=np.full(data.shape[:1], b"x"))
    elif mutation == "retype-float":
        group.create_dataset(name, data=data.astype(np.float32) + 0.5)
    elif mutation == "scalar":
        group.create_dataset(name, data=size)
    else:
        group.create_group(name)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(target=st.sampled_from(TARGETS), mutation=st.sampled_from(MUTATIONS), size=st.integers(0, 100))
def test_any_single_mutation_of_a_valid_file_is_loaded_or_refused_in_one_line(base, tmp_path, target, mutation, size):
    path = tmp_path / "mutated.h5"
    shutil.copyfile(base, path)
    with h5py.File(path, "r+") as h5:
        mutate(h5, target, mutation, size)
    try:
        sweep = mpitof.load_sweep(path)
    except StorageError as exc:
        assert str(exc).startswith(f"not a valid sweep file: {path}: ") and "\n" not in str(exc)
        return
    # Accepted only where the layout allows it: an optional map removed, or floats
    # that stay floats of the same shape.
    optional = target in ("entry/decomposition/depth_std", "entry/decomposition/residual")
    assert (mutation == "delete" and optional) or (mutation == "retype-float" and target in FLOAT_TARGETS)
    assert len(sweep) == F


def test_the_emulator_makes_no_frames_a_sweep_file_refuses():
    from mpitof.errors import MpitofError

    for url in ("emulator://paper?width=161", "emulator://paper?height=121"):
        with pytest.raises(MpitofError, match="less than or equal to"):
            mpitof.open_camera(url)

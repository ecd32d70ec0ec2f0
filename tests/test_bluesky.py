"""The camera in Bluesky plans (``mpitof.bluesky``): a real RunEngine, real sweep
files, the emulator in process and a real daemon process.

Documents are checked against event-model's JSON schemas; the arrays a
StreamResource and its StreamDatum point at are read back from the file they name
and compared with what the file's own reader returns.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import h5py
import numpy as np
import pytest

pytest.importorskip("ophyd_async")

import bluesky.plans as bp  # noqa: E402
from bluesky import RunEngine  # noqa: E402
from bluesky.utils import FailedStatus, RunEngineInterrupted  # noqa: E402
from event_model import DocumentNames, schema_validators  # noqa: E402
from ophyd_async.core import init_devices  # noqa: E402

from mpitof.bluesky import (  # noqa: E402
    DaemonBackend,
    DirectBackend,
    SceneMotor,
    SweepSettings,
    TofDetector,
    abort_reason_wrapper,
)
from mpitof.bluesky.backends import COUNTERS, read_outcome  # noqa: E402
from mpitof.capture.reader import load_sweep  # noqa: E402
from mpitof.cli.main import main as cli_main  # noqa: E402
from mpitof.errors import SettingError  # noqa: E402

#: A small sensor, the ideal board: these tests are about the documents and the plans.
SMALL = "width=32&height=24&model=ideal"
SCENE = f"emulator://small-sheet?{SMALL}&seed=1"
#: Nine frequencies spanning the band: enough to separate the sheet from the wall.
FREQUENCIES = "8,16,24,32,40,48,56,64,72"
F = 9
#: Keyword arguments of SweepSettings for these tests.
PLAN = {"frequencies": FREQUENCIES, "integration_time_us": 2000.0, "max_components": 2}


class Documents:
    """Every document a RunEngine emits, validated against event-model's schema as it arrives."""

    def __init__(self) -> None:
        self.docs: list[tuple[str, dict[str, Any]]] = []

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        schema_validators[DocumentNames[name]].validate(doc)
        self.docs.append((name, doc))

    def of(self, name: str) -> list[dict[str, Any]]:
        return [doc for n, doc in self.docs if n == name]

    def clear(self) -> None:
        self.docs.clear()


@pytest.fixture(scope="module")
def engine() -> tuple[RunEngine, Documents]:
    RE = RunEngine(call_returns_result=True)
    documents = Documents()
    RE.subscribe(documents)
    return RE, documents


@pytest.fixture(scope="module")
def calibration(tmp_path_factory) -> Path:
    """A calibration of the board (EMU-00000001) on the flat target, over the test's frequencies."""
    path = tmp_path_factory.mktemp("calibration") / "cal.h5"
    device = f"emulator://flat?{SMALL}"
    code = cli_main(["calibrate", "-d", "2.0", "--phase-steps", "0", "-f", FREQUENCIES, "--device", device,
                     "-o", str(path), "-q"])
    assert code == 0 and path.is_file()
    return path


#: Back ends the tests opened, closed after each test (their camera or socket).
_OPENED: list[Any] = []


@pytest.fixture(autouse=True)
def _close_backends():
    yield
    while _OPENED:
        _OPENED.pop().close()


def detector(engine, backend, **settings: Any) -> TofDetector:
    _OPENED.append(backend)
    with init_devices():
        tof = TofDetector(backend, SweepSettings(**{**PLAN, **settings}))
    tof.timeout_margin_s = 60.0
    return tof


def stream_arrays(documents: Documents) -> dict[int, dict[str, np.ndarray]]:
    """Each event's arrays (by seq_num), read from the files their StreamResources name."""
    resources = {doc["uid"]: doc for doc in documents.of("stream_resource")}
    out: dict[int, dict[str, np.ndarray]] = {}
    for datum in documents.of("stream_datum"):
        resource = resources[datum["stream_resource"]]
        assert resource["mimetype"] == "application/x-hdf5"
        path = Path(urlparse(resource["uri"]).path)
        with h5py.File(path, "r") as h5:
            data = h5[resource["parameters"]["dataset"]][()][np.newaxis]  # one collection per event
        start, stop = datum["indices"]["start"], datum["indices"]["stop"]
        for seq in range(datum["seq_nums"]["start"], datum["seq_nums"]["stop"]):
            out.setdefault(seq, {})[resource["data_key"]] = data[start:stop][0]
        out[datum["seq_nums"]["start"]].setdefault("_path", path)  # type: ignore[arg-type]
    return out


def test_count_takes_three_sweeps_whose_documents_point_at_the_files(engine, tmp_path):
    RE, documents = engine
    documents.clear()
    backend = DirectBackend(SCENE, tmp_path)
    tof = detector(engine, backend)
    result = RE(bp.count([tof], num=3))
    assert result.exit_status == "success"
    names = [name for name, _ in documents.docs]
    assert names[0] == "start" and names[-1] == "stop" and names.count("event") == 3
    assert documents.of("stop")[0]["num_events"] == {"primary": 3}

    (descriptor,) = documents.of("descriptor")
    keys = descriptor["data_keys"]
    assert keys["tof-raw"]["shape"] == [1, F, 4, 24, 32] and keys["tof-raw"]["dtype_numpy"] == "<u2"
    assert keys["tof-depth"]["shape"] == [1, 2, 24, 32] and keys["tof-depth"]["units"] == "m"
    assert keys["tof-count"]["shape"] == [1, 24, 32] and keys["tof-count"]["dtype_numpy"] == "|u1"
    assert keys["tof-depth_std"]["units"] == "m" and keys["tof-amplitude"]["units"] == "counts"
    assert all(keys[f"tof-{k}"]["external"] == "STREAM:" for k in ("raw", "depth", "amplitude", "count", "depth_std"))
    config = descriptor["configuration"]["tof"]["data"]
    assert config["tof-frequencies"] == FREQUENCIES and config["tof-max_components"] == 2
    assert np.allclose(config["tof-frequency_hz"], [n * 793_700 for n in range(8, 73, 8)], rtol=1e-3)
    assert config["tof-readback_integration_time_us"] == pytest.approx(2000.0, rel=0.01)
    assert 20.0 < config["tof-temperature_c"] < 50.0
    assert config["tof-counters-frames"] >= F and config["tof-counters-retries"] == 0

    arrays = stream_arrays(documents)
    assert sorted(arrays) == [1, 2, 3]
    paths = [arrays[seq]["_path"] for seq in (1, 2, 3)]
    assert len(set(paths)) == 3 and [p.parent for p in paths] == [tmp_path] * 3
    for seq in (1, 2, 3):
        sweep = load_sweep(arrays[seq]["_path"])
        assert sweep.complete
        got = arrays[seq]
        assert got["tof-raw"].shape == tuple(keys["tof-raw"]["shape"][1:])
        np.testing.assert_array_equal(got["tof-raw"], sweep.raw)
        dec = sweep.decomposition
        for key in ("depth", "amplitude", "depth_std"):
            np.testing.assert_array_equal(got[f"tof-{key}"], np.moveaxis(dec[key], -1, 0))
        np.testing.assert_array_equal(got["tof-count"], dec["count"])
    readings = [event["data"]["tof-first_layer_depth_m"] for event in documents.of("event")]
    assert np.isfinite(readings).all()  # uncalibrated: the board's delay is in it (the scan test calibrates)
    assert_outcomes_are_the_files(tof)


def assert_outcomes_are_the_files(tof: TofDetector) -> None:
    """What the detector reported of each sweep (from memory) is what its file reads back."""
    for outcome in tof.outcomes:
        stored = read_outcome(outcome.path, {name: outcome.readback[name] for name in COUNTERS})
        assert (outcome.status, outcome.solved, outcome.shapes) == (stored.status, stored.solved, stored.shapes)
        assert outcome.first_layer_depth_m == stored.first_layer_depth_m or (
            np.isnan(outcome.first_layer_depth_m) and np.isnan(stored.first_layer_depth_m))
        assert outcome.readback.keys() == stored.readback.keys()
        for name, value in outcome.readback.items():
            np.testing.assert_array_equal(value, stored.readback[name])


def test_a_readout_window_of_the_plan_shapes_the_data_keys_and_the_files(engine, tmp_path):
    RE, documents = engine
    documents.clear()
    tof = detector(engine, DirectBackend(SCENE, tmp_path), frequencies="8,24,40,56,72", solve=False, roi="4:20,2:10")
    assert RE(abort_reason_wrapper(bp.count([tof]), [tof])).exit_status == "success"  # the wrapper leaves it alone
    assert documents.of("stop")[0]["reason"] == ""
    (descriptor,) = documents.of("descriptor")
    assert descriptor["data_keys"]["tof-raw"]["shape"] == [1, 5, 4, 8, 16]
    arrays = stream_arrays(documents)[1]
    assert arrays["tof-raw"].shape == (5, 4, 8, 16) and load_sweep(arrays["_path"]).roi == (4, 20, 2, 10)
    assert_outcomes_are_the_files(tof)


@pytest.mark.slow  # a multi-second scenario: calibration and five sweeps
def test_scan_of_the_sheet_is_followed_by_the_first_layer_within_a_centimetre(engine, tmp_path, calibration):
    RE, documents = engine
    documents.clear()
    backend = DirectBackend(SCENE, tmp_path)
    tof = detector(engine, backend, calibration=calibration)
    with init_devices():
        sheet = SceneMotor(backend, "sheet_distance_m")
    result = RE(bp.scan([tof], sheet, 0.3, 1.3, 5))
    assert result.exit_status == "success"
    events = documents.of("event")
    positions = [event["data"]["sheet_distance_m"] for event in events]
    assert positions == pytest.approx([0.3, 0.55, 0.8, 1.05, 1.3])
    depths = np.array([event["data"]["tof-first_layer_depth_m"] for event in events])
    assert np.all(np.abs(depths - positions) < 0.01), depths - positions
    # The same from the arrays the documents point at: the sheet's pixels.
    from mpitof.solver.layers import assign_layers

    arrays = stream_arrays(documents)
    for seq, position in zip(range(1, 6), positions, strict=True):
        got = arrays[seq]
        layers = assign_layers(got["tof-depth"], got["tof-amplitude"], got["tof-depth_std"])
        assert abs(layers.centre_m[0] - position) < 0.01
        with h5py.File(got["_path"], "r") as h5:
            assert h5["entry/decomposition"].attrs["calibration"] == str(calibration.resolve())
    assert backend.board.scene_parameter("sheet_distance_m") == pytest.approx(1.3)


def test_settings_the_board_refuses_fail_at_staging_with_its_reason(engine, tmp_path):
    RE, documents = engine
    documents.clear()
    tof = detector(engine, DirectBackend(SCENE, tmp_path), integration_time_us=5e6)
    with pytest.raises(FailedStatus) as info:
        RE(bp.count([tof]))
    assert isinstance(info.value.__cause__, SettingError)
    message = str(info.value.__cause__)
    assert message == "integration time 5e+06 us is outside the board's range 1..1e+06 us"
    assert "\n" not in message
    assert documents.of("start") == [] and list(tmp_path.iterdir()) == []
    tof = detector(engine, DirectBackend(SCENE, tmp_path), frequencies="1,90")
    with pytest.raises(FailedStatus) as info:
        RE(bp.count([tof]))
    assert str(info.value.__cause__) == "frequencies: index 90 is above the board's highest index 77; allowed 1..77"


def _when(predicate, then) -> threading.Thread:
    """Run ``then`` on a thread as soon as ``predicate`` holds (checked every millisecond)."""

    def run() -> None:
        deadline = time.monotonic() + 60
        while not predicate() and time.monotonic() < deadline:
            time.sleep(0.001)
        then()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


#: A real-time board: a 9-frame sweep of 20 ms frames takes long enough to interrupt it.
REALTIME = f"emulator://small-sheet?{SMALL}&seed=1&realtime=1"


@pytest.mark.slow  # a real-time board; the abort test runs the same stop path
def test_pause_mid_sweep_keeps_the_file_and_resume_finishes_the_count(engine, tmp_path):
    RE, documents = engine
    documents.clear()
    tof = detector(engine, DirectBackend(REALTIME, tmp_path), integration_time_us=20_000.0)
    _pause_in_the_second_sweep_then_resume(RE, documents, tof, tmp_path, "sweep-*.h5")


def _pause_in_the_second_sweep_then_resume(RE, documents, tof, directory: Path, pattern: str) -> None:
    """``bp.count([tof], num=2)`` paused in its second sweep, then resumed: the
    interrupted file is kept (aborted) and the point is taken again in a new one."""
    # Pause during the second sweep: one sweep done, the second one's frames coming in.
    pauser = _when(lambda: len(tof.outcomes) == 1 and tof.controller.frames_captured >= F + 2, RE.request_pause)
    with pytest.raises(RunEngineInterrupted):
        RE(bp.count([tof], num=2))
    pauser.join()
    assert RE.state == "paused"
    interrupted = sorted(directory.glob(pattern))[-1]
    assert load_sweep(interrupted).status == "aborted" and 0 < len(load_sweep(interrupted)) < F
    result = RE.resume()
    assert result.exit_status == "success"
    assert documents.of("stop")[0]["num_events"] == {"primary": 2}
    referenced = [arrays["_path"] for arrays in stream_arrays(documents).values()]
    assert interrupted not in referenced and len(referenced) == 2
    assert all(load_sweep(path).complete for path in referenced)
    assert len(list(directory.glob(pattern))) == 3  # the aborted one is kept


def test_abort_mid_sweep_keeps_the_file_marked_aborted_and_the_stop_document_says_so(engine, tmp_path, caplog):
    RE, documents = engine
    documents.clear()
    tof = detector(engine, DirectBackend(REALTIME, tmp_path), integration_time_us=20_000.0)
    aborter = _when(lambda: tof.controller.frames_captured >= 2, lambda: RE.abort("operator abort"))
    with pytest.raises(RunEngineInterrupted):
        RE(abort_reason_wrapper(bp.count([tof], num=3), [tof]))
    aborter.join()
    assert RE.state == "idle"
    (stop,) = documents.of("stop")
    assert stop["exit_status"] == "abort" and stop["reason"] == f"tof: sweep stopped: {tof.controller.interrupted}"
    (path,) = tmp_path.glob("sweep-*.h5")
    sweep = load_sweep(path)
    assert sweep.status == "aborted" and 2 <= len(sweep) < F
    assert documents.of("stream_datum") == []
    # What the stop document cannot say: the detector logs the kept file.
    assert tof.controller.interrupted == f"capture interrupted after {len(sweep)} of {F} frames; " \
        f"resume with: mpitof capture --resume {path}"
    assert f"tof: sweep stopped: {tof.controller.interrupted}" in caplog.messages


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    import shutil
    import tempfile

    from test_daemon import reap_daemons, running_daemon

    directory = Path(tempfile.mkdtemp(prefix="mpb-", dir="/tmp"))  # a short socket path
    try:
        with running_daemon(directory, device=SCENE, frequencies=FREQUENCIES, integration_time_us=2000.0,
                            solve=True, max_components=2) as running:
            yield running
    finally:
        reap_daemons(directory)
        shutil.rmtree(directory, ignore_errors=True)


@pytest.mark.slow  # a daemon process; the count test runs the detector's path
def test_count_through_the_daemon(engine, daemon):
    RE, documents = engine
    documents.clear()
    tof = detector(engine, DaemonBackend(daemon.socket))
    result = RE(bp.count([tof], num=3))
    assert result.exit_status == "success"
    (descriptor,) = documents.of("descriptor")
    assert descriptor["data_keys"]["tof-raw"]["shape"] == [1, F, 4, 24, 32]
    assert descriptor["configuration"]["tof"]["data"]["tof-counters-frames"] >= F  # read after the first sweep
    arrays = stream_arrays(documents)
    assert sorted(arrays) == [1, 2, 3]
    for seq in (1, 2, 3):
        path = arrays[seq]["_path"]
        assert path.parent == daemon.data / "bluesky"
        sweep = load_sweep(path)
        assert sweep.complete
        np.testing.assert_array_equal(arrays[seq]["tof-raw"], sweep.raw)
        np.testing.assert_array_equal(arrays[seq]["tof-count"], sweep.decomposition["count"])
    assert len({arrays[seq]["_path"] for seq in (1, 2, 3)}) == 3


@pytest.mark.slow  # a daemon process; the direct refusal test runs the same check
def test_the_daemon_refuses_at_staging_what_its_board_refuses(engine, daemon):
    RE, _ = engine
    tof = detector(engine, DaemonBackend(daemon.socket), integration_time_us=5e6)
    with pytest.raises(FailedStatus) as info:
        RE(bp.count([tof]))
    assert isinstance(info.value.__cause__, SettingError)
    assert str(info.value.__cause__) == "integration time 5e+06 us is outside the board's range 1..1e+06 us"


def test_the_motor_refuses_a_value_the_scene_refuses_and_a_device_without_a_scene(tmp_path):
    from mpitof.errors import ConfigError

    backend = DirectBackend(SCENE, tmp_path)
    _OPENED.append(backend)
    with pytest.raises(ConfigError, match="has no parameter 'nope'; its parameters: sheet_distance_m, wall_distance_m"):
        backend.board.scene_parameter("nope")
    with pytest.raises(ConfigError, match="Input should be greater than 0"):
        backend.board.set_scene_parameter("sheet_distance_m", -1.0)
    assert backend.board.scene_parameter("sheet_distance_m") == pytest.approx(1.2)
    assert backend.board.set_scene_parameter("sheet_distance_m", 0.7) == pytest.approx(0.7)
    assert backend.board.sensor.depth_m[0] == pytest.approx(0.7)  # the scene the next exposure renders
    pty = DirectBackend(f"emulator+pty://small-sheet?{SMALL}", tmp_path)
    try:
        with pytest.raises(ConfigError, match="only an in-process emulator"):
            pty.board  # noqa: B018
    finally:
        pty.close()


@pytest.mark.slow  # the count test runs the detector's path; this adds the adaptive capture
def test_an_adaptive_sweep_per_trigger(engine, tmp_path):
    from mpitof.capture.adaptive import AdaptiveSettings

    RE, documents = engine
    documents.clear()
    tof = detector(engine, DirectBackend(SCENE, tmp_path), frequencies="1:77",
                   adaptive=AdaptiveSettings(max_frames=8))
    assert RE(bp.count([tof])).exit_status == "success"
    (descriptor,) = documents.of("descriptor")
    assert descriptor["data_keys"]["tof-raw"]["shape"] == [1, 77, 4, 24, 32]  # one slot per candidate
    arrays = stream_arrays(documents)[1]
    sweep = load_sweep(arrays["_path"])
    assert sweep.metadata["mode"] == "adaptive" and len(sweep) <= 8
    np.testing.assert_array_equal(arrays["tof-count"], sweep.decomposition["count"])


#: The readout window of the windowed daemon's configuration ([sweep] roi): 16 x 8 pixels.
WINDOW = "4:20,2:10"


@pytest.fixture(scope="module")
def windowed_daemon():
    """A daemon on a real-time board whose configuration reads out a window ([sweep] roi)."""
    import shutil
    import tempfile

    from test_daemon import reap_daemons, running_daemon, write_config

    directory = Path(tempfile.mkdtemp(prefix="mpw-", dir="/tmp"))  # a short socket path
    config = write_config(directory, device=REALTIME, frequencies=FREQUENCIES, integration_time_us=2000.0,
                          solve=True, max_components=2)
    text = config.read_text()
    config.write_text(text.replace("[solver]", f'roi = "{WINDOW}"\n[solver]', 1))
    try:
        with running_daemon(directory, config=config) as running:
            yield running
    finally:
        reap_daemons(directory)
        shutil.rmtree(directory, ignore_errors=True)


@pytest.mark.slow  # a daemon process; the direct window test runs the same shapes
def test_the_data_keys_follow_the_daemons_window_and_the_plans(engine, windowed_daemon):
    RE, documents = engine
    for roi, shape in ((None, [8, 16]), ("0:8,0:6", [6, 8])):
        documents.clear()
        tof = detector(engine, DaemonBackend(windowed_daemon.socket, output=f"window-{shape[1]}/"), roi=roi)
        assert RE(bp.count([tof])).exit_status == "success"
        (descriptor,) = documents.of("descriptor")
        keys = descriptor["data_keys"]
        assert keys["tof-raw"]["shape"] == [1, F, 4, *shape] and keys["tof-count"]["shape"] == [1, *shape]
        arrays = stream_arrays(documents)[1]
        assert arrays["tof-raw"].shape == (F, 4, *shape) and arrays["tof-depth"].shape == (2, *shape)
        np.testing.assert_array_equal(arrays["tof-raw"], load_sweep(arrays["_path"]).raw)
        assert predicted_shapes(tof) == {key: keys[key]["shape"] for key in keys}


def predicted_shapes(tof: TofDetector) -> dict[str, list[int]]:
    """The data keys' shapes ``describe()`` predicts when staged, before any sweep."""
    from bluesky.run_engine import call_in_bluesky_event_loop

    async def staged() -> dict[str, Any]:
        tof.controller.outcomes.clear()  # what it predicts, not what the last file holds
        await tof.stage()
        try:
            return await tof.describe()
        finally:
            await tof.unstage()

    return {key: value["shape"] for key, value in call_in_bluesky_event_loop(staged()).items()}


@pytest.mark.slow  # a daemon process on a real-time board
def test_pause_mid_sweep_through_the_daemon_keeps_its_file_and_resume_takes_the_point_again(engine, windowed_daemon):
    RE, documents = engine
    documents.clear()
    tof = detector(engine, DaemonBackend(windowed_daemon.socket, output="paused/"), integration_time_us=20_000.0)
    _pause_in_the_second_sweep_then_resume(RE, documents, tof, windowed_daemon.data / "paused", "*.h5")


@pytest.mark.slow  # a daemon process on a real-time board
def test_abort_mid_sweep_through_the_daemon_cancels_its_sweep_and_keeps_the_file(engine, windowed_daemon):
    RE, documents = engine
    documents.clear()
    backend = DaemonBackend(windowed_daemon.socket, output="aborted/")
    tof = detector(engine, backend, integration_time_us=20_000.0)
    aborter = _when(lambda: tof.controller.frames_captured >= 2, lambda: RE.abort("operator abort"))
    with pytest.raises(RunEngineInterrupted):
        RE(bp.count([tof], num=3))
    aborter.join()
    assert RE.state == "idle"
    (stop,) = documents.of("stop")
    assert stop["exit_status"] == "abort"
    (path,) = (windowed_daemon.data / "aborted").glob("*.h5")
    sweep = load_sweep(path)
    assert sweep.status == "aborted" and 2 <= len(sweep) < F
    assert documents.of("stream_datum") == []
    (job,) = [job for job in backend.client.sweeps()["sweeps"] if job["plan"]["output"] == "aborted/"]
    assert job["state"] == "cancelled" and job["runs"][0]["state"] == "aborted"
    assert tof.controller.interrupted is not None and str(path) in tof.controller.interrupted

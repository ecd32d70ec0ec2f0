"""The viewer's parts without a browser: the event hub, the frame and map encodings,
the front's token and CSRF rules, the file payloads, ``mpitof view``'s refusals, and a
real daemon's event stream (frames, decomposition, layer endpoints) followed by
``mpitof capture``.  The page itself is tested in a browser in test_viewer_browser.py.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from mpitof.cli.main import main
from mpitof.daemon.events import EventHub, encode_images
from mpitof.errors import SettingError, SolverError
from mpitof.solver.layers import assign_layers
from mpitof.viewer import data as viewer_data
from mpitof.viewer.front import COOKIE, file_app

URL = "emulator://paper?width=16&height=12&model=ideal&seed=2"


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A solved and an unsolved 16x12 sweep file (9 frequencies, K = 2)."""
    directory = tmp_path_factory.mktemp("viewer-files")
    solved, raw = directory / "solved.h5", directory / "raw.h5"
    mp = pytest.MonkeyPatch()
    mp.setenv("XDG_CONFIG_HOME", str(directory / "no-config"))
    try:
        common = ["--no-daemon", "--device", URL, "-f", "1:9", "-t", "10ms", "--max-components", "2", "-q"]
        assert main(["capture", *common, "-o", str(solved)]) == 0
        assert main(["capture", *common, "--no-solve", "-o", str(raw)]) == 0
    finally:
        mp.undo()
    return {"solved": solved, "raw": raw}


# --------------------------------------------------------------------------- event hub


class _Frame:
    def __init__(self, buckets: np.ndarray, n: int = 3):
        self.buckets = buckets
        self.frequency_index = n
        self.frequency_hz = n * 793_650.0


def test_frame_images_decode_to_the_frames_amplitude_and_phase():
    rng = np.random.default_rng(0)
    buckets = rng.integers(0, 4000, size=(4, 6, 8)).astype(np.uint16)
    wire = encode_images(buckets)
    m = buckets.astype(float)
    z = (m[0] - m[2]) + 1j * (m[3] - m[1])
    amp = np.frombuffer(base64.b64decode(wire["amplitude"]), np.uint8).reshape(6, 8) / 255 * wire["amplitude_max"]
    phase = np.frombuffer(base64.b64decode(wire["phase"]), np.uint8).reshape(6, 8) / 256 * 2 * math.pi
    assert (wire["width"], wire["height"]) == (8, 6)
    assert np.max(np.abs(amp - np.abs(z))) <= wire["amplitude_max"] / 255
    assert np.max(np.abs(np.angle(np.exp(1j * (phase - np.angle(z)))))) <= 2 * math.pi / 256 + 1e-9
    assert len(wire["amplitude"]) == math.ceil(6 * 8 / 3) * 4  # one byte per pixel, base64


def test_a_slow_subscriber_loses_its_oldest_events_and_publishing_never_waits():
    hub = EventHub(queue_size=4)
    stopping = {"now": False}

    async def scenario() -> list[bytes]:
        stream = hub.stream(stopping=lambda: stopping["now"])
        received = [await stream.__anext__()]  # hello: subscribed
        for i in range(1000):  # nobody reads meanwhile: a publish that waited for the reader would hang here
            hub.publish_frame(1, 1, i + 1, _Frame(np.full((4, 2, 3), i, dtype=np.uint16)))
        received.append(await stream.__anext__())  # "dropped"
        for _ in range(4):
            received.append(await stream.__anext__())
        stopping["now"] = True
        await stream.aclose()
        return received

    received = asyncio.run(scenario())
    assert received[0].startswith(b"retry: 1000\nevent: hello\n")
    assert received[1] == b'event: dropped\ndata: {"dropped": 996}\n\n'
    frames = [json.loads(chunk.split(b"data: ", 1)[1]) for chunk in received[2:]]
    assert [f["sequence"] for f in frames] == [997, 998, 999, 1000]  # the newest kept
    assert all(set(f) >= {"amplitude", "phase", "daemon_ms", "frequency_index"} for f in frames)
    assert hub.subscribers == 0


def test_an_event_is_encoded_once_for_every_subscriber():
    hub = EventHub()
    calls = []

    async def scenario() -> list[bytes]:
        streams = [hub.stream(stopping=lambda: False) for _ in range(3)]
        for s in streams:
            await s.__anext__()
        hub.publish("frame", {"sequence": 1}, late=lambda: calls.append(1) or {"amplitude": "AA=="})
        out = [await s.__anext__() for s in streams]
        for s in streams:
            await s.aclose()
        return out

    out = asyncio.run(scenario())
    assert calls == [1] and len(set(out)) == 1 and b'"amplitude":"AA=="' in out[0]


# --------------------------------------------------------------------------- file payloads


def decode(m: dict[str, Any], shape: tuple[int, int]) -> np.ndarray:
    q = np.frombuffer(base64.b64decode(m["data"]), "<u2").reshape(shape).astype(float)
    return np.where(q == 65535, np.nan, m["lo"] + q / 65534 * (m["hi"] - m["lo"]))


def test_layer_maps_are_the_layers_of_assign_layers_with_their_own_ranges(files):
    from mpitof.capture.reader import load_sweep

    payload = viewer_data.layers_payload(files["solved"])
    dec = load_sweep(files["solved"]).decomposition
    layers = assign_layers(np.moveaxis(dec["depth"], -1, 0), np.moveaxis(dec["amplitude"], -1, 0),
                           np.moveaxis(dec["depth_std"], -1, 0))
    assert len(payload["layers"]) == layers.count >= 2
    shape = (payload["height"], payload["width"])
    assert shape == (12, 16)
    for k, layer in enumerate(payload["layers"]):
        depth = decode(layer["depth"], shape)
        np.testing.assert_array_equal(np.isnan(depth), np.isnan(layers.depth[k]))  # "no path" kept apart
        lo, hi = layer["depth"]["lo"], layer["depth"]["hi"]
        # The colour range is the layer's own (robust percentiles): depths beyond it are drawn at its ends.
        assert np.nanmax(np.abs(depth - np.clip(layers.depth[k], lo, hi))) <= (hi - lo) / 65534
        assert layer["depth"]["unit"] == "m" and layer["amplitude"]["unit"] == "counts"
        assert lo < layers.centre_m[k] < hi
        assert layer["bounds_m"] == [float(v) for v in layers.bounds_m[k]]
    hist = payload["histogram"]
    assert len(hist["edges_m"]) == len(hist["mixed"]) + 1 and len(hist["layers"]) == layers.count
    assert sum(hist["mixed"]) > 0.9 * 16 * 12


def test_pixel_data_has_the_fitted_model_over_the_measured_phasors(files):
    p = viewer_data.pixel_payload(files["solved"], 12, 6)
    assert len(p["frequency_hz"]) == 9 and p["frequency_hz"] == sorted(p["frequency_hz"])
    assert 1 <= len(p["paths"]) <= 2 and all(path["depth_std_m"] > 0 for path in p["paths"])
    measured = np.array(p["magnitude"]) * np.exp(1j * np.array(p["phase_rad"]))
    model = np.array(p["model_magnitude"]) * np.exp(1j * np.array(p["model_phase_rad"]))
    assert np.linalg.norm(measured - model) < 0.15 * np.linalg.norm(measured)  # K = 2 on up to 3 paths
    with pytest.raises(SettingError, match="outside the 16x12 maps"):
        viewer_data.pixel_payload(files["solved"], 16, 0)


def test_payloads_are_computed_once_per_version_of_the_file(files, tmp_path):
    import os

    from mpitof.capture.decompose import decompose_file

    path = tmp_path / "again.h5"
    shutil.copy2(files["solved"], path)
    viewer_data.clear_cache()
    first = viewer_data.layers_payload(path)
    assert viewer_data.layers_payload(path) is first  # a second click: the cached payload, nothing read
    assert viewer_data.pixel_payload(path, 3, 4)["paths"]
    assert viewer_data.cached_files() == 1
    # Re-solved with K = 1: the new decomposition is served, never the cached one.
    stat = path.stat()
    decompose_file(path, max_components=1)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # even with the old modification time
    again = viewer_data.layers_payload(path)
    assert again is not first and again != first
    assert len(viewer_data.pixel_payload(path, 3, 4)["paths"]) == 1
    # Bounded: the least recently used files are forgotten.
    for k in range(viewer_data.CACHE_SIZE + 1):
        copy = tmp_path / f"copy{k}.h5"
        shutil.copy2(files["solved"], copy)
        viewer_data.layers_payload(copy)
    assert viewer_data.cached_files() == viewer_data.CACHE_SIZE


def test_an_unsolved_file_is_refused_naming_mpitof_solve(files):
    with pytest.raises(SolverError, match="run mpitof solve"):
        viewer_data.layers_payload(files["raw"])


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 16x12 paper scene on the realistic board, solved with a phase-step calibration."""
    import mpitof
    from mpitof.calibration import calibrate_phase_steps, save_calibration
    from mpitof.calibration.capture import capture_calibration
    from mpitof.capture.decompose import decompose_file
    from mpitof.capture.sweep import run_sweep

    directory = tmp_path_factory.mktemp("viewer-calibrated")
    small, indices, t_us = "width=16&height=12", list(range(1, 21)), 47_000.0
    frames = capture_calibration(f"emulator://flat?distance_m=2&seed=3&{small}", indices, t_us, phase_steps=32)
    cal, _ = calibrate_phase_steps(frames, 2.0)
    save_calibration(cal, directory / "cal.h5")
    with mpitof.open_camera(f"emulator://paper?seed=4&{small}") as camera:
        run_sweep(camera, indices, t_us, path=directory / "paper.h5")
    decompose_file(directory / "paper.h5", calibration=directory / "cal.h5")
    return directory / "paper.h5"


@pytest.mark.slow  # a phase-step calibration of the realistic board; the ideal model's line has a fast test above
def test_the_model_line_of_a_calibrated_file_is_the_solvers_fit(calibrated):
    ratios = [
        (p := viewer_data.pixel_payload(calibrated, x, y))["model_residual"] / p["residual"]
        for y in range(12) for x in range(16)
    ]
    # The line goes through the measured points as the solver's fit does: its residual.  (The
    # solver's recorded residual is a little below the exact one of its answer on some pixels.)
    assert abs(float(np.median(ratios)) - 1.0) < 1e-3 and 0.99 < min(ratios) and max(ratios) < 1.15
    for x, y in [(2, 3), (12, 6)]:  # three paths on the left, two on the right
        p = viewer_data.pixel_payload(calibrated, x, y)
        assert p["model"].startswith("calibrated with cal.h5: harmonic atoms")
        measured = np.array(p["magnitude"]) * np.exp(1j * np.array(p["phase_rad"]))
        model = np.array(p["model_magnitude"]) * np.exp(1j * np.array(p["model_phase_rad"]))
        # Ideal atoms at the recorded depths (the line before the calibration was used) miss by far more.
        f = np.array(p["frequency_hz"])
        ideal = sum(q["amplitude"] * np.exp(4j * math.pi * f * q["depth_m"] / 299_792_458.0) for q in p["paths"])
        assert np.linalg.norm(measured - model) < 0.2 * np.linalg.norm(measured - ideal)
    assert viewer_data.layers_payload(calibrated)["calibrated"] is True


# --------------------------------------------------------------------------- the front


def test_the_front_needs_its_token_and_a_same_site_post(files):
    app = file_app(files["solved"], "s3cret")

    async def scenario() -> None:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1:9") as http:
            assert (await http.get("/")).status_code == 401
            assert (await http.get("/viewer/file/layers")).status_code == 401
            assert (await http.get("/?token=wrong")).status_code == 403
            assert (await http.get("/static/viewer.js", headers={"Authorization": "Bearer nope"})).status_code == 403
            page = await http.get("/?token=s3cret")
            assert page.status_code == 200 and "<canvas" in page.text
            assert "HttpOnly" in page.headers["set-cookie"] and "SameSite=Strict" in page.headers["set-cookie"]
            assert http.cookies.get(COOKIE) == "s3cret"
            assert (await http.get("/viewer/mode")).json()["mode"] == "file"  # the cookie alone now
            assert (await http.get("/viewer/file/pixel?x=1&y=1")).json()["x"] == 1
            assert (await http.get("/viewer/file/pixel?x=99&y=1")).status_code == 422
            assert (await http.post("/viewer/mode")).status_code == 403  # no CSRF header
            foreign = await http.post("/viewer/mode", headers={"X-Mpitof-Viewer": "1", "Origin": "http://evil.example"})
            assert foreign.status_code == 403 and foreign.json()["error"]["code"] == "csrf"
            assert (await http.get("/static/other.js")).status_code == 404

    asyncio.run(scenario())


def test_mpitof_view_refusals_are_one_line(files, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "no-config"))
    assert main(["view", "--host", "0.0.0.0", str(files["solved"])]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "not a loopback address" in err and "--allow-remote" in err
    assert main(["view", "--socket", str(tmp_path / "none.sock")]) == 3
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no capture daemon" in err
    assert main(["view", str(files["raw"])]) == 5
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "mpitof solve" in err


# --------------------------------------------------------------------------- a real daemon


@pytest.fixture(scope="module")
def daemon() -> Iterator[Any]:
    from test_daemon import running_daemon

    directory = Path(tempfile.mkdtemp(prefix="mpv-", dir="/tmp"))
    try:
        with running_daemon(directory, device=URL, frequencies="1:9", solve=True, max_components=2) as d:
            yield d
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def read_events(http: httpx.Client, until: str, into: list[tuple[str, dict[str, Any], int]]) -> None:
    with http.stream("GET", "/v1/events", timeout=httpx.Timeout(30.0)) as response:
        assert response.headers["content-type"].startswith("text/event-stream")
        kind = None
        for line in response.iter_lines():
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: "):
                into.append((kind or "", json.loads(line[6:]), len(line) - 6))
                if kind == until:
                    return


@pytest.mark.slow  # a daemon, a sweep and its decomposition; the hub and the payloads have fast tests above
def test_the_daemon_streams_frames_and_the_decomposition_and_serves_its_layers(daemon):
    import threading

    events: list[tuple[str, dict[str, Any], int]] = []
    with daemon.http() as http, daemon.client() as client:
        reader = threading.Thread(target=read_events, args=(http, "decomposition", events), daemon=True)
        reader.start()
        deadline = time.monotonic() + 10
        while not events and time.monotonic() < deadline:  # the hello: subscribed
            time.sleep(0.01)
        job = client.submit({"frequencies": "1:9", "integration_time_us": 10_000, "max_components": 2})
        reader.join(60)
        assert not reader.is_alive()
        frames = [data for kind, data, _ in events if kind == "frame" and data["sweep"] == job["id"]]
        assert [f["sequence"] for f in frames] == list(range(1, 10))
        assert [f["frequency_index"] for f in frames] == list(range(1, 10))
        assert all(f["width"] == 16 and f["height"] == 12 for f in frames)
        states = [data["state"] for kind, data, _ in events if kind == "sweep" and data["id"] == job["id"]]
        assert states[0] == "queued" and "capturing" in states and states[-1] == "done"
        decomposition = events[-1][1]
        assert decomposition["state"] == "done"
        layers = http.get(decomposition["layers_url"]).json()
        assert layers["width"] == 16 and layers["layers"]
        pixel = http.get(decomposition["pixel_url"], params={"x": 3, "y": 4}).json()
        assert pixel["x"] == 3 and pixel["paths"]
        missing = http.get(f"/v1/sweeps/{job['id']}/runs/7/layers")
        assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"


@pytest.mark.slow  # a second sweep; the stream itself is covered just above
def test_capture_through_the_daemon_follows_the_event_stream(daemon, monkeypatch, capsys):
    from mpitof.daemon import follow

    seen: list[follow.EventWatch] = []
    original = follow.EventWatch.__init__

    def recording(self: follow.EventWatch, *args: Any, **kwargs: Any) -> None:
        original(self, *args, **kwargs)
        seen.append(self)

    monkeypatch.setattr(follow.EventWatch, "__init__", recording)
    monkeypatch.setattr(follow, "POLL_S", 30.0)  # polling would take minutes: the events must drive it
    monkeypatch.setenv("XDG_CONFIG_HOME", str(daemon.directory / "no-config"))
    code = main(["capture", "--config", str(daemon.config), "-f", "1:9", "-t", "10ms", "-q"])
    assert code == 0, capsys.readouterr().err
    assert seen and seen[0].events >= 9

"""The viewer in a real browser: Debian's chromium, headless, driven by Playwright.

One daemon (emulator, 32x24, ideal board, 77 frequencies, solver on) and one
``mpitof view`` front serve this module; the page submits a sweep, shows its live
frames and its decomposition, and the inspector answers a click.  The frame delays
(daemon to page) and bytes per frame are written to ``viewer-figures.json`` beside
the screenshots: under ``tmp_path``'s module directory, and copied to
``$MPITOF_ARTIFACTS`` when it is set.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from clihelp import cli_env

pytestmark = pytest.mark.slow  # a browser, a daemon and a 77-frame sweep: seconds, end to end

playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")

DEVICE = "emulator://paper?width=32&height=24&model=ideal&seed=3"
WAIT_MS = 60_000


def chromium_path() -> str | None:
    """The system chromium, or None."""
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return None


CHROMIUM = chromium_path()
if CHROMIUM is None:
    pytest.skip("no chromium on PATH (apt-get install chromium, as .ci/run does)", allow_module_level=True)


def start_front(args: list[str], directory: Path) -> tuple[subprocess.Popen, str]:
    """Start ``mpitof view ARGS`` and return it with the URL it prints."""
    log = directory / "view.log"
    with log.open("ab") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mpitof", "view", *args],
            cwd=directory, env=cli_env(), stdout=subprocess.PIPE, stderr=stderr, text=True,
        )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("open http://"):
        stop(proc)
        raise AssertionError(f"mpitof view printed {line!r}; stderr: {log.read_text()}")
    return proc, line.split()[1]


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    if proc.stdout is not None:
        proc.stdout.close()


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Where screenshots and figures go; copied to $MPITOF_ARTIFACTS at the end."""
    out = tmp_path_factory.mktemp("viewer-artifacts")
    yield out
    target = os.environ.get("MPITOF_ARTIFACTS")
    if target:
        Path(target).mkdir(parents=True, exist_ok=True)
        for item in out.iterdir():
            shutil.copy2(item, Path(target) / item.name)


@pytest.fixture(scope="module")
def daemon() -> Iterator[Any]:
    from test_daemon import running_daemon

    directory = Path(tempfile.mkdtemp(prefix="mpv-", dir="/tmp"))
    try:
        with running_daemon(
            directory, device=DEVICE, frequencies="1:77", integration_time_us=10_000.0, solve=True, max_components=3
        ) as d:
            yield d
    finally:
        shutil.rmtree(directory, ignore_errors=True)


@pytest.fixture(scope="module")
def front(daemon: Any) -> Iterator[str]:
    proc, url = start_front(["--socket", str(daemon.socket)], daemon.directory)
    try:
        yield url
    finally:
        stop(proc)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        try:
            yield b
        finally:
            b.close()


#: JS: how many pixels of a canvas are neither black nor the "no path" colour, and how many colours it has.
CANVAS_INK = """(c) => {
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let ink = 0; const colours = new Set();
  for (let i = 0; i < d.length; i += 4) {
    const r = d[i], g = d[i + 1], b = d[i + 2];
    colours.add((r << 16) | (g << 8) | b);
    if (!(r === 0 && g === 0 && b === 0) && !(r === 255 && g === 0 && b === 255)) ink++;
  }
  return [ink, colours.size];
}"""


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]


def test_live_page_submits_a_sweep_shows_its_frames_and_decomposition(daemon, front, browser, artifacts):
    page = browser.new_page(viewport={"width": 1300, "height": 1600})
    page.goto(front)
    page.wait_for_function("document.getElementById('connection').textContent === 'live'", timeout=WAIT_MS)
    # Submit from the page's own form (through the front, with its token cookie and CSRF header).
    page.fill("input[name=frequencies]", "1:77")
    page.fill("input[name=integration_time_us]", "10000")
    page.fill("input[name=max_components]", "3")
    page.click("#submit-button")
    page.wait_for_function("document.getElementById('submit-result').textContent.includes('queued')", timeout=WAIT_MS)
    page.wait_for_function("window.mpitofViewer.frames.length >= 1", timeout=WAIT_MS)
    page.screenshot(path=str(artifacts / "viewer-live.png"), full_page=True)
    page.wait_for_function("window.mpitofViewer.decompositions >= 1", timeout=WAIT_MS)
    frames = page.evaluate("window.mpitofViewer.frames")
    assert [f["sequence"] for f in frames] == list(range(1, 78))
    # The live frame changed as frames arrived: each frequency's phase image differs.
    assert len({f["signature"] for f in frames}) > 70
    for canvas in ("#frame-amplitude", "#frame-phase"):
        ink, colours = page.eval_on_selector(canvas, CANVAS_INK)
        assert ink > 0 and colours > 10, canvas
    # The decomposition: every layer's depth and amplitude maps, the count map, the histogram.
    maps = page.query_selector_all("#layers canvas.map")
    assert len(maps) >= 4
    for canvas in maps + [page.query_selector("#histogram")]:
        ink, colours = canvas.evaluate(CANVAS_INK)
        assert ink > 0 and colours > 1
    ink, _ = page.eval_on_selector("#count-map", CANVAS_INK)  # one colour where every pixel has K paths
    assert ink > 0
    assert "m" in page.inner_text("#layers .bar")  # colour bars carry their unit
    # The inspector: click the middle of the first depth map.
    maps[0].click()
    page.wait_for_function("document.querySelectorAll('#pixel-paths li').length >= 1", timeout=WAIT_MS)
    assert "±" in page.inner_text("#pixel-paths")
    for canvas in ("#plot-magnitude", "#plot-phase"):
        ink, _ = page.eval_on_selector(canvas, CANVAS_INK)
        assert ink > 0
    page.screenshot(path=str(artifacts / "viewer-decomposition.png"), full_page=True)
    delays = [f["delay_ms"] for f in frames]
    sizes = [f["bytes"] for f in frames]
    figures = {
        "frames": len(frames),
        "delay_ms_median": statistics.median(delays),
        "delay_ms_p95": percentile(delays, 95),
        "bytes_per_frame": statistics.median(sizes),
        "sensor": "32x24",
    }
    (artifacts / "viewer-figures.json").write_text(json.dumps(figures, indent=2) + "\n")
    print("viewer figures:", figures)
    assert all(d >= -5.0 for d in delays)  # one clock: the page never sees a frame before the daemon has it
    page.close()


def test_the_page_opens_on_the_latest_decomposition(daemon, front, browser):
    from test_daemon import wait_sweep

    with daemon.client() as client:
        done = [s for s in client.sweeps(limit=20)["sweeps"] if any(r["solve"]["state"] == "done" for r in s["runs"])]
        if not done:  # run alone: decompose one
            job = client.submit({"frequencies": "1:20", "integration_time_us": 10_000, "max_components": 2})
            done = [wait_sweep(client, job["id"])]
    latest = done[-1]
    run = [r for r in latest["runs"] if r["solve"]["state"] == "done"][-1]
    page = browser.new_page(viewport={"width": 1300, "height": 1400})
    page.goto(front)
    # No event and no click: the page shows the newest decomposed run by itself.
    page.wait_for_function("window.mpitofViewer.decompositions >= 1", timeout=WAIT_MS)
    assert page.inner_text("#dec-title").startswith(f"sweep {latest['id']} run {run['number']}:")
    assert page.query_selector_all("#layers canvas.map")
    assert "model:" in page.inner_text("#dec-info")
    page.close()


def test_requests_without_the_right_token_are_refused(front):
    base, token = front.split("/?token=")
    with httpx.Client(base_url=base) as http:
        assert http.get("/").status_code == 401
        assert http.get("/v1/status").status_code == 401
        assert http.get("/v1/events").status_code == 401
        assert http.get("/?token=wrong").status_code == 403
        assert http.get("/", headers={"Authorization": "Bearer wrong"}).status_code == 403
        # The token alone is not enough for a POST: it needs the page's header (CSRF).
        plan = {"frequencies": "1:5", "integration_time_us": 1000}
        refused = http.post("/v1/sweeps", json=plan, headers={"Authorization": f"Bearer {token}"})
        assert refused.status_code == 403 and refused.json()["error"]["code"] == "csrf"
        cross = http.post(
            "/v1/queue/pause",
            headers={"Authorization": f"Bearer {token}", "X-Mpitof-Viewer": "1", "Origin": "http://evil.example"},
        )
        assert cross.status_code == 403
        assert http.get("/v1/status", headers={"Authorization": f"Bearer {token}"}).status_code == 200


def test_recorded_file_without_a_daemon(daemon, browser, artifacts):
    from test_daemon import wait_sweep

    solved = sorted(daemon.data.glob("*.h5"))
    if not solved:  # run alone: capture one
        with daemon.client() as client:
            job = client.submit({"frequencies": "1:20", "integration_time_us": 10_000, "max_components": 2})
            solved = [Path(wait_sweep(client, job["id"])["runs"][0]["path"])]
    proc, url = start_front([str(solved[-1])], daemon.directory)
    try:
        page = browser.new_page(viewport={"width": 1300, "height": 1400})
        page.goto(url)
        page.wait_for_function("window.mpitofViewer.decompositions >= 1", timeout=WAIT_MS)
        assert page.is_hidden("#live") and page.is_hidden("#controls")  # no live frames, no controls
        maps = page.query_selector_all("#layers canvas.map")
        assert maps
        ink, colours = maps[0].evaluate(CANVAS_INK)
        assert ink > 0 and colours > 1
        maps[-1].click()
        page.wait_for_function("document.querySelectorAll('#pixel-paths li').length >= 1", timeout=WAIT_MS)
        page.screenshot(path=str(artifacts / "viewer-file.png"), full_page=True)
        page.close()
    finally:
        stop(proc)

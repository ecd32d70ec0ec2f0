"""Adaptive plans through the daemon: captured in stages into one complete file per
sweep, a spent budget ending the run complete with its reason, continuous repetition,
and the plans the daemon refuses."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import h5py
import pytest
from test_daemon import Daemon, running_daemon, wait_for, wait_sweep

from mpitof.capture.reader import load_sweep

pytestmark = pytest.mark.slow  # a daemon process and several staged sweeps; the planner's own tests are fast


@pytest.fixture(scope="module")
def daemon() -> Iterator[Daemon]:
    directory = Path(tempfile.mkdtemp(prefix="mpd-", dir="/tmp"))
    try:
        with running_daemon(
            directory, device="emulator://flat?width=16&height=12&model=ideal&seed=1",
            frequencies="77", solve=True, max_components=1,
        ) as d:
            yield d
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def test_a_spent_budget_ends_the_run_complete_with_its_reason(daemon):
    with daemon.client() as client:
        # Reachable (best 4.5 mm with every frequency), not in 9 frames.
        job = client.submit({"output": "budget.h5", "adaptive": {"target_depth_std_m": 0.006, "max_frames": 9}})
        assert job["plan"]["adaptive"] == {"target_depth_std_m": 0.006, "max_frames": 9, "max_time_s": None}
        job = wait_sweep(client, job["id"])
    assert job["state"] == "done", job
    run = job["runs"][0]
    assert run["state"] == "complete" and run["solve"]["state"] == "done", run
    assert "budget" in run["finished_reason"] and run["stages"] >= 1
    sweep = load_sweep(daemon.data / "budget.h5")
    assert sweep.complete and len(sweep) == run["frames_total"] <= 9
    assert sweep.decomposition is not None
    with h5py.File(daemon.data / "budget.h5", "r") as h5:
        assert "adaptive" in h5["entry"]


def test_a_reachable_target_ends_when_every_pixel_meets_it(daemon):
    with daemon.client() as client:
        job = wait_sweep(client, client.submit({"adaptive": {"target_depth_std_m": 0.05}})["id"])
    run = job["runs"][0]
    assert job["state"] == "done" and run["state"] == "complete", job
    assert run["frames_total"] < 77 and run["finished_reason"]
    assert load_sweep(run["path"]).complete


def test_continuous_adaptive_sweeps_one_file_each(daemon):
    with daemon.client() as client:
        job = client.submit({"continuous": True, "output": "loop/", "adaptive": {"max_frames": 8}})
        wait_for(lambda: client.sweep(job["id"])["runs_done"] >= 2, "two adaptive repetitions")
        client.cancel(job["id"])
        job = wait_sweep(client, job["id"])
    complete = [r for r in job["runs"] if r["state"] == "complete"]
    assert len(complete) >= 2 and all(r["finished_reason"] for r in complete)
    assert len({r["path"] for r in complete}) == len(complete)


@pytest.mark.parametrize(
    ("plan", "status", "words"),
    [
        ({"adaptive": {"max_frames": 2}, "max_components": 1}, 400, "2K+1"),
        ({"adaptive": {}, "frequencies": "1:2", "max_components": 1}, 400, "candidate"),
        ({"adaptive": {"target_depth_std_m": -1.0}}, 422, "target_depth_std_m"),
        ({"adaptive": {}, "resume": "x.h5"}, 422, "adaptive"),
    ],
)
def test_bad_adaptive_plans_are_refused(daemon, plan, status, words):
    with daemon.http() as http:
        response = http.post("/v1/sweeps", json=plan)
    assert response.status_code == status, response.text
    assert words in response.text


def test_auto_exposure_through_the_daemon_records_the_choice(daemon):
    with daemon.client() as client:
        job = client.submit({"frequencies": "1:4", "auto_exposure": True, "output": "auto.h5", "solve": False})
        assert job["plan"]["auto_exposure"] is True
        job = wait_sweep(client, job["id"])
    assert job["state"] == "done", job
    sweep = load_sweep(daemon.data / "auto.h5")
    choice = sweep.metadata["auto_exposure"]
    assert sweep.complete and set(sweep.integration_time_us) == {choice["integration_time_us"]}
    with daemon.http() as http:
        both = http.post("/v1/sweeps", json={"auto_exposure": True, "integration_time_us": 1000.0})
    assert both.status_code == 422 and "not both" in both.text


def test_a_window_through_the_daemon_and_back_to_the_whole_sensor(daemon):
    with daemon.client() as client:
        windowed = client.submit({"frequencies": "1:4", "roi": "4:12,2:8", "output": "win.h5", "solve": False})
        assert windowed["plan"]["roi"] == [4, 12, 2, 8]
        whole = client.submit({"frequencies": "1:4", "output": "whole.h5", "solve": False})
        assert wait_sweep(client, windowed["id"])["state"] == "done"
        assert wait_sweep(client, whole["id"])["state"] == "done"
    win, full = load_sweep(daemon.data / "win.h5"), load_sweep(daemon.data / "whole.h5")
    assert win.roi == (4, 12, 2, 8) and win.raw.shape[2:] == (6, 8)
    assert full.roi is None and full.raw.shape[2:] == (12, 16)
    with daemon.http() as http:
        outside = http.post("/v1/sweeps", json={"roi": "0:17,0:4"})
        empty = http.post("/v1/sweeps", json={"roi": "4:4,0:4"})
    assert outside.status_code == 400 and "outside the 16x12 sensor" in outside.text
    assert empty.status_code == 400 and "empty along x" in empty.text

"""Adaptive sweeps on disk: the file's layout, what ``complete`` means for it, an
interrupt and its resume, a kill -9 and its resume, and every reader of sweep files
on an adaptive one.

Most tests use :class:`FixedPlanner`, whose stages are known in advance; those with
the real planner read which frequencies it chose from the file's stage log.
"""

from __future__ import annotations

import signal
import threading
import time
from typing import Any

import h5py
import numpy as np
import pytest
from clihelp import popen

import mpitof
from mpitof.capture.adaptive import (
    AdaptiveSettings,
    StageDecision,
    adaptive_sweep,
    resume_adaptive_sweep,
)
from mpitof.capture.decompose import decompose_file
from mpitof.capture.layout import open_sweep_file
from mpitof.capture.reader import load_sweep
from mpitof.capture.sweep import resume_sweep, run_sweep
from mpitof.cli.inspect import summary
from mpitof.cli.main import main
from mpitof.errors import CaptureInterrupted, DeviceError, SettingError, StorageError

URL = "emulator://paper?width=32&height=24&model=ideal&seed=3"
T_US = 2000.0
CANDIDATES = tuple(range(1, 31))
#: FixedPlanner's stages: the first, then two more; then it finishes.
PLAN = ((1, 8, 15, 22, 30), (29, 28, 27), (20, 21))


class FixedPlanner:
    """A planner whose stages are fixed: ``plan[0]`` first, then ``plan[1]``, ... then
    finished with ``reason`` (and ``budget_exhausted``).  It records what it was shown."""

    def __init__(self, settings: AdaptiveSettings, plan=PLAN, *, reason="plan done", budget=False) -> None:
        self.settings = settings
        self.plan = plan
        self.reason = reason
        self.budget = budget
        self.seen: list[tuple[int, tuple[int, ...], float]] = []

    @property
    def decomposition(self) -> Any:
        return None

    def first_stage(self) -> StageDecision:
        return StageDecision(0, tuple(self.plan[0]), False, "first stage: fixed")

    def next_stage(self, sweep, *, stage: int, elapsed_s: float) -> StageDecision:
        self.seen.append((stage, tuple(int(n) for n in sweep.frequency_index), elapsed_s))
        if stage < len(self.plan):
            return StageDecision(stage, tuple(self.plan[stage]), False, f"stage {stage}: fixed", frames_so_far=len(sweep))
        return StageDecision(stage, (), True, self.reason, frames_so_far=len(sweep), budget_exhausted=self.budget)


def settings(**kwargs: Any) -> AdaptiveSettings:
    base: dict[str, Any] = {"candidates": CANDIDATES, "integration_time_us": T_US, "max_components": 1}
    return AdaptiveSettings(**{**base, **kwargs})


def order_of(plan) -> list[int]:
    return [n for stage in plan for n in stage]


def test_file_layout_and_complete(tmp_path):
    path = tmp_path / "a.h5"
    with mpitof.open_camera(URL) as cam:
        result = adaptive_sweep(cam, settings(), path=path, planner=FixedPlanner(settings()), config={"x": 1})
    assert [s.frequencies for s in result.stages] == [*PLAN, ()]
    assert result.reason == "plan done"
    with h5py.File(path, "r") as h5:
        entry = h5["entry"]
        assert entry.attrs["status"] == "complete" and entry.attrs["mode"] == "adaptive"
        slots = h5["entry/sweep/frequency_index"][...].tolist()
        assert slots == list(CANDIDATES)  # one slot per candidate, made up front
        captured = h5["entry/sweep/captured"][...].astype(bool)
        group = entry["adaptive"]
        order = group["capture_order"][...]
        stage = group["stage"][...]
        skipped = group["skipped"][...].astype(bool)
        assert (skipped == ~captured).all()
        want = order_of(PLAN)
        assert [slots[i] for i in np.argsort(np.where(order < 0, 999, order))][: len(want)] == want
        assert sorted(order[captured].tolist()) == list(range(len(want)))
        assert (order[~captured] == -1).all() and (stage[~captured] == -1).all()
        for k, freqs in enumerate(PLAN):
            assert sorted(np.asarray(slots)[stage == k].tolist()) == sorted(freqs)
        rows = [bytes(r).decode() for r in group["stage_log"][...]]
        logged = [StageDecision.from_json(r) for r in rows if r]
        assert logged == list(result.stages)
        assert group.attrs["finished"] and group.attrs["finished_reason"] == "plan done"
        assert not group.attrs["budget_exhausted"]
        assert AdaptiveSettings.from_json(group.attrs["settings"]).candidates == CANDIDATES

    sweep = load_sweep(path)
    assert sweep.complete and sweep.metadata["missing_indices"] == []
    assert sweep.frequency_index.tolist() == want  # capture order
    assert np.array_equal(result.sweep.raw, sweep.raw)
    meta = sweep.metadata["adaptive"]
    assert meta["capture_order"] == want
    assert meta["skipped_indices"] == sorted(set(CANDIDATES) - set(want))
    assert meta["stage_of_frame"] == [k for k, s in enumerate(PLAN) for _ in s]
    assert [StageDecision(**{**r, "frequencies": tuple(r["frequencies"])}) for r in meta["stages"]] == list(result.stages)
    assert meta["stage_elapsed_s"][0] == 0.0 and meta["stage_elapsed_s"][-1] >= len(want) * T_US * 1e-6


def test_budget_end_is_complete_with_its_reason(tmp_path):
    path = tmp_path / "b.h5"
    with mpitof.open_camera("emulator://flat?width=32&height=24&model=ideal&seed=2") as cam:
        result = cam.adaptive_sweep(settings(target_depth_std_m=1e-6, max_frames=7), path=path)
    sweep = load_sweep(path)
    meta = sweep.metadata["adaptive"]
    assert sweep.status == "complete" and sweep.complete
    assert 1 <= len(sweep) <= 7
    assert meta["budget_exhausted"] and meta["finished_reason"] == result.reason
    assert result.stages[-1].finished and result.stages[-1].budget_exhausted
    logged = [n for row in meta["stages"] for n in row["frequencies"]]
    assert sorted(logged) == sorted(sweep.frequency_index.tolist())
    assert len(meta["skipped_indices"]) == len(CANDIDATES) - len(sweep)
    assert result.decomposition is not None  # the planner's, of every frame captured


def test_stop_mid_stage_aborts_keeps_frames_and_resume_completes(tmp_path):
    path = tmp_path / "c.h5"
    stop = threading.Event()
    events = []

    def progress(event):
        events.append((event.done, event.total))
        if event.done == len(PLAN[0]) + 1:  # the first frame of stage 1
            stop.set()

    with mpitof.open_camera(URL) as cam:
        with pytest.raises(CaptureInterrupted, match="resume with: mpitof capture --resume"):
            adaptive_sweep(cam, settings(), path=path, planner=FixedPlanner(settings()), progress=progress, stop=stop)
    assert events[-1] == (len(PLAN[0]) + 1, len(PLAN[0]) + len(PLAN[1]))  # total: frames planned so far
    aborted = load_sweep(path)
    assert aborted.status == "aborted"
    assert aborted.frequency_index.tolist() == order_of(PLAN)[: len(PLAN[0]) + 1]
    assert aborted.metadata["missing_indices"] == sorted(PLAN[1][1:])  # the stage's rest, not the skipped
    assert aborted.metadata["adaptive"]["skipped_indices"] == []

    planner = FixedPlanner(settings())
    with mpitof.open_camera(URL) as cam:
        result = resume_adaptive_sweep(cam, path, planner=planner)
    sweep = load_sweep(path)
    assert sweep.complete
    assert sweep.frequency_index.tolist() == order_of(PLAN)  # every frame once, in order
    assert np.array_equal(sweep.raw[: len(aborted)], aborted.raw)  # the frames kept are the ones captured
    assert [s.frequencies for s in result.stages] == [*PLAN, ()]
    # The rebuilt planner was shown what it saw the first time, then the rest.
    assert [(s, sorted(f)) for s, f, _ in planner.seen] == [
        (k, sorted(order_of(PLAN[:k]))) for k in range(1, len(PLAN) + 1)
    ]
    assert sweep.metadata["adaptive"]["finished"]
    assert len(sweep.metadata["resumed"]) == 1


def test_resume_rebuilds_the_planner_from_the_file(tmp_path):
    """The real planner, interrupted after its first stage: the resume rebuilds it from
    the stored settings and finishes; no frequency is captured twice."""
    path = tmp_path / "d.h5"
    stop = threading.Event()
    url = "emulator://flat?width=32&height=24&model=ideal&seed=5"
    chosen = settings(target_depth_std_m=0.016, max_frames=9)  # reachable (best 12 mm), not by 9 frames
    with mpitof.open_camera(url) as cam:
        with pytest.raises(CaptureInterrupted):
            adaptive_sweep(cam, chosen, path=path, progress=lambda e: e.done == 2 and stop.set(), stop=stop)
        assert load_sweep(path).status == "aborted"
        result = resume_adaptive_sweep(cam, path)
    sweep = load_sweep(path)
    assert sweep.complete and len(sweep) <= 9
    indices = sweep.frequency_index.tolist()
    assert len(set(indices)) == len(indices)
    logged = [n for row in sweep.metadata["adaptive"]["stages"] for n in row["frequencies"]]
    assert logged == indices  # the log's stages, captured in their order
    assert result.stages[-1].budget_exhausted


def test_readers_on_an_adaptive_file(tmp_path, capsys):
    path = tmp_path / "e.h5"
    with mpitof.open_camera(URL) as cam:
        adaptive_sweep(cam, settings(), path=path, planner=FixedPlanner(settings()))
    with open_sweep_file(path):  # the layout validator
        pass
    solved = decompose_file(path, max_components=2)
    sweep = load_sweep(path)
    assert sweep.decomposition is not None and solved.lines()
    assert sweep.decomposition["count"].shape == (24, 32)
    info = summary(str(path))
    assert info["status"] == "complete" and info["frames_captured"] == len(order_of(PLAN))
    assert info["missing_indices"] == [] and info["adaptive"]["finished_reason"] == "plan done"
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "stage 0: n = 1,8,15,22,30 (5): first stage: fixed" in out
    assert "stage 2: n = 20,21 (2): stage 2: fixed" in out
    assert f"{len(CANDIDATES) - 10} skipped on purpose" in out and "end: plan done" in out
    assert main(["solve", str(path), "-k", "1"]) == 0
    assert "decomposition: method=auto, K<=1" in capsys.readouterr().out


@pytest.mark.slow  # matplotlib; the other readers are checked in the fast test above
def test_plot_of_an_adaptive_file(tmp_path):
    pytest.importorskip("matplotlib")
    path = tmp_path / "p.h5"
    with mpitof.open_camera(URL) as cam:
        adaptive_sweep(cam, settings(), path=path, planner=FixedPlanner(settings()))
    assert main(["solve", str(path), "-k", "1"]) == 0
    assert main(["plot", str(path), "-o", str(tmp_path / "figures")]) == 0
    figures = list((tmp_path / "figures").glob("*.png"))
    assert figures and all(p.stat().st_size > 0 for p in figures)


def test_plain_and_adaptive_resumes_refuse_each_others_files(tmp_path):
    stop = threading.Event()
    with mpitof.open_camera(URL) as cam:
        with pytest.raises(CaptureInterrupted):
            run_sweep(cam, [1, 2, 3, 4], T_US, path=tmp_path / "plain.h5", stop=stop,
                      progress=lambda e: stop.set())
        with pytest.raises(CaptureInterrupted):
            adaptive_sweep(cam, settings(), path=tmp_path / "adaptive.h5", planner=FixedPlanner(settings()),
                           stop=stop)
        with pytest.raises(StorageError, match="is an adaptive sweep; resume it with"):
            resume_sweep(cam, tmp_path / "adaptive.h5")
        with pytest.raises(StorageError, match="is not an adaptive sweep"):
            resume_adaptive_sweep(cam, tmp_path / "plain.h5")
    assert load_sweep(tmp_path / "adaptive.h5").status == "aborted"  # still resumable


def test_a_planner_asking_for_a_captured_frequency_is_refused_and_the_file_kept(tmp_path):
    path = tmp_path / "f.h5"
    with mpitof.open_camera(URL) as cam:
        with pytest.raises(SettingError, match="asks again for frequency index 8, captured already"):
            adaptive_sweep(cam, settings(), path=path, planner=FixedPlanner(settings(), plan=((1, 8), (8, 9))))
    sweep = load_sweep(path)
    assert sweep.status == "aborted" and sweep.frequency_index.tolist() == [1, 8]


@pytest.mark.slow  # the driver's reconnect window; the stop test covers the same abort path
def test_a_device_fault_mid_stage_leaves_the_file_aborted_with_its_frames(tmp_path):
    path = tmp_path / "g.h5"
    url = URL + "&faults=disconnect_at:7,disconnect_s:60"  # unplugged for good at the 7th exposure
    with mpitof.open_camera(url, timeout_s=0.1, retries=1, reconnect_timeout_s=0.2) as cam:
        with pytest.raises(DeviceError):
            adaptive_sweep(cam, settings(), path=path, planner=FixedPlanner(settings()))
    sweep = load_sweep(path)
    assert sweep.status == "aborted" and 1 <= len(sweep) < len(order_of(PLAN))
    assert sweep.frequency_index.tolist() == order_of(PLAN)[: len(sweep)]
    assert sweep.metadata["missing_indices"]  # what the interrupted stage still lacks


def test_an_unreachable_target_after_the_first_stage_keeps_the_frames(tmp_path):
    class Refusing(FixedPlanner):
        def next_stage(self, sweep, *, stage, elapsed_s):
            raise SettingError("the target depth std 1 um is below what 77 frequencies reach (2.1 mm)")

    path = tmp_path / "h.h5"
    with mpitof.open_camera(URL) as cam:
        with pytest.raises(SettingError, match="below what 77 frequencies reach"):
            adaptive_sweep(cam, settings(), path=path, planner=Refusing(settings()))
    sweep = load_sweep(path)
    assert sweep.status == "aborted" and sweep.frequency_index.tolist() == list(PLAN[0])


def test_a_reason_too_long_for_the_log_is_shortened(tmp_path):
    path = tmp_path / "l.h5"
    with mpitof.open_camera(URL) as cam:
        result = adaptive_sweep(cam, settings(), path=path, planner=FixedPlanner(settings(), reason="x" * 10_000))
    assert result.reason.endswith(" ...") and len(result.stages[-1].to_json()) <= 4096
    assert load_sweep(path).metadata["adaptive"]["finished_reason"] == result.reason


def test_in_memory_adaptive_sweep(tmp_path):
    with mpitof.open_camera(URL) as cam:
        result = cam.adaptive_sweep(settings(), planner=FixedPlanner(settings()))
    assert result.sweep.path is None and result.sweep.status == "complete"
    assert result.sweep.frequency_index.tolist() == order_of(PLAN)
    assert result.sweep.metadata["adaptive"]["capture_order"] == order_of(PLAN)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_kill9_mid_sweep_leaves_a_readable_file_that_resumes(tmp_path):
    url = "emulator://flat?width=32&height=24&model=ideal&seed=6&realtime=1"
    args = ("--no-daemon", "--device", url, "-f", "1:40", "-t", "50ms", "--max-components", "1",
            "--target-depth-std", "2mm", "--max-frames", "20", "--no-solve", "-q")  # best 1.5 mm
    proc = popen("capture", "--adaptive", *args, "-o", "k.h5", cwd=tmp_path)
    path = tmp_path / "k.h5"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # kill once the second stage has begun
            if path.exists():
                try:
                    if len(load_sweep(path).metadata["adaptive"]["stages"]) >= 2 and len(load_sweep(path)) >= 6:
                        break
                except StorageError:
                    pass
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.communicate(timeout=60)
    killed = load_sweep(path)
    assert killed.status == "in_progress" and len(killed) >= 6
    assert main(["capture", "--resume", str(path), "--no-daemon", "--device", url, "--no-solve", "-q"]) == 0
    sweep = load_sweep(path)
    assert sweep.complete and len(sweep) <= 20
    indices = sweep.frequency_index.tolist()
    assert indices[: len(killed)] == killed.frequency_index.tolist()
    assert len(set(indices)) == len(indices)
    assert np.array_equal(sweep.raw[: len(killed)], killed.raw)

"""The adaptive planner on small emulated frames, through the stage loop and the real emulator.

A flat-target calibration of the ideal board (no phase steps) is applied, so the
planner decomposes with real amplitudes and designs with the board's ``h(f)``;
one slow test runs the realistic board with a phase-step calibration.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from mpitof.calibration import calibrate_phase_steps, calibrate_sweeps
from mpitof.calibration.capture import capture_calibration, capture_target
from mpitof.capture.adaptive import AdaptiveSettings, capture_stages
from mpitof.capture.adaptive.planner import AdaptivePlanner, first_stage_indices
from mpitof.capture.decompose import decompose_sweep
from mpitof.capture.sweep import run_sweep
from mpitof.driver import open_camera
from mpitof.emulator import make_board
from mpitof.errors import SettingError, TargetUnreachable

SMALL = "width=32&height=24"
ALL = list(range(1, 78))
T_US = 47_000.0


def url(scene: str, seed: int = 1, model: str = "ideal") -> str:
    return f"emulator://{scene}?{SMALL}&model={model}&seed={seed}"


@pytest.fixture(scope="module")
def calibration():
    flat = capture_target(f"emulator://flat?distance_m=2&seed=3&{SMALL}&model=ideal", ALL, T_US)
    cal, _ = calibrate_sweeps([flat], [2.0])
    return cal


@pytest.fixture(scope="module")
def full_sheet(calibration):
    """The small-sheet scene's full sweep, decomposed, and its truth (paths per pixel)."""
    with open_camera(url("small-sheet")) as camera:
        sweep = run_sweep(camera, ALL, T_US)
    result, _ = decompose_sweep(sweep, max_components=3, calibration=calibration)
    _, gamma = make_board("small-sheet", {"seed": "1", "width": "32", "height": "24", "model": "ideal"}).sensor.true_components()
    return result, (gamma > 0).sum(axis=-1)


def adaptive(scene: str, calibration, **settings):
    planner = AdaptivePlanner(AdaptiveSettings(**settings), calibration=calibration)
    with open_camera(url(scene)) as camera:
        return capture_stages(camera, planner), planner


def test_the_first_stage_spans_the_band_in_doubling_steps():
    assert first_stage_indices(tuple(ALL), 7) == (1, 3, 7, 15, 31, 54, 77)
    picks = first_stage_indices(tuple(range(10, 41)), 5)
    assert len(picks) == 5 and picks[0] == 10 and picks[-1] == 40
    assert first_stage_indices((2, 4, 6), 7) == (2, 4, 6)
    assert first_stage_indices(tuple(ALL), 3) == (1, 9, 77)
    first = AdaptivePlanner(AdaptiveSettings(max_components=3)).first_stage()
    assert first.frequencies == (1, 3, 7, 15, 31, 47, 63, 77)  # 8: what the noise estimate needs
    first = AdaptivePlanner(AdaptiveSettings(max_components=5)).first_stage()
    assert len(first.frequencies) == 11 and min(first.frequencies) == 1 and max(first.frequencies) == 77
    assert not first.finished and "spanning the band" in first.reason


def test_a_flat_wall_meets_the_target_in_few_frames(calibration):
    result, planner = adaptive("flat", calibration, target_depth_std_m=0.65e-3)
    last = result.stages[-1]
    assert last.finished and not last.budget_exhausted
    assert "meets the target of 0.65 mm" in last.reason
    assert len(result.sweep) <= 16
    dec = result.decomposition
    assert np.mean(np.asarray(dec.count) == 1) >= 0.99
    assert np.mean(np.asarray(dec.depth_std)[..., 0] <= 0.65e-3) >= 0.99
    # After the spanning first stage, the design asks for the top of the band.
    assert min(result.stages[1].frequencies) >= 60
    assert re.fullmatch(r"\d+ pixels short of 0.65 mm: \d+ frequencies of most depth information "
                        r"\(n=[\d,]+\).*", result.stages[1].reason)
    indices = [int(n) for n in result.sweep.frequency_index]
    assert len(set(indices)) == len(indices)  # each index at most once


def test_a_two_path_region_keeps_the_span_and_counts_two(calibration, full_sheet):
    full, truth = full_sheet
    two = truth == 2
    assert 0.05 < two.mean() < 0.15  # the sheet covers about a tenth of the field
    std = np.asarray(full.depth_std)[np.asarray(full.count) == 2]
    target = 2.5 * float(np.median(np.nanmax(std, axis=-1)))  # the two-path pixels can reach it
    result, planner = adaptive("small-sheet", calibration, target_depth_std_m=target)
    count = np.asarray(result.decomposition.count)
    assert np.mean(count[two] == 2) >= 0.99 and np.mean(count[~two] == 1) >= 0.99
    later = [n for stage in result.stages[1:] for n in stage.frequencies]
    assert later and min(later) < 60 < max(later)  # two paths need more than the top of the band
    assert result.stages[-1].finished and not result.stages[-1].budget_exhausted


def test_pixels_that_no_frequency_can_fix_are_not_chased(calibration, full_sheet):
    full, truth = full_sheet
    target = 2 * float(np.median(np.asarray(full.depth_std)[np.asarray(full.count) == 1][:, 0]))
    result, planner = adaptive("small-sheet", calibration, target_depth_std_m=target)
    last = result.stages[-1]
    assert last.finished and not last.budget_exhausted and len(result.sweep) < 30
    # The sheet's two-path pixels cannot reach a single path's target with all 77.
    given_up = int(re.search(r"(\d+) given up \((\d+) cannot reach it", last.reason).group(2))
    assert given_up >= 0.9 * int((truth == 2).sum())
    assert np.mean(np.asarray(result.decomposition.count)[truth == 2] == 2) >= 0.99


def test_the_frame_budget_stops_with_its_reason(calibration):
    result, _ = adaptive("flat", calibration, target_depth_std_m=0.4e-3, max_frames=9)
    last = result.stages[-1]
    assert len(result.sweep) == 9
    assert last.finished and last.budget_exhausted
    assert last.reason.startswith("frame budget of 9 spent;") and "short of 0.4 mm" in last.reason


def test_the_time_budget_stops_with_its_reason(calibration):
    result, _ = adaptive("flat", calibration, target_depth_std_m=0.4e-3, max_time_s=0.5)
    last = result.stages[-1]
    assert last.finished and last.budget_exhausted
    assert last.reason.startswith("time budget of 0.5 s spent;")
    assert len(result.sweep) * T_US * 1e-6 <= 0.5


def test_a_budget_too_small_for_the_first_stage_ends_with_its_reason(calibration):
    result, planner = adaptive("flat", calibration, target_depth_std_m=0.4e-3, max_frames=2)
    last = result.stages[-1]
    assert len(result.sweep) == 2 and last.finished and last.budget_exhausted
    assert last.reason == "frame budget of 2 spent; 768 pixels are short of 0.4 mm (too few frames to decompose)"
    assert result.decomposition is None


def test_a_spent_budget_ends_the_sweep_before_the_target_is_judged_unreachable(calibration):
    result, _ = adaptive("flat", calibration, target_depth_std_m=1e-5, max_frames=8)
    last = result.stages[-1]
    assert len(result.sweep) == 8 and last.finished and last.budget_exhausted
    assert last.reason.startswith("frame budget of 8 spent;") and "cannot reach it with any frequency" in last.reason


def test_no_candidate_left_ends_the_sweep(calibration):
    result, _ = adaptive("flat", calibration, target_depth_std_m=15e-3, candidates=tuple(range(1, 8)))
    assert [int(n) for n in result.sweep.frequency_index] == list(range(1, 8))
    last = result.stages[-1]
    assert last.finished and not last.budget_exhausted
    assert last.reason.startswith("every candidate frequency is captured;")


def test_an_unreachable_target_names_the_best_reachable(calibration):
    with open_camera(url("flat")) as camera:
        full, _ = decompose_sweep(run_sweep(camera, ALL, T_US), max_components=3, calibration=calibration)
    best_full = float(np.median(np.asarray(full.depth_std)[..., 0]))
    with pytest.raises(TargetUnreachable) as info:
        adaptive("flat", calibration, target_depth_std_m=1e-5)
    message = str(info.value)
    assert isinstance(info.value, SettingError) and "\n" not in message
    found = re.fullmatch(
        r"target depth std 0.01 mm is below what 77 frequencies can reach in this scene "
        r"\(best ([\d.]+) mm, median pixel\); raise --target-depth-std",
        message,
    )
    assert found, message
    # The bound it predicts from 7 frames is the full sweep's, to the estimates' noise.
    assert float(found.group(1)) * 1e-3 == pytest.approx(best_full, rel=0.15)


def test_bad_settings_are_refused():
    with pytest.raises(SettingError, match="at least 2K\\+1 = 7"):
        AdaptivePlanner(AdaptiveSettings(), first_stage_size=5)
    with pytest.raises(SettingError, match="margin"):
        AdaptivePlanner(AdaptiveSettings(), margin=0.0)
    with pytest.raises(SettingError, match="tolerance"):
        AdaptivePlanner(AdaptiveSettings(), tolerance=1.0)
    with pytest.raises(SettingError, match="target depth std must be > 0"):
        AdaptivePlanner(AdaptiveSettings(target_depth_std_m=0.0))


@pytest.mark.slow
def test_the_realistic_board_calibrated_counts_the_paper_scene():
    frames = capture_calibration(f"emulator://flat?distance_m=2&seed=1&{SMALL}", ALL, T_US, phase_steps=32)
    cal, _ = calibrate_phase_steps(frames, 2.0)
    planner = AdaptivePlanner(AdaptiveSettings(target_depth_std_m=2e-3), calibration=cal)
    with open_camera(f"emulator://paper?{SMALL}&seed=2") as camera:
        result = capture_stages(camera, planner)
    count = np.asarray(result.decomposition.count)
    assert np.mean(count[:, :16] == 3) >= 0.98 and np.mean(count[:, 16:] == 2) >= 0.98
    assert result.stages[-1].finished and not result.stages[-1].budget_exhausted
    assert len(result.sweep) < 77


def test_a_calibrated_adaptive_sweep_to_a_file_and_its_resume(calibration, tmp_path):
    """The file-backed sweep hands the planner frames that a calibration matches (the
    board's serial number), in the capture and after a resume; the CLI likewise."""
    import threading

    from mpitof.calibration import save_calibration
    from mpitof.capture.adaptive import adaptive_sweep, resume_adaptive_sweep
    from mpitof.capture.reader import load_sweep
    from mpitof.cli.main import main
    from mpitof.errors import CaptureInterrupted

    chosen = AdaptiveSettings(target_depth_std_m=0.004, max_components=1)
    stop = threading.Event()
    path = tmp_path / "cal.h5"
    with open_camera(url("flat")) as camera:
        with pytest.raises(CaptureInterrupted):
            adaptive_sweep(camera, chosen, path=path, calibration=calibration, stop=stop,
                           progress=lambda e: e.done == 9 and stop.set())
        result = resume_adaptive_sweep(camera, path, calibration=calibration)
    sweep = load_sweep(path)
    assert sweep.complete and len(sweep) < 77 and "meets the target" in result.reason
    assert result.decomposition is not None and np.all(np.asarray(result.decomposition.count) == 1)
    cal_file = tmp_path / "c.h5"
    save_calibration(calibration, cal_file)
    code = main(["capture", "--no-daemon", "--device", url("flat"), "--adaptive", "--calibration", str(cal_file),
                 "--target-depth-std", "4mm", "--max-components", "1", "-q", "-o", str(tmp_path / "cli.h5")])
    assert code == 0 and load_sweep(tmp_path / "cli.h5").complete

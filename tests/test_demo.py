"""``mpitof demo paper``: the paper's experiment end to end, in a real subprocess.

One run of the demo (board emulator -> driver -> files -> calibration -> solver ->
figures) is checked against the scene: uncalibrated, the depths are off by the
cable offset and show spurious paths; calibrated, every layer comes back within 1 %
or 1 cm, and the right half has two paths.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image

from mpitof.calibration import load_calibration
from mpitof.capture.sweep import load_sweep
from mpitof.cli.demo import PAPER_RECOVERED_M, find_layers
from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.emulator.fixed_pattern import FixedPattern
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene

#: The whole demo runs once for the module (the longest subprocess of the suite);
#: its stages are in the fast subset one by one (capture, calibration, solve, plot).
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SCENE_DEPTHS_M = sorted(layer.depth_m for layer in Scene.load("paper").layers)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("demo") / "paper"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MPITOF_")}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    result = subprocess.run(
        [sys.executable, "-m", "mpitof", "demo", "paper", "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=out.parent,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return out, result


def test_demo_writes_the_chain_of_files_and_the_figures(demo):
    out, _ = demo
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        [
            "flat-target.h5",
            "calibration.h5",
            "paper.h5",
            "paper-uncalibrated.h5",
            "paper-fig2.png",
            "paper-fig3.png",
            "paper-fig4.png",
            "paper-uncalibrated-fig4.png",
        ]
    )
    for png in out.glob("*.png"):
        pixels = image.imread(png)
        assert pixels.ndim == 3 and pixels.shape[0] > 200 and pixels.shape[1] > 400
        assert pixels[..., :3].std() > 0.05  # not a blank canvas


def test_demo_prints_layers_beside_the_paper(demo):
    _, result = demo
    lines = result.stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("layer"))
    rows = lines[header + 1 : header + 4]
    for row, true_m, paper_m in zip(rows, SCENE_DEPTHS_M, PAPER_RECOVERED_M, strict=True):
        assert f"{true_m:.2f} m" in row and f"{paper_m:.2f} m" in row
        assert "OUT OF TOLERANCE" not in row
    assert "within 1% or 1 cm of the scene (the paper: within 3%): yes" in result.stdout
    assert "right half 2 in" in result.stdout


def test_calibration_recovers_the_hidden_response(demo):
    out, _ = demo
    cal = load_calibration(out / "calibration.h5")
    truth = SystemResponse.for_board(cal.serial_number).h(cal.frequency_hz)  # the board's hidden response
    # The default board is the real one: h also holds the mean of its pixels' delays
    # and their drift at the calibration's temperature (the delay map's mean is 0).
    pattern = FixedPattern.for_board(cal.serial_number, 120, 160)
    bulk_m = float(np.mean(pattern.delay_at(cal.temperature_c)))
    truth = truth * np.exp(1j * 4 * np.pi * cal.frequency_hz * bulk_m / SPEED_OF_LIGHT_M_S)
    assert float(np.sqrt(np.mean(np.angle(cal.response / truth) ** 2))) < 1e-3
    assert float(np.max(np.abs(np.abs(cal.response) / np.abs(truth) - 1))) < 0.01
    assert cal.delay_m == pytest.approx(18.56, abs=0.01)
    assert cal.harmonics is not None and cal.pixel_maps is not None  # phase steps on the 1.1 board
    error = cal.pixel_maps.delay_m - (pattern.delay_m - np.mean(pattern.delay_m))
    assert float(np.sqrt(np.mean(error**2))) < 0.002  # the delay map to 2 mm rms


def test_calibrated_layers_within_1_percent_or_1_cm(demo):
    out, _ = demo
    dec = load_sweep(out / "paper.h5").decomposition
    depth, count = dec["depth"], dec["count"]
    assert dec["attrs"]["calibration"] == str((out / "calibration.h5").resolve())
    layers = find_layers(depth, 3)
    for found, true_m in zip(layers, SCENE_DEPTHS_M, strict=True):
        assert abs(found.median_m - true_m) <= max(0.01 * true_m, 0.01)
    width = count.shape[1]
    # Right half: the near sheet and the wall; left half: all three layers.
    assert np.mean(count[:, width // 2 :] == 2) >= 0.99
    assert np.mean(count[:, : width // 2] == 3) >= 0.99
    assert np.all(np.isnan(depth[..., 2][:, width // 2 :][count[:, width // 2 :] == 2]))


def test_uncalibrated_depths_are_off_by_the_cable_offset_with_spurious_paths(demo):
    out, _ = demo
    dec = load_sweep(out / "paper-uncalibrated.h5").decomposition
    assert dec["attrs"]["calibration"] == ""
    layers = find_layers(dec["depth"], 3)
    offsets = [found.median_m - true_m for found, true_m in zip(layers, SCENE_DEPTHS_M, strict=True)]
    # The 18.56 m cable offset, give or take what the PLL errors and roll-off add.
    assert all(abs(offset - 18.56) < 0.5 for offset in offsets), offsets
    count = dec["count"]
    assert np.mean(count[:, count.shape[1] // 2 :] > 2) > 0.5  # ghosts on the two-path half

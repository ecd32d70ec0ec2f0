"""The paper's experiment on the emulator, over several seeds: where the time goes,
how well the calibration recovers the hidden response, and the recovered layers.

The board is the emulator's default, the realistic one (``model=real``); the flat
target is calibrated with phase steps, as ``mpitof demo paper`` does.

    python benchmarks/paper.py [--seeds 3] [--frequencies 77]

Prints, per seed, the seconds of each stage (flat capture, calibration, paper
capture, solve without and with calibration, figures), the calibration's error
against the emulator's hidden response (read here only to judge it), and each
layer's median recovered depth and spread beside the scene's and the paper's.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from mpitof.calibration import calibrate_phase_steps, save_calibration
from mpitof.calibration.capture import capture_calibration, capture_target
from mpitof.calibration.phasestep import DEFAULT_PHASE_STEPS
from mpitof.capture.decompose import decompose_file
from mpitof.capture.sweep import load_sweep
from mpitof.cli.demo import PAPER_RECOVERED_M, find_layers
from mpitof.cli.plot import plot_file
from mpitof.config import parse_frequencies
from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.emulator.fixed_pattern import FixedPattern
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene


def run_seed(seed: int, indices: list[int], work: Path) -> dict:
    times: dict[str, float] = {}

    def stage(name: str, start: float) -> float:
        now = time.perf_counter()
        times[name] = now - start
        return now

    t = time.perf_counter()
    frames = capture_calibration(
        f"emulator://flat?distance_m=2&seed={seed}", indices, 47_000.0, phase_steps=DEFAULT_PHASE_STEPS
    )
    t = stage("capture flat", t)
    cal, _ = calibrate_phase_steps(frames, 2.0)
    cal = save_calibration(cal, work / "cal.h5")
    t = stage("calibrate", t)
    capture_target(f"emulator://paper?seed={seed}", indices, 47_000.0, path=work / "paper.h5")
    shutil.copyfile(work / "paper.h5", work / "raw.h5")
    t = stage("capture paper", t)
    decompose_file(work / "raw.h5")
    t = stage("solve uncalibrated", t)
    decompose_file(work / "paper.h5", calibration=cal)
    t = stage("solve calibrated", t)
    plot_file(work / "paper.h5", work)
    stage("figures", t)
    truth = SystemResponse.for_board(cal.serial_number).h(cal.frequency_hz)  # the board's hidden response
    # ... which on the real board also holds its pixels' mean delay and drift.
    bulk_m = float(np.mean(FixedPattern.for_board(cal.serial_number, 120, 160).delay_at(cal.temperature_c)))
    truth = truth * np.exp(4j * np.pi * cal.frequency_hz * bulk_m / SPEED_OF_LIGHT_M_S)
    phase_mrad = 1e3 * float(np.sqrt(np.mean(np.angle(cal.response / truth) ** 2)))
    amp_pct = 100 * float(np.max(np.abs(np.abs(cal.response) / np.abs(truth) - 1)))
    dec = load_sweep(work / "paper.h5").decomposition
    raw = load_sweep(work / "raw.h5").decomposition
    return {
        "times": times,
        "phase_mrad": phase_mrad,
        "amp_pct": amp_pct,
        "delay_m": cal.delay_m,
        "layers": find_layers(dec["depth"], 3),
        "raw_layers": find_layers(raw["depth"], 3),
        "right_count2": float(np.mean(dec["count"][:, dec["count"].shape[1] // 2 :] == 2)),
        "raw_right_extra": float(np.mean(raw["count"][:, raw["count"].shape[1] // 2 :] > 2)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--frequencies", default="77")
    args = parser.parse_args()
    indices = parse_frequencies(args.frequencies)
    truth = sorted(layer.depth_m for layer in Scene.load("paper").layers)
    results = []
    for seed in range(args.seeds):
        with tempfile.TemporaryDirectory() as tmp:
            results.append(run_seed(seed, indices, Path(tmp)))
    stages = list(results[0]["times"])
    print(f"{len(indices)} frequencies, 160 x 120 pixels, {args.seeds} seed(s); seconds per stage:")
    print("seed  " + "  ".join(f"{s:>18}" for s in stages) + "   total")
    for seed, r in enumerate(results):
        print(f"{seed:4d}  " + "  ".join(f"{r['times'][s]:18.2f}" for s in stages) + f"  {sum(r['times'].values()):6.2f}")
    print()
    print("calibration against the hidden response: phase rms [mrad], worst amplitude error [%], delay [m]")
    for seed, r in enumerate(results):
        print(f"{seed:4d}  {r['phase_mrad']:8.4f}  {r['amp_pct']:8.4f}  {r['delay_m']:9.4f}")
    print()
    print("layer  scene [m]  paper [m]  calibrated median [m] (spread [mm]) per seed ... | uncalibrated median [m]")
    for j, (true_m, paper_m) in enumerate(zip(truth, PAPER_RECOVERED_M, strict=True)):
        cal = "  ".join(f"{r['layers'][j].median_m:8.4f} ({1e3 * r['layers'][j].spread_m:4.1f})" for r in results)
        raw = "  ".join(f"{r['raw_layers'][j].median_m:7.2f}" for r in results)
        print(f"{j + 1:5d}  {true_m:9.2f}  {paper_m:9.2f}  {cal} | {raw}")
    print()
    for seed, r in enumerate(results):
        print(
            f"seed {seed}: right half count = 2 in {100 * r['right_count2']:.2f}% of its pixels calibrated; "
            f"uncalibrated, {100 * r['raw_right_extra']:.0f}% show a spurious extra path"
        )


if __name__ == "__main__":
    main()

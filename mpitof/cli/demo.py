"""``mpitof demo paper``: the paper's experiment, end to end, on the emulator.

One command runs the whole chain that a lab would run on the board: capture the flat
calibration target, calibrate, capture the paper's three-layer scene (Bhandari et al.,
Optics Letters 2014, Fig. 2), decompose it without and with the calibration, and draw
the paper's Fig. 2, 3 and 4.  It prints the recovered layer depths beside the
scene's and the paper's.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from pathlib import Path

import numpy as np

#: Where the demo writes when ``-o`` is not given.
DEFAULT_DIRECTORY = "demo-paper"
#: The layers the paper reports recovering (its Fig. 4 text), metres.
PAPER_RECOVERED_M = (0.19, 3.6, 8.1)
#: How close a recovered layer must come to the scene: 1 % or 1 cm, whichever is larger.
TOLERANCE_RELATIVE = 0.01
TOLERANCE_ABSOLUTE_M = 0.01
#: Depths within this distance of a layer's peak count as that layer, metres.
LAYER_WINDOW_M = 0.5

FILES = ("flat-target.h5", "calibration.h5", "paper.h5", "paper-uncalibrated.h5")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the paper's experiment end to end on the emulator",
        description="Capture the flat calibration target and the paper's scene on the "
        "emulator, calibrate, decompose with and without the calibration, write the "
        "paper's Fig. 2/3/4 as PNGs, and print the recovered layer depths beside the "
        "paper's 0.19 m, 3.6 m and 8.1 m.",
    )
    p.add_argument("scenario", choices=("paper",), help="the experiment to run (paper: Bhandari et al. 2014)")
    p.add_argument("-o", "--output", metavar="DIR", default=DEFAULT_DIRECTORY, help=f"directory (default {DEFAULT_DIRECTORY})")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="emulator noise seed (default 0)")
    p.add_argument(
        "--target-distance", type=float, default=2.0, metavar="METRES", help="calibration target distance (default 2)"
    )
    p.add_argument("--frequencies", "-f", default="77", metavar="SPEC", help="frequency indices (default 77: 1..77)")
    p.set_defaults(func=run)


@dataclasses.dataclass(frozen=True)
class LayerEstimate:
    """One cluster of recovered depths: a layer as the decomposition sees it."""

    median_m: float
    spread_m: float
    pixels: int


def find_layers(depth: np.ndarray, count: int, *, window_m: float = LAYER_WINDOW_M) -> list[LayerEstimate]:
    """Group recovered depths into layers, without knowing where the layers are.

    Parameters
    ----------
    depth : ndarray of float
        Recovered depths of every component of every pixel, metres (NaN ignored).
    count : int
        Layers to find.
    window_m : float
        Half-width of a layer: depths within it of a peak belong to that layer.

    Returns
    -------
    list of LayerEstimate
        Sorted by depth: the ``count`` most populated peaks of the depth histogram
        (2 cm bins), each with the median of its depths and their robust spread
        (1.4826 times the median absolute deviation).
    """
    values = np.asarray(depth, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        return []
    edges = np.arange(values.min() - 0.02, values.max() + 0.04, 0.02)
    hist, edges = np.histogram(values, bins=edges)
    centres = 0.5 * (edges[1:] + edges[:-1])
    hist = hist.astype(np.float64)
    peaks = []
    for _ in range(count):
        if not hist.any():
            break
        peak = float(centres[int(np.argmax(hist))])
        peaks.append(peak)
        hist[np.abs(centres - peak) <= 2 * window_m] = 0.0
    layers = []
    for peak in sorted(peaks):
        members = values[np.abs(values - peak) <= window_m]
        median = float(np.median(members))
        members = values[np.abs(values - median) <= window_m]
        median = float(np.median(members))
        spread = 1.4826 * float(np.median(np.abs(members - median)))
        layers.append(LayerEstimate(median, spread, int(members.size)))
    return layers


def run(args: argparse.Namespace) -> int:
    from mpitof import plots  # noqa: F401  (before capturing: MissingExtra without matplotlib)
    from mpitof.calibration import PhaseStepFrames, calibrate_phase_steps, calibrate_sweeps, save_calibration
    from mpitof.calibration.capture import capture_calibration, capture_target, emulator_target_url
    from mpitof.calibration.phasestep import DEFAULT_PHASE_STEPS
    from mpitof.calibration.stepfile import save_phase_steps
    from mpitof.capture.decompose import decompose_file
    from mpitof.capture.output import prepare_directory
    from mpitof.capture.reader import load_sweep
    from mpitof.cli.plot import plot_file
    from mpitof.config import parse_frequencies
    from mpitof.constants import DEFAULT_INTEGRATION_TIME_US
    from mpitof.emulator.scene import Scene

    start = time.perf_counter()
    out = prepare_directory(Path(args.output))
    for name in FILES:
        (out / name).unlink(missing_ok=True)
    indices = parse_frequencies(args.frequencies)
    integration = DEFAULT_INTEGRATION_TIME_US
    seed = int(args.seed)
    target_url = f"{emulator_target_url(None, args.target_distance)}&seed={seed}"
    paper_url = f"emulator://paper?seed={seed}"
    print(f"mpitof demo paper: Bhandari et al., Optics Letters 2014, on the emulator; files in {out}/")

    step = _Steps(5)
    # Phase steps when the board can shift its phase (protocol 1.1), else one plain sweep.
    flat = capture_calibration(target_url, indices, integration, phase_steps=DEFAULT_PHASE_STEPS, path=out / FILES[0])
    if isinstance(flat, PhaseStepFrames):
        save_phase_steps(flat, out / FILES[0])
        what = f"{len(indices)} frequencies x {DEFAULT_PHASE_STEPS} phase steps"
    else:
        what = f"{len(flat)} frequencies"
    step(f"captured the flat target at {args.target_distance:g} m ({target_url}): {what} -> {FILES[0]}")
    if isinstance(flat, PhaseStepFrames):
        calibration, _ = calibrate_phase_steps(flat, args.target_distance)
    else:
        calibration, _ = calibrate_sweeps([flat], [args.target_distance])
    calibration = save_calibration(calibration, out / FILES[1])
    phase_std = float(np.sqrt(np.mean(calibration.phase_std_rad**2)))
    extra = ""
    if calibration.harmonics is not None and calibration.pixel_maps is not None:
        low = dict(zip(calibration.harmonics.orders.tolist(), np.abs(calibration.harmonics.coefficients[0]), strict=True))
        extra = (
            f"; harmonics |b-3| {low.get(-3, 0.0):.3f}, |b+5| {low.get(5, 0.0):.3f} at "
            f"n={int(calibration.frequency_index[0])}, "
            f"delay map {1e3 * float(np.std(calibration.pixel_maps.delay_m)):.1f} mm rms"
        )
    step(
        f"calibrated -> {FILES[1]}: constant delay {calibration.delay_m:.3f} m, per-frequency phase "
        f"terms {1e3 * float(np.sqrt(np.mean(calibration.phase_departure_rad**2))):.1f} mrad rms, "
        f"h known to {1e3 * phase_std:.3f} mrad{extra}"
    )
    capture_target(paper_url, indices, integration, path=out / FILES[2])
    shutil.copyfile(out / FILES[2], out / FILES[3])
    step(f"captured the paper's scene ({paper_url}) -> {FILES[2]}")
    decompose_file(out / FILES[3])
    decompose_file(out / FILES[2], calibration=calibration)
    step(f"decomposed it without ({FILES[3]}) and with the calibration ({FILES[2]})")
    pictures = plot_file(out / FILES[2], out)
    pictures += plot_file(out / FILES[3], out, figures=("fig4",))
    step("plotted " + ", ".join(p.name for p in pictures))

    scene = Scene.load("paper")
    truth = sorted((layer.depth_m, layer.name) for layer in scene.layers)
    calibrated = load_sweep(out / FILES[2]).decomposition
    uncalibrated = load_sweep(out / FILES[3]).decomposition
    ok = _report(truth, calibrated, uncalibrated, scene)
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0 if ok else 1


class _Steps:
    def __init__(self, total: int):
        self.total = total
        self.done = 0
        self.start = time.perf_counter()

    def __call__(self, text: str) -> None:
        self.done += 1
        print(f"[{self.done}/{self.total}] {text} ({time.perf_counter() - self.start:.1f} s)")
        sys.stdout.flush()


def _expected_count(scene, height: int, width: int) -> np.ndarray:  # noqa: ANN001 - a Scene
    covered = np.zeros((height, width), dtype=np.int64)
    for layer in scene.layers:
        covered += layer.region().mask(height, width)
    return covered


def _report(truth, calibrated: dict, uncalibrated: dict, scene) -> bool:  # noqa: ANN001
    depth = np.asarray(calibrated["depth"])  # (H, W, K)
    count = np.asarray(calibrated["count"])
    layers = find_layers(depth, len(truth))
    print()
    print("layer        scene    paper (2014)   recovered: median    spread   pixels   error")
    ok = len(layers) == len(truth)
    for (true_m, name), paper_m, found in zip(truth, PAPER_RECOVERED_M, layers, strict=False):
        error = found.median_m - true_m
        tolerance = max(TOLERANCE_RELATIVE * true_m, TOLERANCE_ABSOLUTE_M)
        within = abs(error) <= tolerance
        ok &= within
        print(
            f"{name:<12} {true_m:5.2f} m   {paper_m:5.2f} m       {found.median_m:9.4f} m  {1e3 * found.spread_m:6.1f} mm "
            f"{found.pixels:7d}   {1e3 * error:+6.1f} mm ({100 * error / true_m:+.2f}%){'' if within else '  OUT OF TOLERANCE'}"
        )
    expected = _expected_count(scene, *count.shape)
    right = expected[:, count.shape[1] // 2 :]
    left = expected[:, : count.shape[1] // 2]
    right_ok = float(np.mean(count[:, count.shape[1] // 2 :] == right))
    left_ok = float(np.mean(count[:, : count.shape[1] // 2] == left))
    print(
        f"path count: right half {int(np.median(right))} in {100 * right_ok:.1f}% of its pixels, "
        f"left half {int(np.median(left))} in {100 * left_ok:.1f}%"
    )
    ok &= right_ok >= 0.99 and left_ok >= 0.99
    print(
        f"calibrated layers within 1% or 1 cm of the scene (the paper: within 3%): {'yes' if ok else 'NO'}"
    )
    raw_depth = np.asarray(uncalibrated["depth"])
    raw_count = np.asarray(uncalibrated["count"])
    raw_layers = find_layers(raw_depth, len(truth))
    half = raw_count.shape[1] // 2
    spurious_right = float(np.mean(raw_count[:, half:] > expected[:, half:]))
    offsets = "/".join(f"{layer.median_m - t:+.2f}" for layer, (t, _) in zip(raw_layers, truth, strict=False))
    print(
        "uncalibrated, for comparison: layers at "
        + ", ".join(f"{layer.median_m:.2f} m" for layer in raw_layers)
        + f", the scene's {offsets} m (the cable delay); the right half shows a spurious extra "
        f"path in {100 * spurious_right:.0f}% of its pixels"
    )
    return bool(ok)

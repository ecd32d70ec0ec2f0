"""The solver's calibrated model: harmonic atoms, physical amplitudes, the misfit flag.

    python benchmarks/solver_model.py [--repeat 5] [--seed 1] [--workers 1]

All frames come from the emulator's sensor with ``SystemResponse.none()`` (a
perfect calibration of the system response), so what is left is the board's
correlation waveform (``square``: band-limited triangle, 4 buckets) and the scene.
The exact folded harmonics (``Harmonics.from_waveform_coefficients`` of the
board's hidden coefficients) stand in for a calibration.

* cost: the paper scene (160 x 120, 77 PLL frequencies, K = 3) on the square
  board, solved today (fundamental atoms), with harmonics, and with harmonics
  and physical amplitudes: the best of ``--repeat`` interleaved runs on
  ``--workers`` threads (default 1), and the ratios to today's time in the same
  run;
* ghost rate: a flat wall at 2 m (2000 pixels, K = 5), pixels with more than one
  path, without and with harmonics;
* paper-scene accuracy: counts 3 left / 2 right, and every layer within 1 cm
  in the pixels with the right count ("-": none has it);
* accuracy against the bound: one path (amplitude 1, sigma 0.1, 3000 pixels),
  depth RMSE over the Cramer-Rao bound of the model in use, complex and physical,
  and the physical RMSE over the complex one (same data);
* misfit: the fraction flagged on the flat wall, the corner (K = 1 and 3), the
  moving board (right half; the still left half) and the edges (mixed pixels;
  pure ones), ideal sinusoidal board.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.emulator.pll import best_setting
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.emulator.waveform import CorrelationWaveform
from mpitof.solver import crb_depth_std, decompose, estimate_noise_sigma, phasors
from mpitof.solver.harmonics import Harmonics

SERIAL = "EMU-00000001"
T_US = 47_000.0
FRAME_S = 0.05
PLL = np.array([best_setting(round(n * BASE_FREQUENCY_HZ), 50_000_000).frequency_hz for n in range(1, 78)])
SQUARE = CorrelationWaveform.for_board(SERIAL, "square")


def harmonics(freq: np.ndarray) -> Harmonics:
    return Harmonics.from_waveform_coefficients(SQUARE.coefficients(freq), SQUARE.harmonics(), 4)


def render(sensor: SensorModel, freq: np.ndarray, frame_s: float = 0.0) -> np.ndarray:
    return np.stack(
        [sensor.render(f, T_US, frequency_index=i, time_s=i * frame_s) for i, f in enumerate(freq)]
    )


def sensor(scene: str, overrides: dict[str, str] | None, seed: int, square: bool) -> SensorModel:
    return SensorModel(
        Scene.load(scene, overrides),
        seed=seed,
        response=SystemResponse.none(),
        waveform=SQUARE if square else None,
    )


def cost_and_paper(seed: int, repeat: int, workers: int) -> dict:
    model = sensor("paper", None, seed, square=True)
    raw = render(model, PLL)
    z, sigma, harm = phasors(raw), estimate_noise_sigma(raw), harmonics(PLL)
    runs = {
        "today": {},
        "harmonics": {"harmonics": harm},
        "harmonics+physical": {"harmonics": harm, "amplitudes": "physical"},
    }
    best = dict.fromkeys(runs, math.inf)
    results = {}
    for _ in range(repeat):
        for name, kw in runs.items():
            t = time.perf_counter()
            results[name] = decompose(z, PLL, 3, noise_sigma=sigma, workers=workers, **kw)
            best[name] = min(best[name], time.perf_counter() - t)
    depth, _ = model.true_components()
    truth = np.sort(depth, axis=-1)
    paper = {}
    for name, res in results.items():
        half = res.count.shape[1] // 2
        ok = res.count == np.isfinite(truth).sum(axis=-1)
        err = np.abs(res.depth - truth)[ok[..., None] & np.isfinite(truth)]
        paper[name] = (
            float(np.mean(res.count[:, :half] == 3)),
            float(np.mean(res.count[:, half:] == 2)),
            float(np.mean(err < 0.01)) if err.size else math.nan,
        )
    return {"time": best, "paper": paper}


def ghost_rate(seed: int) -> dict:
    model = sensor("flat", {"distance_m": "2", "width": "40", "height": "50"}, seed, square=True)
    f = np.arange(1, 78) * BASE_FREQUENCY_HZ
    z = phasors(render(model, f))
    sigma = math.sqrt(2.0) * model.noise_sigma(f[0], T_US)
    out = {}
    for name, kw in (("none", {}), ("harmonics", {"harmonics": harmonics(f)})):
        res = decompose(z, f, 5, noise_sigma=sigma, **kw)
        out[name] = float(np.mean(res.count > 1))
    return out


def rmse_vs_bound(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    n, sigma = 3000, 0.1
    depth = rng.uniform(1.0, 20.0, n)
    w = 4.0 * np.pi * PLL / SPEED_OF_LIGHT_M_S
    z = np.exp(1j * depth[:, None] * w)
    z += sigma / math.sqrt(2.0) * (rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape))
    out = {}
    for amplitudes in ("complex", "physical"):
        res = decompose(z, PLL, 1, noise_sigma=sigma, amplitudes=amplitudes)
        rmse = float(np.sqrt(np.nanmean((res.depth[:, 0] - depth) ** 2)))
        bound = crb_depth_std(PLL, depth[:, None], np.ones((n, 1)), sigma, amplitudes=amplitudes)
        out[amplitudes] = (rmse, float(np.sqrt(np.mean(bound**2))))
    return out


def misfit(seed: int) -> dict:
    f = np.arange(1, 78) * BASE_FREQUENCY_HZ
    out = {}

    def solve(scene: str, k: int, frame_s: float = 0.0, overrides=None):
        model = sensor(scene, overrides, seed, square=False)
        z = phasors(render(model, f, frame_s))
        sigma = math.sqrt(2.0) * model.noise_sigma(f[0], T_US)
        return model, decompose(z, f, k, noise_sigma=sigma)

    _, res = solve("flat", 3, overrides={"width": "40", "height": "50"})
    out["flat wall, K=3"] = float(np.mean(res.misfit))
    for k in (1, 3):
        model, res = solve("corner", k)
        depth, _ = model.true_components()
        near = np.abs(res.depth[..., 0] - np.nanmin(depth, axis=-1))
        out[f"corner, K={k}"] = float(np.mean(res.misfit))
        out[f"corner, K={k}: component 0 within 10 cm of the direct return"] = float(np.mean(near < 0.1))
    _, res = solve("moving", 3, FRAME_S)
    half = res.count.shape[1] // 2
    out["moving, K=3: right half (board)"] = float(np.mean(res.misfit[:, half:]))
    out["moving, K=3: left half (still wall)"] = float(np.mean(res.misfit[:, :half]))
    model, res = solve("edges", 3)
    _, gamma = model.true_components()
    mixed = (gamma > 0).sum(axis=-1) == 2
    out["edges, K=3: mixed pixels"] = float(np.mean(res.misfit[mixed]))
    out["edges, K=3: pure pixels"] = float(np.mean(res.misfit[~mixed]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    print(f"{Path(sys.argv[0]).name}: seed {args.seed}, best of {args.repeat}")

    r = cost_and_paper(args.seed, args.repeat, args.workers)
    today = r["time"]["today"]
    print(f"\npaper scene, square board, 160 x 120 x 77, K = 3, {args.workers} worker(s)")
    print(f"{'model':<22}{'solve s':>9}{'ratio':>8}{'3 left':>9}{'2 right':>9}{'< 1 cm':>9}")
    for name, t in r["time"].items():
        left, right, cm = r["paper"][name]
        within = "-" if math.isnan(cm) else f"{100 * cm:.1f}%"
        print(f"{name:<22}{t:>9.3f}{t / today:>8.2f}{100 * left:>8.1f}%{100 * right:>8.1f}%{within:>9}")

    g = ghost_rate(args.seed)
    print("\nflat wall at 2 m, square board, 2000 pixels, K = 5: pixels with > 1 path")
    print(f"{'without harmonics':<22}{100 * g['none']:>8.1f}%")
    print(f"{'with harmonics':<22}{100 * g['harmonics']:>8.1f}%")

    b = rmse_vs_bound(args.seed)
    print("\none path, amplitude 1, sigma 0.1, 77 PLL frequencies, 3000 pixels")
    print(f"{'amplitudes':<22}{'RMSE mm':>9}{'CRB mm':>9}{'RMSE/CRB':>10}")
    for name, (rmse, bound) in b.items():
        print(f"{name:<22}{1000 * rmse:>9.2f}{1000 * bound:>9.2f}{rmse / bound:>10.3f}")
    print(f"physical RMSE / complex RMSE: {b['physical'][0] / b['complex'][0]:.3f}")

    m = misfit(args.seed)
    print("\nmisfit (ideal sinusoidal board, noise level given)")
    for name, frac in m.items():
        print(f"{name:<66}{100 * frac:>7.1f}%")


if __name__ == "__main__":
    main()

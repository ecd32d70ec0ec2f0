"""The solver's hard cases, in one run: the range wrap, the noise estimate at large
K, cost with an unknown noise level, honest flags, and extreme scales.

    python benchmarks/solver_hardening.py            # full run (a few minutes)
    python benchmarks/solver_hardening.py --quick    # a short run

Every figure is measured in this run; ratios compare two configurations timed
interleaved in the same run.

1. The range wrap, on the emulated board's PLL frequencies and on exact ``n f0``:
   depth RMSE / CRB per path (``mpitof.solver.crb``, RMS over pixels; errors taken
   modulo the reported range) and the rate of spurious paths, for paths at the
   ends of the range, straddling it, both near it, and five paths.
2. ``noise_sigma=None``: the fraction of 3-path pixels counted 3 at K = 3 .. 25.
3. Frame time of a 90 %-single-path frame against an all-three-path frame, with
   the noise level given and unknown.
4. The rate of ``merged`` flags at 100:1 and 1000:1 dynamic range.
5. Scale equivariance: the largest relative change of depth, amplitude and
   noise level when ``z`` (and sigma) are scaled by 1e+-160 (and 1e+-300).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.emulator.pll import best_setting
from mpitof.solver import crb_depth_std, decompose

N_INDEX = np.arange(1, 78)
PLL = np.array([best_setting(round(n * BASE_FREQUENCY_HZ), 50_000_000).frequency_hz for n in N_INDEX])
NOMINAL = N_INDEX * BASE_FREQUENCY_HZ
RAYLEIGH_M = SPEED_OF_LIGHT_M_S / (2 * BASE_FREQUENCY_HZ * 77)

#: name -> (depths, amplitudes) of the wrap cases.
WRAP_CASES = {
    "0.3 m + 186 m": ([0.3, 186.0], [1.0, 0.8]),
    "at 0 m": ([0.0], [1.0]),
    "at the range end": ([-0.002], [1.0]),
    "straddling the wrap": ([0.5, 187.5], [1.0, 0.9]),
    "both near the wrap": ([185.9, 188.6], [1.0, 0.9]),
    "both near 0": ([0.05, 2.7], [1.0, 0.9]),
    "five paths": ([0.3, 20.0, 50.0, 120.0, 186.0], [1.0, 0.9, 0.8, 0.7, 0.6]),
}


def synth(rng, f, depth, amp, sigma):
    d = np.nan_to_num(depth)
    a = np.where(np.isfinite(depth), amp, 0.0)
    z = np.einsum("pk,pkf->pf", a, np.exp(1j * (4 * np.pi / SPEED_OF_LIGHT_M_S) * d[..., None] * f))
    noise = rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape)
    return z + sigma / np.sqrt(2) * noise


def wrapped_errors(res_depth, true_depth, range_m):
    """Errors modulo the range, matching reported to true paths up to a cyclic shift
    (a path just below 0 is reported just below the range, last)."""
    k = true_depth.shape[1]
    order = np.argsort(true_depth % range_m, axis=1)
    truth = np.take_along_axis(true_depth % range_m, order, axis=1)
    best = None
    for shift in range(k):
        e = np.roll(res_depth[:, :k], shift, axis=1) - truth
        e = (e + range_m / 2) % range_m - range_m / 2
        if best is None:
            best = e
        else:
            better = np.sum(e**2, axis=1) < np.sum(best**2, axis=1)
            best = np.where(better[:, None], e, best)
    return best, order


def wrap_section(args, rng):
    print("\n== 1. The range wrap (sigma given, K = 5 unless fewer paths; RMSE over pixels "
          "with the right count) ==")
    print(f"{'case':22} {'freq':5} {'SNR':>4} {'K':>2} {'right count':>11} {'spurious':>9} "
          f"{'converged':>9}  RMSE/CRB per path")
    worst, worst_spurious = 0.0, 0.0
    for name, (depths, amps) in WRAP_CASES.items():
        k = len(depths)
        for fname, f in (("pll", PLL), ("exact", NOMINAL)):
            for snr in args.wrap_snr:
                kmax = max(k, 3) if k < 5 else 5
                sigma = 10 ** (-snr / 20)
                amp = np.array(amps) * np.exp(1j * rng.uniform(0, 2 * np.pi, (args.pixels, k)))
                depth = np.tile(np.array(depths), (args.pixels, 1))
                z = synth(rng, f, depth, amp, sigma)
                res = decompose(z, f, kmax, noise_sigma=sigma)
                ok = res.count == k
                spurious = float(np.mean(res.count > k))
                err, order = wrapped_errors(res.depth[ok], depth[ok], res.depth_range_m)
                crb = crb_depth_std(f, np.take_along_axis(depth[ok], order, 1),
                                    np.take_along_axis(amp[ok], order, 1), sigma)
                ratio = np.sqrt(np.mean(err**2, axis=0)) / np.sqrt(np.mean(crb**2, axis=0))
                worst = max(worst, float(np.max(ratio)))
                worst_spurious = max(worst_spurious, spurious)
                print(f"{name:22} {fname:5} {snr:4.0f} {kmax:2d} {np.mean(ok):11.4f} {spurious:9.4f} "
                      f"{np.mean(res.converged):9.4f}  " + " ".join(f"{r:5.3f}" for r in ratio))
    print(f"worst RMSE/CRB {worst:.3f} (target <= 1.05); worst spurious rate {worst_spurious:.4f} "
          "(false-alarm rate 1e-3: binomial spread at this pixel count "
          f"+-{3 * np.sqrt(1e-3 / args.pixels):.4f})")


def three_path_scene(rng, pixels, snr_db=20.0, single=None):
    depth = rng.uniform(1.0, 3.0, pixels)[:, None] + 1.5 * RAYLEIGH_M * np.arange(3)[None, :]
    amp = 10 ** (snr_db / 20) * np.exp(1j * rng.uniform(0, 2 * np.pi, (pixels, 3)))
    if single is not None:
        depth[single, 1:] = np.nan
    return depth, amp


def large_k_section(args, rng):
    print("\n== 2. noise_sigma=None at large K: fraction of 3-path pixels counted 3 ==")
    depth, amp = three_path_scene(rng, args.pixels)
    z = synth(rng, PLL, depth, amp, 1.0)
    for k in (3, 8, 12, 16, 25, 38):
        import warnings

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            t0 = time.perf_counter()
            res = decompose(z, PLL, k)
            t = time.perf_counter() - t0
        sig = np.median(res.noise_sigma[res.count == 3]) if np.any(res.count == 3) else np.nan
        print(f"K = {k:2d}: count == 3 {np.mean(res.count == 3):.4f}   median noise_sigma "
              f"{sig:.3f} (true 1)   {len(caught)} warnings   {t:.2f} s")


def timed_together(fns, repeat):
    wall = {k: np.inf for k in fns}
    out = {}
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            out[name] = fn()
            wall[name] = min(wall[name], time.perf_counter() - t0)
    return wall, out


def cost_section(args, rng):
    print("\n== 3. Cost follows the scene: 90 % single-path vs all-three-path frame "
          f"({args.frame_pixels} pixels, 25 dB, best of {args.repeat}) ==")
    frames, expected = {}, {}
    for name, frac in (("three", 1.0), ("single", 0.1)):
        single = rng.random(args.frame_pixels) >= frac
        depth, amp = three_path_scene(rng, args.frame_pixels, 25.0, single)
        frames[name] = synth(rng, PLL, depth, amp, 1.0)
        expected[name] = np.where(single, 1, 3)
    fns = {}
    for name, z in frames.items():
        fns[(name, "given")] = lambda z=z: decompose(z, PLL, 3, noise_sigma=1.0)
        fns[(name, "unknown")] = lambda z=z: decompose(z, PLL, 3)
    wall, out = timed_together(fns, args.repeat)
    for (name, mode), t in wall.items():
        correct = np.mean(out[(name, mode)].count == expected[name])
        print(f"{name:6} frame, sigma {mode:7}  {t:7.3f} s   count correct {correct:.4f}")
    for mode in ("given", "unknown"):
        print(f"sigma {mode:7}: three / single = {wall[('three', mode)] / wall[('single', mode)]:.2f} x")
    for name in ("three", "single"):
        print(f"{name:6} frame: unknown / given = "
              f"{wall[(name, 'unknown')] / wall[(name, 'given')]:.2f} x")


def merged_section(args, rng):
    print("\n== 4. merged flags on two resolvable paths at high dynamic range (K = 3) ==")
    for ratio_db in (40.0, 60.0):
        depth = np.stack([rng.uniform(1.0, 3.0, args.pixels), rng.uniform(8.0, 12.0, args.pixels)], 1)
        strong = 10 ** (70 / 20)
        amp = np.stack([np.full(args.pixels, strong), np.full(args.pixels, strong / 10 ** (ratio_db / 20))], 1)
        amp = amp * np.exp(1j * rng.uniform(0, 2 * np.pi, amp.shape))
        z = synth(rng, PLL, depth, amp, 1.0)
        for mode, sigma in (("given", 1.0), ("unknown", None)):
            res = decompose(z, PLL, 3, noise_sigma=sigma)
            print(f"{10 ** (ratio_db / 20):5.0f}:1  sigma {mode:7}  merged {np.mean(res.merged):.4f}   "
                  f"count == 2 {np.mean(res.count == 2):.4f}   merged with count 2 "
                  f"{np.mean(res.merged & (res.count == 2)):.4f}")


def scale_section(args, rng):
    print("\n== 5. Scale equivariance (3 paths, 30 dB, K = 3): max relative change ==")
    depth, amp = three_path_scene(rng, args.scale_pixels, 30.0)
    z = synth(rng, PLL, depth, amp, 1.0)
    for mode in ("given", "unknown"):
        ref = decompose(z, PLL, 3, noise_sigma=1.0 if mode == "given" else None)
        for scale in (1e-300, 1e-160, 1e160, 1e300):
            zs = (z * scale) if scale >= 1 else (z * np.sqrt(scale)) * np.sqrt(scale)
            with np.errstate(all="ignore"):
                res = decompose(zs, PLL, 3, noise_sigma=scale if mode == "given" else None)
            same = np.mean(res.count == ref.count)
            dd = _nanmax(np.abs(res.depth - ref.depth))
            da = _nanmax(np.abs(res.amplitude / scale - ref.amplitude) / ref.amplitude)
            ds = _nanmax(np.abs(res.noise_sigma / scale - ref.noise_sigma) / ref.noise_sigma)
            print(f"sigma {mode:7} x {scale:7.0e}: count same {same:.4f}  invalid {np.mean(res.invalid):.3f}  "
                  f"depth {dd:.1e} m  amplitude {da:.1e}  noise_sigma {ds:.1e}  "
                  f"residual finite {np.mean(np.isfinite(res.residual)):.3f}")


def _nanmax(x: np.ndarray) -> float:
    """Largest finite-or-inf value, NaN (not a warning) when there is none."""
    x = np.asarray(x)[~np.isnan(x)]
    return float(x.max()) if x.size else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.quick:
        args.pixels, args.frame_pixels, args.scale_pixels, args.repeat = 1000, 4800, 200, 1
        args.wrap_snr = [20.0, 60.0]
    else:
        args.pixels, args.frame_pixels, args.scale_pixels, args.repeat = 4000, 19200, 1000, 3
        args.wrap_snr = [20.0, 40.0, 60.0]
    rng = np.random.default_rng(args.seed)
    wrap_section(args, rng)
    large_k_section(args, rng)
    cost_section(args, rng)
    merged_section(args, rng)
    scale_section(args, rng)


if __name__ == "__main__":
    main()

"""Numerical stability of the default solver at K = 1..8 on square-wave harmonic
ghosts, and the ghost rate of a flat wall.

    python benchmarks/stability.py            # 2000 pixels per scene
    python benchmarks/stability.py --quick    # 300 pixels

The data is what a square-wave camera gives with 4-bucket sampling: a triangle
correlation with harmonics c_m = 1/m^2 (m = 1, 3, 5, 7), harmonic m of a path at
phase phi landing in the fundamental's bin as exp(-j m phi) for m = 3, 7 and
exp(+j m phi) for m = 5; optionally a 60 MHz band limit that attenuates the
harmonics with frequency; complex Gaussian noise of sigma 0.1 on 77
frequencies n * f0.  Scenes: a flat wall at 2 m, and the paper's three layers
(0.30, 3.68, 8.07 m at amplitudes 1, 0.7, 0.5).

Per K it prints the floating-point warnings raised during the solve (counted
by category and message), the fraction of valid pixels with a NaN or inf in a
field that is promised finite, the histogram of counts and the solve time per
pixel.  Then the ghost rate: the fraction of flat-wall pixels reported with
more than one path at K = 5 (the solver's model has no harmonics yet).
"""

from __future__ import annotations

import argparse
import collections
import time
import warnings

import numpy as np

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.solver import decompose

F = np.arange(1, 78) * BASE_FREQUENCY_HZ
W = 4.0 * np.pi * F / SPEED_OF_LIGHT_M_S
HARMONICS = ((1, 1), (3, -1), (5, 1), (7, -1))
SCENES = {"flat wall": ([2.0], [1.0]), "three layers": ([0.30, 3.68, 8.07], [1.0, 0.7, 0.5])}


def ghosts(depths, amps, n_pix, rng, sigma=0.1, band_hz=None):
    z = np.zeros((n_pix, F.size), dtype=np.complex128)
    for d, a in zip(depths, amps, strict=True):
        for m, sign in HARMONICS:
            c = np.full(F.size, 1.0 / m**2)
            if band_hz is not None:
                c *= np.sqrt((1 + (F / band_hz) ** 2) / (1 + (m * F / band_hz) ** 2))
            z += a * c * np.exp(1j * sign * m * W * d)
    noise = rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape)
    return z + sigma / np.sqrt(2) * noise


def not_finite_fraction(res) -> float:
    """Valid pixels with a NaN/inf in a promised field (or depth_std <= 0)."""
    k = res.depth.shape[-1]
    present = np.arange(k) < res.count[..., None]
    bad = np.zeros(res.count.shape, dtype=bool)
    for name in ("depth", "amplitude", "phase", "depth_std"):
        bad |= np.any(present & ~np.isfinite(getattr(res, name)), axis=-1)
    bad |= np.any(present & ~(res.depth_std > 0.0), axis=-1)
    bad |= ~np.isfinite(res.residual) | ~np.isfinite(res.noise_sigma)
    return float(np.mean(bad[~res.invalid])) if np.any(~res.invalid) else 0.0


def solve(z, k, sigma):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        res = decompose(z, F, k, noise_sigma=sigma)
        dt = time.perf_counter() - t0
    kinds = collections.Counter(
        f"{w.category.__name__}: {w.message}" for w in caught
    )
    return res, dt, kinds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="300 pixels per scene")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    n_pix = 300 if args.quick else 2000
    rng = np.random.default_rng(args.seed)
    decompose(ghosts([2.0], [1.0], 16, rng), F, 2, noise_sigma=0.1)  # build the model once
    ghost_rate = {}
    for band in (None, 60e6):
        band_name = "no band limit" if band is None else "60 MHz band limit"
        for scene, (depths, amps) in SCENES.items():
            z = ghosts(depths, amps, n_pix, rng, band_hz=band)
            for sigma in (0.1, None):
                print(f"\n== {scene}, {band_name}, noise_sigma={sigma}, {n_pix} pixels ==")
                print(f"{'K':>2} {'warnings':>8} {'not finite':>10} {'us/pixel':>9}  counts 0..K"
                      "  (warnings by kind)")
                for k in range(1, 9):
                    res, dt, kinds = solve(z, k, sigma)
                    hist = np.bincount(res.count.ravel(), minlength=k + 1).tolist()
                    print(f"{k:>2} {sum(kinds.values()):>8} {not_finite_fraction(res):>10.4f} "
                          f"{1e6 * dt / n_pix:>9.1f}  {hist}  {dict(kinds) if kinds else ''}")
                    if scene == "flat wall" and k == 5:
                        ghost_rate[band_name, sigma] = float(np.mean(res.count > 1))
    print("\n== Ghost rate: flat-wall pixels with more than one path at K = 5 ==")
    for (band_name, sigma), rate in ghost_rate.items():
        print(f"{band_name:18} noise_sigma={sigma!s:5} {100 * rate:6.1f} %")


if __name__ == "__main__":
    main()

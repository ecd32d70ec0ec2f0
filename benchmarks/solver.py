"""The sparse solver against its targets: speed, accuracy against the Cramer-Rao
bound, honest error bars, and cost that follows scene complexity.

    python benchmarks/solver.py            # full run (a few minutes)
    python benchmarks/solver.py --quick    # a short run
    python benchmarks/solver.py --blas     # only the BLAS cap against no cap

For each method (the default ``auto`` and the paper's ``omp`` with L = 62832) at
several SNRs and separations of three paths, the run prints:

* run time per full 160 x 120 x 77 frame (``omp`` is timed on a subset of the
  pixels and scaled: it takes minutes per frame);
* depth RMSE per path, and RMSE / CRB per path, with the CRB from the Fisher
  information at the true parameters of every pixel (RMS over pixels);
* the reported ``depth_std`` (RMS) over the empirical RMSE.

Then the speed of the paper's scene from the emulator (both methods, same run),
the ratio of a 90 %-single-path frame to an all-three-path frame, and a PNG of run
time against error.  SNR is per path and per sample, ``|a|^2 / E|n|^2``; all three
paths have the same SNR.  Targets (issue 4): ``auto`` <= 0.5 s per K = 3 frame on
two cores, >= 100x faster than ``omp``, RMSE <= 1.1 CRB at >= 15 dB and >= 1
Rayleigh, ``depth_std`` within 20 % of the RMSE, 90 %-single >= 2x faster.

The BLAS section (issue 15) times the same frames with the default cap (one BLAS
thread per solver worker, :mod:`mpitof.solver.threads`) and without it
(``blas_threads`` = the CPU count, the library's own setting), interleaved in one
run, for one and two workers; then again with a background process burning one
core.  It prints medians and the uncapped / capped ratio.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.emulator.pll import best_setting
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.solver import crb_depth_std, decompose, estimate_noise_sigma, phasors

try:
    import threadpoolctl
except ImportError:  # the BLAS section needs it; the rest does not
    threadpoolctl = None

FRAME = (120, 160)
N_PIXELS = FRAME[0] * FRAME[1]
RAYLEIGH_M = SPEED_OF_LIGHT_M_S / (2 * BASE_FREQUENCY_HZ * 77)
FREQ = np.array([best_setting(round(n * BASE_FREQUENCY_HZ), 50_000_000).frequency_hz for n in range(1, 78)])
SIGMA = 1.0


def three_paths(rng: np.random.Generator, pixels: int, snr_db: float, sep_rayleigh: float):
    """Three paths ``sep`` Rayleigh apart (first at 1-3 m), equal SNR, random phases."""
    first = rng.uniform(1.0, 3.0, pixels)
    depth = first[:, None] + sep_rayleigh * RAYLEIGH_M * np.arange(3)[None, :]
    amp = 10 ** (snr_db / 20) * SIGMA * np.exp(1j * rng.uniform(0, 2 * np.pi, (pixels, 3)))
    return depth, amp


def synth(rng: np.random.Generator, depth: np.ndarray, amp: np.ndarray) -> np.ndarray:
    d = np.nan_to_num(depth)
    a = np.where(np.isfinite(depth), amp, 0.0)
    z = np.einsum("pk,pkf->pf", a, np.exp(1j * (4 * np.pi / SPEED_OF_LIGHT_M_S) * d[..., None] * FREQ))
    noise = rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape)
    return z + SIGMA / np.sqrt(2) * noise


def timed(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def timed_together(fns: dict, repeat: int) -> tuple[dict, dict, dict]:
    """Best wall and CPU seconds of several calls, run interleaved, so that the
    load of other processes on the machine hits all of them alike."""
    wall = {k: np.inf for k in fns}
    cpu = {k: np.inf for k in fns}
    out = {}
    for _ in range(repeat):
        for name, fn in fns.items():
            w0, c0 = time.perf_counter(), time.process_time()
            out[name] = fn()
            wall[name] = min(wall[name], time.perf_counter() - w0)
            cpu[name] = min(cpu[name], time.process_time() - c0)
    return wall, cpu, out


def accuracy(res, depth: np.ndarray, amp: np.ndarray) -> dict:
    found = res.count == 3
    if not found.any():
        return {"found": 0.0, "rmse": np.full(3, np.nan), "ratio": np.full(3, np.nan),
                "std_ratio": np.full(3, np.nan)}
    err = res.depth[found] - depth[found]
    rmse = np.sqrt(np.mean(err**2, axis=0))
    crb = np.sqrt(np.mean(crb_depth_std(FREQ, depth[found], amp[found], SIGMA) ** 2, axis=0))
    std = np.sqrt(np.mean(res.depth_std[found] ** 2, axis=0))
    return {"found": float(found.mean()), "rmse": rmse, "ratio": rmse / crb, "std_ratio": std / rmse}


def sweep_table(args, rng: np.random.Generator) -> list[dict]:
    rows = []
    print("\n== Accuracy and speed per configuration (three paths, SNR per path) ==")
    print(f"{'method':6} {'SNR':>4} {'sep':>4} {'s/frame':>8} {'found':>6}  "
          f"{'RMSE per path [mm]':>26}  {'RMSE/CRB per path':>20}  {'depth_std/RMSE':>17}")
    for snr in args.snr:
        for sep in args.sep:
            depth, amp = three_paths(rng, args.pixels, snr, sep)
            z = synth(rng, depth, amp)
            for method in ("auto", "omp"):
                if method == "omp" and not args.omp_configs:
                    continue
                if method == "auto":
                    t, res = timed(lambda z=z: decompose(z, FREQ, 3, noise_sigma=SIGMA), args.repeat)
                    per_frame = t * N_PIXELS / args.pixels
                else:
                    sub = slice(0, args.omp_pixels)
                    t, res = timed(
                        lambda z=z, sub=sub: decompose(z[sub], FREQ, 3, method="omp", noise_sigma=SIGMA), 1
                    )
                    per_frame = t * N_PIXELS / args.omp_pixels
                    depth_s, amp_s = depth[sub], amp[sub]
                acc = accuracy(res, depth if method == "auto" else depth_s,
                               amp if method == "auto" else amp_s)
                rows.append({"method": method, "snr": snr, "sep": sep, "time": per_frame, **acc})
                print(f"{method:6} {snr:4.0f} {sep:4.1f} {per_frame:8.3f} {acc['found']:6.3f}  "
                      f"{_fmt(acc['rmse'] * 1e3, 8.2)}  {_fmt(acc['ratio'], 6.2)}  "
                      f"{_fmt(acc['std_ratio'], 5.2)}")
    return rows


def _fmt(values: np.ndarray, spec: float) -> str:
    w, p = str(spec).split(".")
    return " ".join(f"{v:{w}.{p}f}" for v in values)


def paper_speed(args) -> dict:
    print("\n== The paper's scene (emulator, 47 ms, no system response), full frame ==")
    model = SensorModel(Scene.load("paper"), seed=1, response=SystemResponse.none())
    raw = np.stack([model.render(f, 47_000.0, frequency_index=i) for i, f in enumerate(FREQ)])
    z = phasors(raw)
    t_sigma, sigma = timed(lambda: estimate_noise_sigma(raw), args.repeat)
    # OMP on a subset from both halves (three and two paths), scaled to the frame.
    cols = args.omp_pixels // 4
    zs = np.concatenate([z[:2, :cols], z[:2, -cols:]], axis=1)
    ss = np.concatenate([sigma[:2, :cols], sigma[:2, -cols:]], axis=1)
    wall, cpu, runs = timed_together(
        {
            "auto_w1": lambda: decompose(z, FREQ, 3, noise_sigma=sigma, workers=1),
            "auto_w2": lambda: decompose(z, FREQ, 3, noise_sigma=sigma, workers=2),
            "omp": lambda: decompose(zs, FREQ, 3, method="omp", noise_sigma=ss, workers=1),
        },
        args.repeat,
    )
    res = runs["auto_w1"]
    scale = N_PIXELS / zs[..., 0].size
    omp_frame, omp_cpu = wall["omp"] * scale, cpu["omp"] * scale
    out = {"auto_w1": wall["auto_w1"], "auto_w2": wall["auto_w2"]}
    t_none, _ = timed(lambda: decompose(z, FREQ, 3), 1)
    # The production path: the default system response, divided out (here with
    # the true h(f), standing in for a calibration).
    real = SensorModel(Scene.load("paper"), seed=1)
    raw_h = np.stack([real.render(f, 47_000.0, frequency_index=i) for i, f in enumerate(FREQ)])
    z_h, s_h = phasors(raw_h), estimate_noise_sigma(raw_h)
    h = real.response.h(FREQ)
    t_cal, res_cal = timed(lambda: decompose(z_h, FREQ, 3, noise_sigma=s_h, calibration=h), args.repeat)
    t_uncal, res_uncal = timed(lambda: decompose(z_h, FREQ, 3, noise_sigma=s_h), 1)
    width = res.count.shape[1]
    left = np.mean(res.count[:, : width // 2] == 3)
    right = np.mean(res.count[:, width // 2 :] == 2)
    print(f"estimate_noise_sigma(raw)             {t_sigma:8.3f} s")
    print(f"auto, noise from raw, 1 worker        {out['auto_w1']:8.3f} s/frame   "
          f"(CPU {cpu['auto_w1']:.3f} s, BLAS threads included)")
    print(f"auto, noise from raw, 2 workers       {out['auto_w2']:8.3f} s/frame   "
          f"(CPU {cpu['auto_w2']:.3f} s)")
    print(f"auto, noise estimated from residuals  {t_none:8.3f} s/frame")
    print(f"auto, system response + calibration   {t_cal:8.3f} s/frame   counts L==3 "
          f"{np.mean(res_cal.count[:, :80] == 3):.4f} R==2 {np.mean(res_cal.count[:, 80:] == 2):.4f}")
    print(f"auto, system response, uncalibrated   {t_uncal:8.3f} s/frame   (model mismatch: "
          f"median residual {np.median(res_uncal.residual / (77 * s_h**2)):.0f} x N sigma^2, "
          f"every pixel gets K paths)")
    print(f"omp (L = 62832), {zs[..., 0].size} pixels, scaled  {omp_frame:8.1f} s/frame   "
          f"(CPU {omp_cpu:.1f} s)")
    best = min(out.values())
    print(f"speed-up auto / omp                   {omp_frame / best:8.0f} x   "
          f"(CPU time: {omp_cpu / cpu['auto_w1']:.0f} x)")
    print(f"counts: left half == 3 {left:.4f}, right half == 2 {right:.4f}")
    print(f"sweep capture time 77 x 47 ms = {77 * 0.047:.2f} s; auto is "
          f"{77 * 0.047 / best:.0f} x faster than capture")
    return {"auto": best, "omp": omp_frame}


def complexity_ratio(args, rng: np.random.Generator) -> float:
    print("\n== Cost follows complexity: 90 % single-path frame vs all-three-path frame ==")
    frames, expected = {}, {}
    for name, frac_three in (("all three paths", 1.0), ("90 % single path", 0.1)):
        depth, amp = three_paths(rng, N_PIXELS, 25.0, 1.5)
        single = rng.random(N_PIXELS) >= frac_three
        depth[single, 1:] = np.nan
        frames[name] = synth(rng, depth, amp)
        expected[name] = np.where(single, 1, 3)
    wall, cpu, runs = timed_together(
        {name: (lambda z=z: decompose(z, FREQ, 3, noise_sigma=SIGMA)) for name, z in frames.items()},
        max(args.repeat, 3),
    )
    for name in frames:
        correct = np.mean(runs[name].count == expected[name])
        print(f"{name:18} {wall[name]:8.3f} s/frame (CPU {cpu[name]:.3f} s)   count correct {correct:.4f}")
    ratio = wall["all three paths"] / wall["90 % single path"]
    ratio_cpu = cpu["all three paths"] / cpu["90 % single path"]
    print(f"ratio {ratio:.2f} x (CPU time {ratio_cpu:.2f} x)")
    return ratio


def blas_threads_now() -> str:
    """The thread count of each loaded BLAS library, as threadpoolctl reports it."""
    libs = [lib for lib in threadpoolctl.threadpool_info() if lib["user_api"] == "blas"]
    return ", ".join(f"{lib['internal_api']} {lib['version']}: {lib['num_threads']}" for lib in libs)


def timed_medians(fns: dict, repeat: int) -> tuple[dict, dict]:
    """Median wall and CPU seconds of several calls, run interleaved."""
    wall: dict = {k: [] for k in fns}
    cpu: dict = {k: [] for k in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)
    return ({k: float(np.median(v)) for k, v in wall.items()},
            {k: float(np.median(v)) for k, v in cpu.items()})


def blas_cap(args) -> dict:
    """Frame time with the default BLAS cap against the library's own setting."""
    cores = os.cpu_count() or 1
    print("\n== BLAS cap: one BLAS thread per solver worker against the library's setting ==")
    print(f"cores {cores}; BLAS before: {blas_threads_now()}")
    model = SensorModel(Scene.load("paper"), seed=1, response=SystemResponse.none())
    raw = np.stack([model.render(f, 47_000.0, frequency_index=i) for i, f in enumerate(FREQ)])
    z, sigma = phasors(raw), estimate_noise_sigma(raw)
    fns = {}
    for workers in (1, 2):
        for label, blas in (("capped", None), ("uncapped", cores)):
            fns[(workers, label)] = (lambda w=workers, b=blas: decompose(
                z, FREQ, 3, noise_sigma=sigma, workers=w, blas_threads=b))
    capped, free = decompose(z, FREQ, 3, noise_sigma=sigma), decompose(
        z, FREQ, 3, noise_sigma=sigma, blas_threads=cores)
    same = all(np.array_equal(getattr(capped, n), getattr(free, n)) for n in ("count", "merged", "converged"))
    diff = {n: int(np.sum(~np.isclose(getattr(capped, n), getattr(free, n), rtol=0, atol=0, equal_nan=True)))
            for n in ("depth", "amplitude", "depth_std", "residual")}
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = max(float(np.nanmax(np.abs(getattr(capped, n) - getattr(free, n)) / np.abs(getattr(capped, n))))
                  for n in ("depth", "amplitude", "depth_std", "residual"))
    print(f"paper scene, full 160 x 120 x 77 frame, {args.blas_repeat} interleaved repeats")
    print(f"with and without the cap: counts and flags identical {same}; pixels whose value differs "
          f"{diff}; largest relative difference {rel:.1e}")
    ratios = {}
    loads = [("machine as found", 0), ("plus a background process burning one core", 1)]
    for load_name, burners in loads:
        procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(burners)]
        try:
            wall, cpu = timed_medians(fns, args.blas_repeat)
        finally:
            for proc in procs:
                proc.kill()
                proc.wait()
        print(f"-- {load_name} (load average now {os.getloadavg()[0]:.1f}) --")
        print(f"{'workers':>7} {'capped s':>9} {'uncapped s':>11} {'ratio':>6}   CPU s capped / uncapped")
        for workers in (1, 2):
            c, u = wall[(workers, "capped")], wall[(workers, "uncapped")]
            ratios[(load_name, workers)] = u / c
            print(f"{workers:7d} {c:9.3f} {u:11.3f} {u / c:6.2f}   "
                  f"{cpu[(workers, 'capped')]:.3f} / {cpu[(workers, 'uncapped')]:.3f}")
    print(f"BLAS after: {blas_threads_now()}")
    return ratios


def figure(rows: list[dict], path: Path) -> None:
    fig = Figure(figsize=(7.0, 4.2))
    ax = fig.subplots()
    norm = matplotlib.colors.Normalize(vmin=10, vmax=40)
    cmap = matplotlib.colormaps["viridis"]
    for method, marker in (("auto", "o"), ("omp", "s")):
        pts = [r for r in rows if r["method"] == method and np.isfinite(r["rmse"]).all()]
        for resolved in (True, False):
            sel = [r for r in pts if (r["sep"] >= 1.0) == resolved]
            if not sel:
                continue
            t = [r["time"] for r in sel]
            e = [float(np.sqrt(np.mean(r["rmse"] ** 2))) * 1e3 for r in sel]
            colors = [cmap(norm(r["snr"])) for r in sel]
            label = f"{method}, {'>= 1' if resolved else '< 1'} Rayleigh"
            if resolved:
                ax.scatter(t, e, c=colors, marker=marker, edgecolors="k", label=label)
            else:
                ax.scatter(t, e, facecolors="none", edgecolors=colors, marker=marker, label=label)
    fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="SNR per path [dB]")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("run time per 160 x 120 x 77 frame [s]")
    ax.set_ylabel("depth RMSE over the three paths [mm]")
    ax.set_title("solver: run time against error")
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    print(f"\nwrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer configurations, one repeat")
    parser.add_argument("--out", type=Path, default=Path("out/solver-benchmark.png"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--blas", action="store_true", help="only the BLAS cap against no cap")
    parser.add_argument("--blas-repeat", type=int, default=7, help="repeats of the BLAS section")
    args = parser.parse_args()
    if args.blas:
        if threadpoolctl is None:
            parser.error("the BLAS section needs threadpoolctl")
        print(f"cpu count {os.cpu_count()}; numpy {np.__version__}")
        blas_cap(args)
        return
    if args.quick:
        args.snr, args.sep = [15.0, 30.0], [1.0, 2.0]
        args.pixels, args.omp_pixels, args.repeat = 4000, 16, 1
    else:
        args.snr, args.sep = [10.0, 15.0, 20.0, 30.0, 40.0], [0.5, 1.0, 1.5, 2.0, 3.0]
        args.pixels, args.omp_pixels, args.repeat = N_PIXELS, 48, 3
    args.omp_configs = True
    rng = np.random.default_rng(args.seed)
    print(f"cpu count {os.cpu_count()}; numpy {np.__version__}; solver BLAS threads: one per worker "
          "(the default cap)")
    rows = sweep_table(args, rng)
    speed = paper_speed(args)
    ratio = complexity_ratio(args, rng)
    if threadpoolctl is not None:
        args.blas_repeat = 1 if args.quick else 5
        blas_cap(args)
    figure(rows, args.out)
    print("\n== Against the targets ==")
    ok = [r for r in rows if r["method"] == "auto" and r["snr"] >= 15 and r["sep"] >= 1.0]
    worst = max(float(np.max(r["ratio"])) for r in ok) if ok else float("nan")
    std_dev = max(float(np.max(np.abs(r["std_ratio"] - 1))) for r in ok) if ok else float("nan")
    print(f"auto s per K=3 paper frame   {speed['auto']:.3f}   (target <= 0.5)")
    print(f"auto / omp speed-up          {speed['omp'] / speed['auto']:.0f} x   (target >= 100)")
    print(f"worst RMSE/CRB (>=15 dB, >=1 R) {worst:.3f}   (target <= 1.1)")
    print(f"worst |depth_std/RMSE - 1|   {std_dev:.3f}   (target <= 0.2)")
    print(f"90 %-single speed ratio      {ratio:.2f} x   (target >= 2)")


if __name__ == "__main__":
    main()

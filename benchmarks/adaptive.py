"""Adaptive sweeps against the full sweep and the best uniform subset, on the realistic board.

    python benchmarks/adaptive.py [--quick] [--seed 1] [--phase-steps 32] [--json FILE]

Everything runs on the default board, ``model=real`` (harmonic ghosts, fixed
pattern, thermal drift, the ADC's bend), calibrated with phase steps on the flat
target at 2 m as ``benchmarks/realism.py`` does (once per run), 160 x 120 frames
(80 x 60 with ``--quick``) at 47 ms, K = 3.  For each scene (``flat``,
``small-sheet``, ``paper``) it captures, in one run:

* the **full** sweep, n = 1..77;
* the **adaptive** sweep (:class:`mpitof.capture.adaptive.planner.AdaptivePlanner`
  through :func:`mpitof.capture.adaptive.capture_stages`), with the target
  twice the full sweep's median ``depth_std`` on single-path pixels (on all
  paths where no pixel has one path, as in the paper scene);
* the smallest **uniform** subset, every k-th index down from n = 77, that
  meets the same target: the pixels that meet it with the full sweep meet it
  with the subset in at least 99 % of cases (its frames are taken from the full
  sweep's: the same board, the same frames).

Figures per sweep: frames; capture time at 47 ms (frames x integration time,
plus for the adaptive sweep the host's measured time between stages, its
``elapsed_s``); the time to a decomposed result (that capture time plus the
solve, for the full and uniform sweeps; the adaptive sweep's last decision is
its decomposition of every frame, already in its capture time); the share of the full sweep's target-meeting pixels that meet
the target; depth RMSE against the emulator's truth per region (pixels grouped
by the layers that cover them; each layer's RMSE over the pixels with a path
within 0.5 m of it); path counts against the truth and against the full sweep;
and the share of pixels where a sweep reports one path and the full sweep two
or more.  Only this script reads the truth.

Then (unless ``--scenes-only``) the other two parts of scene-adaptive acquisition,
in the same run: the readout window (``benchmarks/roi.py``: a quarter-area window
against the whole sensor, bytes over the link, on disk, and solve time) and
auto-exposure (``benchmarks/exposure.py``: the ``retro`` scene at a fixed 47 ms
and auto-exposed), plus an adaptive sweep of ``retro`` with auto-exposure, whose
frames are counted for saturation.  The goals are checked at the end.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

import mpitof
from mpitof.calibration import calibrate_phase_steps
from mpitof.calibration.capture import capture_calibration
from mpitof.capture.adaptive import AdaptiveSettings, adaptive_sweep, capture_stages
from mpitof.capture.adaptive.planner import AdaptivePlanner
from mpitof.capture.decompose import decompose_sweep
from mpitof.capture.reader import Sweep
from mpitof.capture.sweep import run_sweep
from mpitof.emulator import make_board

T_US = 47_000.0
K = 3
SCENES = ("flat", "small-sheet", "paper")
ALL = list(range(1, 78))


def subset(sweep: Sweep, indices: list[int]) -> Sweep:
    """The frames of ``sweep`` at ``indices`` (in the sweep's order)."""
    keep = np.flatnonzero(np.isin(sweep.frequency_index, indices))

    def pick(a: Any) -> Any:
        return None if a is None else np.asarray(a)[keep]

    return Sweep(
        raw=sweep.raw[keep], frequency_index=sweep.frequency_index[keep], frequency_hz=sweep.frequency_hz[keep],
        integration_time_us=sweep.integration_time_us[keep], frame_counter=sweep.frame_counter[keep],
        timestamp_s=sweep.timestamp_s[keep], temperature_c=sweep.temperature_c[keep],
        metadata=dict(sweep.metadata), phase_shift_steps=pick(sweep.phase_shift_steps),
        phase_shift_rad=pick(sweep.phase_shift_rad),
    )


def target_of(result: Any) -> float:
    """Twice the median depth_std on single-path pixels (all paths when under 1 % have one)."""
    count = np.asarray(result.count)
    std = np.asarray(result.depth_std, dtype=np.float64)
    single = count == 1
    if single.mean() >= 0.01:
        return 2.0 * float(np.median(std[single][:, 0]))
    return 2.0 * float(np.nanmedian(std[count > 0]))


def meets(result: Any, target: float) -> np.ndarray:
    """Pixels whose every path's depth_std is at most the target."""
    std = np.asarray(result.depth_std, dtype=np.float64)
    present = np.isfinite(np.asarray(result.depth, dtype=np.float64))
    worst = np.max(np.where(present, np.nan_to_num(std, nan=np.inf), 0.0), axis=-1)
    return (np.asarray(result.count) > 0) & (worst <= target)


def score(result: Any, full: Any, truth: tuple[np.ndarray, np.ndarray], target: float) -> dict[str, Any]:
    """The figures of one sweep's decomposition (module docstring)."""
    true_depth, gamma = truth
    covered = gamma > 0
    n_true = covered.sum(axis=-1)
    count = np.asarray(result.count).astype(int)
    full_count = np.asarray(full.count).astype(int)
    depth = np.asarray(result.depth, dtype=np.float64)
    multi = n_true >= 2
    full_meets = meets(full, target)
    out: dict[str, Any] = {
        "count_right": float(np.mean(count == n_true)),
        "multi_count_right": float(np.mean(count[multi] == n_true[multi])) if multi.any() else None,
        "agree_full": float(np.mean(count == full_count)),
        "one_where_full_two": float(np.mean((count == 1) & (full_count >= 2))),
        "target_met": float(np.mean(meets(result, target)[full_meets])) if full_meets.any() else 1.0,
        "regions": {},
    }
    names = [f"layer{i}" for i in range(covered.shape[-1])]
    keys = [tuple(np.flatnonzero(c)) for c in covered.reshape(-1, covered.shape[-1])]
    key_map = np.array([hash(k) for k in keys]).reshape(count.shape)
    for key in sorted(set(keys)):
        if not key:
            continue
        region = key_map == hash(key)
        layers = {}
        for layer in key:
            d_true = true_depth[..., layer][region]
            err = np.nanmin(np.abs(depth[region] - d_true[:, None]), axis=-1, initial=np.inf)
            hit = err < 0.5
            layers[names[layer]] = {
                "depth_m": float(np.nanmedian(d_true)),
                "rmse_mm": float(1e3 * np.sqrt(np.mean(err[hit] ** 2))) if hit.any() else None,
                "missed": int((~hit).sum()),
            }
        out["regions"]["+".join(names[i] for i in key)] = {"pixels": int(region.sum()), "layers": layers}
    return out


def uniform_subset(
    full_sweep: Sweep, full: Any, cal: Any, target: float, full_solve_s: float
) -> tuple[int, list[int], Any, float]:
    """The smallest every-k-th subset (down from n = 77) that meets the target (module docstring):
    ``(k, indices, decomposition, solve seconds)``; k = 1, the full sweep, when no sparser one
    does.  Steps above 11 leave fewer than 2K + 1 = 7 frequencies."""
    full_meets = meets(full, target)
    for step in range(11, 1, -1):
        indices = sorted(range(77, 0, -step))
        result, seconds = decompose_sweep(subset(full_sweep, indices), max_components=K, calibration=cal)
        if not full_meets.any() or np.mean(meets(result, target)[full_meets]) >= 0.99:
            return step, indices, result, seconds
    return 1, ALL, full, full_solve_s


def run_scene(scene: str, cal: Any, size: str, seed: int) -> dict[str, Any]:
    url = f"emulator://{scene}?seed={seed}{size}"
    with mpitof.open_camera(url) as camera:
        full_sweep = run_sweep(camera, ALL, T_US)
    full, full_solve_s = decompose_sweep(full_sweep, max_components=K, calibration=cal)
    target = target_of(full)
    with mpitof.open_camera(url) as camera:
        planner = AdaptivePlanner(AdaptiveSettings(target_depth_std_m=target, max_components=K), calibration=cal)
        adaptive = capture_stages(camera, planner, integration_time_us=T_US)
    params = {"seed": str(seed)}
    if size:
        params.update(dict(kv.split("=") for kv in size.strip("&").split("&")))
    truth = make_board(scene, params).sensor.true_components()
    u_step, u_indices, u_result, u_solve_s = uniform_subset(full_sweep, full, cal, target, full_solve_s)
    frame_s = T_US * 1e-6
    # Time to a decomposed result: the adaptive sweep's last decision is its decomposition
    # (of every frame), so its capture time is already that; the others add their solve.
    rows = {
        "adaptive": (len(adaptive.sweep), adaptive.elapsed_s, adaptive.decomposition, adaptive.elapsed_s),
        "full": (77, 77 * frame_s, full, 77 * frame_s + full_solve_s),
        "uniform": (len(u_indices), len(u_indices) * frame_s, u_result, len(u_indices) * frame_s + u_solve_s),
    }
    out: dict[str, Any] = {
        "scene": scene, "target_mm": 1e3 * target,
        "adaptive_stages": [s.reason for s in adaptive.stages],
        "adaptive_order": [int(n) for n in adaptive.sweep.frequency_index],
        "uniform_step": u_step,
        "uniform_indices": u_indices,
        "sweeps": {},
    }
    for name, (frames, seconds, result, to_result) in rows.items():
        out["sweeps"][name] = {
            "frames": frames, "capture_s": seconds, "host_s": seconds - frames * frame_s, "result_s": to_result,
            **score(result, full, truth, target),
        }
    return out


def print_scene(r: dict[str, Any]) -> None:
    print(f"\n{r['scene']}: target {r['target_mm']:.3f} mm (2x the full sweep's median depth_std)")
    for line in r["adaptive_stages"]:
        print(f"  stage: {line}")
    print(f"  adaptive order: {r['adaptive_order']}")
    step = r["uniform_step"]
    print(f"  uniform: every {step}-th index down from 77" if step > 1 else
          "  uniform: no subset sparser than the full sweep meets the target")
    print("  sweep     frames  time [s] (host)  to result [s]  target met  count=truth  multi=truth  count=full  1-where-full>=2  RMSE per region/layer [mm]")
    for name, s in r["sweeps"].items():
        multi = "-" if s["multi_count_right"] is None else f"{100 * s['multi_count_right']:.2f} %"
        rmse = "; ".join(
            f"{region}({v['pixels']}): " + ", ".join(
                f"{lv['depth_m']:.2f} m {'-' if lv['rmse_mm'] is None else format(lv['rmse_mm'], '.2f')}"
                + (f" ({lv['missed']} missed)" if lv["missed"] else "")
                for lv in v["layers"].values()
            )
            for region, v in s["regions"].items()
        )
        print(
            f"  {name:<9s} {s['frames']:6d}  {s['capture_s']:8.3f} ({s['host_s']:5.2f})  {s['result_s']:13.3f}  "
            f"{100 * s['target_met']:8.2f} %  "
            f"{100 * s['count_right']:9.2f} %  {multi:>10s}  {100 * s['agree_full']:8.2f} %  "
            f"{100 * s['one_where_full_two']:12.3f} %    {rmse}"
        )


def goals(results: dict[str, dict[str, Any]]) -> list[tuple[str, bool, str]]:
    """Each goal: (what, met, the figure)."""
    out = []
    a = {k: v["sweeps"]["adaptive"] for k, v in results.items()}
    if "flat" in a:
        out.append(("flat wall in at most 12 frames", a["flat"]["frames"] <= 12, f"{a['flat']['frames']} frames"))
    if "small-sheet" in a:
        s = a["small-sheet"]
        out.append(("small-sheet in at most 30 frames", s["frames"] <= 30, f"{s['frames']} frames"))
        out.append(("small-sheet multi-path pixels counted right >= 99 %", s["multi_count_right"] >= 0.99,
                    f"{100 * s['multi_count_right']:.2f} %"))
    if "paper" in a:
        p = a["paper"]
        out.append(("paper counted right in >= 99 % of pixels", p["count_right"] >= 0.99,
                    f"{100 * p['count_right']:.2f} % with {p['frames']} frames"))
    worst = max(v["one_where_full_two"] for v in a.values())
    out.append(("one path where the full sweep finds two: <= 1 % of pixels", worst <= 0.01,
                f"worst scene {100 * worst:.3f} %"))
    return out


def adaptive_auto_exposed(cal: Any, size: str, seed: int) -> dict[str, Any]:
    """An adaptive sweep of ``retro`` with auto-exposure: its frames, time and saturated frames."""
    from mpitof.capture.exposure import saturated_frames

    settings = AdaptiveSettings(max_components=K, auto_exposure=True, target_depth_std_m=0.002)
    with mpitof.open_camera(f"emulator://retro?seed={seed}{size}") as cam:
        result = adaptive_sweep(cam, settings, calibration=cal)
    sweep = result.sweep
    choice = sweep.metadata["auto_exposure"]
    hit = saturated_frames(sweep.raw, full_scale=choice["full_scale_counts"], percentile=99.9)
    return {
        "frames": len(sweep), "integration_time_us": choice["integration_time_us"],
        "saturated_frames": int(hit.sum()), "elapsed_s": result.elapsed_s, "reason": result.reason,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="80 x 60 frames instead of 160 x 120")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--phase-steps", type=int, default=32)
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--json", metavar="FILE", help="also write every figure as JSON")
    parser.add_argument("--scenes-only", action="store_true", help="leave out the window and auto-exposure parts")
    args = parser.parse_args()
    size = "&width=80&height=60" if args.quick else ""
    start = time.perf_counter()
    frames = capture_calibration(f"emulator://flat?distance_m=2&seed={args.seed}{size}", ALL, T_US,
                                 phase_steps=args.phase_steps)
    cal, _ = calibrate_phase_steps(frames, 2.0)
    print(f"calibration: {time.perf_counter() - start:.1f} s, {cal.describe()}")
    results = {}
    for scene in args.scenes.split(","):
        results[scene] = run_scene(scene, cal, size, args.seed + 1)
        print_scene(results[scene])
    checked = goals(results)
    extra: dict[str, Any] = {}
    if not args.scenes_only:
        import exposure
        import roi

        print()
        extra["roi"] = roi.measure()
        for line in roi.table(extra["roi"]):
            print(line)
        ratio = extra["roi"]["ratio"]
        checked.append(("quarter-area window: at most 0.3x the bytes over the link", ratio["transport_bytes"] <= 0.3,
                        f"{ratio['transport_bytes']:.3f}x"))
        checked.append(("quarter-area window: at most 0.3x the solve time", ratio["solve_s"] <= 0.3,
                        f"{ratio['solve_s']:.3f}x"))
        print()
        extra["exposure"] = exposure.measure(phase_steps=16 if args.quick else args.phase_steps, seed=args.seed)
        exposure.print_figures(extra["exposure"])
        extra["adaptive_auto"] = adaptive_auto_exposed(cal, size, args.seed + 1)
        a = extra["adaptive_auto"]
        print(f"adaptive sweep of retro with auto-exposure: {a['frames']} frames at "
              f"{a['integration_time_us'] / 1000:.2f} ms, {a['saturated_frames']} saturated; {a['reason']}")
        fixed, auto = extra["exposure"]["fixed"], extra["exposure"]["auto"]
        checked.append(("auto-exposure: no saturated frame on retro, where a fixed 47 ms saturates",
                        fixed["saturated_frames"] > 0 and auto["saturated_frames"] == 0 and a["saturated_frames"] == 0,
                        f"fixed {fixed['saturated_frames']} of {fixed['frames']}, auto {auto['saturated_frames']}, "
                        f"adaptive+auto {a['saturated_frames']} of {a['frames']}"))
    print("\ngoals:")
    for what, ok, figure in checked:
        print(f"  {'met ' if ok else 'MISSED'}  {what}: {figure}")
    print(f"\n{time.perf_counter() - start:.0f} s in all")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"results": results, **extra,
                       "goals": [{"goal": g, "met": m, "figure": f} for g, m, f in checked]},
                      fh, indent=1, default=str)


if __name__ == "__main__":
    main()

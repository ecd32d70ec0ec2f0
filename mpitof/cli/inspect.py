"""``mpitof inspect FILE``: summarise a sweep file."""

from __future__ import annotations

import argparse
import json

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise a sweep file",
        description="Print a sweep file's status, source, device, frequencies and, "
        "when it has been solved, its decomposition.",
    )
    p.add_argument("file", metavar="FILE", help="an HDF5 sweep file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def summary(path: str) -> dict:
    """The facts ``mpitof inspect`` prints, as a JSON-serialisable dict."""
    from mpitof.capture.decompose import summarise
    from mpitof.capture.reader import load_sweep

    sweep = load_sweep(path)
    meta = sweep.metadata
    planned = len(sweep) + len(meta["missing_indices"])
    device = meta.get("device") or {}
    out = {
        "path": str(path),
        "status": meta.get("status"),
        "source": meta.get("source"),
        "mpitof_version": meta.get("mpitof_version"),
        "start_time": meta.get("start_time"),
        "end_time": meta.get("end_time") or None,
        "resumed": meta.get("resumed") or [],
        "device": device,
        "devices": meta.get("devices") if isinstance(meta.get("devices"), list) else [device],
        "frames_captured": len(sweep),
        "frames_planned": planned,
        "missing_indices": meta["missing_indices"],
        "frequency_index": sweep.frequency_index.tolist(),
        "frequency_hz_min": float(sweep.frequency_hz.min()) if len(sweep) else None,
        "frequency_hz_max": float(sweep.frequency_hz.max()) if len(sweep) else None,
        "integration_time_us": sorted(set(sweep.integration_time_us.tolist())),
        "temperature_c": [float(np.nanmin(sweep.temperature_c)), float(np.nanmax(sweep.temperature_c))]
        if len(sweep)
        else None,
        "shape": list(sweep.raw.shape),
        "buckets": sweep.buckets,
        "roi": list(sweep.roi) if sweep.roi is not None else None,
        "file_format": f"{meta.get('file_format')}.{meta.get('file_format_minor', 0)}",
        "phase_shift_steps": sorted({int(k) for k in sweep.phase_shift_steps}),
        "phase_shift_rad": [float(sweep.phase_shift_rad.min()), float(sweep.phase_shift_rad.max())]
        if len(sweep)
        else None,
        "saturated_samples": int((sweep.raw == 65535).sum()),
    }
    if "auto_exposure" in meta:
        out["auto_exposure"] = meta["auto_exposure"]
    adaptive = meta.get("adaptive")
    if adaptive is not None:
        out["adaptive"] = {
            key: adaptive[key]
            for key in (
                "settings", "stages", "stage_elapsed_s", "capture_order", "stage_of_frame", "skipped_indices",
                "pending_indices", "finished", "finished_reason", "budget_exhausted",
            )
        }
        out["adaptive"]["candidates"] = len(adaptive["candidates"])
    if sweep.decomposition is not None:
        dec = sweep.decomposition
        out["decomposition"] = {
            "attrs": {
                k: (v.item() if isinstance(v, np.generic) else v.tolist() if isinstance(v, np.ndarray) else v)
                for k, v in dec["attrs"].items()
                if k != "NX_class"
            },
            "components": [c.__dict__ for c in summarise(dec["depth"], dec["amplitude"], dec["count"])],
            "count_histogram": {int(k): int(v) for k, v in zip(*np.unique(dec["count"], return_counts=True), strict=True)},
        }
    return out


def _fmt_range(indices: list[int]) -> str:
    if not indices:
        return "none"
    runs, start, prev = [], indices[0], indices[0]
    for n in indices[1:] + [None]:
        if n is not None and n == prev + 1:
            prev = n
            continue
        runs.append(f"{start}" if start == prev else f"{start}..{prev}")
        if n is not None:
            start = prev = n
    return ",".join(runs)


def _print_adaptive(info: dict, adaptive: dict) -> None:
    """The adaptive part of ``mpitof inspect``: settings, each stage and its reason, the end."""
    settings = adaptive["settings"]
    skipped = adaptive["skipped_indices"]
    budgets = []
    if settings.get("max_frames") is not None:
        budgets.append(f"{settings['max_frames']} frames")
    if settings.get("max_time_s") is not None:
        budgets.append(f"{settings['max_time_s']:g} s")
    print(
        f"adaptive:    {info['frames_captured']} of {adaptive['candidates']} candidate frequencies captured"
        + (f", {len(skipped)} skipped on purpose" if adaptive["finished"] else "")
        + f"; target depth std {1000 * float(settings.get('target_depth_std_m', 0)):g} mm, K <= "
        f"{settings.get('max_components')}, budget {', '.join(budgets) or 'none'}"
    )
    for row in adaptive["stages"]:
        freqs = [int(n) for n in row.get("frequencies", [])]
        if row.get("finished") or not freqs:
            continue
        print(f"  stage {row.get('stage')}: n = {','.join(map(str, freqs))} ({len(freqs)}): {row.get('reason')}")
    if adaptive["finished"]:
        budget = " (a budget ended it)" if adaptive["budget_exhausted"] else ""
        print(f"  end: {adaptive['finished_reason']}{budget}")
    elif adaptive["pending_indices"]:
        print(f"  unfinished: stage frequencies n = {_fmt_range(adaptive['pending_indices'])} not captured yet")
    else:
        print("  unfinished: the plan has not ended (mpitof capture --resume FILE finishes it)")


def run(args: argparse.Namespace) -> int:
    info = summary(args.file)
    if args.json:
        print(json.dumps(info, indent=2, default=str))
        return 0
    dev = info["device"]
    print(f"file:        {info['path']}")
    status = info["status"]
    if status == "in_progress":
        status += " (being written, or the writer was killed: mpitof capture --resume FILE finishes it)"
    print(f"status:      {status}")
    print(f"source:      {info['source']}" + ("  (EMULATED DATA, not from the camera)" if info["source"] == "emulator" else ""))
    if dev:
        keys = [k for k in ("url", "serial_number", "firmware_version", "protocol_version") if k in dev]
        print("device:      " + ", ".join(f"{k}={dev[k]}" for k in keys))
    for i, other in enumerate(info.get("devices", [])[1:], start=2):  # resumed with another device
        keys = [k for k in ("url", "serial_number", "firmware_version") if k in other]
        print(f"  device {i}:  " + ", ".join(f"{k}={other[k]}" for k in keys) + " (resumed)")
    print(f"started:     {info['start_time']}" + (f", ended {info['end_time']}" if info["end_time"] else ""))
    if info["resumed"]:
        print(f"resumed:     {', '.join(info['resumed'])}")
    print(f"frames:      {info['frames_captured']} of {info['frames_planned']} captured; raw {tuple(info['shape'])} uint16")
    print(f"buckets:     {info['buckets']} per frame (file format {info['file_format']})")
    if info["roi"] is not None:
        x0, x1, y0, y1 = info["roi"]
        print(f"window:      x {x0}:{x1}, y {y0}:{y1} of the sensor ({x1 - x0} x {y1 - y0} pixels; --roi {x0}:{x1},{y0}:{y1})")
    if any(info["phase_shift_steps"]):
        lo, hi = info["phase_shift_rad"]
        steps = ", ".join(str(k) for k in info["phase_shift_steps"])
        print(f"phase shift: {steps} PLL steps ({lo:.4f} .. {hi:.4f} rad)")
    adaptive = info.get("adaptive")
    shown = sorted(info["frequency_index"]) if adaptive is not None else info["frequency_index"]
    print(f"frequencies: n = {_fmt_range(shown)}" + (" (capture order below)" if adaptive is not None else ""))
    if info["frequency_hz_min"] is not None:
        print(f"             {info['frequency_hz_min'] / 1e6:.4f} .. {info['frequency_hz_max'] / 1e6:.4f} MHz (read back)")
    if info["missing_indices"]:
        print(f"missing:     n = {_fmt_range(info['missing_indices'])}")
    print(f"integration: {', '.join(f'{t:g} us' for t in info['integration_time_us'])}")
    auto = info.get("auto_exposure")
    if isinstance(auto, dict):
        print(f"             auto-exposure: {auto.get('reason')}")
    if info["temperature_c"]:
        print(f"temperature: {info['temperature_c'][0]:.2f} .. {info['temperature_c'][1]:.2f} C")
    if info["saturated_samples"]:
        print(f"saturated:   {info['saturated_samples']} samples at full scale")
    if adaptive is not None:
        _print_adaptive(info, adaptive)
    dec = info.get("decomposition")
    if dec is None:
        print("decomposition: none (run: mpitof solve FILE)")
    else:
        a = dec["attrs"]
        print(
            f"decomposition: method={a.get('method')}, K<={a.get('max_components')}, "
            f"solved {a.get('solved_time')}; pixels by path count: "
            + ", ".join(f"{k}: {v}" for k, v in sorted(dec["count_histogram"].items()))
        )
        cal = a.get("calibration")
        if cal:
            print(
                f"  calibrated with {cal} (id {a.get('calibration_id')}, board "
                f"{a.get('calibration_serial_number')}, taken {a.get('calibration_created')})"
            )
        else:
            print("  uncalibrated: depths include the camera's own delay (run mpitof calibrate)")
        for c in dec["components"]:
            if c["pixels"]:
                print(
                    f"  component {c['component'] + 1}: median depth {c['median_depth_m']:.3f} m "
                    f"over {c['pixels']} pixels"
                )
            else:
                print(f"  component {c['component'] + 1}: none found")
    return 0

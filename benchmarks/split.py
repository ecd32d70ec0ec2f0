"""One full sweep decomposed in one process and split into bands on a 2-worker LocalCluster.

    python benchmarks/split.py [--blocks 4] [--workers 2] [--calibrated] [--phase-steps 16]
                               [--dask-malloc-trim] [--json]

The paper's scene on the default board (``model=real``), full frame (160 x 120),
all 77 frequencies at 47 ms, is captured to a file and copied twice.  One copy is
decomposed in this process (:func:`mpitof.cluster.task.solve_one`, which is
``mpitof solve``'s ``decompose_file``), the other split into ``--blocks`` bands of
rows on a ``LocalCluster`` of ``--workers`` worker processes
(:func:`mpitof.cluster.split.solve_split`), both with K = 3 and the noise estimated
from the raw counts.  ``--calibrated`` does both again with a phase-step
calibration of the board (flat target at 2 m, ``--phase-steps`` steps): pixel maps,
harmonic atoms and physical amplitudes.  The cluster starts with
:data:`mpitof.cluster.split.WORKER_CONFIG`; ``--dask-malloc-trim`` keeps Dask's own
``MALLOC_TRIM_THRESHOLD_`` instead, to show what it costs.

For each it gives the wall time of each way (the file's decomposition written;
each is run twice, the second with ``force``: the first pays for the imports and
the solver's model tables in each process, and is given apart),
the cluster's start-up time (not included), and for every array of
``/entry/decomposition`` the largest absolute difference between the two files
(NaN where both are NaN counts as equal) and whether they are bit for bit the same.

:func:`measure` returns the figures as a dict; ``--json`` prints it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

FREQUENCIES = list(range(1, 78))
T_US = 47_000.0


def _arrays(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with h5py.File(path) as h5:
        group = h5["entry/decomposition"]
        return {name: group[name][...] for name in group}, dict(group.attrs)


def _compare(one: Path, split: Path) -> dict[str, Any]:
    a, a_attrs = _arrays(one)
    b, b_attrs = _arrays(split)
    out: dict[str, Any] = {}
    for name in sorted(a):
        x, y = a[name].astype(np.float64), b[name].astype(np.float64)
        both_nan = np.isnan(x) & np.isnan(y)
        diff = np.where(both_nan, 0.0, np.abs(x - y))
        out[name] = {
            "max_abs_diff": float(np.nanmax(diff)) if diff.size else 0.0,
            "identical": bool(np.array_equal(a[name], b[name], equal_nan=True)),
        }
    differ = sorted(k for k in a_attrs if str(a_attrs[k]) != str(b_attrs.get(k)))
    out["attributes_that_differ"] = differ
    return out


def measure(
    blocks: int = 4, workers: int = 2, calibrated: bool = False, phase_steps: int = 16,
    dask_malloc_trim: bool = False,
) -> dict[str, Any]:
    """Time and compare the unsplit and the split decomposition of one full sweep.

    Returns
    -------
    dict
        ``runs``: one entry per calibration (``uncalibrated``, and ``calibrated``
        with ``calibrated=True``), each with ``unsplit_s``, ``split_s`` (the
        second run), ``unsplit_cold_s``, ``split_cold_s`` (the first) and
        ``arrays`` (per array ``max_abs_diff`` and ``identical``) and
        ``identical`` (every array); ``cluster_start_s``; the settings.
    """
    import dask
    import distributed

    from mpitof.calibration.capture import capture_target
    from mpitof.cluster.split import WORKER_CONFIG, solve_split
    from mpitof.cluster.task import SolveParams, solve_one

    config = {} if dask_malloc_trim else WORKER_CONFIG
    figures: dict[str, Any] = {"dask_malloc_trim": dask_malloc_trim, "blocks": blocks, "workers": workers, "frequencies": len(FREQUENCIES),
                               "frame": "160x120", "runs": {}}
    with tempfile.TemporaryDirectory(prefix="mpitof-split-") as tmp:
        work = Path(tmp)
        raw = work / "raw.h5"
        capture_target("emulator://paper?seed=1", FREQUENCIES, T_US, path=raw)
        calibrations: dict[str, Any] = {"uncalibrated": None}
        if calibrated:
            from mpitof.calibration import calibrate_phase_steps
            from mpitof.calibration.capture import capture_calibration

            frames = capture_calibration("emulator://flat?distance_m=2&seed=3", FREQUENCIES, T_US,
                                         phase_steps=phase_steps)
            calibrations["calibrated"], _ = calibrate_phase_steps(frames, 2.0)
        start = time.perf_counter()
        with dask.config.set(config), distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                      dashboard_address=":0") as cluster, distributed.Client(cluster) as client:
            figures["cluster_start_s"] = time.perf_counter() - start
            for label, cal in calibrations.items():
                one, split = work / f"{label}-one.h5", work / f"{label}-split.h5"
                shutil.copyfile(raw, one)
                shutil.copyfile(raw, split)
                params = SolveParams(max_components=3)
                times: dict[str, list[float]] = {"unsplit": [], "split": []}
                for force in (False, True):  # cold (imports, model tables), then warm
                    t0 = time.perf_counter()
                    r_one = solve_one(one, params, calibration=cal, force=force)
                    t1 = time.perf_counter()
                    r_split = solve_split(client, split, params, blocks=blocks, calibration=cal, force=force)
                    t2 = time.perf_counter()
                    if r_one.status != "done" or r_split.status != "done":
                        raise RuntimeError(f"{label}: {r_one.reason or r_split.reason}")
                    times["unsplit"].append(t1 - t0)
                    times["split"].append(t2 - t1)
                arrays = _compare(one, split)
                figures["runs"][label] = {
                    "unsplit_s": times["unsplit"][1],
                    "split_s": times["split"][1],
                    "unsplit_cold_s": times["unsplit"][0],
                    "split_cold_s": times["split"][0],
                    "arrays": {k: v for k, v in arrays.items() if k != "attributes_that_differ"},
                    "attributes_that_differ": arrays["attributes_that_differ"],
                    "identical": all(v["identical"] for k, v in arrays.items() if k != "attributes_that_differ"),
                }
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--calibrated", action="store_true", help="also with a phase-step calibration")
    parser.add_argument("--phase-steps", type=int, default=16)
    parser.add_argument("--dask-malloc-trim", action="store_true",
                        help="start the workers with Dask's MALLOC_TRIM_THRESHOLD_ (slower)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    figures = measure(args.blocks, args.workers, args.calibrated, args.phase_steps, args.dask_malloc_trim)
    if args.json:
        print(json.dumps(figures, indent=2))
        return
    print(f"one {figures['frame']} sweep, {figures['frequencies']} frequencies, K = 3; "
          f"split into {figures['blocks']} blocks on {figures['workers']} workers "
          f"(cluster start {figures['cluster_start_s']:.1f} s, not counted"
          f"{'; Dask MALLOC_TRIM_THRESHOLD_' if figures['dask_malloc_trim'] else ''})")
    for label, run in figures["runs"].items():
        print(f"\n{label}: unsplit {run['unsplit_s']:.2f} s, split {run['split_s']:.2f} s "
              f"(first run: {run['unsplit_cold_s']:.2f} s, {run['split_cold_s']:.2f} s), "
              f"identical: {'yes' if run['identical'] else 'no'}")
        print(f"  {'array':<10} {'max |diff|':>12}  bit for bit")
        for name, row in run["arrays"].items():
            print(f"  {name:<10} {row['max_abs_diff']:>12.3g}  {'yes' if row['identical'] else 'no'}")
        print(f"  attributes that differ: {', '.join(run['attributes_that_differ']) or 'none'}")


if __name__ == "__main__":
    main()

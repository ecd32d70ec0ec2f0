"""A recorded sweep played back as a board (``replay://``): bit-identity and frame rate.

    python benchmarks/replay.py [--quick] [--frequencies 77] [--repeat 3]

For the ideal board, the realistic board (``model=real``: square correlation, fixed
pattern, real ADC) and the realistic board solved with a calibration (``mpitof
calibrate`` of its flat target), in one run:

* captures a sweep from the emulator into a file and decomposes it (K = 3), as
  ``mpitof capture`` does;
* captures the same plan over ``replay://`` of that file into a new file and
  decomposes that the same way;
* compares ``raw`` and the decomposition's ``depth``, ``amplitude``, ``count`` and
  ``depth_std`` with ``np.array_equal`` (NaN equal to NaN).  Goal: identical.

Then the frame rate: frames per second of ``Camera.frames`` over ``emulator://``
(the board renders every frame) and over ``replay://`` (the board hands out the
recorded ones), both in-process with simulated exposures, interleaved, the best of
``--repeat``; their ratio is the figure (the machine is shared and noisy).
``--quick`` uses a 32 x 24 sensor and 20 frequencies.
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np

import mpitof
from mpitof.capture.decompose import decompose_file
from mpitof.capture.sweep import run_sweep
from mpitof.cli.main import main as cli

T_US = 47_000.0
ARRAYS = ("depth", "amplitude", "count", "depth_std")


def _identical(a: Path, b: Path) -> dict[str, bool]:
    one, two = mpitof.load_sweep(a), mpitof.load_sweep(b)
    same = {"raw": bool(np.array_equal(one.raw, two.raw))}
    for name in ARRAYS:
        x, y = one.decomposition[name], two.decomposition[name]  # type: ignore[index]
        same[name] = bool(x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True))
    return same


def _calibrate(where: Path, size: str, frequencies: list[int]) -> Path:
    path = where / "calibration.h5"
    plan = ",".join(str(n) for n in frequencies)
    with redirect_stdout(io.StringIO()), redirect_stderr(io.StringIO()) as err:
        code = cli(["calibrate", "-q", "--distance", "2.0", "-f", plan, "--device",
                    f"emulator://flat?seed=1{size}", "-o", str(path)])
    if code != 0:
        raise SystemExit(f"calibration failed: {err.getvalue().strip()}")
    return path


def measure(*, quick: bool = False, frequencies: int = 77, repeat: int = 3) -> dict[str, Any]:
    """Run both parts; return ``cases`` (name -> identical flags, seconds) and ``rate``."""
    size = "&width=32&height=24" if quick else ""
    indices = list(range(1, (20 if quick else frequencies) + 1))
    cases: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as scratch:
        where = Path(scratch)
        calibration = _calibrate(where, size, indices)
        setups = (
            ("ideal board", f"emulator://paper?seed=5&model=ideal{size}", None),
            ("realistic board", f"emulator://paper?seed=6{size}", None),
            ("realistic, calibrated", f"emulator://paper?seed=6{size}", calibration),
        )
        for name, url, cal in setups:
            original, copy = where / f"{len(cases)}-original.h5", where / f"{len(cases)}-replayed.h5"
            start = time.perf_counter()
            with mpitof.open_camera(url) as cam:
                run_sweep(cam, indices, T_US, path=original)
            decompose_file(original, max_components=3, calibration=cal)
            with mpitof.open_camera(f"replay://{original}") as cam:
                run_sweep(cam, indices, T_US, path=copy)
            decompose_file(copy, max_components=3, calibration=cal)
            cases[name] = {"identical": _identical(original, copy), "seconds": time.perf_counter() - start}
        source = where / "0-original.h5"
        best = {"emulator": float("inf"), "replay": float("inf")}
        urls = {"emulator": f"emulator://paper?seed=5&model=ideal{size}", "replay": f"replay://{source}"}
        for _ in range(max(1, repeat)):
            for kind, url in urls.items():
                with mpitof.open_camera(url) as cam:
                    start = time.perf_counter()
                    for _frame in cam.frames(indices, T_US):
                        pass
                    best[kind] = min(best[kind], time.perf_counter() - start)
    rate = {kind: len(indices) / seconds for kind, seconds in best.items()}
    return {"cases": cases, "rate": rate, "frames": len(indices), "quick": quick,
            "pixels": (32 * 24) if quick else (160 * 120)}


def table(figures: dict[str, Any]) -> list[str]:
    """The figures of :func:`measure` as the lines of a table."""
    lines = [
        f"replay://: {figures['frames']} frames of {figures['pixels']} pixels at {T_US / 1000:g} ms, "
        "captured from the emulator, replayed into a new file, both decomposed (K = 3)",
        f"{'':<24}" + "".join(f"{name:>11}" for name in ("raw", *ARRAYS)) + f"{'verdict':>10}",
    ]
    for name, case in figures["cases"].items():
        same = case["identical"]
        lines.append(f"{name:<24}" + "".join(f"{'equal' if same[k] else 'DIFFERS':>11}" for k in same)
                     + f"{'identical' if all(same.values()) else 'MISSED':>10}")
    rate = figures["rate"]
    lines.append(
        f"frame rate, frames/s: emulator {rate['emulator']:.0f}, replay {rate['replay']:.0f}, "
        f"replay/emulator {rate['replay'] / rate['emulator']:.2f}x (in-process, simulated exposures, best of runs)"
    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 32 x 24 sensor and 20 frequencies")
    parser.add_argument("--frequencies", "-f", type=int, default=77, help="frequencies 1..N (default 77)")
    parser.add_argument("--repeat", type=int, default=3, help="interleaved frame-rate runs; the best counts")
    args = parser.parse_args()
    for line in table(measure(quick=args.quick, frequencies=args.frequencies, repeat=args.repeat)):
        print(line)


if __name__ == "__main__":
    main()

"""What a role installs and how fast mpitof starts: the base install against everything.

    python benchmarks/footprint.py               # two fresh venvs in a temp dir
    python benchmarks/footprint.py --runs 11

In one run it builds two virtual environments from this checkout, ``pip install .``
(base: driver, emulator, HDF5 store, solver, CLI) and ``pip install '.[plot,daemon]'``
(everything but the test tools), then reports for each:

- the installed size of site-packages, MB (pip and setuptools, the same in both,
  left out; the total with them is shown too);
- the wall-clock time of ``python -c "import mpitof"`` and of ``mpitof --help``,
  the median of ``--runs`` runs each after one warm-up run, alternating between the
  two environments so that a change of machine load hits both alike;

and the ratio everything / base of each figure.  Needs the package index (or the
local wheel sources pip is configured with).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: site-packages entries that every venv has, whatever is installed in it.
TOOLING = ("pip", "setuptools", "_distutils_hack", "pkg_resources", "distutils-precedence.pth")
#: Each role and the extras its venv installs.
ROLES = {"base": "", "everything": "[plot,daemon]"}


def build(venv: Path, extras: str) -> None:
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run(
        [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", f"{ROOT}{extras}"],
        check=True,
        cwd=ROOT,
    )


def site_packages(venv: Path) -> Path:
    (found,) = (venv / "lib").glob("python*/site-packages")
    return found


def size_mb(path: Path, *, skip: tuple[str, ...] = ()) -> float:
    total = 0
    for entry in path.iterdir():
        if any(entry.name == s or entry.name.startswith(f"{s}-") for s in skip):
            continue
        if entry.is_symlink() or entry.is_file():
            total += entry.lstat().st_size
            continue
        for dirpath, _, files in os.walk(entry):
            total += sum(os.lstat(os.path.join(dirpath, f)).st_size for f in files)
    return total / 1e6


def once(argv: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    subprocess.run(argv, check=True, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=9, help="timed runs per figure, at least 7 (default 9)")
    args = parser.parse_args()
    if args.runs < 7:
        parser.error("--runs: at least 7")
    with tempfile.TemporaryDirectory(prefix="mpitof-footprint-") as tmp:
        tmp_path = Path(tmp)
        venvs = {role: tmp_path / role for role in ROLES}
        for role, extras in ROLES.items():
            print(f"building the {role} venv: pip install '.{extras}' ...", file=sys.stderr, flush=True)
            build(venvs[role], extras)
        sizes = {
            role: (size_mb(site_packages(v), skip=TOOLING), size_mb(site_packages(v))) for role, v in venvs.items()
        }
        commands = {
            "import mpitof": lambda v: [str(v / "bin" / "python"), "-c", "import mpitof"],
            "mpitof --help": lambda v: [str(v / "bin" / "mpitof"), "--help"],
        }
        times: dict[tuple[str, str], list[float]] = {}
        for name, argv in commands.items():
            for venv in venvs.values():  # warm-up: page cache, .pyc files
                once(argv(venv), tmp_path)
            for _ in range(args.runs):
                for role, venv in venvs.items():
                    times.setdefault((name, role), []).append(once(argv(venv), tmp_path))

    medians = {key: statistics.median(values) for key, values in times.items()}
    rows = [
        ("site-packages, MB (less pip/setuptools)", sizes["base"][0], sizes["everything"][0], "{:.1f}"),
        ("site-packages, MB (total)", sizes["base"][1], sizes["everything"][1], "{:.1f}"),
    ]
    for name in commands:
        rows.append((f"{name}, ms (median of {args.runs})", 1e3 * medians[(name, "base")],
                     1e3 * medians[(name, "everything")], "{:.0f}"))
    width = max(len(r[0]) for r in rows)
    print(f"{'':{width}}  {'base':>10}  {'everything':>10}  {'ratio':>6}")
    for label, base, everything, fmt in rows:
        print(f"{label:{width}}  {fmt.format(base):>10}  {fmt.format(everything):>10}  {everything / base:6.2f}")
    print(f"python {sys.version.split()[0]}; base = pip install .; everything = pip install '.[plot,daemon]'")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Regenerate ``deploy/daemon-requirements.txt``: the exact versions for the lab daemon.

It builds a clean virtual environment in a temporary directory, installs
``.[daemon]`` (the base install and the daemon's extra, no plotting, no test tools)
from this checkout, and records ``pip freeze --exclude mpitof``: every package
installed, with its exact version.  The lab machine then installs exactly those::

    python3 tools/daemon_requirements.py                    # rewrite the file
    pip install -c deploy/daemon-requirements.txt '.[daemon]'

Run it with the Python the lab machine runs (``--python``, default: this one); the
file says which one resolved it.  Standard library only.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUTPUT = ROOT / "deploy" / "daemon-requirements.txt"


def resolve(python: str) -> tuple[list[str], str]:
    """Install ``.[daemon]`` into a fresh venv made by ``python``; return its pins and
    a description of the interpreter."""
    with tempfile.TemporaryDirectory(prefix="mpitof-deploy-") as tmp:
        venv = Path(tmp) / "venv"
        subprocess.run([python, "-m", "venv", str(venv)], check=True)
        pip = [str(venv / "bin" / "python"), "-m", "pip"]
        subprocess.run([*pip, "install", "--quiet", "--upgrade", "pip"], check=True)
        subprocess.run([*pip, "install", "--quiet", f"{ROOT}[daemon]"], check=True)
        frozen = subprocess.run(
            [*pip, "freeze", "--exclude", "mpitof"], check=True, capture_output=True, text=True
        ).stdout
        described = subprocess.run(
            [
                str(venv / "bin" / "python"),
                "-c",
                "import platform; print(platform.python_implementation(), platform.python_version(), "
                "platform.system().lower(), platform.machine())",
            ],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    pins = sorted((line.strip() for line in frozen.splitlines() if line.strip()), key=str.lower)
    bad = [line for line in pins if "==" not in line or line.startswith("-")]
    if bad:
        raise SystemExit(f"not an exact pin from an index: {bad[0]!r}")
    return pins, described


def render(pins: list[str], interpreter: str) -> str:
    """The file's text."""
    header = [
        "# Exact versions for the lab daemon's deployment: mpitof's base and [daemon]",
        "# dependencies and everything they pull in, as installed in a clean venv.",
        f"# Resolved on {interpreter} by tools/daemon_requirements.py; do not edit by hand.",
        "# Install:    pip install -c deploy/daemon-requirements.txt '.[daemon]'",
        "# Regenerate: python3 tools/daemon_requirements.py   (after changing pyproject.toml)",
    ]
    return "\n".join(header + pins) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--python", default=sys.executable, help="interpreter to resolve with (default: this one)")
    args = parser.parse_args(argv)
    pins, interpreter = resolve(args.python)
    OUTPUT.parent.mkdir(parents=True, exist_ok=True)
    OUTPUT.write_text(render(pins, interpreter), encoding="utf-8")
    print(f"wrote {OUTPUT.relative_to(ROOT)}: {len(pins)} pins ({interpreter})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

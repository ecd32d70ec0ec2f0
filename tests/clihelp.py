"""Running the ``mpitof`` command in a real subprocess, for the CLI tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def cli_env(**extra: str) -> dict[str, str]:
    """The environment for a subprocess: the repository importable, no user config."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MPITOF_")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    env["XDG_CONFIG_HOME"] = "/nonexistent-mpitof-test"
    env.update(extra)
    return env


def mpitof(*args: str, cwd: Path, timeout: float = 120, **env: str) -> subprocess.CompletedProcess:
    """Run ``python -m mpitof ARGS`` and return the completed process (text output)."""
    return subprocess.run(
        [sys.executable, "-m", "mpitof", *args],
        cwd=cwd,
        env=cli_env(**env),
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


def popen(*args: str, cwd: Path, **env: str) -> subprocess.Popen:
    """Start ``python -m mpitof ARGS`` with piped stdout and stderr."""
    return subprocess.Popen(
        [sys.executable, "-m", "mpitof", *args],
        cwd=cwd,
        env=cli_env(**env),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        stdin=subprocess.DEVNULL,
    )


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    """Assert stderr is one error line without a traceback; return it."""
    lines = [line for line in proc.stderr.splitlines() if line.strip() and not line.startswith("mpitof: no device")]
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]

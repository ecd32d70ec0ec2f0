"""A few points of ``benchmarks/crash_safety.py`` (which runs 20 and prints counts):
a second writer during a capture, kill -9 of the capture and of its resume at
seeded random moments, and a last resume that must finish the file bit-identical."""

from __future__ import annotations

import importlib.util
import sys

import pytest
from clihelp import REPO


def load_benchmark():
    spec = importlib.util.spec_from_file_location("crash_safety", REPO / "benchmarks" / "crash_safety.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bench():
    return load_benchmark()


@pytest.fixture(scope="module")
def reference(bench):
    return bench.reference_frames()


@pytest.fixture(scope="module")
def capture_s(bench):
    """The nominal length of the capture (the benchmark measures it instead)."""
    return bench.N_FRAMES * 0.040


@pytest.mark.slow
@pytest.mark.parametrize("seed", [101])
def test_kill_points(bench, reference, capture_s, tmp_path, seed):
    point = bench.run_point(seed, tmp_path, reference, capture_s)
    assert point.readable and point.identical, point
    assert point.second_writer in ("refused", "after the end"), point
    if point.resume_killed:
        assert point.readable_after_resume_kill, point
    assert point.resumed_identical, point
    assert point.leftovers == [], point

"""The PNG figures: files are written, are PNGs, and the inputs are checked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpitof import plots

PNG = b"\x89PNG\r\n\x1a\n"


def maps(h: int = 12, w: int = 16, k: int = 3):
    rng = np.random.default_rng(0)
    depth = np.sort(rng.uniform(0, 10, (h, w, k)), axis=-1)
    amplitude = rng.uniform(0, 1, (h, w, k))
    count = np.full((h, w), k)
    count[:, w // 2 :] = k - 1
    depth[:, w // 2 :, -1] = np.nan
    amplitude[:, w // 2 :, -1] = np.nan
    return depth, amplitude, count


def is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG


@pytest.mark.slow
def test_component_maps_into_a_directory(tmp_path: Path) -> None:
    depth, amplitude, count = maps()
    written = plots.plot_components(depth, amplitude, count, tmp_path / "figs")
    assert [p.name for p in written] == ["components.png", "count.png"]
    assert all(is_png(p) for p in written)


def test_component_maps_into_a_file_even_without_any_path(tmp_path: Path) -> None:
    depth, amplitude, count = maps()
    depth[:] = np.nan
    written = plots.plot_components(depth, amplitude, np.zeros_like(count), tmp_path / "c.png")
    assert written == [tmp_path / "c.png"] and is_png(written[0])


@pytest.mark.slow
def test_mixed_view_and_histogram(tmp_path: Path) -> None:
    depth, _, _ = maps()
    rng = np.random.default_rng(1)
    z = rng.standard_normal(depth.shape[:2]) + 1j * rng.standard_normal(depth.shape[:2])
    f = 3 * 0.7937e6
    assert is_png(plots.plot_mixed(z, f, tmp_path / "fig2.png"))
    mixed = plots.mixed_depth(z, f)
    assert np.all((mixed >= 0) & (mixed < 299792458.0 / (2 * f)))
    assert is_png(plots.plot_histogram(mixed, depth, tmp_path / "fig4.png"))


def test_mixed_depth_of_a_single_path() -> None:
    f = 10e6
    d = 3.0
    z = np.array([[2.0 * np.exp(1j * 4 * np.pi * f * d / 299792458.0)]])
    np.testing.assert_allclose(plots.mixed_depth(z, f), [[d]])


def test_bad_inputs(tmp_path: Path) -> None:
    depth, amplitude, count = maps()
    with pytest.raises(ValueError):
        plots.plot_components(depth, amplitude[..., :2], count, tmp_path)
    with pytest.raises(ValueError):
        plots.plot_mixed(np.ones(5, dtype=complex), 1e6, tmp_path / "x.png")
    with pytest.raises(ValueError):
        plots.plot_mixed(np.ones((2, 2), dtype=complex), 0.0, tmp_path / "x.png")
    with pytest.raises(ValueError):
        plots.plot_histogram(np.ones(3), np.ones((3, 1)), tmp_path / "x.png", bins=0)

"""PNG figures of a decomposition, in the style of the paper's Figs. 2-4.

Every function takes plain arrays and writes PNG files; nothing is shown on
screen.  Figures are drawn with matplotlib's object API on an Agg canvas, so no
global backend is set and no display is needed.

* :func:`plot_mixed`: depth and amplitude measured at one frequency, where
  multi-path mixes the layers (Fig. 2, right);
* :func:`plot_components`: depth and amplitude maps of each recovered path
  (Fig. 3), plus a map of the path count;
* :func:`plot_histogram`: histogram of the mixed-pixel depths against the recovered
  depths of each path (Fig. 4).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.extras import needs

with needs("plot", "mpitof.plots"):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

#: Resolution of the PNG files, dots per inch.
DPI = 110


def plot_components(
    depth: np.ndarray,
    amplitude: np.ndarray,
    count: np.ndarray,
    out: str | Path,
    *,
    roi: tuple[int, int, int, int] | None = None,
) -> list[Path]:
    """Depth and amplitude maps of every path (paper Fig. 3) and the path count.

    Parameters
    ----------
    depth : (H, W, K) float ndarray
        Depths, metres, NaN where a pixel has no k-th path (drawn blank).
    amplitude : (H, W, K) float ndarray
        Amplitudes ``|a_k|``, NaN or 0 where absent.
    count : (H, W) int ndarray
        Paths per pixel.
    out : str or Path
        A directory (created if needed), which receives ``components.png`` and
        ``count.png``; or a file name ending in ``.png`` for the component figure
        alone.
    roi : (int, int, int, int), optional
        The readout window ``(x0, x1, y0, y1)`` the maps cover: the figures say
        so in their title, in sensor pixels.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    ValueError
        If the shapes disagree.
    """
    depth = np.asarray(depth, dtype=np.float64)
    amplitude = np.asarray(amplitude, dtype=np.float64)
    count = np.asarray(count)
    if depth.ndim != 3 or amplitude.shape != depth.shape or count.shape != depth.shape[:2]:
        raise ValueError(
            "depth and amplitude must be (H, W, K) and count (H, W); got "
            f"{depth.shape}, {amplitude.shape}, {count.shape}"
        )
    target = Path(out)
    single = target.suffix.lower() == ".png"
    if not single:
        target.mkdir(parents=True, exist_ok=True)
    k_count = depth.shape[2]
    finite_d = depth[np.isfinite(depth)]
    d_max = float(np.percentile(finite_d, 99.5)) * 1.05 if finite_d.size else 1.0
    amp = np.where(np.isfinite(depth), amplitude, np.nan)
    finite_a = amp[np.isfinite(amp)]
    a_max = float(np.percentile(finite_a, 99.5)) if finite_a.size else 1.0
    fig = Figure(figsize=(7.0, 2.3 * k_count + 0.4))
    axes = fig.subplots(k_count, 2, squeeze=False)
    for k in range(k_count):
        _map(fig, axes[k, 0], depth[:, :, k], 0.0, max(d_max, 1e-9), "viridis", "m", roi)
        axes[k, 0].set_title(f"path {k + 1}: depth")
        _map(fig, axes[k, 1], amp[:, :, k], 0.0, max(a_max, 1e-12), "gray", "a.u.", roi)
        axes[k, 1].set_title(f"path {k + 1}: amplitude")
    _window_title(fig, roi)
    fig.tight_layout()
    paths = [target if single else target / "components.png"]
    _save(fig, paths[0])
    if not single:
        fig = Figure(figsize=(4.0, 3.0))
        ax = fig.subplots()
        img = ax.imshow(count, cmap="magma", vmin=0, vmax=max(k_count, 1), interpolation="nearest",
                        extent=_extent(roi))
        fig.colorbar(img, ax=ax, ticks=range(k_count + 1), label="paths")
        ax.set_title("paths per pixel" if roi is None else f"paths per pixel, {_window_text(roi)}", fontsize=9)
        ax.set_axis_off()
        fig.tight_layout()
        paths.append(target / "count.png")
        _save(fig, paths[1])
    return paths


def plot_mixed(
    z_at_one_frequency: np.ndarray,
    frequency_hz: float,
    path: str | Path,
    *,
    roi: tuple[int, int, int, int] | None = None,
) -> Path:
    """Depth and amplitude as one frequency measures them (paper Fig. 2, right).

    Parameters
    ----------
    z_at_one_frequency : (H, W) complex ndarray
        Phasors at one frequency.
    frequency_hz : float
        That frequency, Hz (> 0).
    path : str or Path
        PNG file to write.
    roi : (int, int, int, int), optional
        The readout window ``(x0, x1, y0, y1)`` that ``z`` covers (named in the
        title, in sensor pixels).

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        If ``z`` is not 2-D or the frequency is not > 0.
    """
    z = np.asarray(z_at_one_frequency)
    if z.ndim != 2:
        raise ValueError(f"z_at_one_frequency must be (H, W), got {z.shape}")
    if not (math.isfinite(frequency_hz) and frequency_hz > 0):
        raise ValueError(f"frequency_hz must be > 0, got {frequency_hz!r}")
    depth = mixed_depth(z, frequency_hz)
    amp = np.abs(z)
    fig = Figure(figsize=(7.0, 2.8))
    axes = fig.subplots(1, 2)
    # The colour scale spans the depths present (robust percentiles), not the whole
    # unambiguous range, in which the mixed depths would all look alike.
    finite = depth[np.isfinite(depth)]
    if finite.size:
        lo, hi = (float(v) for v in np.percentile(finite, [0.5, 99.5]))
    else:
        lo, hi = 0.0, SPEED_OF_LIGHT_M_S / (2.0 * frequency_hz)
    if hi - lo < 1e-3:
        lo, hi = lo - 0.5, hi + 0.5
    _map(fig, axes[0], depth, lo, hi, "viridis", "m", roi)
    axes[0].set_title(f"depth at {frequency_hz / 1e6:.4g} MHz")
    _map(fig, axes[1], amp, 0.0, float(np.percentile(amp, 99.5)) or 1.0, "gray", "counts", roi)
    axes[1].set_title("amplitude")
    _window_title(fig, roi)
    fig.tight_layout()
    out = Path(path)
    _save(fig, out)
    return out


def mixed_depth(z: np.ndarray, frequency_hz: float) -> np.ndarray:
    """Depth one frequency reports, ``arg(z) c / (4 pi f)`` in [0, c / (2 f)).

    Parameters
    ----------
    z : complex ndarray
    frequency_hz : float

    Returns
    -------
    depth : float64 ndarray, shape of ``z``
    """
    phase = np.mod(np.angle(z), 2.0 * math.pi)
    return phase * SPEED_OF_LIGHT_M_S / (4.0 * math.pi * frequency_hz)


def plot_histogram(
    mixed_depth_m: np.ndarray,
    component_depths: np.ndarray,
    path: str | Path,
    *,
    bins: int = 120,
) -> Path:
    """Histogram of mixed-pixel depths against the recovered paths (paper Fig. 4).

    Parameters
    ----------
    mixed_depth_m : (...) float ndarray
        Depths measured at one frequency (see :func:`mixed_depth`).
    component_depths : (..., K) float ndarray
        Recovered depths, NaN where absent.
    path : str or Path
        PNG file to write.
    bins : int, optional
        Number of histogram bins (>= 1).

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        If ``bins`` < 1.
    """
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    mixed = np.asarray(mixed_depth_m, dtype=np.float64).ravel()
    comps = np.asarray(component_depths, dtype=np.float64)
    comps = comps.reshape(-1, comps.shape[-1]) if comps.ndim > 1 else comps[:, None]
    values = [mixed[np.isfinite(mixed)]] + [
        comps[:, k][np.isfinite(comps[:, k])] for k in range(comps.shape[1])
    ]
    everything = np.concatenate([v for v in values if v.size] or [np.zeros(1)])
    # A few stray far paths (false alarms) should not squash the clusters.
    lo, hi = (float(x) for x in np.percentile(everything, [0.2, 99.8]))
    pad = 0.05 * (hi - lo) if hi > lo else 0.5
    lo, hi = lo - pad, hi + pad
    edges = np.linspace(lo, hi, bins + 1)
    fig = Figure(figsize=(6.5, 3.5))
    ax = fig.subplots()
    ax.hist(values[0], bins=edges, histtype="stepfilled", alpha=0.35, color="0.4",
            label="mixed pixel depths")
    ordinal = ["1st", "2nd", "3rd"]
    for k, v in enumerate(values[1:]):
        label = f"{ordinal[k] if k < 3 else f'{k + 1}th'} path"
        ax.hist(v, bins=edges, histtype="step", linewidth=1.6, label=label)
    ax.set_xlabel("depth [m]")
    ax.set_ylabel("pixel count")
    ax.set_title("depth histogram")
    ax.legend(frameon=False)
    fig.tight_layout()
    out = Path(path)
    _save(fig, out)
    return out


def _window_text(roi: tuple[int, int, int, int]) -> str:
    x0, x1, y0, y1 = roi
    return f"sensor window x {x0}:{x1}, y {y0}:{y1}"


def _window_title(fig: Figure, roi: tuple[int, int, int, int] | None) -> None:
    """Name the readout window a figure's maps cover, in sensor pixels."""
    if roi is not None:
        fig.suptitle(_window_text(roi), fontsize=9)


def _extent(roi: tuple[int, int, int, int] | None) -> tuple[float, float, float, float] | None:
    """imshow's extent that puts each pixel at its sensor coordinates."""
    if roi is None:
        return None
    x0, x1, y0, y1 = roi
    return (x0 - 0.5, x1 - 0.5, y1 - 0.5, y0 - 0.5)


def _map(
    fig: Figure, ax, data: np.ndarray, vmin: float, vmax: float, cmap: str, unit: str,
    roi: tuple[int, int, int, int] | None = None,
) -> None:
    img = ax.imshow(np.ma.masked_invalid(data), cmap=cmap, vmin=vmin, vmax=vmax,
                    interpolation="nearest", extent=_extent(roi))
    fig.colorbar(img, ax=ax, label=unit, fraction=0.046, pad=0.04)
    ax.set_axis_off()


def _save(fig: Figure, path: Path) -> None:
    FigureCanvasAgg(fig)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=DPI)
    except OSError as exc:  # full disk, read-only or vanished directory
        from mpitof.errors import StorageError

        raise StorageError(f"cannot write {path}: {exc.strerror or exc}") from None

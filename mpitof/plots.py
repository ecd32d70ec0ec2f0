"""PNG figures of a decomposition, in the style of the paper's Figs. 2-4.

Every function takes plain arrays and writes PNG files; nothing is shown on
screen.  Figures are drawn with matplotlib's object API on an Agg canvas, so no
global backend is set and no display is needed.

* :func:`plot_mixed`: depth and amplitude measured at one frequency, where
  multi-path mixes the layers (Fig. 2, right);
* :func:`plot_components`: depth and amplitude maps of each layer of the scene
  (Fig. 3), found across pixels by :func:`mpitof.solver.layers.assign_layers`,
  plus a map of the path count;
* :func:`plot_histogram`: histogram of the mixed-pixel depths against the recovered
  depths of each layer (Fig. 4);
* :func:`thumbnail_png`: a small PNG of one map, for a notebook's summary.

Every figure carries a title block (:class:`mpitof.plotinfo.FigureInfo`: file,
source, calibration, capture date), also written into the PNG's text chunks.
Each layer's depth map has its own colour range; pixels without a path in the map
are drawn in :data:`NO_PATH_COLOUR`, which is in neither colour map, and named in a
legend.  Amplitudes are in counts everywhere (:data:`mpitof.plotinfo.AMPLITUDE_UNIT`).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.extras import needs
from mpitof.plotinfo import AMPLITUDE_UNIT, FigureInfo
from mpitof.solver.layers import Layers, assign_layers

with needs("plot", "mpitof.plots"):
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

#: Resolution of the PNG files, dots per inch.
DPI = 110

#: Colour maps of depth and amplitude maps.
DEPTH_CMAP = "viridis"
AMPLITUDE_CMAP = "gray"

#: Pixels without a path in a map: a magenta that neither colour map contains.
NO_PATH_COLOUR = "#e0119d"

#: Room above the axes for the heading and the title block, inches.
_TITLE_IN = 0.55


def colour_map(name: str):  # noqa: ANN201 - a matplotlib Colormap
    """The colour map ``name`` with :data:`NO_PATH_COLOUR` for masked (no path) pixels."""
    return colormaps[name].with_extremes(bad=NO_PATH_COLOUR)


def layers_of(
    depth: np.ndarray, amplitude: np.ndarray, depth_std: np.ndarray | None = None, misfit: np.ndarray | None = None
) -> Layers:
    """:func:`~mpitof.solver.layers.assign_layers` of maps in the solver's (H, W, K) order."""
    d = np.moveaxis(np.asarray(depth, dtype=np.float64), -1, 0)
    a = np.moveaxis(np.asarray(amplitude, dtype=np.float64), -1, 0)
    s = None if depth_std is None else np.moveaxis(np.asarray(depth_std, dtype=np.float64), -1, 0)
    return assign_layers(d, a, s, misfit=misfit)


def plot_components(
    depth: np.ndarray,
    amplitude: np.ndarray,
    count: np.ndarray,
    out: str | Path,
    *,
    roi: tuple[int, int, int, int] | None = None,
    depth_std: np.ndarray | None = None,
    info: FigureInfo | None = None,
    layers: Layers | None = None,
) -> list[Path]:
    """Depth and amplitude maps of every layer (paper Fig. 3) and the path count.

    The paths are grouped into the scene's layers across pixels
    (:func:`~mpitof.solver.layers.assign_layers`), one row per layer named by its
    depth ("layer 2: 3.68 m"), each depth map with its own colour range.

    Parameters
    ----------
    depth : (H, W, K) float ndarray
        Depths, metres, NaN where a pixel has no k-th path.
    amplitude : (H, W, K) float ndarray
        Amplitudes ``|a_k|``, counts, NaN or 0 where absent.
    count : (H, W) int ndarray
        Paths per pixel.
    out : str or Path
        A directory (created if needed), which receives ``components.png`` and
        ``count.png``; or a file name ending in ``.png`` for the component figure
        alone.
    roi : (int, int, int, int), optional
        The readout window ``(x0, x1, y0, y1)`` the maps cover: the figures say
        so in their title, in sensor pixels.
    depth_std : (H, W, K) float ndarray, optional
        The paths' depth uncertainty (sets the gap between layers).
    info : FigureInfo, optional
        The title block (file, source, calibration, date).
    layers : Layers, optional
        The layers, when already assigned; else assigned here.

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
    info = _with_window(info, roi)
    target = Path(out)
    single = target.suffix.lower() == ".png"
    if not single:
        target.mkdir(parents=True, exist_ok=True)
    if layers is None:
        layers = layers_of(depth, amplitude, depth_std)
    rows = max(layers.count, 1)
    fig = Figure(figsize=(7.0, 2.3 * rows + 0.4 + _TITLE_IN))
    axes = fig.subplots(rows, 2, squeeze=False)
    for index in range(layers.count):
        lo, hi = layers.depth_range(index)
        _map(fig, axes[index, 0], layers.depth[index], lo, hi, DEPTH_CMAP, "depth [m]", roi)
        axes[index, 0].set_title(f"{layers.label(index)}, depth", fontsize=9)
        amp = layers.amplitude[index]
        _map(fig, axes[index, 1], amp, 0.0, _amplitude_top(amp), AMPLITUDE_CMAP, f"amplitude [{AMPLITUDE_UNIT}]", roi)
        axes[index, 1].set_title(f"{layers.label(index)}, amplitude", fontsize=9)
    if layers.count == 0:
        for ax in axes[0]:
            ax.set_axis_off()
        axes[0, 0].text(0.5, 0.5, "no layer: no pixel has a path", ha="center", va="center", transform=axes[0, 0].transAxes)
    scattered = int(layers.unassigned.sum())
    note = f"{scattered} path(s) in no layer (scattered or a weaker second path of a layer)" if scattered else ""
    heading = "Fig. 3: layers across pixels"
    _finish(fig, heading, info, legend=True, note=note)
    paths = [target if single else target / "components.png"]
    _save(fig, paths[0], info, heading)
    if not single:
        k_count = depth.shape[2]
        fig = Figure(figsize=(4.6, 3.0 + _TITLE_IN))
        ax = fig.subplots()
        img = ax.imshow(count, cmap="magma", vmin=0, vmax=max(k_count, 1), interpolation="nearest",
                        extent=_extent(roi))
        fig.colorbar(img, ax=ax, ticks=range(k_count + 1), label="paths")
        ax.set_axis_off()
        heading = "paths per pixel"
        _finish(fig, heading, info, wrap=True)
        paths.append(target / "count.png")
        _save(fig, paths[1], info, heading)
    return paths


def plot_mixed(
    z_at_one_frequency: np.ndarray,
    frequency_hz: float,
    path: str | Path,
    *,
    roi: tuple[int, int, int, int] | None = None,
    info: FigureInfo | None = None,
) -> Path:
    """Depth and amplitude as one frequency measures them (paper Fig. 2, right).

    Parameters
    ----------
    z_at_one_frequency : (H, W) complex ndarray
        Phasors at one frequency, counts.
    frequency_hz : float
        That frequency, Hz (> 0).
    path : str or Path
        PNG file to write.
    roi : (int, int, int, int), optional
        The readout window ``(x0, x1, y0, y1)`` that ``z`` covers (named in the
        title, in sensor pixels).
    info : FigureInfo, optional
        The title block (file, source, calibration, date).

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
    info = _with_window(info, roi)
    amp = np.abs(z)
    # A pixel with no signal has no phase: no path, not a depth of 0 m.
    depth = np.where(amp > 0, mixed_depth(z, frequency_hz), np.nan)
    fig = Figure(figsize=(7.0, 2.8 + _TITLE_IN))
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
    _map(fig, axes[0], depth, lo, hi, DEPTH_CMAP, "depth [m]", roi)
    axes[0].set_title(f"depth at {frequency_hz / 1e6:.4g} MHz", fontsize=9)
    _map(fig, axes[1], np.where(amp > 0, amp, np.nan), 0.0, _amplitude_top(amp), AMPLITUDE_CMAP,
         f"amplitude [{AMPLITUDE_UNIT}]", roi)
    axes[1].set_title(f"amplitude at {frequency_hz / 1e6:.4g} MHz", fontsize=9)
    heading = "Fig. 2: the mixed pixel at one frequency"
    _finish(fig, heading, info, legend=bool(np.any(amp <= 0)))
    out = Path(path)
    _save(fig, out, info, heading)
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
    info: FigureInfo | None = None,
    layers: Layers | None = None,
) -> Path:
    """Histogram of mixed-pixel depths against the recovered layers (paper Fig. 4).

    Parameters
    ----------
    mixed_depth_m : (...) float ndarray
        Depths measured at one frequency (see :func:`mixed_depth`).
    component_depths : (..., K) float ndarray
        Recovered depths, NaN where absent; drawn per path rank when ``layers``
        is not given.
    path : str or Path
        PNG file to write.
    bins : int, optional
        Number of histogram bins (>= 1).
    info : FigureInfo, optional
        The title block; its calibration is in the heading ("calibrated" or
        "uncalibrated"), so the two Fig. 4 of one scene have different titles.
    layers : Layers, optional
        The decomposition's layers (:func:`layers_of`): one histogram per layer,
        named by its depth.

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
    if layers is not None:
        recovered = [d[np.isfinite(d)] for d in layers.depth]
        labels = [layers.label(i) for i in range(layers.count)]
    else:
        comps = np.asarray(component_depths, dtype=np.float64)
        comps = comps.reshape(-1, comps.shape[-1]) if comps.ndim > 1 else comps[:, None]
        recovered = [comps[:, k][np.isfinite(comps[:, k])] for k in range(comps.shape[1])]
        ordinal = ["1st", "2nd", "3rd"]
        labels = [f"{ordinal[k] if k < 3 else f'{k + 1}th'} path" for k in range(len(recovered))]
    values = [mixed[np.isfinite(mixed)], *recovered]
    everything = np.concatenate([v for v in values if v.size] or [np.zeros(1)])
    # A few stray far paths (false alarms) should not squash the clusters.
    lo, hi = (float(x) for x in np.percentile(everything, [0.2, 99.8]))
    pad = 0.05 * (hi - lo) if hi > lo else 0.5
    lo, hi = lo - pad, hi + pad
    edges = np.linspace(lo, hi, bins + 1)
    fig = Figure(figsize=(6.5, 3.5 + _TITLE_IN))
    ax = fig.subplots()
    ax.hist(values[0], bins=edges, histtype="stepfilled", alpha=0.35, color="0.4",
            label="mixed pixel depths")
    for v, label in zip(values[1:], labels, strict=True):
        ax.hist(v, bins=edges, histtype="step", linewidth=1.6, label=label)
    ax.set_xlabel("depth [m]")
    ax.set_ylabel("pixel count")
    ax.legend(frameon=False, fontsize=8)
    info = info or FigureInfo()
    heading = f"Fig. 4: depth histogram, {'calibrated' if info.calibrated else 'uncalibrated'}"
    _finish(fig, heading, info)
    out = Path(path)
    _save(fig, out, info, heading)
    return out


def thumbnail_png(
    data: np.ndarray, *, cmap: str = DEPTH_CMAP, unit: str = "", width_in: float = 2.4
) -> bytes:
    """A small PNG of one map (for a notebook), no-path pixels in :data:`NO_PATH_COLOUR`.

    Parameters
    ----------
    data : (H, W) float ndarray
        The map; NaN where nothing is there.
    cmap : str
        Colour map.
    unit : str
        The colour bar's label.
    width_in : float
        Width, inches (at 80 dpi).

    Returns
    -------
    bytes
        The PNG file's bytes.
    """
    data = np.asarray(data, dtype=np.float64)
    finite = data[np.isfinite(data)]
    lo, hi = (float(v) for v in np.percentile(finite, [0.5, 99.5])) if finite.size else (0.0, 1.0)
    if hi - lo <= 0:
        lo, hi = lo - 0.5, hi + 0.5
    h, w = data.shape
    fig = Figure(figsize=(width_in, width_in * h / max(w, 1) * 0.8 + 0.2))
    ax = fig.subplots()
    _map(fig, ax, data, lo, hi, cmap, unit)
    fig.tight_layout(pad=0.2)
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=80)
    return buffer.getvalue()


def _amplitude_top(amp: np.ndarray) -> float:
    """The top of an amplitude colour bar: a quarter above the brightest pixels, so
    that a uniform surface is drawn light grey rather than the figure's white."""
    finite = amp[np.isfinite(amp) & (amp > 0)]
    top = 1.25 * float(np.percentile(finite, 99.5)) if finite.size else 1.0
    return top if top > 0 else 1.0


def _with_window(info: FigureInfo | None, roi: tuple[int, int, int, int] | None) -> FigureInfo:
    """The title block, naming the readout window when there is one."""
    import dataclasses

    info = info or FigureInfo()
    if roi is not None and not info.window:
        x0, x1, y0, y1 = roi
        info = dataclasses.replace(info, window=f"sensor window x {x0}:{x1}, y {y0}:{y1}")
    return info


def _finish(
    fig: Figure, heading: str, info: FigureInfo, *, legend: bool = False, note: str = "", wrap: bool = False
) -> None:
    """The heading and title block on top, the no-path legend and a note at the bottom."""
    line = info.line()
    if wrap and len(line) > 60:  # a narrow figure: one field a line
        line = line.replace(" | ", "\n")
    lines = line.count("\n") + 1 if line else 0
    height = fig.get_figheight()
    fig.text(0.5, 1 - 0.08 / height, heading, ha="center", va="top", fontsize=10, weight="bold")
    if line:
        fig.text(0.5, 1 - 0.30 / height, line, ha="center", va="top", fontsize=7, color="0.25")
    bottom = 0.0
    if legend:
        fig.legend(handles=[Patch(facecolor=NO_PATH_COLOUR, label="no path")], loc="lower left",
                   fontsize=7, frameon=False)
        bottom = 0.25 / height
    if note:
        fig.text(0.99, 0.02, note, ha="right", va="bottom", fontsize=6.5, color="0.35")
        bottom = 0.25 / height
    top = 1 - (_TITLE_IN + 0.12 * max(lines - 1, 0)) / height
    fig.tight_layout(rect=(0, bottom, 1, top))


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
    img = ax.imshow(np.ma.masked_invalid(data), cmap=colour_map(cmap), vmin=vmin, vmax=vmax,
                    interpolation="nearest", extent=_extent(roi))
    fig.colorbar(img, ax=ax, label=unit, fraction=0.046, pad=0.04)
    ax.set_xticks([])  # a frame, so that a uniform bright map is not lost against the page
    ax.set_yticks([])


def _save(fig: Figure, path: Path, info: FigureInfo | None = None, title: str = "") -> None:
    FigureCanvasAgg(fig)
    metadata = (info or FigureInfo()).png_metadata(title)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=DPI, metadata=metadata)
    except OSError as exc:  # full disk, read-only or vanished directory
        from mpitof.errors import StorageError

        raise StorageError(f"cannot write {path}: {exc.strerror or exc}") from None

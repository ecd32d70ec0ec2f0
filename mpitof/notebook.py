"""HTML summaries of sweeps and decompositions, for Jupyter.

``Sweep._repr_html_``, ``Decomposition._repr_html_`` and
``SolveSummary._repr_html_`` call these: a summary table (shape, frequencies,
integration time, status, source, calibration; paths per pixel, layers and their
``depth_std``) and, when matplotlib is installed, a small thumbnail (a base64 PNG
in the page).  Without matplotlib the table says so in place of the thumbnail.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Iterable
from typing import Any

import numpy as np

from mpitof.plotinfo import AMPLITUDE_UNIT, FigureInfo

#: Shown instead of a thumbnail when matplotlib is not installed.
NO_THUMBNAIL = "(no thumbnail: matplotlib is not installed; pip install 'mpitof[plot]')"


def sweep_html(sweep: Any) -> str:
    """The HTML summary of a :class:`~mpitof.capture.reader.Sweep`.

    Parameters
    ----------
    sweep : Sweep

    Returns
    -------
    str
        A ``<div>`` with thumbnails (the first frame's amplitude; the nearest layer's
        depth once solved) and a table.
    """
    info = FigureInfo.from_sweep(sweep)
    raw = np.asarray(sweep.raw)
    n = np.asarray(sweep.frequency_index)
    f = np.asarray(sweep.frequency_hz)
    t = np.asarray(sweep.integration_time_us)
    rows: list[tuple[str, str]] = [
        ("file", info.file or "(in memory)"),
        ("shape", f"{raw.shape[0]} frames x {raw.shape[1]} buckets x {raw.shape[2]} x {raw.shape[3]} pixels"),
        ("frequencies", _frequencies(n, f)),
        ("integration time", _integration(t)),
        ("status", str(sweep.status) + (f", missing n={sweep.metadata.get('missing_indices')}" if sweep.metadata.get("missing_indices") else "")),
        ("source", info.source),
        ("captured", info.date),
    ]
    if info.window:
        rows.append(("window", info.window))
    images: list[tuple[str, np.ndarray, str, str]] = []
    if raw.shape[0]:
        from mpitof.solver import phasors

        z = phasors(raw[:1])[..., 0]
        images.append((f"amplitude at n={int(n[0])} [{AMPLITUDE_UNIT}]", np.abs(z), "gray", AMPLITUDE_UNIT))
    dec = sweep.decomposition
    if dec is None:
        rows.append(("decomposition", "not solved (mpitof solve FILE)"))
    else:
        attrs = dec.get("attrs", {})
        rows.append(("calibration", info.calibration))
        rows.append(("decomposition", f"method {attrs.get('method', '?')}, K <= {attrs.get('max_components', '?')}"))
        rows += _paths_rows(dec["depth"], dec["amplitude"], dec.get("depth_std"), dec["count"], images, dec.get("misfit"))
    return _render("Sweep", rows, images)


def decomposition_html(result: Any) -> str:
    """The HTML summary of a :class:`~mpitof.solver.result.Decomposition`.

    Parameters
    ----------
    result : Decomposition

    Returns
    -------
    str
    """
    depth = np.asarray(result.depth)
    rows: list[tuple[str, str]] = [
        ("pixels", " x ".join(str(s) for s in depth.shape[:-1]) or "1"),
        ("method", f"{result.method}, K <= {result.max_components}"),
        ("unambiguous range", f"{result.depth_range_m:.2f} m"),
        ("Rayleigh width", f"{result.rayleigh_m:.3f} m"),
        ("misfit pixels", str(int(np.count_nonzero(result.misfit)))),
    ]
    images: list[tuple[str, np.ndarray, str, str]] = []
    if depth.ndim == 3:
        rows += _paths_rows(depth, result.amplitude, result.depth_std, result.count, images, result.misfit)
    else:
        rows.append(("paths per pixel", _count_text(np.asarray(result.count))))
    return _render("Decomposition", rows, images)


def summary_html(summary: Any) -> str:
    """The HTML summary of a :class:`~mpitof.capture.decompose.SolveSummary` (no thumbnail).

    Parameters
    ----------
    summary : SolveSummary

    Returns
    -------
    str
    """
    rows = [
        ("file", str(summary.path.name if summary.path else "")),
        ("method", f"{summary.method}, K <= {summary.max_components}, {summary.solve_time_s:.2f} s"),
        ("calibration", summary.calibration or "uncalibrated"),
        ("paths per pixel", ", ".join(f"{k}: {v}" for k, v in sorted(summary.count_histogram.items()))),
    ]
    for c in summary.components:
        rows.append(
            (f"component {c.component + 1}", "none found" if c.pixels == 0 else
             f"median {c.median_depth_m:.3f} m over {c.pixels} pixels, amplitude {c.median_amplitude:.1f} {AMPLITUDE_UNIT}")
        )
    return _render("SolveSummary", rows, [], thumbnails=False)


def _paths_rows(
    depth: Any, amplitude: Any, depth_std: Any, count: Any, images: list[tuple[str, np.ndarray, str, str]],
    misfit: Any = None,
) -> list[tuple[str, str]]:
    """Rows on paths per pixel, layers and depth_std; the nearest layer's depth map into ``images``."""
    from mpitof.solver.layers import assign_layers

    d = np.moveaxis(np.asarray(depth, dtype=np.float64), -1, 0)
    a = np.moveaxis(np.asarray(amplitude, dtype=np.float64), -1, 0)
    s = None if depth_std is None else np.moveaxis(np.asarray(depth_std, dtype=np.float64), -1, 0)
    layers = assign_layers(d, a, s, misfit=None if misfit is None else np.asarray(misfit, dtype=bool))
    rows = [("paths per pixel", _count_text(np.asarray(count)))]
    if layers.count == 0:
        rows.append(("layers", "none"))
    for index in range(layers.count):
        std = layers.depth_std[index]
        std_text = f", median depth_std {1e3 * float(np.nanmedian(std)):.2f} mm" if np.isfinite(std).any() else ""
        rows.append((layers.label(index), f"{layers.pixels(index)} pixels{std_text}"))
    if int(layers.unassigned.sum()):
        rows.append(("paths in no layer", str(int(layers.unassigned.sum()))))
    if layers.count:
        images.append((f"{layers.label(0)}, depth [m]", layers.depth[0], "viridis", "m"))
    return rows


def _count_text(count: np.ndarray) -> str:
    values, counts = np.unique(count, return_counts=True)
    return ", ".join(f"{int(v)}: {int(c)}" for v, c in zip(values, counts, strict=True))


def _frequencies(n: np.ndarray, f: np.ndarray) -> str:
    if n.size == 0:
        return "none captured"
    finite = f[np.isfinite(f)]
    mhz = f", {finite.min() / 1e6:.4g}-{finite.max() / 1e6:.4g} MHz" if finite.size else ""
    return f"{n.size} (n = {int(n.min())}..{int(n.max())}{mhz})"


def _integration(t: np.ndarray) -> str:
    finite = t[np.isfinite(t)]
    if finite.size == 0:
        return "?"
    lo, hi = float(finite.min()) / 1e3, float(finite.max()) / 1e3
    return f"{lo:.4g} ms" if hi - lo < 1e-6 else f"{lo:.4g}-{hi:.4g} ms"


def _thumbnails(images: Iterable[tuple[str, np.ndarray, str, str]]) -> str:
    try:
        from mpitof.plots import thumbnail_png
    except ImportError:
        return f"<p><i>{html.escape(NO_THUMBNAIL)}</i></p>"
    parts = []
    for caption, data, cmap, unit in images:
        png = base64.b64encode(thumbnail_png(data, cmap=cmap, unit=unit)).decode("ascii")
        parts.append(
            f'<figure style="display:inline-block;margin:0 8px 0 0"><img src="data:image/png;base64,{png}" '
            f'alt="{html.escape(caption)}"/><figcaption style="font-size:80%">{html.escape(caption)}</figcaption></figure>'
        )
    return "<div>" + "".join(parts) + "</div>"


def _render(kind: str, rows: list[tuple[str, str]], images: list[tuple[str, np.ndarray, str, str]], *, thumbnails: bool = True) -> str:
    table = "".join(
        f'<tr><th style="text-align:left">{html.escape(k)}</th><td style="text-align:left">{html.escape(v)}</td></tr>'
        for k, v in rows
    )
    pictures = _thumbnails(images) if thumbnails and images else ""
    return f"<div><b>mpitof {html.escape(kind)}</b>{pictures}<table>{table}</table></div>"

"""What the viewer page draws from a solved sweep file, as JSON-able dicts.

:func:`layers_payload` gives the decomposition view: each layer's depth and
amplitude map (:func:`~mpitof.solver.layers.assign_layers`) with its own range,
the path-count map and the Fig. 4 histogram.  :func:`pixel_payload` gives the
pixel inspector: |z(f)| and arg z(f) of one pixel against frequency, the fitted
paths' model z(f) = sum_k a_k exp(+j 4 pi f d_k / c) on the same axes, and each
path's depth and ``depth_std``.

Maps travel as base64 of little-endian uint16, row-major: value = lo + q / 65534 *
(hi - lo) for q < 65535, and q = 65535 where the map has no value (no path).
``[lo, hi]`` is the map's colour range (a layer's own, from robust percentiles):
values beyond it are sent as its ends, as the colours draw them.  Exact values
are the pixel inspector's (:func:`pixel_payload`).
"""

from __future__ import annotations

import base64
import collections
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np

from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.errors import SettingError, SolverError

#: The frequency index whose wrapped depths are the histogram's "mixed pixel depths" (as ``mpitof plot``).
MIXED_FREQUENCY_INDEX = 3
#: Code of "no value" in an encoded map.
NO_VALUE = 65535
#: Bins of the histogram.
HISTOGRAM_BINS = 120
#: Loaded files kept for the inspector's clicks.
_CACHE_SIZE = 4

_cache: collections.OrderedDict[tuple[str, int, int], Any] = collections.OrderedDict()
_cache_lock = threading.Lock()


def encode_map(values: np.ndarray, lo: float, hi: float) -> str:
    """One map as base64 uint16 within ``[lo, hi]`` (NaN -> :data:`NO_VALUE`)."""
    values = np.asarray(values, dtype=np.float64)
    span = hi - lo if hi > lo else 1.0
    q = np.rint(np.clip((values - lo) / span, 0.0, 1.0) * (NO_VALUE - 1))
    q = np.where(np.isfinite(values), q, NO_VALUE).astype("<u2")
    return base64.b64encode(q.tobytes()).decode("ascii")


def _finite_range(values: np.ndarray) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(finite, [0.5, 99.5]))
    if hi <= lo:
        hi = lo + max(abs(lo) * 1e-3, 1e-6)
    return lo, hi


def _load(path: str | Path) -> Any:
    """The sweep of ``path``, cached by name, size and modification time."""
    from mpitof.capture.reader import load_sweep

    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise SettingError(f"{path}: {exc.strerror}; give an existing sweep file") from None
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
    sweep = load_sweep(path)
    if sweep.decomposition is None:
        raise SolverError(f"{path} is not solved yet: run mpitof solve {path} first")
    with _cache_lock:
        _cache[key] = sweep
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return sweep


def _response(decomposition: dict[str, Any]) -> np.ndarray | None:
    """h(f) of each frame as a calibrated decomposition recorded it, else None."""
    attrs = decomposition.get("attrs", {})
    if "calibration_phase_rad" not in attrs or not attrs.get("calibration"):
        return None
    amplitude = np.atleast_1d(np.asarray(attrs["calibration_amplitude"], dtype=np.float64))
    phase = np.atleast_1d(np.asarray(attrs["calibration_phase_rad"], dtype=np.float64))
    return np.asarray(amplitude * np.exp(1j * phase))


def _phasors(sweep: Any) -> np.ndarray:
    """(H, W, F) phasors, divided by h(f) when the decomposition is calibrated."""
    from mpitof.solver import phasors

    z = phasors(sweep.raw)
    h = _response(sweep.decomposition)
    if h is not None and h.size == z.shape[-1]:
        z = z / h
    return np.asarray(z)


def layers_payload(path: str | Path) -> dict[str, Any]:
    """The decomposition view of a solved sweep file.

    Parameters
    ----------
    path : str or Path
        A sweep file with ``/entry/decomposition``.

    Returns
    -------
    dict
        ``file``, ``source``, ``width``, ``height``, ``origin`` (x0, y0), ``calibrated``;
        ``layers``: per layer ``centre_m``, ``depth`` and ``amplitude`` (each
        ``{"data", "lo", "hi", "unit"}``, :func:`encode_map`) and ``depth_std``;
        ``count``: the path-count map (``data``, ``max``); ``histogram``:
        ``edges_m``, ``mixed`` (the wrapped depths at n = 3) and one count list
        per layer.

    Raises
    ------
    SolverError
        If the file has no decomposition (run ``mpitof solve`` first).
    SettingError
        If the file does not exist.
    """
    from mpitof.solver.layers import assign_layers

    sweep = _load(path)
    dec = sweep.decomposition
    depth = np.moveaxis(np.asarray(dec["depth"], dtype=np.float64), -1, 0)
    amplitude = np.moveaxis(np.asarray(dec["amplitude"], dtype=np.float64), -1, 0)
    std = np.moveaxis(np.asarray(dec["depth_std"], dtype=np.float64), -1, 0) if "depth_std" in dec else None
    layers = assign_layers(depth, amplitude, std)
    height, width = depth.shape[1:]
    out_layers = []
    for index in range(layers.count):
        d_lo, d_hi = layers.depth_range(index)
        a_lo, a_hi = _finite_range(layers.amplitude[index])
        a_lo = min(a_lo, 0.0)
        s_lo, s_hi = _finite_range(layers.depth_std[index])
        out_layers.append(
            {
                "index": index,
                "centre_m": float(layers.centre_m[index]),
                "bounds_m": [float(v) for v in layers.bounds_m[index]],
                "depth": {"data": encode_map(layers.depth[index], d_lo, d_hi), "lo": d_lo, "hi": d_hi, "unit": "m"},
                "amplitude": {
                    "data": encode_map(layers.amplitude[index], a_lo, a_hi), "lo": a_lo, "hi": a_hi, "unit": "counts",
                },
                "depth_std": {
                    "data": encode_map(layers.depth_std[index], s_lo, s_hi), "lo": s_lo, "hi": s_hi, "unit": "m",
                },
                "pixels": int(np.count_nonzero(np.isfinite(layers.depth[index]))),
            }
        )
    count = np.asarray(dec["count"], dtype=np.float64)
    count_max = max(1, int(np.nanmax(count)) if count.size else 1)
    # Fig. 4: the wrapped depths at one frequency against each layer's depths.
    nearest = int(np.argmin(np.abs(sweep.frequency_index - MIXED_FREQUENCY_INDEX)))
    z = _phasors(sweep)[..., nearest]
    f_hz = float(sweep.frequency_hz[nearest])
    mixed = (np.mod(np.angle(z), 2 * math.pi) * SPEED_OF_LIGHT_M_S / (4 * math.pi * f_hz)).ravel()
    values = [mixed[np.isfinite(mixed)]] + [
        layers.depth[k][np.isfinite(layers.depth[k])] for k in range(layers.count)
    ]
    everything = np.concatenate([v for v in values if v.size] or [np.zeros(1)])
    lo, hi = (float(v) for v in np.percentile(everything, [0.2, 99.8]))
    pad = 0.05 * (hi - lo) if hi > lo else 0.5
    edges = np.linspace(lo - pad, hi + pad, HISTOGRAM_BINS + 1)
    counts = [np.histogram(v, bins=edges)[0].astype(int).tolist() for v in values]
    meta = sweep.metadata
    return {
        "file": str(Path(path).name),
        "source": str(meta.get("source", "")),
        "start_time": str(meta.get("start_time", "")),
        "calibrated": _response(dec) is not None,
        "width": int(width),
        "height": int(height),
        "origin": list(sweep.origin),
        "layers": out_layers,
        "count": {"data": encode_map(count, 0.0, float(count_max)), "lo": 0.0, "hi": float(count_max), "unit": "paths"},
        "histogram": {
            "edges_m": [round(float(e), 5) for e in edges],
            "mixed": counts[0],
            "mixed_frequency_index": int(sweep.frequency_index[nearest]),
            "layers": counts[1:],
        },
    }


def pixel_payload(path: str | Path, x: int, y: int) -> dict[str, Any]:
    """The pixel inspector's data for pixel (x, y) of the file's maps (0-based, in the map).

    Returns
    -------
    dict
        ``x``, ``y``, ``frequency_hz`` (ascending), ``magnitude`` and ``phase_rad``
        (measured), ``model_magnitude`` and ``model_phase_rad`` (the fitted paths),
        ``paths``: ``depth_m``, ``amplitude``, ``depth_std_m``, ``layer`` of each.

    Raises
    ------
    SettingError
        If (x, y) is outside the maps.
    SolverError
        If the file has no decomposition.
    """
    from mpitof.solver.layers import assign_layers

    sweep = _load(path)
    dec = sweep.decomposition
    depth_all = np.asarray(dec["depth"], dtype=np.float64)
    height, width = depth_all.shape[:2]
    if not (0 <= int(x) < width and 0 <= int(y) < height):
        raise SettingError(f"pixel ({x}, {y}) is outside the {width}x{height} maps; give 0 <= x < {width}, 0 <= y < {height}")
    x, y = int(x), int(y)
    z = _phasors(sweep)[y, x, :]
    f = np.asarray(sweep.frequency_hz, dtype=np.float64)
    order = np.argsort(f)
    f, z = f[order], z[order]
    depths = depth_all[y, x, :]
    amps = np.asarray(dec["amplitude"], dtype=np.float64)[y, x, :]
    stds = np.asarray(dec["depth_std"], dtype=np.float64)[y, x, :] if "depth_std" in dec else np.full_like(depths, np.nan)
    layers = assign_layers(
        np.moveaxis(depth_all, -1, 0), np.moveaxis(np.asarray(dec["amplitude"], dtype=np.float64), -1, 0),
        None if "depth_std" not in dec else np.moveaxis(np.asarray(dec["depth_std"], dtype=np.float64), -1, 0),
    )
    model = np.zeros_like(z)
    paths = []
    for k in range(depths.size):
        if not (np.isfinite(depths[k]) and np.isfinite(amps[k])):
            continue
        model = model + amps[k] * np.exp(1j * 4 * math.pi * f * depths[k] / SPEED_OF_LIGHT_M_S)
        where = np.flatnonzero(layers.component[:, y, x] == k)
        paths.append(
            {
                "component": k,
                "depth_m": float(depths[k]),
                "amplitude": float(amps[k]),
                "depth_std_m": float(stds[k]) if np.isfinite(stds[k]) else None,
                "layer": int(where[0]) if where.size else None,
            }
        )

    def rounded(values: np.ndarray, digits: int) -> list[float]:
        return [round(float(v), digits) for v in values]

    return {
        "x": x,
        "y": y,
        "frequency_hz": rounded(f, 1),
        "magnitude": rounded(np.abs(z), 3),
        "phase_rad": rounded(np.angle(z), 5),
        "model_magnitude": rounded(np.abs(model), 3),
        "model_phase_rad": rounded(np.angle(model), 5),
        "paths": paths,
    }

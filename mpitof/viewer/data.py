"""What the viewer page draws from a solved sweep file, as JSON-able dicts.

:func:`layers_payload` gives the decomposition view: each layer's depth and
amplitude map (:func:`~mpitof.solver.layers.assign_layers`) with its own range,
the path-count map and the Fig. 4 histogram.  :func:`pixel_payload` gives the
pixel inspector: z(f) of one pixel against frequency, as the solver saw it, and
the model the solver fitted on the same axes: the same atoms (harmonic ghosts
when the calibration measured them, :func:`model_columns`) at the same depths,
and each path's depth and ``depth_std``.

A file is read, and its layers assigned, once per version of it: the
:data:`CACHE_SIZE` most recently used solved files keep their layer payload and
what the inspector needs (no raw frames), keyed by path, inode, size and
modification and change times, so a second click costs a few arrays' slicing
and a re-solved file is never served stale.

Maps travel as base64 of little-endian uint16, row-major: value = lo + q / 65534 *
(hi - lo) for q < 65535, and q = 65535 where the map has no value (no path).
``[lo, hi]`` is the map's colour range (a layer's own, from robust percentiles):
values beyond it are sent as its ends, as the colours draw them.  Exact values
are the pixel inspector's (:func:`pixel_payload`).
"""

from __future__ import annotations

import base64
import collections
import dataclasses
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
#: Solved files whose payloads are kept (the layer view and the inspector's arrays).
CACHE_SIZE = 4

_cache: collections.OrderedDict[tuple[Any, ...], _Solved] = collections.OrderedDict()
_cache_lock = threading.Lock()
_build_locks: dict[tuple[Any, ...], threading.Lock] = {}


@dataclasses.dataclass
class _Solved:
    """What the viewer keeps of one solved file: no raw frames, only the
    phasors as the solver saw them and the decomposition, in (H, W, ...) order."""

    key: tuple[Any, ...]
    z: np.ndarray  # (H, W, F) complex64 (half the memory), divided by h(f) when calibrated, file order
    frequency_hz: np.ndarray  # (F,)
    frequency_index: np.ndarray  # (F,)
    weights: np.ndarray  # (F,) |h|^2 (ones without a response): the solver's weights
    mask: np.ndarray | None  # (H, W, F) samples the solver excluded (saturated)
    depth: np.ndarray  # (H, W, K) as recorded
    amplitude: np.ndarray  # (H, W, K)
    depth_std: np.ndarray  # (H, W, K)
    count: np.ndarray  # (H, W) paths per pixel
    residual: np.ndarray | None  # (H, W) the solver's
    offset_m: np.ndarray | None  # (H, W) taken out of the recorded depths (delay map, drift)
    harmonics: Any  # Harmonics or None
    physical: bool
    model: str  # what the inspector's line is, in words
    calibrated: bool
    layers: Any  # Layers
    metadata: dict[str, Any]
    origin: tuple[int, int]
    payload: dict[str, Any] | None = None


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


def _key(path: Path) -> tuple[Any, ...]:
    """What identifies one version of a file: a re-solved file (rewritten and
    renamed into place, or written over) differs in inode, size or a time."""
    try:
        st = path.stat()
    except OSError as exc:
        raise SettingError(f"{path}: {exc.strerror}; give an existing sweep file") from None
    return (str(path.resolve()), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def clear_cache() -> None:
    """Forget every cached file (the next request reads its file again)."""
    with _cache_lock:
        _cache.clear()


def cached_files() -> int:
    """Number of solved files whose payloads are cached (at most :data:`CACHE_SIZE`)."""
    with _cache_lock:
        return len(_cache)


def _solved(path: str | Path) -> _Solved:
    """The viewer's data of ``path``, computed once per version of the file.

    Kept for the :data:`CACHE_SIZE` most recently used files, keyed by path,
    inode, size and modification and change times, so a re-solved file is read
    again, never served stale.
    """
    path = Path(path)
    key = _key(path)
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
        lock = _build_locks.setdefault(key, threading.Lock())
    with lock:  # two first requests for one file read it once
        with _cache_lock:
            if key in _cache:
                _cache.move_to_end(key)
                return _cache[key]
        try:
            entry = _build(path, key)
            if _key(path) == key:  # not replaced while it was read
                with _cache_lock:
                    _cache[key] = entry
                    while len(_cache) > CACHE_SIZE:
                        _cache.popitem(last=False)
        finally:
            with _cache_lock:
                _build_locks.pop(key, None)
    return entry


def _response(decomposition: dict[str, Any]) -> np.ndarray | None:
    """h(f) of each frame as a calibrated decomposition recorded it, else None."""
    attrs = decomposition.get("attrs", {})
    if "calibration_phase_rad" not in attrs or not attrs.get("calibration"):
        return None
    amplitude = np.atleast_1d(np.asarray(attrs["calibration_amplitude"], dtype=np.float64))
    phase = np.atleast_1d(np.asarray(attrs["calibration_phase_rad"], dtype=np.float64))
    return np.asarray(amplitude * np.exp(1j * phase))


def _truthy(value: Any) -> bool:
    if isinstance(value, bytes | str):
        return str(value if isinstance(value, str) else value.decode()).lower() in ("1", "true", "yes")
    return bool(value)


def _solver_view(sweep: Any, attrs: dict[str, Any]) -> tuple[Any, str]:
    """The solver's inputs as the decomposition was made, and the model in words.

    With a calibration file (``attrs["calibration"]``) still readable, it is
    applied again with the recorded model (harmonic atoms, amplitude model):
    the same phasors, atoms and depth offsets the solver had.  Otherwise the
    recorded h(f) alone, with plain atoms.
    """
    from mpitof.capture.decompose import SolverInputs, solver_inputs
    from mpitof.errors import MpitofError
    from mpitof.solver import phasors

    physical = str(attrs.get("amplitude_model", "complex")) == "physical"
    name = str(attrs.get("calibration", "") or "")
    note = ""
    if name and not name.startswith("unsaved calibration") and Path(name).is_file():
        from mpitof.calibration import load_calibration

        try:
            cal = load_calibration(name)
            inputs = solver_inputs(
                sweep, cal, harmonics="on" if _truthy(attrs.get("harmonics")) else "off",
                amplitudes="physical" if physical else "complex",
            )
        except MpitofError as exc:
            note = f" ({Path(name).name} does not apply now: {exc})"
        else:
            atoms = "harmonic atoms" if inputs.harmonics is not None else "plain atoms"
            amps = "real amplitudes >= 0" if physical else "complex amplitudes"
            return inputs, f"calibrated with {Path(name).name}: {atoms}, {amps}"
    elif name:
        note = f" (calibration {name} not found: plain atoms)"
    h = _response({"attrs": attrs})
    z = phasors(sweep.raw)
    inputs = SolverInputs(z, h, None, "physical" if physical and h is not None else "complex", 1.0, None, {})
    if h is None:
        return inputs, "ideal paths: sum of a_k exp(+j 4 pi f d_k / c)"
    return inputs, "recorded h(f), plain atoms" + note


def _build(path: Path, key: tuple[Any, ...]) -> _Solved:
    from mpitof.capture.reader import load_sweep
    from mpitof.solver import saturation_mask
    from mpitof.solver.layers import assign_layers

    sweep = load_sweep(path)
    dec = sweep.decomposition
    if dec is None:
        raise SolverError(f"{path} is not solved yet: run mpitof solve {path} first")
    attrs = dict(dec.get("attrs", {}))
    inputs, model = _solver_view(sweep, attrs)
    z = np.asarray(inputs.z, dtype=np.complex128)
    weights = np.ones(z.shape[-1])
    if inputs.response is not None and np.size(inputs.response) == z.shape[-1]:
        h = np.asarray(inputs.response, dtype=np.complex128)
        z = z / h
        weights = np.abs(h) ** 2
    mask = np.moveaxis(np.asarray(saturation_mask(sweep.raw)), 0, -1)
    depth = np.asarray(dec["depth"], dtype=np.float64)
    amplitude = np.asarray(dec["amplitude"], dtype=np.float64)
    std = np.asarray(dec["depth_std"], dtype=np.float64) if "depth_std" in dec else np.full_like(depth, np.nan)
    layers = assign_layers(np.moveaxis(depth, -1, 0), np.moveaxis(amplitude, -1, 0), np.moveaxis(std, -1, 0))
    return _Solved(
        key=key,
        z=z.astype(np.complex64),
        frequency_hz=np.asarray(sweep.frequency_hz, dtype=np.float64),
        frequency_index=np.asarray(sweep.frequency_index),
        weights=weights,
        mask=mask if mask.shape == z.shape and mask.any() else None,
        depth=depth,
        amplitude=amplitude,
        depth_std=std,
        count=np.asarray(dec["count"], dtype=np.float64),
        residual=np.asarray(dec["residual"], dtype=np.float64) if "residual" in dec else None,
        offset_m=None if inputs.depth_offset_m is None else np.asarray(inputs.depth_offset_m, dtype=np.float64),
        harmonics=inputs.harmonics,
        physical=inputs.amplitudes == "physical",
        model=model,
        calibrated=inputs.response is not None,
        layers=layers,
        metadata=dict(sweep.metadata),
        origin=tuple(sweep.origin),
    )


def model_columns(
    frequency_hz: np.ndarray, depth_m: np.ndarray, harmonics: Any = None
) -> np.ndarray:
    """The solver's atoms at the given depths: (F, K) columns
    ``exp(j w d) + sum_i b_i(f) exp(j s_i w d)``, ``w = 4 pi f / c``
    (:mod:`mpitof.solver.atoms`; without ``harmonics`` the fundamental alone).

    Parameters
    ----------
    frequency_hz : (F,) array_like
    depth_m : (K,) array_like
        Depths as the solver had them (before any per-pixel offset was taken out).
    harmonics : Harmonics, optional
        Orders and coefficients, one row per frequency, in ``frequency_hz``'s order.
    """
    w = 4.0 * math.pi * np.asarray(frequency_hz, dtype=np.float64)[:, None] / SPEED_OF_LIGHT_M_S
    phase = w * np.asarray(depth_m, dtype=np.float64)[None, :]
    columns = np.exp(1j * phase)
    if harmonics is not None:
        for i, order in enumerate(np.asarray(harmonics.orders)):
            b = np.asarray(harmonics.coefficients)[:, i][:, None]
            columns = columns + b * np.exp(1j * int(order) * phase)
    return columns


def _fitted(entry: _Solved, x: int, y: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The fitted model z(f) of pixel (x, y) (file frame order), its amplitudes,
    and the components that make it."""
    depths = entry.depth[y, x, :]
    amps = entry.amplitude[y, x, :]
    used = [k for k in range(depths.size) if np.isfinite(depths[k]) and np.isfinite(amps[k])]
    z = entry.z[y, x, :].astype(np.complex128)
    if not used:
        return np.zeros_like(z), np.zeros(0), used
    d = depths[used] + (0.0 if entry.offset_m is None else entry.offset_m[y, x])
    columns = model_columns(entry.frequency_hz, d, entry.harmonics)
    if entry.physical:
        a: np.ndarray = amps[used].astype(np.complex128)
    else:
        # Complex amplitudes are not recorded, only |a|: the solver's are the
        # weighted least-squares ones at its depths, so solve for them again.
        keep = np.ones(z.size, dtype=bool) if entry.mask is None else ~entry.mask[y, x, :]
        root = np.sqrt(entry.weights[keep])[:, None]
        a = np.linalg.lstsq(columns[keep] * root, z[keep] * root[:, 0], rcond=None)[0]
    return columns @ a, a, used


def layers_payload(path: str | Path) -> dict[str, Any]:
    """The decomposition view of a solved sweep file.

    Computed once per version of the file (the :data:`CACHE_SIZE` most recent
    files are kept; a re-solved file is read again).  The dict is shared: do not
    change it.

    Parameters
    ----------
    path : str or Path
        A sweep file with ``/entry/decomposition``.

    Returns
    -------
    dict
        ``file``, ``source``, ``width``, ``height``, ``origin`` (x0, y0), ``calibrated``,
        ``model`` (the inspector's model line, in words);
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
    entry = _solved(path)
    with _cache_lock:
        payload = entry.payload
    if payload is None:
        payload = _layers(entry, Path(path).name)
        with _cache_lock:
            entry.payload = payload
    return payload


def _layers(entry: _Solved, name: str) -> dict[str, Any]:
    layers = entry.layers
    height, width = entry.depth.shape[:2]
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
    count = entry.count
    count_max = max(1, int(np.nanmax(count)) if count.size else 1)
    # Fig. 4: the wrapped depths at one frequency against each layer's depths.
    nearest = int(np.argmin(np.abs(entry.frequency_index - MIXED_FREQUENCY_INDEX)))
    z = entry.z[..., nearest]
    f_hz = float(entry.frequency_hz[nearest])
    mixed = (np.mod(np.angle(z), 2 * math.pi) * SPEED_OF_LIGHT_M_S / (4 * math.pi * f_hz)).ravel()
    values = [mixed[np.isfinite(mixed)]] + [
        layers.depth[k][np.isfinite(layers.depth[k])] for k in range(layers.count)
    ]
    everything = np.concatenate([v for v in values if v.size] or [np.zeros(1)])
    lo, hi = (float(v) for v in np.percentile(everything, [0.2, 99.8]))
    pad = 0.05 * (hi - lo) if hi > lo else 0.5
    edges = np.linspace(lo - pad, hi + pad, HISTOGRAM_BINS + 1)
    counts = [np.histogram(v, bins=edges)[0].astype(int).tolist() for v in values]
    meta = entry.metadata
    return {
        "file": name,
        "source": str(meta.get("source", "")),
        "start_time": str(meta.get("start_time", "")),
        "calibrated": entry.calibrated,
        "model": entry.model,
        "width": int(width),
        "height": int(height),
        "origin": list(entry.origin),
        "layers": out_layers,
        "count": {"data": encode_map(count, 0.0, float(count_max)), "lo": 0.0, "hi": float(count_max), "unit": "paths"},
        "histogram": {
            "edges_m": [round(float(e), 5) for e in edges],
            "mixed": counts[0],
            "mixed_frequency_index": int(entry.frequency_index[nearest]),
            "layers": counts[1:],
        },
    }


def pixel_payload(path: str | Path, x: int, y: int) -> dict[str, Any]:
    """The pixel inspector's data for pixel (x, y) of the file's maps (0-based, in the map).

    The model is the one the solver fitted: with a calibration whose file is still
    readable, the same phasors (leak, gain), atoms (harmonic ghosts) and depth
    offsets; complex amplitudes (which the file records as ``|a|`` only) are the
    weighted least-squares ones at the recorded depths, as the solver's are.

    Returns
    -------
    dict
        ``x``, ``y``, ``frequency_hz`` (ascending), ``magnitude`` and ``phase_rad``
        (measured), ``model_magnitude`` and ``model_phase_rad`` (the fitted paths),
        ``model`` (in words), ``model_residual`` (its weighted squared misfit over
        the samples the solver used) and ``residual`` (the solver's, or None),
        ``paths``: ``depth_m``, ``amplitude``, ``depth_std_m``, ``layer`` of each.

    Raises
    ------
    SettingError
        If (x, y) is outside the maps.
    SolverError
        If the file has no decomposition.
    """
    entry = _solved(path)
    height, width = entry.depth.shape[:2]
    if not (0 <= int(x) < width and 0 <= int(y) < height):
        raise SettingError(f"pixel ({x}, {y}) is outside the {width}x{height} maps; give 0 <= x < {width}, 0 <= y < {height}")
    x, y = int(x), int(y)
    z = entry.z[y, x, :].astype(np.complex128)
    model, _, used = _fitted(entry, x, y)
    keep = np.ones(z.size, dtype=bool) if entry.mask is None else ~entry.mask[y, x, :]
    misfit = float(np.sum(entry.weights[keep] * np.abs(z[keep] - model[keep]) ** 2))
    f = entry.frequency_hz
    order = np.argsort(f)
    depths, amps, stds = entry.depth[y, x, :], entry.amplitude[y, x, :], entry.depth_std[y, x, :]
    paths = []
    for k in used:
        where = np.flatnonzero(entry.layers.component[:, y, x] == k)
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

    residual = None if entry.residual is None else float(entry.residual[y, x])
    return {
        "x": x,
        "y": y,
        "frequency_hz": rounded(f[order], 1),
        "magnitude": rounded(np.abs(z[order]), 3),
        "phase_rad": rounded(np.angle(z[order]), 5),
        "model_magnitude": rounded(np.abs(model[order]), 3),
        "model_phase_rad": rounded(np.angle(model[order]), 5),
        "model": entry.model,
        "model_residual": misfit,
        "residual": residual if residual is None or math.isfinite(residual) else None,
        "paths": paths,
    }

"""Layers across pixels: which of a pixel's paths is the sheet, which the wall.

The solver ranks a pixel's paths by depth, so "path 2" is the second-nearest return
of *that* pixel: on the paper scene it is the left sheet in the left half of the
image and the wall in the right half, and the wall's "MIT" is split between paths 2
and 3.  A figure, a viewer or an export wants the scene's surfaces instead.

:func:`assign_layers` finds them from the depths of every path of every pixel: the
depths are sorted and split where consecutive depths are further apart than a gap
(a few times the typical ``depth_std``, at least ``min_gap_m``).  Each run of depths
that holds enough of the paths is a layer; its paths keep their depth, amplitude and
``depth_std``, placed in the layer's map.  Depths in no layer (scattered ghosts) and
a pixel's second path in the same layer (the weaker one) are left out and counted.
A slanted surface has no gap in its depths and stays one layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Smallest gap between two layers' depths, metres.
MIN_GAP_M = 0.05

#: The gap is at least this many times the median ``depth_std`` of the paths.
GAP_STDS = 8.0

#: A run of depths holding fewer than this share of all paths is not a layer.
MIN_SHARE = 0.002


@dataclass(frozen=True)
class Layers:
    """The paths of a decomposition regrouped by surface.

    Attributes
    ----------
    centre_m : (L,) float ndarray
        Median depth of each layer, metres, nearest first.
    bounds_m : (L, 2) float ndarray
        Smallest and largest depth that belongs to each layer, metres.
    depth, amplitude, depth_std : (L, H, W) float ndarray
        Each layer's path at each pixel, NaN where the pixel has no path in it.
    component : (L, H, W) int8 ndarray
        The index (in the solver's per-pixel order) of the path placed there, -1
        where none.
    unassigned : (H, W) int16 ndarray
        Paths of each pixel that are in no layer.
    """

    centre_m: np.ndarray
    bounds_m: np.ndarray
    depth: np.ndarray
    amplitude: np.ndarray
    depth_std: np.ndarray
    component: np.ndarray
    unassigned: np.ndarray

    @property
    def count(self) -> int:
        """Number of layers."""
        return int(self.centre_m.size)

    def depth_range(self, layer: int, *, pad: float = 0.05) -> tuple[float, float]:
        """A colour range for one layer's depth map: its bounds, widened by ``pad`` of their span."""
        lo, hi = (float(v) for v in self.bounds_m[layer])
        span = max(hi - lo, 1e-3)
        return lo - pad * span, hi + pad * span


def assign_layers(
    depth: np.ndarray,
    amplitude: np.ndarray,
    depth_std: np.ndarray | None = None,
    *,
    min_gap_m: float = MIN_GAP_M,
    min_share: float = MIN_SHARE,
) -> Layers:
    """Group every pixel's paths into the scene's layers.

    Parameters
    ----------
    depth, amplitude : (K, H, W) float ndarray
        The decomposition as the file stores it: NaN depth (or zero amplitude) where
        a pixel has no k-th path.
    depth_std : (K, H, W) float ndarray, optional
        Each path's standard deviation; sets the gap between layers (``GAP_STDS`` of
        its median) and is carried into the layer maps.  Without it the gap is
        ``min_gap_m`` and the maps hold NaN.
    min_gap_m : float
        Smallest gap between two layers' depths, metres.
    min_share : float
        A run of depths with fewer than this share of all paths is not a layer.

    Returns
    -------
    Layers

    Raises
    ------
    ValueError
        If the shapes disagree.
    """
    depth = np.asarray(depth, dtype=np.float64)
    amplitude = np.asarray(amplitude, dtype=np.float64)
    if depth.ndim != 3 or amplitude.shape != depth.shape:
        raise ValueError(f"depth and amplitude must both be (K, H, W); got {depth.shape} and {amplitude.shape}")
    std = np.full_like(depth, np.nan) if depth_std is None else np.asarray(depth_std, dtype=np.float64)
    if std.shape != depth.shape:
        raise ValueError(f"depth_std must be {depth.shape}; got {std.shape}")
    _, h, w = depth.shape
    present = np.isfinite(depth) & np.isfinite(amplitude) & (amplitude > 0)
    values = np.sort(depth[present])
    finite_std = std[present & np.isfinite(std)]
    gap = max(min_gap_m, GAP_STDS * float(np.median(finite_std))) if finite_std.size else min_gap_m
    runs: list[tuple[float, float, float]] = []
    if values.size:
        cuts = np.flatnonzero(np.diff(values) > gap) + 1
        least = max(1, int(np.ceil(min_share * values.size)))
        for run in np.split(values, cuts):
            if run.size >= least:
                runs.append((float(run[0]), float(run[-1]), float(np.median(run))))
    n_layers = len(runs)
    bounds = np.array([(lo, hi) for lo, hi, _ in runs], dtype=np.float64).reshape(n_layers, 2)
    centre = np.array([c for _, _, c in runs], dtype=np.float64)
    out_depth = np.full((n_layers, h, w), np.nan)
    out_amp = np.full((n_layers, h, w), np.nan)
    out_std = np.full((n_layers, h, w), np.nan)
    out_comp = np.full((n_layers, h, w), -1, dtype=np.int8)
    layer_of = np.full(depth.shape, -1, dtype=np.int64)
    for index, (lo, hi) in enumerate(bounds):
        layer_of[present & (depth >= lo) & (depth <= hi)] = index
    # Strongest first, so that a pixel's weaker second path in one layer is the one left out.
    order = np.argsort(-np.where(present, amplitude, -np.inf), axis=0, kind="stable")
    rows, cols = np.indices((h, w))
    for rank in range(depth.shape[0]):
        k = order[rank]
        layer = layer_of[k, rows, cols]
        free = layer >= 0
        free[free] = out_comp[layer[free], rows[free], cols[free]] < 0
        sel = (layer[free], rows[free], cols[free])
        ks = k[free]
        out_depth[sel] = depth[ks, rows[free], cols[free]]
        out_amp[sel] = amplitude[ks, rows[free], cols[free]]
        out_std[sel] = std[ks, rows[free], cols[free]]
        out_comp[sel] = ks
    placed = (out_comp >= 0).sum(axis=0)
    unassigned = (present.sum(axis=0) - placed).astype(np.int16)
    return Layers(centre, bounds, out_depth, out_amp, out_std, out_comp, unassigned)

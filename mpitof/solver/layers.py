"""Layers across pixels: which of a pixel's paths is the sheet, which the wall.

The solver ranks a pixel's paths by depth, so "path 2" is the second-nearest return
of *that* pixel: on the paper scene it is the left sheet in the left half of the
image and the wall in the right half, and the wall's "MIT" is split between paths 2
and 3.  A figure, a viewer or an export wants the scene's surfaces instead.

:func:`assign_layers` finds them from the depths of every path of every pixel:

1. **Dense depths.**  A depth with fewer than ``min_share`` of the lit pixels'
   paths within one gap of it is scattered (a ghost of an uncalibrated board's
   response, a false alarm) and takes no part in finding layers.
2. **Runs.**  The dense depths are sorted and split where consecutive depths are
   further apart than the gap: a few times the typical ``depth_std``
   (``GAP_STDS``), at least ``min_gap_m``.  A slanted surface has no gap in its
   depths and stays one run; so does a surface whose depth an uncalibrated board
   bends by some centimetres where the paths in front of it change.  A run that
   holds two or more paths of many of its pixels (``MAX_STACKED``) is several
   surfaces that a wide gap merged: its depths are split again with half the gap,
   down to ``min_gap_m``.
3. **Placement.**  Every pixel's paths, strongest first, go into the run whose
   depth range holds them; a pixel's second path in the same run (the weaker one)
   is left out.
4. **Judgement.**  A run is a layer if it covers at least ``min_share`` of the lit
   pixels, if most of its pixels have a 4-neighbour in it (a surface is
   contiguous; ghosts are scattered: ``MIN_COHERENCE``), and if its paths are not
   all weak echoes of a stronger path of the same pixel (median amplitude at least
   ``GHOST_RATIO`` of the pixel's strongest).  Runs that fail are dropped and the
   paths placed again.

Paths in no layer are counted in :attr:`Layers.unassigned`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Smallest gap between two layers' depths, metres.  Larger than the bias an
#: uncalibrated board's response puts between parts of one surface (a few cm to
#: 0.3 m), smaller than the paper scene's closest layers (3.4 m apart).
MIN_GAP_M = 0.4

#: The gap is at least this many times the median ``depth_std`` of the paths.
GAP_STDS = 8.0

#: A layer covers at least this share of the pixels that have a path.
MIN_SHARE = 0.01

#: At least this share of a layer's pixels have a 4-neighbour in the same layer.
MIN_COHERENCE = 0.5

#: A layer's median amplitude is at least this share of its pixels' strongest path.
GHOST_RATIO = 0.12

#: A run in which more than this share of its pixels have two or more paths is
#: several surfaces (one surface gives a pixel one path; a surface in front of
#: part of another, as the paper's left sheet, stacks paths in only that part): it
#: is split again with a narrower gap.
MAX_STACKED = 0.1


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
    misfit_share : (L,) float ndarray or None
        Share of each layer's pixels whose fit is not within the noise (the
        decomposition's ``misfit``: an uncalibrated board, motion during the sweep,
        continuous multi-path), when ``misfit`` was given.
    """

    centre_m: np.ndarray
    bounds_m: np.ndarray
    depth: np.ndarray
    amplitude: np.ndarray
    depth_std: np.ndarray
    component: np.ndarray
    unassigned: np.ndarray
    misfit_share: np.ndarray | None = None

    @property
    def count(self) -> int:
        """Number of layers."""
        return int(self.centre_m.size)

    def pixels(self, layer: int) -> int:
        """Pixels that have a path in ``layer``."""
        return int(np.count_nonzero(self.component[layer] >= 0))

    def label(self, layer: int) -> str:
        """The layer's name by its depth, as figures show it: ``"layer 2: 3.68 m"``.

        ``"layer 2: 3.68 m (misfit)"`` when most of its pixels are misfit: their
        depths are the best fit of a model that does not hold there.
        """
        text = f"layer {layer + 1}: {float(self.centre_m[layer]):.2f} m"
        if self.misfit_share is not None and float(self.misfit_share[layer]) >= 0.5:
            text += " (misfit)"
        return text

    def depth_range(self, layer: int, *, pad: float = 0.05) -> tuple[float, float]:
        """A colour range for one layer's depth map.

        The 0.5th to 99.5th percentile of the layer's depths (so a handful of edge
        pixels do not stretch it), widened by ``pad`` of their span, and at least
        1 cm wide.
        """
        values = self.depth[layer][np.isfinite(self.depth[layer])]
        if values.size:
            lo, hi = (float(v) for v in np.percentile(values, [0.5, 99.5]))
        else:
            lo, hi = (float(v) for v in self.bounds_m[layer])
        span = hi - lo
        if span < 0.01:
            middle = 0.5 * (lo + hi)
            return middle - 0.005 - pad * 0.01, middle + 0.005 + pad * 0.01
        return lo - pad * span, hi + pad * span


def assign_layers(
    depth: np.ndarray,
    amplitude: np.ndarray,
    depth_std: np.ndarray | None = None,
    *,
    min_gap_m: float = MIN_GAP_M,
    min_share: float = MIN_SHARE,
    misfit: np.ndarray | None = None,
) -> Layers:
    """Group every pixel's paths into the scene's layers (see the module's text).

    Parameters
    ----------
    depth, amplitude : (K, H, W) float ndarray
        The decomposition as the file stores it: NaN depth (or zero amplitude) where
        a pixel has no k-th path.
    depth_std : (K, H, W) float ndarray, optional
        Each path's standard deviation; widens the gap between layers (``GAP_STDS``
        of its median) and is carried into the layer maps.  Without it the gap is
        ``min_gap_m`` and the maps hold NaN.
    min_gap_m : float
        Smallest gap between two layers' depths, metres.
    min_share : float
        A layer covers at least this share of the pixels that have a path (and a
        depth is dense when this share of the paths lies within one gap of it).
    misfit : (H, W) bool ndarray, optional
        The decomposition's ``misfit`` map; gives :attr:`Layers.misfit_share` (and
        ``"(misfit)"`` in a mostly misfit layer's label).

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
    present = np.isfinite(depth) & np.isfinite(amplitude) & (amplitude > 0)
    lit = int(np.count_nonzero(present.any(axis=0)))
    least = max(3, int(np.ceil(min_share * lit)))
    finite_std = std[present & np.isfinite(std)]
    gap = max(min_gap_m, GAP_STDS * float(np.median(finite_std))) if finite_std.size else min_gap_m
    bounds = _split_stacked(_dense_runs(np.sort(depth[present]), gap, least), depth, present, least, gap, min_gap_m)
    strongest = np.max(np.where(present, amplitude, 0.0), axis=0)
    relative = np.where(present, amplitude / np.where(strongest > 0, strongest, 1.0), 0.0)
    while True:
        placed = _place(depth, present, amplitude, bounds)
        keep = [
            index
            for index in range(len(bounds))
            if _is_layer(placed[index], relative, least)
        ]
        if len(keep) == len(bounds):
            break
        bounds = [bounds[i] for i in keep]
    n_layers = len(bounds)
    h, w = depth.shape[1:]
    out_depth = np.full((n_layers, h, w), np.nan)
    out_amp = np.full((n_layers, h, w), np.nan)
    out_std = np.full((n_layers, h, w), np.nan)
    rows, cols = np.indices((h, w))
    for index, comp in enumerate(placed):
        where = comp >= 0
        sel = (comp[where], rows[where], cols[where])
        out_depth[index][where] = depth[sel]
        out_amp[index][where] = amplitude[sel]
        out_std[index][where] = std[sel]
    out_comp = np.stack(placed).astype(np.int8) if n_layers else np.full((0, h, w), -1, dtype=np.int8)
    centre = np.array([float(np.median(d[np.isfinite(d)])) for d in out_depth], dtype=np.float64)
    bounds_m = np.array(
        [(float(np.nanmin(d)), float(np.nanmax(d))) for d in out_depth], dtype=np.float64
    ).reshape(n_layers, 2)
    unassigned = (present.sum(axis=0) - (out_comp >= 0).sum(axis=0)).astype(np.int16)
    share = None
    if misfit is not None:
        bad = np.asarray(misfit, dtype=bool)
        if bad.shape != (h, w):
            raise ValueError(f"misfit must be {(h, w)}; got {bad.shape}")
        share = np.array([float(np.mean(bad[c >= 0])) for c in out_comp], dtype=np.float64)
    return Layers(centre, bounds_m, out_depth, out_amp, out_std, out_comp, unassigned, share)


def _dense_runs(values: np.ndarray, gap: float, least: int) -> list[tuple[float, float]]:
    """Depth ranges of the runs of dense sorted ``values`` split at gaps over ``gap``."""
    if values.size == 0:
        return []
    around = np.searchsorted(values, values + gap, side="right") - np.searchsorted(values, values - gap, side="left")
    dense = values[around >= least]
    if dense.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(dense) > gap) + 1
    return [(float(run[0]), float(run[-1])) for run in np.split(dense, cuts) if run.size >= least]


def _split_stacked(
    bounds: list[tuple[float, float]],
    depth: np.ndarray,
    present: np.ndarray,
    least: int,
    gap: float,
    min_gap_m: float,
) -> list[tuple[float, float]]:
    """Split each run that holds two or more paths of many of its pixels.

    A wide gap (a large ``depth_std``) can merge surfaces whose depths are further
    apart than their paths' spread but closer than the gap.  Such a run's depths are
    split into runs again (:func:`_dense_runs`) with half the gap, and so on down to
    ``min_gap_m``, until each part holds mostly one path per pixel.
    """
    out: list[tuple[float, float]] = []
    todo = [(lo, hi, gap) for lo, hi in bounds]
    while todo:
        lo, hi, width = todo.pop(0)
        inside = present & (depth >= lo) & (depth <= hi)
        per_pixel = inside.sum(axis=0)
        pixels = int(np.count_nonzero(per_pixel))
        if not pixels or np.count_nonzero(per_pixel >= 2) <= MAX_STACKED * pixels or width <= min_gap_m:
            out.append((lo, hi))
            continue
        width = max(min_gap_m, 0.5 * width)
        parts = _dense_runs(np.sort(depth[inside]), width, least)
        if not parts:
            out.append((lo, hi))
            continue
        todo[0:0] = [(a, b, width) for a, b in parts]
    return out


def _place(
    depth: np.ndarray, present: np.ndarray, amplitude: np.ndarray, bounds: list[tuple[float, float]]
) -> list[np.ndarray]:
    """For each depth range, the (H, W) index of the path placed in it (-1: none).

    Strongest paths first, so that a pixel's weaker second path in one range is the
    one left out.
    """
    k_count, h, w = depth.shape
    layer_of = np.full(depth.shape, -1, dtype=np.int64)
    for index, (lo, hi) in enumerate(bounds):
        layer_of[present & (depth >= lo) & (depth <= hi)] = index
    out = np.full((len(bounds), h, w), -1, dtype=np.int64)
    order = np.argsort(-np.where(present, amplitude, -np.inf), axis=0, kind="stable")
    rows, cols = np.indices((h, w))
    for rank in range(k_count):
        k = order[rank]
        layer = layer_of[k, rows, cols]
        free = layer >= 0
        free[free] = out[layer[free], rows[free], cols[free]] < 0
        out[layer[free], rows[free], cols[free]] = k[free]
    return list(out)


def _is_layer(component: np.ndarray, relative: np.ndarray, least: int) -> bool:
    """Whether the paths placed in one range (``component``, (H, W)) make a layer."""
    mask = component >= 0
    pixels = int(np.count_nonzero(mask))
    if pixels < least:
        return False
    neighbour = np.zeros_like(mask)
    neighbour[1:] |= mask[:-1]
    neighbour[:-1] |= mask[1:]
    neighbour[:, 1:] |= mask[:, :-1]
    neighbour[:, :-1] |= mask[:, 1:]
    if np.count_nonzero(mask & neighbour) < MIN_COHERENCE * pixels:
        return False
    rows, cols = np.nonzero(mask)
    strength = relative[component[mask], rows, cols]
    return float(np.median(strength)) >= GHOST_RATIO

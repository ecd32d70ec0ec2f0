"""The flat per-pixel output arrays of :func:`~mpitof.solver.decompose`, filled
block by block and assembled into a :class:`~mpitof.solver.result.Decomposition`."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpitof.solver.grid import FrequencyGrid
from mpitof.solver.result import BlockResult, Decomposition
from mpitof.solver.smallsolve import inverse_diagonal


class Output:
    """Flat per-pixel output arrays, filled block by block."""

    def __init__(self, n_pix: int, kmax: int, dtype: type, physical: bool = False) -> None:
        self.dtype = dtype
        self.physical = physical
        self.depth = np.full((n_pix, kmax), np.nan)
        self.amplitude = np.full((n_pix, kmax), np.nan)
        self.phase = np.full((n_pix, kmax), np.nan)
        self.depth_std = np.full((n_pix, kmax), np.nan)
        self.count = np.zeros(n_pix, dtype=np.uint8)
        self.residual = np.full(n_pix, np.nan)
        self.sigma = np.full(n_pix, np.nan)
        self.merged = np.zeros(n_pix, dtype=bool)
        self.unresolved = np.zeros(n_pix, dtype=bool)
        self.invalid = np.zeros(n_pix, dtype=bool)
        self.converged = np.ones(n_pix, dtype=bool)
        self.misfit = np.zeros(n_pix, dtype=bool)

    def put(
        self, where: np.ndarray, res: BlockResult, grid: FrequencyGrid, scale: np.ndarray
    ) -> None:
        """Store a block's results for pixels ``where``, solved at ``z / scale``."""
        kmax = res.theta.shape[0]
        present = np.arange(kmax)[:, None] < res.count[None, :]  # (K, A)
        count = res.count
        if self.physical:
            # A path at zero amplitude (the one path of a pixel whose data the
            # non-negative fit cannot use) is no path; it sorts last.
            present &= res.a != 0.0
            count = present.sum(axis=0)
        theta = np.where(present, res.theta, 0.0)
        # Report every path in [0, P): a path moved by whole periods keeps its
        # model (exactly on an exact grid, to alias_mismatch otherwise).
        turns = np.floor(theta / grid.theta_period)
        # Real amplitudes stay real (the model has no free phase to carry it).
        a = res.a if self.physical else res.a * np.exp(1j * grid.alias_phase * turns)
        depth = grid.depth_from_theta(theta)
        var = inverse_diagonal(res.hessian)  # (K, A), of theta
        std = np.sqrt(0.5 * res.sigma2[None, :] * var) * grid.metres_per_radian
        # An ill-posed path's std is huge, not infinite: it stays finite in the
        # output dtype too.
        std = np.minimum(std, np.finfo(self.dtype).max)
        depth = np.where(present, depth, np.nan)
        order = np.argsort(np.where(present, depth, np.inf), axis=0, kind="stable")
        cols = np.arange(theta.shape[1])[None, :]
        depth = depth[order, cols]
        amp = np.where(present, np.abs(a), np.nan)[order, cols]
        phase = np.where(present, np.angle(a), np.nan)[order, cols]
        std = np.where(present, std, np.nan)[order, cols]
        self.depth[where] = depth.T
        self.phase[where] = phase.T
        self.depth_std[where] = std.T
        self.count[where] = count
        # Squared units may leave the float range: inf or 0, as the arithmetic has it.
        with np.errstate(over="ignore", under="ignore"):
            self.amplitude[where] = amp.T * scale[:, None]
            self.residual[where] = np.maximum(res.residual, 0.0) * scale * scale
            self.sigma[where] = np.sqrt(res.sigma2) * scale
        self.merged[where] = res.merged
        self.converged[where] = res.converged
        self.misfit[where] = res.misfit
        if kmax > 1:
            gap = np.diff(depth, axis=0)  # NaN where absent
            wrap = grid.depth_range_m - (depth[np.maximum(count, 1) - 1, cols[0]] - depth[0])
            close = np.any(gap < grid.rayleigh_m, axis=0)
            close |= (count > 1) & (wrap < grid.rayleigh_m)
            self.unresolved[where] = close

    def finish(
        self, pix_shape: tuple[int, ...], method: str, kmax: int, grid: FrequencyGrid
    ) -> Decomposition:
        def shaped(x: np.ndarray, last: bool) -> np.ndarray:
            shape = pix_shape + ((kmax,) if last else ())
            if x.dtype.kind == "f":
                with np.errstate(over="ignore", under="ignore"):
                    x = x.astype(self.dtype, copy=False)
            return x.reshape(shape)

        if self.dtype != np.float64:
            # A depth a hair below the range can round up to it in float32: keep it
            # inside [0, range) at the last representable value.
            top = np.nextafter(np.array(grid.depth_range_m, dtype=self.dtype), self.dtype(0))
            depth32: NDArray[np.floating[Any]] = self.depth.astype(self.dtype)
            self.depth = np.where(depth32 > top, top, depth32)

        return Decomposition(
            depth=shaped(self.depth, True),
            amplitude=shaped(self.amplitude, True),
            phase=shaped(self.phase, True),
            count=shaped(self.count, False),
            residual=shaped(self.residual, False),
            depth_std=shaped(self.depth_std, True),
            noise_sigma=shaped(self.sigma, False),
            merged=shaped(self.merged, False),
            unresolved=shaped(self.unresolved, False),
            invalid=shaped(self.invalid, False),
            converged=shaped(self.converged, False),
            misfit=shaped(self.misfit, False),
            method=method,
            max_components=kmax,
            depth_range_m=grid.depth_range_m,
            rayleigh_m=grid.rayleigh_m,
        )

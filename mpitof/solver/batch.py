"""The batches the sweep model works on: pixels placed on the grid, and the model
evaluated at one set of phases.

:class:`Block` holds A pixels on the grid places of a
:class:`~mpitof.solver.model.SweepModel` (phasors, sample weights, energies);
:class:`Evaluation` holds everything the variable-projection fit needs at one
``theta`` for such a block.  Both are plain frozen data with pixel-last arrays;
the model builds and consumes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, TypeAlias

import numpy as np
from numpy.typing import NDArray

from mpitof.solver.grid import FrequencyGrid

#: Selects pixels: a slice, integer positions or a boolean mask.
PixelIndex: TypeAlias = slice | NDArray[np.integer[Any]] | NDArray[np.bool_]


class GridPlaces(Protocol):
    """What :meth:`Block.build` needs of a sweep model: its grid places."""

    grid: FrequencyGrid
    width: int
    present: NDArray[np.float64]
    w2: NDArray[np.float64]
    nu_powers: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Block:
    """A batch of pixels on the grid places of a :class:`SweepModel`.

    Attributes
    ----------
    z : (width, A) complex128 ndarray
        Phasors, zero at places without a frequency and at excluded samples.
    weight : (width, A) float64 ndarray or None
        1 where a sample is used, 0 elsewhere; None when every pixel uses every
        frequency of the grid.
    energy : (A,) float64 ndarray
        ``sum w2 |z|^2`` (the weighted energy).
    count : (A,) int64 ndarray
        Samples used per pixel.
    diag : (3, A) float64 ndarray
        ``sum w2 nu^p`` over the samples used, p = 0, 1, 2 (Gram diagonals).
    """

    z: np.ndarray
    weight: np.ndarray | None
    energy: np.ndarray
    count: np.ndarray
    diag: np.ndarray

    @classmethod
    def build(cls, model: GridPlaces, z: np.ndarray, keep: np.ndarray | None) -> Block:
        """Place (A, F) phasors on the grid.

        Parameters
        ----------
        model : SweepModel (any :class:`GridPlaces`)
        z : (A, F) complex ndarray
            Finite phasors in the grid's frequency order.
        keep : (A, F) bool ndarray or None
            Samples to use (None: all).
        """
        n_px = z.shape[0]
        out = np.zeros((model.width, n_px), dtype=np.complex128)
        pos = model.grid.positions
        if keep is None:
            zu = z
            out[pos] = z.T
            weight = None
            diag = np.repeat((model.nu_powers @ model.present)[:, None], n_px, axis=1)
            count = np.full(n_px, model.grid.size, dtype=np.int64)
        else:
            zu = np.where(keep, z, 0.0)
            out[pos] = zu.T
            weight = np.zeros((model.width, n_px))
            weight[pos] = keep.T
            diag = model.nu_powers @ weight
            count = keep.sum(axis=1).astype(np.int64)
        w = model.w2[pos]
        energy = np.einsum("af,af,f->a", zu.real, zu.real, w) + np.einsum(
            "af,af,f->a", zu.imag, zu.imag, w
        )
        return cls(z=out, weight=weight, energy=energy, count=count, diag=diag)

    def take(self, index: PixelIndex) -> Block:
        """The sub-block of pixels ``index`` (a slice, integer or boolean)."""
        return Block(
            z=self.z[:, index],
            weight=None if self.weight is None else self.weight[:, index],
            energy=self.energy[index],
            count=self.count[index],
            diag=self.diag[:, index],
        )

    @property
    def size(self) -> int:
        """Number of pixels A."""
        return int(self.energy.size)


@dataclass(frozen=True, eq=False)
class Evaluation:
    """The model at one ``theta`` for a block of A pixels and K components.

    Attributes
    ----------
    theta : (K, A) float64 ndarray
    a : (K, A) complex128 ndarray
        Least-squares amplitudes.
    residual : (A,) float64 ndarray
        ``||z - E a||^2`` (as ``||z||^2 - b^H a``; may sit a rounding error below 0).
    b : (K, A) complex128 ndarray
        ``E^H z``.
    t1 : (K, A) complex128 ndarray
        ``(nu E)^H z``.
    gram : (3, K, K, A) complex128 ndarray
        ``sum nu^p conj(e_i) e_j`` for p = 0, 1, 2.
    low : (K, K, A) complex128 ndarray
        Cholesky factor of ``gram[0]``.
    """

    theta: np.ndarray
    a: np.ndarray
    residual: np.ndarray
    b: np.ndarray
    t1: np.ndarray
    gram: np.ndarray
    low: np.ndarray

    def take(self, keep: PixelIndex) -> Evaluation:
        """The evaluation restricted to pixels ``keep``."""
        return Evaluation(
            theta=self.theta[:, keep],
            a=self.a[:, keep],
            residual=self.residual[keep],
            b=self.b[:, keep],
            t1=self.t1[:, keep],
            gram=self.gram[..., keep],
            low=self.low[..., keep],
        )

    def where(self, mask: np.ndarray, other: Evaluation) -> Evaluation:
        """Pixel by pixel: this evaluation where ``mask``, else ``other``."""

        def pick(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return np.where(mask, x, y)

        return Evaluation(
            theta=pick(self.theta, other.theta),
            a=pick(self.a, other.a),
            residual=pick(self.residual, other.residual),
            b=pick(self.b, other.b),
            t1=pick(self.t1, other.t1),
            gram=pick(self.gram, other.gram),
            low=pick(self.low, other.low),
        )

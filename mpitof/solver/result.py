"""What a decomposition returns: :class:`Decomposition` (public) and the per-block
working record :class:`BlockResult`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Decomposition:
    """Per-pixel paths found by :func:`mpitof.solver.decompose`.

    Shapes use ``...`` for the pixel axes of the input ``z`` (for example
    (H, W)) and K for ``max_components``.  Arrays are read-only.  Float arrays are
    float32 for complex64 input and float64 otherwise.

    Attributes
    ----------
    depth : (..., K) float ndarray
        Depths of the paths, metres, in [0, depth_range_m), ascending (so
        component 0 is the nearest path); NaN where a pixel has fewer than K
        paths (the absent ones come last).
    amplitude : (..., K) float ndarray
        ``|a_k|`` in the units of ``z`` (counts for raw phasors); NaN where absent.
        With ``amplitudes="physical"`` the fitted real amplitude, > 0.
    phase : (..., K) float ndarray
        ``arg a_k``, radians, of the model ``z(f) = sum_k a_k e_k(f)`` (after
        calibration; ``e_k`` the path's atom, ``exp(1j 4 pi f d_k / c)`` plus its
        harmonics if given); 0 for ``amplitudes="physical"``; NaN where absent.
    count : (...) uint8 ndarray
        Number of paths found (0 for dark, invalid or fully masked pixels).
    residual : (...) float ndarray
        Residual energy ``sum_f |z - model|^2`` over the samples used (with a
        calibration h: ``sum_f |z - h model|^2``, in the units of the raw ``z``);
        the energy ``||z||^2`` for pixels without paths; NaN for invalid pixels.
        inf (or 0) where the value leaves the float range (``|z|`` past about
        1e154 in float64, 1e19 in float32); everything else is scale-free.
    depth_std : (..., K) float ndarray
        One-sigma depth uncertainty, metres, from the Fisher information at the
        estimate (all paths and amplitudes jointly) of the model in use: its
        atoms (with harmonics if given) and its amplitudes (complex, or real for
        ``"physical"``, about half the complex model's for one path); NaN where
        absent.
    noise_sigma : (...) float ndarray
        The noise level used: ``sqrt(E|n|^2)`` per sample, in the units of ``z``
        (given, or estimated from the residual of the pixel's reported fit).
    merged : (...) bool ndarray
        The reported fit is one path short of what the data asked for: the fit
        with one path more collapsed (two paths closer than a tenth of the
        Rayleigh width, or cancelling), and the weaker was dropped.  Never set
        on a pixel whose reported fit is within the noise.
    unresolved : (...) bool ndarray
        Two reported paths are closer than the Rayleigh width (``rayleigh_m``):
        their depths are the best fit but strongly correlated (see ``depth_std``).
    invalid : (...) bool ndarray
        The pixel held NaN or inf, or fewer than 3 samples were left after the
        mask (too few to fit one path and judge it): nothing fitted.
    converged : (...) bool ndarray
        The refinement of the reported fit met its tolerance (always True for
        ``method="omp"`` and for pixels without paths).
    misfit : (...) bool ndarray
        No model of up to K paths fits within the noise: the reported fit's
        residual is above the stopping threshold ``eps0(count)`` at
        ``false_alarm`` (with ``noise_sigma`` given), or, with the noise level
        unknown, the reported fit's residual is not white (the whiteness rule's
        g-test).  Continuous multi-path, motion during the sweep, an
        uncalibrated board.  Such a pixel still reports its best K-path fit, and
        its nearest path (component 0: components are sorted by depth) is the
        direct return where one dominates.  Never set on dark or invalid
        pixels; set on every ``merged`` pixel whose fit is above the noise.
    method : str
        ``"auto"`` or ``"omp"``.
    max_components : int
        K.
    depth_range_m : float
        Unambiguous range, metres: ``c / (2 g f0)`` on an exact grid, the range
        of the period fitted to the read-back frequencies otherwise
        (:attr:`FrequencyGrid.depth_range_m`).
    rayleigh_m : float
        Rayleigh resolution of the grid, metres.
    """

    depth: np.ndarray
    amplitude: np.ndarray
    phase: np.ndarray
    count: np.ndarray
    residual: np.ndarray
    depth_std: np.ndarray
    noise_sigma: np.ndarray
    merged: np.ndarray
    unresolved: np.ndarray
    invalid: np.ndarray
    converged: np.ndarray
    misfit: np.ndarray
    method: str
    max_components: int
    depth_range_m: float
    rayleigh_m: float

    def __post_init__(self) -> None:
        for name in (
            "depth", "amplitude", "phase", "count", "residual", "depth_std",
            "noise_sigma", "merged", "unresolved", "invalid", "converged", "misfit",
        ):
            getattr(self, name).setflags(write=False)

    @property
    def complex_amplitude(self) -> np.ndarray:
        """(..., K) complex ``a_k``; 0 where absent."""
        present = np.isfinite(self.amplitude)
        amp = np.where(present, self.amplitude, 0.0)
        ph = np.where(present, self.phase, 0.0)
        return amp * np.exp(1j * ph)

    def _repr_html_(self) -> str:
        """Jupyter's view: a thumbnail and a summary table (:func:`mpitof.notebook.decomposition_html`)."""
        from mpitof.notebook import decomposition_html

        return decomposition_html(self)


@dataclass(frozen=True, eq=False)
class BlockResult:
    """Per-pixel outcome of a block (pixel-last arrays, K = max components).

    Attributes
    ----------
    theta : (K, A) float64 ndarray
        Phases, NaN where absent (not wrapped, not sorted).
    a : (K, A) complex128 ndarray
        Amplitudes of the atoms (``exp(1j theta nu)`` plus any harmonics; real
        for the physical model), 0 where absent.
    count : (A,) int64 ndarray
    residual : (A,) float64 ndarray
    hessian : (K, K, A) float64 ndarray
        ``Re(D^H (I - P) D)`` of the reported paths (zero rows where absent).
    sigma2 : (A,) float64 ndarray
        Noise power used (given or estimated).
    merged, converged : (A,) bool ndarray
    misfit : (A,) bool ndarray
        The reported fit is not within the noise (see :class:`Decomposition`).
    """

    theta: np.ndarray
    a: np.ndarray
    count: np.ndarray
    residual: np.ndarray
    hessian: np.ndarray
    sigma2: np.ndarray
    merged: np.ndarray
    converged: np.ndarray
    misfit: np.ndarray

    @classmethod
    def empty(cls, k: int, size: int) -> BlockResult:
        """All pixels without paths."""
        return cls(
            theta=np.full((k, size), np.nan),
            a=np.zeros((k, size), dtype=np.complex128),
            count=np.zeros(size, dtype=np.int64),
            residual=np.zeros(size),
            hessian=np.zeros((k, k, size)),
            sigma2=np.zeros(size),
            merged=np.zeros(size, dtype=bool),
            converged=np.ones(size, dtype=bool),
            misfit=np.zeros(size, dtype=bool),
        )

    def store(
        self,
        where: np.ndarray,
        theta: np.ndarray,
        a: np.ndarray,
        residual: np.ndarray,
        hessian: np.ndarray,
        converged: np.ndarray,
    ) -> None:
        """Write a k-path result (k = ``theta.shape[0]``) for pixels ``where``."""
        k = theta.shape[0]
        self.theta[:, where] = np.nan
        self.a[:, where] = 0.0
        self.hessian[:, :, where] = 0.0
        self.theta[:k, where] = theta
        self.a[:k, where] = a
        self.hessian[:k, :k, where] = hessian
        self.count[where] = k
        self.residual[where] = residual
        self.converged[where] = converged

"""Multi-path decomposition of multi-frequency ToF sweeps (arrays in, arrays out).

Typical use on a raw sweep stack ``raw`` of shape (F, 4, H, W)::

    from mpitof import solver

    z = solver.phasors(raw)                        # (H, W, F) complex
    result = solver.decompose(
        z,
        frequency_hz,                              # read back from the board
        max_components=3,
        noise_sigma=solver.estimate_noise_sigma(raw),
        mask=solver.saturation_mask(raw),
    )
    result.depth, result.amplitude, result.count, result.depth_std

The default method reaches the Cramer-Rao bound (:mod:`mpitof.solver.auto`); the
paper's OMP is kept as ``method="omp"`` (:mod:`mpitof.solver.omp`).  On calibrated
data ``harmonics=`` (:class:`Harmonics`, the correlation's folded harmonics) and
``amplitudes="physical"`` (real, non-negative amplitudes) give the atoms of the
real board (:mod:`mpitof.solver.atoms`); ``result.misfit`` marks the pixels that
no K-path model fits within the noise.
:mod:`mpitof.solver.crb` computes the bound itself.  This package imports neither
the driver nor the emulator.
"""

from __future__ import annotations

from mpitof.solver.crb import crb_depth_std, fisher_information
from mpitof.solver.decompose import decompose
from mpitof.solver.grid import FrequencyGrid
from mpitof.solver.harmonics import Harmonics, signed_orders
from mpitof.solver.phasors import estimate_noise_sigma, phasors, saturation_mask
from mpitof.solver.result import Decomposition

__all__ = [
    "Decomposition",
    "FrequencyGrid",
    "Harmonics",
    "crb_depth_std",
    "decompose",
    "estimate_noise_sigma",
    "fisher_information",
    "phasors",
    "saturation_mask",
    "signed_orders",
]

"""Decomposing archives of sweep files in batches, on a Dask cluster or embedded.

:mod:`mpitof.cluster.task` is one file's task (skipped when already decomposed
with the same parameters and calibration); the batch that runs many of them on
Dask distributed, and the split of one big sweep over workers, build on it.
Dask is the optional extra ``mpitof[cluster]``: :func:`require_distributed` says
how to install it when it is missing.
"""

from __future__ import annotations

from typing import Any

from mpitof.cluster.task import FileResult, SolveParams, fingerprint, solve_one

__all__ = ["FileResult", "SolveParams", "fingerprint", "require_distributed", "solve_one"]


def require_distributed() -> Any:
    """The ``distributed`` module, or a one-line :class:`~mpitof.errors.ConfigError` saying how to install it."""
    try:
        import distributed
    except ImportError:
        from mpitof.errors import ConfigError

        raise ConfigError(
            "batch solving needs Dask distributed, which is not installed: pip install 'mpitof[cluster]'"
        ) from None
    return distributed

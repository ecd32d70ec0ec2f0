"""Optional dependencies (the extras of ``pyproject.toml``) and the one-line error
when one is missing.

The base install (driver, emulator, HDF5 store, solver, CLI) needs none of them:

- ``[plot]``: matplotlib, for ``mpitof plot`` and the figures of ``mpitof demo``;
- ``[daemon]``: fastapi, uvicorn, httpx and prometheus_client, for ``mpitof daemon``
  and its clients (``mpitof status``, ``mpitof queue``, ``mpitof capture`` through a
<<<<<<< HEAD
  running daemon).
- ``[export]``: tifffile, for ``mpitof export --format tiff``.
=======
  running daemon);
- ``[bluesky]``: ophyd-async, bluesky and event-model, for :mod:`mpitof.bluesky`.
>>>>>>> i13-bluesky

A module that needs an extra imports it inside :func:`needs`, which turns the
``ModuleNotFoundError`` of one of that extra's modules into :class:`MissingExtra`::

    with needs("plot", "mpitof.plots"):
        from matplotlib.figure import Figure

The CLI prints it as one line, ``mpitof plot needs matplotlib, which is not
installed: pip install 'mpitof[plot]'``, and exits with
:data:`mpitof.cli.exitcodes.MISSING_EXTRA`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from mpitof.errors import MpitofError

#: Each extra and the top-level modules it brings (with what they pull in and
#: mpitof imports itself: starlette comes with fastapi).
EXTRAS: dict[str, tuple[str, ...]] = {
    "plot": ("matplotlib",),
    "daemon": ("fastapi", "starlette", "uvicorn", "httpx", "prometheus_client"),
    "cluster": ("dask", "distributed"),
    "export": ("tifffile",),
    "bluesky": ("ophyd_async", "bluesky", "event_model"),
}


class MissingExtra(MpitofError, ImportError):
    """Raised when a feature needs an optional dependency that is not installed.

    The message names the extra that brings it: ``mpitof.plots needs matplotlib,
    which is not installed: pip install 'mpitof[plot]'``.  It is an
    :class:`ImportError` too, so ``except ImportError`` around an import still works.

    Attributes
    ----------
    feature : str
        What needs it (a module or a command).
    module : str
        The top-level module that is missing (also ``name``, as for any ImportError).
    extra : str
        The extra that installs it.
    requirement : str
        The message without the feature: ``needs ..., which is not installed: pip install ...``.
    """

    def __init__(self, feature: str, module: str, extra: str):
        self.feature = feature
        self.module = module
        self.extra = extra
        self.requirement = f"needs {module}, which is not installed: pip install 'mpitof[{extra}]'"
        super().__init__(f"{feature} {self.requirement}", name=module)


def extra_for(module: str | None) -> str | None:
    """The extra that brings the (possibly dotted) ``module``, or None if no extra does."""
    top = (module or "").partition(".")[0]
    for extra, modules in EXTRAS.items():
        if top in modules:
            return extra
    return None


def missing_extra(exc: ModuleNotFoundError, feature: str) -> MissingExtra | None:
    """:class:`MissingExtra` for a failed import of an extra's module, else None."""
    extra = extra_for(exc.name)
    if extra is None:
        return None
    return MissingExtra(feature, str(exc.name).partition(".")[0], extra)


@contextlib.contextmanager
def needs(extra: str, feature: str) -> Iterator[None]:
    """Import an extra's modules in this block; a missing one raises :class:`MissingExtra`.

    Parameters
    ----------
    extra : str
        A key of :data:`EXTRAS`.
    feature : str
        What needs it, for the message (``"mpitof.plots"``).

    Raises
    ------
    MissingExtra
        If an import in the block fails because a module of ``extra`` is not
        installed.  Any other ``ModuleNotFoundError`` (a base dependency, a module
        an installed package needs) passes through unchanged.
    """
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; choose from {', '.join(EXTRAS)}")
    try:
        yield
    except ModuleNotFoundError as exc:
        error = missing_extra(exc, feature)
        if error is None or error.extra != extra:
            raise
        raise error from exc

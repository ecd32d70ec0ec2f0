"""The browser viewer: a page (static HTML, JS and CSS, no build step) and the data it
shows, served by ``mpitof view`` (:mod:`mpitof.cli.view`) in front of the capture
daemon, or for one recorded file.

:mod:`mpitof.viewer.data` turns a solved sweep file into what the page draws: the
layer maps (:func:`~mpitof.solver.layers.assign_layers`), the path-count map, the
Fig. 4 histogram and one pixel's phasors against frequency with the fitted model.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

#: The page's files, served under ``/static/``.
STATIC_FILES = ("index.html", "viewer.js", "viewer.css")


def static_path(name: str) -> Path:
    """The installed file ``name`` of the page (one of :data:`STATIC_FILES`)."""
    return Path(str(resources.files("mpitof.viewer") / "static" / name))

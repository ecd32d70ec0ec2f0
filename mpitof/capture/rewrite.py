"""Changing a sweep file after its capture without ever putting the original at risk.

Owns :func:`rewrite_sweep_file` (copy object by object, change the copy, sync,
rename atomically over the original, under the file's lock) and the changes made
that way: :func:`write_decomposition`, and :func:`clear_unfinished_slots`, which a
writer applies when it finishes or resumes a file.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mpitof.capture.fileformat import now_iso
from mpitof.capture.files import file_identity, orphan_path, replace_synced, storage_error
from mpitof.capture.layout import open_sweep_file
from mpitof.capture.lock import SweepLock
from mpitof.errors import StorageError


def clear_unfinished_slots(h5: h5py.File) -> list[int]:
    """Clear ``captured`` where a slot has no finite read-back frequency; return the
    indices n of every slot that is not captured (in plan order)."""
    sweep = h5["entry/sweep"]
    captured = np.asarray(sweep["captured"][...], dtype=bool)
    headless = captured & ~np.isfinite(np.asarray(sweep["frequency_hz"][...], dtype=float))
    if headless.any():
        sweep["captured"][...] = (captured & ~headless).astype("u1")
    missing = ~captured | headless
    return [int(n) for n in np.asarray(sweep["frequency_index"][...])[missing]]


def finish_adaptive_plan(h5: h5py.File, reason: str, budget_exhausted: bool) -> list[int]:
    """Record that an adaptive sweep's plan finished: mark every slot it never
    captured ``skipped``, and store why it ended.

    A slot flagged captured without a finite read-back frequency is cleared first;
    if there is one, nothing is marked and its indices are returned (the file is
    then not complete: a resume captures them).

    Returns
    -------
    list of int
        The indices n of slots flagged captured without their header (usually none).
    """
    sweep = h5["entry/sweep"]
    captured = np.asarray(sweep["captured"][...], dtype=bool)
    headless = captured & ~np.isfinite(np.asarray(sweep["frequency_hz"][...], dtype=float))
    if headless.any():
        sweep["captured"][...] = (captured & ~headless).astype("u1")
        return [int(n) for n in np.asarray(sweep["frequency_index"][...])[headless]]
    group = h5["entry/adaptive"]
    group["skipped"][...] = (~captured).astype("u1")
    group.attrs["finished"] = True
    group.attrs["finished_reason"] = str(reason)
    group.attrs["budget_exhausted"] = bool(budget_exhausted)
    return []


def _copy_attrs(src: h5py.AttributeManager, dst: h5py.AttributeManager) -> None:
    for key, value in src.items():
        dst[key] = value


def rewrite_sweep_file(
    path: str | os.PathLike,
    change: Callable[[h5py.File], None],
    *,
    locked: bool = False,
    expect: tuple[int, int] | None = None,
) -> None:
    """Apply ``change`` to a sweep file without ever putting the original at risk.

    The file is copied object by object (HDF5 object copy: compressed chunks are
    copied as they are) into ``<name>.tmp-<pid>`` beside it, ``change(h5)`` is called
    on the copy opened read-write, the copy is fsynced, and it replaces the original
    by an atomic rename.  Works on files left by a killed SWMR writer, and the
    result is a clean, normally closed file.

    The file's :class:`~mpitof.capture.lock.SweepLock` is held throughout (taken
    here unless ``locked`` says the caller holds it), and the rename happens only if
    the path still names the inode that was copied; otherwise the changed copy is
    kept as ``<stem>.orphan-<pid><suffix>`` and the path left alone.

    Parameters
    ----------
    locked : bool
        The caller holds the file's lock already.
    expect : (st_dev, st_ino), optional
        The inode the caller wrote; refuse if the path names another one.

    Raises
    ------
    SweepLockedError
        If another writer holds the file (and ``locked`` is false).
    StorageError
        If reading the original or writing the copy fails (the original is left
        untouched and the temporary file removed), or if the path was replaced
        meanwhile by another program.
    """
    path = Path(path)
    lock = None if locked else SweepLock.acquire(path, action="update")
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        source = file_identity(path)
        if expect is not None and source != expect:
            raise StorageError(f"{path} was replaced by another program; it was left alone")
        with open_sweep_file(path, repairable=True) as src, h5py.File(tmp, "w", libver="latest") as dst:
            _copy_attrs(src.attrs, dst.attrs)
            for name in src:
                # One copy call per top-level group keeps hard links inside it
                # (the NXdata views) pointing at one shared copy.
                src.copy(src[name], dst, name=name)
            change(dst)
        try:
            now = file_identity(path)
        except FileNotFoundError:
            now = None
        if now != source:
            orphan = orphan_path(path)
            os.replace(tmp, orphan)
            raise StorageError(
                f"{path} was replaced by another program during this update; it was left alone, "
                f"and the updated copy is {orphan}"
            )
        replace_synced(tmp, path)
    except (OSError, RuntimeError) as exc:
        tmp.unlink(missing_ok=True)
        raise storage_error("update", path, exc) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        if lock is not None:
            lock.release()


def write_decomposition(
    path: str | os.PathLike,
    arrays: dict[str, np.ndarray],
    attrs: dict[str, Any],
) -> None:
    """Store a decomposition as ``/entry/decomposition`` (replacing any earlier one).

    Parameters
    ----------
    path : path-like
        A sweep file.  It is changed through :func:`rewrite_sweep_file`, so a crash
        meanwhile leaves the original intact.
    arrays : dict
        ``depth`` and ``amplitude`` (K, H, W), ``count`` (H, W) and optionally
        ``depth_std`` (K, H, W), ``residual`` (H, W) and ``misfit`` (H, W), 1 where
        no model of up to K paths fits within the noise.
    attrs : dict
        Scalars describing the run (method, max_components, noise_sigma,
        calibration, solve_time_s...), stored as attributes of the group.
    """
    dtypes = {"count": "u1", "misfit": "u1"}

    def add(h5: h5py.File) -> None:
        entry = h5["entry"]
        if "decomposition" in entry:
            del entry["decomposition"]
        group = entry.create_group("decomposition")
        group.attrs["NX_class"] = "NXdata"
        group.attrs["signal"] = "depth"
        group.attrs["auxiliary_signals"] = [n for n in ("amplitude", "depth_std") if n in arrays]
        group.attrs["axes"] = ["component", "y", "x"]
        k = int(np.asarray(arrays["depth"]).shape[0])
        group.create_dataset("component", data=np.arange(k, dtype=np.int32))
        group["y"] = entry["sweep/y"]
        group["x"] = entry["sweep/x"]
        units = {"depth": "m", "depth_std": "m", "amplitude": "counts", "residual": "counts^2"}
        for name, value in arrays.items():
            data = np.asarray(value, dtype=dtypes.get(name, "f4"))
            ds = group.create_dataset(name, data=data, compression="gzip", shuffle=True)
            if name in units:
                ds.attrs["units"] = units[name]
        for key, value in attrs.items():
            group.attrs[key] = "" if value is None else value
        group.attrs["solved_time"] = now_iso()
        entry.attrs["default"] = "decomposition"

    rewrite_sweep_file(path, add)

"""Exports of a solved sweep: point clouds, depth images and arrays, one file per layer.

The layers are the scene's surfaces across pixels (:func:`mpitof.solver.layers.assign_layers`),
numbered from 1, nearest first.  A layer's path at pixel ``(i, j)`` has the range ``r``
along the pixel's ray (the decomposition's depth); with the lens intrinsics
(:class:`~mpitof.driver.lens.Lens`) its point is ``r * d``, ``d`` the unit direction of
the undistorted ray of the pixel's *sensor* coordinates (a readout window's origin
added), and its depth ``Z = r * d_z`` along the optical axis.

Formats (``docs/export.md``):

- ``ply``: the points with ``amplitude``, ``depth_std`` and the sensor pixel ``u, v``
  as vertex properties, binary little-endian (or ASCII);
- ``csv``: the same points as a table;
- ``png16``: Z in millimetres as a 16-bit grey PNG, 0 where the layer has no path,
  as RealSense and Kinect tools write depth;
- ``tiff``: Z in metres as a float32 TIFF, NaN where no path (``tifffile``);
- ``npy``: the same array as NumPy's ``.npy``.

Which lens: ``lens`` given by the caller (``--lens``) wins, then a calibration file's,
then a config's ``[device] lens``, then the one recorded in the file (its ``@config``'s
``device.lens``, then its ``@device``'s ``lens`` as the board reported it).  Without any,
a point cloud is refused and a depth image holds the range along the ray instead of Z
(:attr:`Export.quantity` says which).
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpitof.driver.lens import Lens, parse_lens
from mpitof.errors import ConfigError, SolverError, StorageError

__all__ = [
    "FORMATS",
    "Export",
    "export_file",
    "calibration_lens",
    "layer_points",
    "plane_rms",
    "read_ply",
    "read_png16",
    "recorded_lens",
    "resolve_lens",
    "set_calibration_lens",
    "write_png16",
    "write_ply",
]

#: The formats of :func:`export_file` and their file suffixes.
FORMATS = {"ply": ".ply", "csv": ".csv", "png16": ".png", "tiff": ".tiff", "npy": ".npy"}
#: Formats that hold points (XYZ) and so need a lens.
POINT_FORMATS = frozenset({"ply", "csv"})
#: Largest depth a 16-bit PNG holds, millimetres (65535 is kept free: 0 is "no path").
PNG16_MAX_MM = 65535


@dataclass
class Export:
    """What :func:`export_file` wrote.

    Attributes
    ----------
    files : list of Path
        The files, one per layer exported, nearest layer first.
    layers : list of int
        The layer number (1-based) of each file.
    points : list of int
        Pixels with a path in each file's layer.
    lens : Lens or None
        The intrinsics used (None: the file had none and none was given).
    lens_source : str
        Where they came from: ``"--lens"``, ``"calibration"``, ``"config"``,
        ``"file config"``, ``"board"`` or ``"none"``.
    quantity : str
        What a depth image holds: ``"z"`` (along the optical axis) or ``"range"``
        (along the ray, without a lens).
    """

    files: list[Path] = field(default_factory=list)
    layers: list[int] = field(default_factory=list)
    points: list[int] = field(default_factory=list)
    lens: Lens | None = None
    lens_source: str = "none"
    quantity: str = "z"


def recorded_lens(metadata: dict[str, Any]) -> tuple[Lens | None, str]:
    """The lens a sweep file records, and where: its ``@config`` override, else its board's.

    Parameters
    ----------
    metadata : dict
        :attr:`Sweep.metadata <mpitof.capture.reader.Sweep.metadata>` (``config``, ``device``).

    Returns
    -------
    (Lens or None, str)
        The lens and ``"file config"``, ``"board"`` or ``"none"``.
    """
    config = metadata.get("config") or {}
    device_config = config.get("device") if isinstance(config, dict) else None
    if isinstance(device_config, dict) and device_config.get("lens"):
        return parse_lens(device_config["lens"], name="the file's @config device.lens"), "file config"
    device = metadata.get("device") or {}
    if isinstance(device, dict) and device.get("lens"):
        return parse_lens(device["lens"], name="the file's @device lens"), "board"
    return None, "none"


def calibration_lens(path: str | Path) -> Lens | None:
    """The lens a calibration file carries: its ``/calibration@lens`` (JSON), else the
    lens of the board it was measured on (its device record), else None.

    Raises
    ------
    CalibrationError
        If the file is not a calibration.
    ConfigError
        If its recorded lens is malformed.
    """
    import h5py

    from mpitof.calibration.store import load_calibration

    calibration = load_calibration(path)
    with h5py.File(path, "r") as h5:
        text = h5["calibration"].attrs.get("lens")
    if text is not None:
        try:
            value = json.loads(text.decode() if isinstance(text, bytes) else str(text))
        except ValueError:
            raise ConfigError(
                f"{path}: /calibration@lens is not JSON ({str(text)[:60]!r}); record the lens again "
                "with mpitof.export.set_calibration_lens, or give --lens"
            ) from None
        return parse_lens(value, name=f"{path}: /calibration@lens")
    lens = (calibration.device or {}).get("lens")
    return parse_lens(lens, name=f"{path}: the device's lens") if lens else None


def set_calibration_lens(path: str | Path, lens: Lens) -> None:
    """Record ``lens`` in a calibration file as ``/calibration@lens``, so that it wins over
    the lens a sweep file records (for instance intrinsics from a checkerboard)."""
    import h5py

    from mpitof.calibration.store import load_calibration

    load_calibration(path)  # a calibration file, or CalibrationError
    with h5py.File(path, "r+") as h5:
        h5["calibration"].attrs["lens"] = json.dumps(lens.to_json())


def resolve_lens(
    metadata: dict[str, Any],
    *,
    lens: Lens | str | None = None,
    calibration: str | Path | None = None,
    config_lens: Lens | None = None,
) -> tuple[Lens | None, str]:
    """The lens to use for a sweep: ``lens``, the calibration's, ``config_lens``, the file's.

    Returns
    -------
    (Lens or None, str)
        The lens and its source (see :attr:`Export.lens_source`).

    Raises
    ------
    ConfigError
        If ``lens`` is malformed.
    """
    if lens is not None:
        return parse_lens(lens, name="--lens"), "--lens"
    if calibration is not None:
        found = calibration_lens(calibration)
        if found is not None:
            return found, "calibration"
    if config_lens is not None:
        return config_lens, "config"
    return recorded_lens(metadata)


def layer_points(
    layer_range_m: np.ndarray, lens: Lens, origin: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """(H, W, 3) XYZ, metres, of one layer's ranges (H, W) along the rays (NaN stays NaN)."""
    return lens.points(layer_range_m, origin)


def export_file(
    path: str | Path,
    fmt: str,
    *,
    layer: int | None = None,
    out: str | Path | None = None,
    lens: Lens | str | None = None,
    calibration: str | Path | None = None,
    config_lens: Lens | None = None,
    ascii: bool = False,
) -> Export:
    """Write each layer (or one) of a solved sweep file in ``fmt``.

    Parameters
    ----------
    path : path-like
        A sweep file with a decomposition (``mpitof solve``).
    fmt : str
        One of :data:`FORMATS`.
    layer : int, optional
        The layer to write, 1-based (1 is the nearest); default every layer.
    out : path-like, optional
        With one layer, a file name (it has a suffix) or a directory; with several, a
        directory.  Default: beside ``path``.  Files are named
        ``<stem>-layer<K><suffix>``.
    lens, calibration, config_lens
        Override the file's lens (module docstring for the order).
    ascii : bool
        PLY only: ASCII instead of binary little-endian.

    Returns
    -------
    Export

    Raises
    ------
    ConfigError
        Unknown format, a layer outside the file's, a malformed lens, or a point
        format without any lens.
    SolverError
        If the file has no decomposition (run ``mpitof solve`` first).
    StorageError
        If the file is not a readable sweep or the output cannot be written.
    """
    from mpitof.capture.reader import load_sweep
    from mpitof.solver.layers import assign_layers

    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: unknown; choose one of {', '.join(FORMATS)}")
    path = Path(path)
    sweep = load_sweep(path)
    decomposition = sweep.decomposition
    if decomposition is None:
        raise SolverError(f"{path} has no decomposition to export: run mpitof solve {path} first")
    chosen, source = resolve_lens(sweep.metadata, lens=lens, calibration=calibration, config_lens=config_lens)
    if chosen is None and fmt in POINT_FORMATS:
        device = sweep.metadata.get("device") or {}
        problem = device.get("lens_problem") if isinstance(device, dict) else None
        why = "its board reports none" if not problem else "its board's lens was unusable"
        raise ConfigError(
            f"{path} records no lens intrinsics ({why}): give --lens fx,fy,cx,cy[,k1,k2,k3] "
            "or a --calibration with a lens to export points"
        )
    moved = {k: np.moveaxis(np.asarray(decomposition[k], dtype=np.float64), -1, 0) for k in ("depth", "amplitude")}
    std = decomposition.get("depth_std")
    layers = assign_layers(
        moved["depth"], moved["amplitude"], None if std is None else np.moveaxis(np.asarray(std, np.float64), -1, 0)
    )
    if layers.count == 0:
        raise SolverError(f"{path}: the decomposition holds no paths to export")
    if layer is None:
        wanted = list(range(1, layers.count + 1))
    else:
        if not 1 <= int(layer) <= layers.count:
            raise ConfigError(
                f"--layer {layer}: the file has {layers.count} layer{'s' if layers.count != 1 else ''} "
                f"(1..{layers.count}, nearest first)"
            )
        wanted = [int(layer)]
    roi = sweep.roi
    origin = (0, 0) if roi is None else (int(roi[0]), int(roi[2]))
    result = Export(lens=chosen, lens_source=source, quantity="z" if chosen is not None else "range")
    targets = _targets(path, out, fmt, wanted)
    for target in targets:
        if target.exists() and target.resolve() == path.resolve():
            raise ConfigError(f"-o {target}: that is the sweep file itself; give another name")
        if target.is_file() and _is_hdf5(target):  # another sweep or a calibration: captured data
            raise ConfigError(
                f"-o {target}: an HDF5 file (a sweep or calibration?) is there and is never overwritten; "
                "give another name"
            )
    for k, target in zip(wanted, targets, strict=True):
        r = layers.depth[k - 1]
        present = np.isfinite(r)
        if chosen is not None:
            xyz = chosen.points(r, origin)
            z = xyz[..., 2]
        else:
            xyz, z = None, r
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            if fmt in POINT_FORMATS:
                assert xyz is not None
                _write_points(target, fmt, xyz, r, layers.amplitude[k - 1], layers.depth_std[k - 1], origin, ascii)
            elif fmt == "png16":
                write_png16(target, np.where(present, z, np.nan), quantity=result.quantity)
            elif fmt == "tiff":
                _write_tiff(target, z.astype(np.float32), result.quantity)
            else:
                with open(target, "wb") as f:  # np.save given a name would add .npy to it
                    np.save(f, z.astype(np.float32))
        except OSError as exc:
            raise StorageError(f"{target}: cannot write: {exc.strerror or exc}") from exc
        result.files.append(target)
        result.layers.append(k)
        result.points.append(int(present.sum()))
    return result


def _is_hdf5(path: Path) -> bool:
    """Whether ``path`` starts with HDF5's signature (a file that cannot be read: False)."""
    try:
        with open(path, "rb") as f:
            return f.read(8) == b"\x89HDF\r\n\x1a\n"
    except OSError:
        return False


def _targets(path: Path, out: str | Path | None, fmt: str, wanted: list[int]) -> list[Path]:
    suffix = FORMATS[fmt]
    if out is not None and Path(out).suffix and not Path(out).is_dir():
        if len(wanted) != 1:
            raise ConfigError(f"-o {out}: {len(wanted)} layers need a directory; give one, or pick a --layer")
        return [Path(out)]
    directory = path.parent if out is None else Path(out)
    return [directory / f"{path.stem}-layer{k}{suffix}" for k in wanted]


def _write_points(
    target: Path,
    fmt: str,
    xyz: np.ndarray,
    range_m: np.ndarray,
    amplitude: np.ndarray,
    depth_std: np.ndarray,
    origin: tuple[int, int],
    ascii: bool,
) -> None:
    rows, cols = np.nonzero(np.isfinite(range_m))
    columns = {
        "x": xyz[rows, cols, 0],
        "y": xyz[rows, cols, 1],
        "z": xyz[rows, cols, 2],
        "range": range_m[rows, cols],
        "amplitude": amplitude[rows, cols],
        "depth_std": depth_std[rows, cols],
        "u": cols + origin[0],
        "v": rows + origin[1],
    }
    if fmt == "ply":
        write_ply(target, columns, ascii=ascii)
    else:
        header = "x_m,y_m,z_m,range_m,amplitude,depth_std_m,u,v"
        table = np.column_stack([columns[k] for k in ("x", "y", "z", "range", "amplitude", "depth_std", "u", "v")])
        np.savetxt(target, table, delimiter=",", header=header, comments="",
                   fmt=["%.6f"] * 4 + ["%.6g", "%.6g", "%d", "%d"])


#: PLY property types of the vertex columns :func:`write_ply` knows.
_PLY_TYPES = {"u": ("ushort", "<u2"), "v": ("ushort", "<u2")}


def write_ply(path: str | Path, columns: dict[str, np.ndarray], *, ascii: bool = False) -> Path:
    """Write a PLY point cloud: one vertex per row of ``columns``.

    Parameters
    ----------
    path : path-like
    columns : dict of str to (P,) ndarray
        ``x``, ``y``, ``z`` first (metres), then any vertex properties; each is
        written as ``float`` (float32) except ``u`` and ``v`` (``ushort``).
    ascii : bool
        ``format ascii 1.0`` instead of ``binary_little_endian 1.0``.
    """
    path = Path(path)
    names = list(columns)
    count = len(next(iter(columns.values()))) if columns else 0
    types = [_PLY_TYPES.get(name, ("float", "<f4")) for name in names]
    header = ["ply", f"format {'ascii' if ascii else 'binary_little_endian'} 1.0",
              "comment mpitof point cloud: metres, camera frame (x right, y down, z along the axis)",
              f"element vertex {count}"]
    header += [f"property {ply} {name}" for name, (ply, _) in zip(names, types, strict=True)]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        if ascii:
            table = np.column_stack([columns[n] for n in names]) if names else np.empty((0, 0))
            formats = ["%d" if ply == "ushort" else "%.6g" for ply, _ in types]
            np.savetxt(f, table, fmt=formats, delimiter=" ")
        else:
            record = np.empty(count, dtype=[(n, t) for n, (_, t) in zip(names, types, strict=True)])
            for n in names:
                record[n] = columns[n]
            f.write(record.tobytes())
    return path


def write_png16(path: str | Path, depth_m: np.ndarray, *, quantity: str = "z") -> Path:
    """Write depth (metres, NaN: no path) as a 16-bit grey PNG in millimetres, 0 = no path.

    Depths are rounded to the millimetre and clipped to 1..65535 mm, as RealSense and
    Kinect tools write depth.  The PNG (colour type 0, bit depth 16, big-endian samples)
    is written with zlib: no imaging library is needed for this one format.  Its
    ``Description`` text says what the values are: ``quantity`` ``"z"`` (along the
    optical axis) or ``"range"`` (along each pixel's ray, without a lens).
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    height, width = depth.shape
    mm = np.where(np.isfinite(depth), np.clip(np.rint(depth * 1000.0), 1, PNG16_MAX_MM), 0).astype(">u2")
    raw = b"".join(b"\x00" + mm[row].tobytes() for row in range(height))  # filter 0 on every row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    along = "the range along each pixel's ray" if quantity == "range" else "depth along the optical axis"
    text = f"Description\x00{along} in millimetres, 0: no path".encode("latin-1")
    data = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"tEXt", text)
    data += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    path = Path(path)
    path.write_bytes(data)
    return path


def read_png16(path: str | Path) -> np.ndarray:
    """(H, W) uint16 of a PNG written by :func:`write_png16` (grey, 16-bit, filter 0 rows).

    Raises
    ------
    StorageError
        If the file is not such a PNG.
    """
    data = Path(path).read_bytes()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise StorageError(f"{path}: not a PNG file")
    pos, idat, size = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        if kind == b"IHDR":
            size = struct.unpack(">IIBB", body[:10])
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    if size is None or size[2:] != (16, 0):
        raise StorageError(f"{path}: not a 16-bit grey PNG")
    width, height = size[0], size[1]
    rows = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(height, 1 + 2 * width)
    if rows[:, 0].any():
        raise StorageError(f"{path}: rows use PNG filters this reader does not undo")
    return rows[:, 1:].copy().view(">u2").astype(np.uint16)


def _write_tiff(path: Path, image: np.ndarray, quantity: str = "z") -> None:
    from mpitof import extras

    with extras.needs("export", "mpitof export --format tiff"):
        import tifffile
    tifffile.imwrite(path, image, photometric="minisblack", metadata={"unit": "m", "quantity": "range" if quantity == "range" else "depth"})


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex columns of a PLY written by :func:`write_ply` (binary little-endian or ASCII).

    Raises
    ------
    StorageError
        If the file is not such a PLY.
    """
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise StorageError(f"{path}: not a PLY file")
    lines = data[:end].decode("ascii").splitlines()
    binary = "format binary_little_endian 1.0" in lines
    names, types = [], []
    for line in lines:
        if line.startswith("property "):
            _, ply, name = line.split()
            names.append(name)
            types.append("<u2" if ply == "ushort" else "<f4")
    count = int(next(line.split()[2] for line in lines if line.startswith("element vertex")))
    body = data[end + len(b"end_header\n") :]
    if binary:
        record = np.frombuffer(body, dtype=list(zip(names, types, strict=True)), count=count)
        return {n: record[n].copy() for n in names}
    table = np.loadtxt(body.decode("ascii").splitlines(), ndmin=2).reshape(count, len(names))
    return {n: table[:, i] for i, n in enumerate(names)}


def plane_rms(points: np.ndarray) -> float:
    """Rms distance, metres, of (P, 3) points to their least-squares plane (total least squares)."""
    p = np.asarray(points, dtype=np.float64)
    centred = p - p.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    return float(np.sqrt(np.mean((centred @ normal) ** 2)))

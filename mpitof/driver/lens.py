"""Lens intrinsics: a pinhole with radial distortion, and the ray of each pixel.

A point ``(X, Y, Z)`` in the camera frame (Z along the optical axis, X to the right
along the rows, Y down the columns) is imaged at the normalised coordinates
``x = X / Z``, ``y = Y / Z``, distorted radially,

.. math::

    x_d = x\\,(1 + k_1 r^2 + k_2 r^4 + k_3 r^6), \\quad r^2 = x^2 + y^2,

and lands on the sensor at ``u = f_x x_d + c_x``, ``v = f_y y_d + c_y`` (pixels;
the centre of pixel column ``u`` is at ``u``, of row ``v`` at ``v``).  This is the
Brown-Conrady radial model of OpenCV and of the Kinect and RealSense SDKs without
their tangential terms.  The intrinsics are in *sensor* coordinates: a readout
window's pixel ``(i, j)`` is sensor pixel ``(x0 + i, y0 + j)``.

A time-of-flight camera measures the range ``r`` along each pixel's ray; its point
is ``r * d`` with ``d`` the ray's unit direction, found by inverting the distortion
(:meth:`Lens.undistort`, fixed-point iteration as OpenCV's ``undistortPoints``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mpitof.errors import ConfigError

__all__ = ["Lens", "default_lens", "parse_lens"]

#: Horizontal field of view of the emulated board's lens, degrees.
DEFAULT_FIELD_OF_VIEW_DEG = 60.0
#: Radial distortion of the emulated board's lens (a mild barrel, as of a small M12 lens).
DEFAULT_K1 = -0.12
DEFAULT_K2 = 0.02

#: Fixed-point iterations of :meth:`Lens.undistort`.
UNDISTORT_ITERATIONS = 20


class Lens(BaseModel):
    """Pinhole intrinsics plus radial distortion, in sensor pixels."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fx: float = Field(gt=0, le=1e6)
    """Focal length along the rows, pixels."""
    fy: float = Field(gt=0, le=1e6)
    """Focal length along the columns, pixels."""
    cx: float = Field(ge=-1e6, le=1e6)
    """Principal point, column (sensor pixels, pixel centres at integers)."""
    cy: float = Field(ge=-1e6, le=1e6)
    """Principal point, row (sensor pixels)."""
    k1: float = Field(default=0.0, ge=-10, le=10)
    """First radial distortion coefficient (of ``r^2``)."""
    k2: float = Field(default=0.0, ge=-10, le=10)
    """Second radial distortion coefficient (of ``r^4``)."""
    k3: float = Field(default=0.0, ge=-10, le=10)
    """Third radial distortion coefficient (of ``r^6``)."""

    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised coordinates of the undistorted ``(x, y)``."""
        r2 = x * x + y * y
        factor = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        return x * factor, y * factor

    def undistort(self, xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates of the distorted ``(xd, yd)``.

        Fixed-point iteration ``x <- xd / (1 + k1 r^2 + ...)`` from ``x = xd``; it
        converges for the mild distortion of a camera lens (``|k1| r^2`` well
        below 1), to well below a micro-radian after :data:`UNDISTORT_ITERATIONS`.
        """
        x = np.array(xd, dtype=np.float64, copy=True)
        y = np.array(yd, dtype=np.float64, copy=True)
        if self.k1 == 0.0 and self.k2 == 0.0 and self.k3 == 0.0:
            return x, y
        for _ in range(UNDISTORT_ITERATIONS):
            r2 = x * x + y * y
            factor = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
            x = xd / factor
            y = yd / factor
        return x, y

    def normalised(
        self, width: int, height: int, origin: tuple[int, int] = (0, 0)
    ) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates ``(x, y)`` of a block of pixels.

        Parameters
        ----------
        width, height : int
            Size of the block, pixels.
        origin : (int, int)
            Sensor column and row of its first pixel (a readout window's ``x0, y0``).

        Returns
        -------
        x, y : (height, width) float64 ndarray
        """
        u = np.arange(width, dtype=np.float64) + origin[0]
        v = np.arange(height, dtype=np.float64) + origin[1]
        uu, vv = np.meshgrid(u, v)
        return self.undistort((uu - self.cx) / self.fx, (vv - self.cy) / self.fy)

    def rays(self, width: int, height: int, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
        """(height, width, 3) unit direction of each pixel's ray (see :meth:`normalised`)."""
        x, y = self.normalised(width, height, origin)
        norm = np.sqrt(1.0 + x * x + y * y)
        return np.stack([x / norm, y / norm, 1.0 / norm], axis=-1)

    def range_per_depth(self, width: int, height: int, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
        """(height, width) range along each pixel's ray to a plane at unit distance (>= 1)."""
        x, y = self.normalised(width, height, origin)
        scale: np.ndarray = np.sqrt(1.0 + x * x + y * y)
        return scale

    def points(self, range_m: np.ndarray, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
        """(..., H, W, 3) camera-frame XYZ, metres, of ranges ``(..., H, W)`` along the rays."""
        range_m = np.asarray(range_m, dtype=np.float64)
        height, width = range_m.shape[-2:]
        xyz: np.ndarray = range_m[..., None] * self.rays(width, height, origin)
        return xyz

    def to_json(self) -> dict[str, float]:
        """The intrinsics as a JSON object (the form files and configs record)."""
        return {k: float(v) for k, v in self.model_dump().items()}

    def __str__(self) -> str:
        return (
            f"fx {self.fx:.2f} fy {self.fy:.2f} cx {self.cx:.2f} cy {self.cy:.2f} px, "
            f"k1 {self.k1:g} k2 {self.k2:g} k3 {self.k3:g}"
        )


def default_lens(width: int, height: int) -> Lens:
    """The emulated board's lens for a ``width`` x ``height`` sensor.

    A 60 degree horizontal field of view with square pixels, the principal point at
    the sensor's centre and a mild barrel distortion (:data:`DEFAULT_K1`,
    :data:`DEFAULT_K2`): on the 160 x 120 sensor fx = fy = 138.6 px, and a plane
    is about 20 % further along the corner rays than along the axis.
    """
    f = (width / 2.0) / math.tan(math.radians(DEFAULT_FIELD_OF_VIEW_DEG) / 2.0)
    return Lens(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, k1=DEFAULT_K1, k2=DEFAULT_K2)


_FIELDS = ("fx", "fy", "cx", "cy", "k1", "k2", "k3")


def parse_lens(value: Any, *, name: str = "lens") -> Lens:
    """A :class:`Lens` from text ``"fx,fy,cx,cy[,k1[,k2[,k3]]]"``, a mapping or a Lens.

    Raises
    ------
    ConfigError
        If the value has too few or too many numbers, a number is not one, or a
        field is out of range; the message names ``name``.
    """
    if isinstance(value, Lens):
        return value
    form = "give fx,fy,cx,cy[,k1[,k2[,k3]]] in pixels (e.g. 138.6,138.6,79.5,59.5,-0.12,0.02)"
    if isinstance(value, str):
        parts = [p.strip() for p in value.split(",")]
        if not 4 <= len(parts) <= 7:
            raise ConfigError(f"{name} {value!r}: {len(parts)} number{'s' if len(parts) != 1 else ''}; {form}")
        try:
            numbers = [float(p) for p in parts]
        except ValueError:
            raise ConfigError(f"{name} {value!r}: not all numbers; {form}") from None
        if not all(math.isfinite(v) for v in numbers):
            raise ConfigError(f"{name} {value!r}: numbers must be finite; {form}")
        value = dict(zip(_FIELDS, numbers, strict=False))
    if not isinstance(value, dict):
        raise ConfigError(f"{name}: expected text or a table, got {type(value).__name__}; {form}")
    try:
        return Lens.model_validate(value)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "lens"
        raise ConfigError(f"{name}: {where}: {first['msg']}; {form}") from None

"""Layered scenes for the emulated camera, loaded from ``configs/scenes/*.toml``.

A scene is a stack of flat layers facing the camera, front to back.  Each layer
returns a fraction of the light that reaches it (``reflectance``, which may vary
over the layer: the paper's wall carries dark "MIT" lettering; a retro-reflective
layer returns ``retroreflective_gain`` times more) and passes a fraction on
(``transmittance``; 0 for an opaque wall).  A layer may cover only part of the
field of view (the paper's second sheet covers the left half).

A scene file looks like::

    name = "flat"
    description = "One opaque wall"
    ambient = 0.05

    [parameters]            # short override names -> dotted paths into the scene
    distance_m = "layers.0.depth_m"

    [[layers]]
    name = "wall"
    depth_m = 2.0
    reflectance = 0.8
    transmittance = 0.0
    coverage = "full"       # or "left_half", ..., or { x_min = 0.0, x_max = 0.5 };
                            # add partial_pixels = true for mixed pixels on its border

    [layers.text]           # optional dark lettering on this layer
    text = "MIT"
    reflectance = 0.4

Any field can be overridden at load time, for instance from the query of an
``emulator://flat?distance_m=2.5`` URL: see :meth:`Scene.load`.
"""

from __future__ import annotations

import copy
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

import mpitof
from mpitof.constants import SENSOR_HEIGHT, SENSOR_WIDTH, SPEED_OF_LIGHT_M_S
from mpitof.emulator.overrides import describe, set_path
from mpitof.emulator.sensor_settings import SensorSettings
from mpitof.emulator.textmap import SUPPORTED_CHARACTERS, text_mask
from mpitof.errors import ConfigError

#: Named coverage regions and the rectangle (x_min, x_max, y_min, y_max) each stands for.
NAMED_REGIONS: dict[str, tuple[float, float, float, float]] = {
    "full": (0.0, 1.0, 0.0, 1.0),
    "left_half": (0.0, 0.5, 0.0, 1.0),
    "right_half": (0.5, 1.0, 0.0, 1.0),
    "top_half": (0.0, 1.0, 0.0, 0.5),
    "bottom_half": (0.0, 1.0, 0.5, 1.0),
}

_SCENE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


class Region(BaseModel):
    """A rectangle in normalised image coordinates (0 = left/top edge, 1 = right/bottom).

    A pixel belongs to the region when its centre ``((x + 0.5) / W, (y + 0.5) / H)``
    lies in ``[x_min, x_max) x [y_min, y_max)``.  With ``partial_pixels`` a pixel
    on the border sees the layer over the part of its area the rectangle covers
    instead: a *mixed pixel*, whose one return is split between this layer and
    what lies behind it, as at every depth edge of a real scene.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    x_min: float = Field(default=0.0, ge=0.0, le=1.0)
    """Left edge, fraction of the image width."""
    x_max: float = Field(default=1.0, ge=0.0, le=1.0)
    """Right edge, fraction of the image width."""
    y_min: float = Field(default=0.0, ge=0.0, le=1.0)
    """Top edge, fraction of the image height."""
    y_max: float = Field(default=1.0, ge=0.0, le=1.0)
    """Bottom edge, fraction of the image height."""
    partial_pixels: bool = False
    """Border pixels are covered by the fraction of their area inside the rectangle
    (mixed pixels) instead of all or nothing by their centre."""

    @model_validator(mode="after")
    def _check_order(self) -> Region:
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError(
                "region needs x_min < x_max and y_min < y_max "
                f"(got x {self.x_min}..{self.x_max}, y {self.y_min}..{self.y_max})"
            )
        return self

    def mask(self, height: int, width: int) -> np.ndarray:
        """(height, width) bool ndarray, True for the pixels inside the region."""
        xs = (np.arange(width) + 0.5) / width
        ys = (np.arange(height) + 0.5) / height
        col = (xs >= self.x_min) & (xs < self.x_max)
        row = (ys >= self.y_min) & (ys < self.y_max)
        return row[:, None] & col[None, :]

    def coverage(self, height: int, width: int) -> np.ndarray:
        """(height, width) float64 ndarray: the fraction of each pixel the layer covers.

        0 or 1 by the pixel's centre (:meth:`mask`), unless ``partial_pixels``: then
        the area of the pixel inside the rectangle, in [0, 1].
        """
        if not self.partial_pixels:
            return self.mask(height, width).astype(np.float64)
        col = _overlap(width, self.x_min, self.x_max)
        row = _overlap(height, self.y_min, self.y_max)
        return row[:, None] * col[None, :]


def _overlap(n: int, lo: float, hi: float) -> np.ndarray:
    """The length of ``[i, i + 1) & [lo * n, hi * n)`` for each of the n pixels ``i``."""
    edges = np.arange(n + 1, dtype=np.float64)
    return np.clip(np.minimum(edges[1:], hi * n) - np.maximum(edges[:-1], lo * n), 0.0, 1.0)


class TextPattern(BaseModel):
    """Lettering printed on a layer, drawn with the built-in 5x7 block font."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    text: str = Field(min_length=1, max_length=32)
    """The characters to draw (letters, digits, space, ``-`` and ``.``)."""
    reflectance: float = Field(ge=0.0, le=1.0)
    """Reflectance of the layer inside the glyphs (the ink), fraction."""
    text_height: float = Field(default=0.45, gt=0.0, le=1.0)
    """Glyph height, fraction of the image height."""
    center_x: float = Field(default=0.5, ge=0.0, le=1.0)
    """Horizontal centre of the text, fraction of the image width."""
    center_y: float = Field(default=0.5, ge=0.0, le=1.0)
    """Vertical centre of the text, fraction of the image height."""

    @model_validator(mode="after")
    def _check_characters(self) -> TextPattern:
        missing = sorted({c for c in self.text.upper() if c not in SUPPORTED_CHARACTERS})
        if missing:
            raise ValueError(
                f"the block font cannot draw {''.join(missing)!r}; "
                f"supported characters are {SUPPORTED_CHARACTERS!r}"
            )
        return self


class Layer(BaseModel):
    """One flat layer of the scene, perpendicular to the optical axis."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(default="", max_length=64)
    """Label of the layer, for messages and plots."""
    depth_m: float = Field(gt=0.0, le=1000.0)
    """Distance from the camera, metres (at the board's power-on, if it moves)."""
    velocity_m_s: float = Field(default=0.0, ge=-10.0, le=10.0)
    """Speed along the line of sight, metres per second (positive: away from the
    camera).  A moving layer is at ``depth_m + velocity_m_s * t`` at board time
    ``t`` (the middle of each exposure), so a sweep sees it move from frame to
    frame; its place among the layers (what it hides) stays that of power-on."""
    reflectance: float = Field(ge=0.0, le=1.0)
    """Fraction of the incident light returned to the camera."""
    transmittance: float = Field(default=0.0, ge=0.0, le=1.0)
    """Fraction of the incident light passed on to the layers behind; 0 is opaque."""
    coverage: Literal["full", "left_half", "right_half", "top_half", "bottom_half"] | Region = (
        "full"
    )
    """The part of the field the layer covers: a named region or a :class:`Region`."""
    text: TextPattern | None = None
    """Optional lettering whose ink changes the reflectance inside the glyphs."""
    retroreflective_gain: float = Field(default=1.0, ge=1.0, le=100.0)
    """How many times brighter than a white diffuse surface of the same reflectance
    the layer returns the light, 1..100: a retro-reflector (road-sign sheeting, a
    cat's eye) sends the light back towards its source, and the camera sits beside
    its lasers, so its return ``reflectance * retroreflective_gain`` exceeds 1.
    1 (default) is a diffuse (Lambertian) layer."""
    interreflection: float = Field(default=0.0, ge=0.0, le=1.0)
    """Light that reaches the camera from this layer after bouncing off the scene
    around it (a concave corner's walls), as a fraction of the direct return.  It
    arrives as a continuous spread of longer paths, not as one more depth."""
    interreflection_length_m: float = Field(default=0.0, ge=0.0, le=100.0)
    """Mean extra path of the interreflected light, metres: its density over the
    extra path s is ``exp(-s / L) / L``."""

    @model_validator(mode="after")
    def _check_energy(self) -> Layer:
        brightest = max(self.reflectance, self.text.reflectance if self.text else 0.0)
        if brightest + self.transmittance > 1.0 + 1e-12:
            raise ValueError(
                f"reflectance ({brightest}) + transmittance ({self.transmittance}) "
                "must not exceed 1"
            )
        return self

    def region(self) -> Region:
        """The covered rectangle as a :class:`Region`."""
        if isinstance(self.coverage, Region):
            return self.coverage
        x_min, x_max, y_min, y_max = NAMED_REGIONS[self.coverage]
        return Region(x_min=x_min, x_max=x_max, y_min=y_min, y_max=y_max)

    def reflectance_map(self, height: int, width: int) -> np.ndarray:
        """(height, width) float64 ndarray of the layer's reflectance (text included),
        times its ``retroreflective_gain``."""
        refl = np.full((height, width), self.reflectance, dtype=np.float64)
        if self.text is not None:
            ink = text_mask(
                self.text.text,
                height=height,
                width=width,
                center_x=self.text.center_x,
                center_y=self.text.center_y,
                text_height=self.text.text_height,
            )
            refl[ink] = self.text.reflectance
        if self.retroreflective_gain != 1.0:
            refl *= self.retroreflective_gain
        return refl


class Scene(BaseModel):
    """A layered scene: what the emulated camera looks at.

    Notes
    -----
    With the layers sorted by depth, the return of layer ``k`` at pixel ``(y, x)`` is

    .. math::

        \\Gamma_k(y, x) = R_k(y, x) \\prod_{j < k,\\ (y, x) \\in A_j} T_j^2

    where ``R_k`` is its reflectance map, ``T_j`` the transmittance of a layer in
    front and ``A_j`` the region it covers (the light crosses it twice).  Outside
    ``A_k`` the return is 0.  With ``falloff = "inverse_square"`` each return is also
    scaled by ``(reference_distance_m / depth_m)**2``.  Layers at equal depth keep
    their file order, the first one counted as in front.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1, max_length=64)
    """Short name of the scene (the file stem by convention)."""
    description: str = ""
    """One or two sentences on what the scene is for."""
    width: int = Field(default=SENSOR_WIDTH, ge=1, le=SENSOR_WIDTH)
    """Sensor width, pixels (at most the PMD19k-2's; smaller for quick tests)."""
    height: int = Field(default=SENSOR_HEIGHT, ge=1, le=SENSOR_HEIGHT)
    """Sensor height, pixels (at most the PMD19k-2's)."""
    ambient: float = Field(default=0.05, ge=0.0, le=100.0)
    """Ambient (unmodulated) light, in units of the DC level a return of Gamma = 1 gives."""
    geometry: Literal["layered", "perspective"] = "layered"
    """How a layer's distance reaches the pixels.  ``"layered"`` (default): every pixel
    sees a layer at its ``depth_m``, one range per layer, as the paper's figures show
    it.  ``"perspective"``: a layer is a plane at distance ``depth_m`` along the
    optical axis, and each pixel sees it at the range along its own ray, through the
    board's lens (:class:`~mpitof.driver.lens.Lens`), growing towards the corners."""
    falloff: Literal["none", "inverse_square"] = "none"
    """Whether returns fall off with the square of the distance."""
    reference_distance_m: float = Field(default=1.0, gt=0.0, le=1000.0)
    """Distance, metres, at which the inverse-square falloff factor is 1."""
    layers: list[Layer] = Field(min_length=1, max_length=16)
    """The layers, in any order (they are sorted by depth)."""
    parameters: dict[str, str] = Field(default_factory=dict)
    """Short override names mapped to dotted field paths (``distance_m = "layers.0.depth_m"``)."""
    sensor: SensorSettings | None = None
    """Sensor settings for this scene; ``None`` keeps the sensor defaults."""

    # -- loading ----------------------------------------------------------------

    @staticmethod
    def scene_directory() -> Path:
        """Directory holding the shipped ``<name>.toml`` scene files."""
        packaged = Path(mpitof.__file__).parent / "data" / "scenes"
        if packaged.is_dir():
            return packaged
        return Path(mpitof.__file__).parents[1] / "configs" / "scenes"

    @classmethod
    def available(cls) -> list[str]:
        """Names of the shipped scenes, sorted."""
        directory = cls.scene_directory()
        if not directory.is_dir():
            return []
        return sorted(p.stem for p in directory.glob("*.toml"))

    @classmethod
    def load(cls, name_or_path: str | Path, overrides: dict[str, str] | None = None) -> Scene:
        """Load a scene by name or from a TOML file, applying optional overrides.

        Parameters
        ----------
        name_or_path : str or Path
            A bare name such as ``"paper"`` is looked up as ``<name>.toml`` in
            :meth:`scene_directory`; a :class:`~pathlib.Path`, or a string holding a
            path separator or ending in ``.toml``, is read as that file.
        overrides : dict of str to str, optional
            Field values given as text, as they arrive in a URL query.  A key is
            either a short name from the scene's ``[parameters]`` table (the flat
            scene offers ``distance_m``) or a dotted path into the scene such as
            ``ambient``, ``layers.0.depth_m`` or ``sensor.gain_e_per_count``.  Values
            are converted and range-checked like the file's own.

        Returns
        -------
        Scene

        Raises
        ------
        ConfigError
            If the name is unknown (the message lists the available scenes), the file
            cannot be read, its TOML is malformed (the message gives the line), a
            field is unknown, missing or out of range (the message names the file
            and the field), or an override key is unknown.
        """
        path = cls._resolve(name_or_path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read scene file: {exc.strerror or exc}") from exc
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
        return cls.from_dict(data, source=str(path), overrides=overrides)

    @classmethod
    def from_dict(
        cls,
        data: dict[str, Any],
        *,
        source: str = "<scene>",
        overrides: dict[str, str] | None = None,
    ) -> Scene:
        """Build a scene from parsed TOML data (see :meth:`load` for ``overrides``).

        Raises
        ------
        ConfigError
            If a field is unknown, missing or out of range, or an override key is
            unknown; the message starts with ``source``.
        """
        data = copy.deepcopy(data)
        override_paths: dict[tuple[str, ...], str] = {}
        if overrides:
            aliases = data.get("parameters", {})
            if not isinstance(aliases, dict):
                aliases = {}
            for key, value in overrides.items():
                target = aliases.get(key, key)
                if not isinstance(target, str):
                    raise ConfigError(f"{source}: parameters.{key} must be a dotted path string")
                dotted = tuple(target.split("."))
                set_path(data, dotted, value, key=key, source=source, aliases=aliases, fields=cls.model_fields)
                override_paths[dotted] = key
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(describe(exc, source, override_paths, data)) from exc

    @staticmethod
    def _resolve(name_or_path: str | Path) -> Path:
        if isinstance(name_or_path, Path):
            return name_or_path
        text = str(name_or_path)
        if "/" in text or "\\" in text or text.endswith(".toml"):
            return Path(text)
        available = Scene.available()
        if not _SCENE_NAME.match(text) or text not in available:
            raise ConfigError(
                f"unknown scene {text!r}; available scenes: {', '.join(available) or '(none)'}"
                f" (in {Scene.scene_directory()})"
            )
        return Scene.scene_directory() / f"{text}.toml"

    # -- geometry ----------------------------------------------------------------

    def layer_spread(self, frequency_hz: np.ndarray) -> np.ndarray | None:
        """(K, F) complex128 factor of each layer's return at each frequency, in the
        depth order of :meth:`layer_returns`, or None when no layer interreflects.

        A layer at depth d returns ``Gamma (exp(j w d) + beta * integral of
        exp(-s/L)/L exp(j w (d + s)) ds)`` with ``w = 4 pi f / c``: the direct path
        times ``1 + beta / (1 - j w L)`` (``beta``: ``interreflection``, ``L``:
        ``interreflection_length_m``).
        """
        order = sorted(range(len(self.layers)), key=lambda i: self.layers[i].depth_m)
        beta = np.array([self.layers[i].interreflection for i in order], dtype=np.float64)
        if not beta.any():
            return None
        length = np.array([self.layers[i].interreflection_length_m for i in order], dtype=np.float64)
        w = (4.0 * np.pi / SPEED_OF_LIGHT_M_S) * np.atleast_1d(np.asarray(frequency_hz, dtype=np.float64))
        return 1.0 + beta[:, None] / (1.0 - 1j * np.outer(length, w))

    def layer_velocities(self) -> np.ndarray:
        """(K,) float64 ndarray: each layer's speed, m/s, in the depth order of
        :meth:`layer_returns`."""
        order = sorted(range(len(self.layers)), key=lambda i: self.layers[i].depth_m)
        return np.array([self.layers[i].velocity_m_s for i in order], dtype=np.float64)

    def layer_returns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-layer return amplitudes, layers sorted by depth.

        Returns
        -------
        depth_m : (K,) float64 ndarray
            Layer depths, ascending.
        gamma : (K, height, width) float64 ndarray
            Return amplitude ``Gamma_k(y, x)`` of each layer (see Notes of
            :class:`Scene`); 0 where the layer does not cover the pixel.
        covered : (K, height, width) bool ndarray
            True where the layer covers the pixel, or part of it.
        """
        order = sorted(range(len(self.layers)), key=lambda i: self.layers[i].depth_m)
        k_count = len(order)
        depth = np.empty(k_count, dtype=np.float64)
        gamma = np.zeros((k_count, self.height, self.width), dtype=np.float64)
        covered = np.zeros((k_count, self.height, self.width), dtype=bool)
        round_trip = np.ones((self.height, self.width), dtype=np.float64)
        for k, index in enumerate(order):
            layer = self.layers[index]
            depth[k] = layer.depth_m
            # alpha: the fraction of each pixel the layer covers (0 or 1 but at the
            # border of a region with partial_pixels).  The uncovered part passes
            # all the light, the covered part the layer's transmittance.
            alpha = layer.region().coverage(self.height, self.width)
            covered[k] = alpha > 0
            refl = layer.reflectance_map(self.height, self.width)
            if self.falloff == "inverse_square":
                refl = refl * (self.reference_distance_m / layer.depth_m) ** 2
            gamma[k] = alpha * (refl * round_trip)
            round_trip = round_trip * ((1.0 - alpha) + alpha * layer.transmittance**2)
        return depth, gamma, covered

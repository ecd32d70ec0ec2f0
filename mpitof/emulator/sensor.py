"""Sensor physics of the emulated camera: a scene in, 16-bit ADC counts out.

:class:`SensorModel` renders one raw frame, the four correlation buckets of one
modulation frequency, from a :class:`~mpitof.emulator.scene.Scene`.  The output
depends only on the scene, the settings, the seed and the request, so a
retransmitted or re-triggered frame is bit-identical.

Notes
-----
For pixel ``(y, x)``, frequency ``f`` and bucket ``q = 0..3`` the mean number of
photo-electrons is

.. math::

    \\lambda_q = r\\,t\\,\\Bigl[\\sum_k \\Gamma_k + b
        + \\frac{s_0^2}{2} \\sum_k \\Gamma_k\\, c(f)
          \\cos\\bigl(q\\tfrac{\\pi}{2} + \\tfrac{4\\pi f d_k}{c_0} + \\phi_{sys}(f)\\bigr)\\Bigr]

with ``r = signal_rate_e_per_s``, ``t`` the integration time, ``b`` the scene's
ambient level, ``s0 = modulation_depth`` and ``h(f) = c(f) exp(j phi_sys(f))`` the
:class:`~mpitof.emulator.response.SystemResponse`.  The first two terms are the DC
level ``C0`` (each return brings its own unmodulated part, plus the ambient light).
The count is

.. math::

    m_q = \\operatorname{clip}_{[0, 65535]}
          \\operatorname{round}\\bigl(o + N_q / g + \\sigma_r \\xi_q\\bigr),
    \\qquad N_q \\sim \\operatorname{Poisson}(\\lambda_q),\\ \\xi_q \\sim \\mathcal N(0, 1)

with ``o = offset_counts``, ``g = gain_e_per_count`` and ``sigma_r =
read_noise_counts``.

**Correlation waveform.**  The cosine is the ideal sinusoid (the default).  With a
square :class:`~mpitof.emulator.waveform.CorrelationWaveform` each bucket also
samples the odd harmonics ``m``, ``c_m(f) cos(q m pi/2 + m psi_k)`` relative to the
cosine, which N-bucket sampling folds into ``z`` (:mod:`mpitof.emulator.waveform`).

**The phasor.**  The ``+ q pi/2`` sign makes the mean phasor in counts
``z = (m0 - m2) + j (m3 - m1) = kappa h(f) sum_k Gamma_k exp(+j 4 pi f d_k / c0)``,
with ``kappa = r t s0^2 / g`` (:meth:`SensorModel.phasor_scale`): the project's
phasor convention (paper eq. 4 and 8).  The derivation, and that of its noise
(:meth:`SensorModel.noise_sigma`), are in the Notes of :mod:`mpitof.emulator.render`.

**The real board.**  A :class:`~mpitof.emulator.fixed_pattern.FixedPattern` adds
each pixel's delay (and its drift with the board temperature), gain, offset and tap
mismatch (the formulas, and the tap leak they put in ``z``, are in its module
Notes); an :class:`~mpitof.emulator.adc.AdcCurve` bends the counts above
:data:`ADC_LINEAR_LIMIT_COUNTS` before rounding.  Without them (the defaults) every
frame is as described above, bit for bit.

**Defaults** and the reasons for them: :class:`~mpitof.emulator.sensor_settings.SensorSettings`.
"""

from __future__ import annotations

import numpy as np

from mpitof.constants import BUCKETS
from mpitof.driver.lens import Lens, default_lens
from mpitof.emulator.adc import ADC_LINEAR_LIMIT_COUNTS, ADC_MAX_COUNTS, AdcCurve
from mpitof.emulator.fixed_pattern import FixedPattern
from mpitof.emulator.render import SceneReturns, digitize, mean_electrons, phasor_noise_variance, scene_phasors
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor_settings import (
    SensorSettings,
    check_count,
    check_exposure,
    check_frequency,
    check_integration,
    check_request,
    check_temperature,
)
from mpitof.emulator.waveform import CorrelationWaveform
from mpitof.errors import SettingError

__all__ = ["ADC_LINEAR_LIMIT_COUNTS", "ADC_MAX_COUNTS", "SensorModel", "SensorSettings"]


class SensorModel:
    """Turns a scene into raw N-bucket frames of 16-bit counts.

    Parameters
    ----------
    scene : Scene or str
        The scene, or the name or path of a scene file (see
        :meth:`~mpitof.emulator.scene.Scene.load`).
    seed : int, optional
        Seed of the noise; with the request it fixes every frame bit for bit.
    response : SystemResponse, optional
        System response to apply (a property of the camera, not of the scene).
        Defaults to ``SystemResponse()`` (18.56 m cable offset, roll-off, PLL
        errors); the emulated board passes ``SystemResponse.for_board(serial)``.
        Pass ``SystemResponse.none()`` for an ideal camera.
    settings : SensorSettings, optional
        Photometric settings.  Defaults to the scene's ``sensor`` section, or else to
        ``SensorSettings()``.
    waveform : CorrelationWaveform, optional
        Shape of the correlation (a property of the board, like ``response``).
        Defaults to the ideal sinusoid of the module Notes; the emulated board's
        ``correlation=square`` passes ``CorrelationWaveform.for_board(serial,
        "square")``, whose harmonics every bucket samples
        (:mod:`mpitof.emulator.waveform`).
    fixed_pattern : FixedPattern, optional
        Per-pixel delay, gain, offset and tap mismatch and the delay's thermal
        drift (the board's, like ``response``); ``FixedPattern.none()`` by default.
        The real board passes ``FixedPattern.for_board(serial, height, width)``.
    adc : AdcCurve, optional
        Non-linearity of the ADC near full scale; None (default): linear.  The real
        board passes ``AdcCurve.for_board(serial)``.
    lens : Lens, optional
        The board's lens: the rays of a perspective scene, and what a 1.3 board
        reports; default :func:`~mpitof.driver.lens.default_lens` of the frame size.

    Attributes
    ----------
    width, height : int
        Frame size in pixels.
    scene : Scene
    response : SystemResponse
    settings : SensorSettings
    waveform : CorrelationWaveform
    fixed_pattern : FixedPattern
    adc : AdcCurve or None
    depth_m : (K,) float64 ndarray
        Layer depths, ascending.

    Raises
    ------
    SettingError
        If ``seed`` is negative or not an integer, or the fixed pattern's maps do
        not match the frame.
    ConfigError
        If ``scene`` names a scene file that cannot be loaded.
    """

    def __init__(
        self,
        scene: Scene | str,
        *,
        seed: int = 0,
        response: SystemResponse | None = None,
        settings: SensorSettings | None = None,
        waveform: CorrelationWaveform | None = None,
        fixed_pattern: FixedPattern | None = None,
        adc: AdcCurve | None = None,
        lens: Lens | None = None,
    ) -> None:
        if isinstance(scene, str):
            scene = Scene.load(scene)
        check_count("seed", seed)
        self.scene: Scene = scene
        self.seed = int(seed)
        self.response: SystemResponse = response or SystemResponse()
        self.settings: SensorSettings = settings or scene.sensor or SensorSettings()
        self.waveform: CorrelationWaveform = waveform or CorrelationWaveform()
        self.fixed_pattern: FixedPattern = fixed_pattern or FixedPattern.none()
        self.fixed_pattern.check_shape(scene.height, scene.width)
        self.adc: AdcCurve | None = None if adc is None or adc.linear else adc
        self.width = scene.width
        self.height = scene.height
        self.lens: Lens = lens or default_lens(scene.width, scene.height)
        self._returns = SceneReturns.of(scene, self.lens)
        self._windows: dict[tuple[int, int, int, int], tuple[SceneReturns, FixedPattern]] = {}
        self.depth_m = self._returns.depth_m
        self.velocity_m_s = self._returns.velocity_m_s

    def set_scene(self, scene: Scene) -> None:
        """Replace the scene the sensor sees, live: the next exposure renders it.

        The board's parts (response, waveform, fixed pattern, ADC) and the
        photometric settings stay as they are; only the layers and the ambient light
        change.  :meth:`mpitof.emulator.board.Board.set_scene_parameter` changes one
        parameter this way.

        Raises
        ------
        SettingError
            If the new scene's frame size differs from the sensor's.
        """
        if (scene.width, scene.height) != (self.width, self.height):
            raise SettingError(
                f"the new scene is {scene.width}x{scene.height} pixels, the sensor {self.width}x{self.height}; "
                "a live scene change keeps the frame size"
            )
        returns = SceneReturns.of(scene, self.lens)  # the board's lens, not the default one
        self.scene = scene
        self._returns = returns
        self._windows = {}
        self.depth_m = returns.depth_m
        self.velocity_m_s = returns.velocity_m_s

    # -- public API ----------------------------------------------------------------

    def render(
        self,
        frequency_hz: float,
        integration_time_us: float,
        *,
        frequency_index: int,
        exposure_number: int = 0,
        time_s: float = 0.0,
        phase_shift_rad: float = 0.0,
        n_buckets: int = BUCKETS,
        temperature_c: float | None = None,
        window: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """One raw frame: the N buckets at one modulation frequency.

        Parameters
        ----------
        frequency_hz : float
            Modulation frequency the board actually synthesized, Hz, in (0, 1e9].
        integration_time_us : float
            Integration time, microseconds, in [1, 1e6].
        frequency_index : int
            Index of the frequency in the sweep (>= 0); it seeds the noise.
        exposure_number : int, optional
            Count of earlier exposures at this request (>= 0); a re-triggered
            exposure passes a new number to get new noise.
        time_s : float, optional
            Board time of the middle of the exposure, seconds (>= 0): where the
            scene's moving layers are (``Layer.velocity_m_s``).
        phase_shift_rad : float, optional
            Delay of the illumination against the reference, as a phase of the
            fundamental (finite): it adds to every path's phase as a longer path
            would, ``m`` times to harmonic ``m``.  The board sets it in steps of
            its PLL's VCO (``docs/protocol.md``); 0 by default.
        n_buckets : int, optional
            Buckets per period, sampled at ``2 pi q / N`` (4 by default, the
            board's ``N``; see :mod:`mpitof.emulator.waveform`).
        temperature_c : float, optional
            Board temperature during the exposure, degrees C in [-60, 150]: the
            fixed pattern's delay drifts by ``alpha (T - 30)``.  None (default)
            is 30 C, no drift; without a fixed pattern it changes nothing.
        window : (int, int, int, int), optional
            Read out only the pixels ``x0 <= x < x1``, ``y0 <= y < y1`` (the
            board's readout window, protocol 1.2); None (default) or the whole
            sensor: every pixel.  Each pixel's mean (scene, fixed pattern, ADC) is
            the full frame's at that pixel; the noise is drawn afresh.

        Returns
        -------
        buckets : (N, height, width) uint16 ndarray
            Counts ``m_q``, saturating at 65535 (see module Notes); with a window
            ``(N, y1 - y0, x1 - x0)``.  The noise is drawn from
            ``default_rng([seed, frequency_index, exposure_number,
            round(integration_time_us * 1000)])``, with ``x0, x1, y0, y1``
            appended for a window smaller than the sensor.

        Raises
        ------
        SettingError
            If an argument is out of its range.
        """
        check_request(frequency_hz, integration_time_us, n_buckets, temperature_c)
        check_exposure(frequency_index, exposure_number, time_s, phase_shift_rad)
        cut = self._check_window(window)
        integration_us = float(integration_time_us)
        key = [self.seed, int(frequency_index), int(exposure_number), round(integration_us * 1000)]
        rng = np.random.default_rng(key if cut is None else key + list(cut))
        returns, pattern = self._parts(cut)
        mean = self._mean_electrons(
            float(frequency_hz),
            integration_us,
            int(n_buckets),
            time_s=float(time_s),
            phase_shift_rad=float(phase_shift_rad),
            temperature_c=None if temperature_c is None else float(temperature_c),
            returns=returns,
            pattern=pattern,
        )
        counts = digitize(rng, mean, self.settings, pattern, self.adc)
        height, width = self._shape(cut)
        return counts.astype(np.uint16).reshape(int(n_buckets), height, width)

    def expected_counts(
        self,
        frequency_hz: float,
        integration_time_us: float,
        *,
        n_buckets: int = BUCKETS,
        temperature_c: float | None = None,
        window: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """Noise-free mean of :meth:`render`.

        Parameters
        ----------
        frequency_hz : float
            Modulation frequency, Hz, in (0, 1e9].
        integration_time_us : float
            Integration time, microseconds, in [1, 1e6].
        n_buckets : int, optional
            Buckets per period, sampled at phase offsets ``2 pi q / N`` (default 4,
            what the board sends; other N serve the study of aliasing,
            :mod:`mpitof.emulator.waveform`).
        temperature_c : float, optional
            Board temperature, degrees C (None: 30 C), as in :meth:`render`.
        window : (int, int, int, int), optional
            ``(x0, x1, y0, y1)``: only those pixels, as in :meth:`render`.

        Returns
        -------
        counts : (N, height, width) float64 ndarray
            ``offset + lambda_q / gain``, with everything the board adds: the
            fixed pattern (its delay, gain, offset and tap mismatch) and the ADC
            curve, taken at the noise-free level (the curvature moves the mean of
            a noisy bucket by well under a count).  Before rounding and before
            saturation: a value above 65535 shows how far over range the request is.

        Raises
        ------
        SettingError
            If an argument is out of its range.
        """
        check_request(frequency_hz, integration_time_us, n_buckets, temperature_c)
        cut = self._check_window(window)
        returns, pattern = self._parts(cut)
        electrons = self._mean_electrons(
            float(frequency_hz), float(integration_time_us), int(n_buckets), temperature_c=temperature_c,
            returns=returns, pattern=pattern,
        )
        counts = self.settings.offset_counts + electrons / self.settings.gain_e_per_count
        pattern.apply_offsets(counts)
        if self.adc is not None:
            self.adc.compress(counts)
        return counts.reshape(-1, *self._shape(cut))

    def true_components(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of every pixel: the depth and return amplitude of each layer.

        Returns
        -------
        depth_m : (height, width, K) float64 ndarray
            Depth of layer ``k`` (sorted by depth), NaN where it does not cover;
            in a perspective scene, the range along the pixel's ray.
        amplitude : (height, width, K) float64 ndarray
            Return amplitude ``Gamma_k`` (dimensionless), 0 where it does not cover.
            In counts the phasor of component k is ``phasor_scale(t) * Gamma_k`` times
            ``h(f)``.  The fixed pattern's truth is :attr:`fixed_pattern`.
        """
        depth = np.where(self._returns.covered, self._returns.range_m(), np.nan)
        return np.moveaxis(depth, 0, -1).copy(), np.moveaxis(self._returns.gamma, 0, -1).copy()

    def phasor_scale(self, integration_time_us: float) -> float:
        """Counts of phasor magnitude per unit of ``Gamma`` (with ``h = 1``).

        Returns ``kappa = signal_rate * t * modulation_depth**2 / gain``.

        Raises
        ------
        SettingError
            If the integration time is outside [1, 1e6] us.
        """
        check_integration(integration_time_us)
        return self._phasor_scale(float(integration_time_us))

    def ideal_phasors(
        self,
        frequency_hz: np.ndarray,
        integration_time_us: float,
        *,
        with_response: bool = True,
        fixed_pattern: bool = False,
        temperature_c: float | None = None,
    ) -> np.ndarray:
        """Noise-free phasors ``(m0 - m2) + 1j (m3 - m1)`` of the sinusoidal model.

        Parameters
        ----------
        frequency_hz : (F,) float ndarray
            Modulation frequencies, Hz, each in (0, 1e9].
        integration_time_us : float
            Integration time, microseconds, in [1, 1e6].
        with_response : bool, optional
            Apply the system response ``h(f)`` (the raw camera's view, default) or
            not (the view after a perfect calibration).
        fixed_pattern : bool, optional
            Also apply each pixel's multiplicative fixed pattern,
            ``G_p (1 + tau_p)/2 exp(j 4 pi f delta_p(T) / c)`` (gain, tap scale
            and delay, :mod:`mpitof.emulator.fixed_pattern`).  False by default:
            the scene's phasors as a perfect per-pixel calibration sees them.
        temperature_c : float, optional
            Board temperature for the delay's drift (None: 30 C), with ``fixed_pattern``.

        Returns
        -------
        z : (height, width, F) complex128 ndarray
            ``kappa * h(f) * sum_k Gamma_k exp(+1j 4 pi f d_k / c)`` in counts
            (module Notes): the fundamental only.  The correlation's harmonics, the
            tap leak, the ADC curve and saturation are not modelled here;
            :meth:`expected_counts` has them all.

        Raises
        ------
        SettingError
            If an argument is out of its range or ``frequency_hz`` is not 1-D.
        """
        f = np.asarray(frequency_hz, dtype=np.float64)
        if f.ndim != 1:
            raise SettingError(f"frequency_hz must be a 1-D array, got shape {f.shape}")
        for value in f:
            check_frequency(value)
        check_integration(integration_time_us)
        check_temperature(temperature_c)
        z = scene_phasors(self._returns, f, self._phasor_scale(float(integration_time_us)))
        if with_response:
            z *= self.response.h(f)[None, :]
        pixel = self.fixed_pattern.phasor_gain(f, temperature_c) if fixed_pattern else None
        if pixel is not None:
            z *= pixel
        return z.reshape(self.height, self.width, f.size)

    def noise_sigma(self, frequency_hz: float, integration_time_us: float) -> np.ndarray:
        """Standard deviation of the real (and of the imaginary) part of the phasor noise.

        Parameters
        ----------
        frequency_hz : float
            Modulation frequency, Hz, in (0, 1e9].  The shot noise of a phasor
            component comes from the DC level only, so the result does not depend
            on it; it is taken for symmetry with the other methods.
        integration_time_us : float
            Integration time, microseconds, in [1, 1e6].

        Returns
        -------
        sigma : (height, width) float64 ndarray
            ``sqrt(2 r t (sum_k Gamma_k + b) / g^2 + 2 sigma_r^2 + 2/12)`` counts: shot,
            read and rounding noise (module Notes); valid below saturation and
            below the ADC's knee.  With a fixed pattern the shot term is scaled by
            the pixel's mean collection over its taps, ``G_p (1 + tau_p) / 2``.

        Raises
        ------
        SettingError
            If an argument is out of its range.
        """
        check_frequency(frequency_hz)
        check_integration(integration_time_us)
        variance = phasor_noise_variance(
            self._returns, self.settings, self.fixed_pattern, float(integration_time_us)
        )
        return np.sqrt(variance).reshape(self.height, self.width)

    def depth_at(self, time_s: float) -> np.ndarray:
        """(K,) float64 ndarray: the layers' depths at board time ``time_s``, metres."""
        return self._returns.depth_at(time_s)

    # -- private: act without checking ------------------------------------------------

    def _check_window(self, window: tuple[int, int, int, int] | None) -> tuple[int, int, int, int] | None:
        """The window as four ints, or None for the whole sensor (SettingError if outside it)."""
        if window is None:
            return None
        try:
            x0, x1, y0, y1 = (int(v) for v in window)
        except (TypeError, ValueError):
            raise SettingError(f"window must be (x0, x1, y0, y1), got {window!r}") from None
        if not (0 <= x0 < x1 <= self.width and 0 <= y0 < y1 <= self.height):
            raise SettingError(
                f"window x {x0}..{x1}, y {y0}..{y1} is not inside the {self.width}x{self.height} sensor"
            )
        if (x0, x1, y0, y1) == (0, self.width, 0, self.height):
            return None
        return (x0, x1, y0, y1)

    def _shape(self, cut: tuple[int, int, int, int] | None) -> tuple[int, int]:
        return (self.height, self.width) if cut is None else (cut[3] - cut[2], cut[1] - cut[0])

    def _parts(self, cut: tuple[int, int, int, int] | None) -> tuple[SceneReturns, FixedPattern]:
        """The scene's returns and the fixed pattern of the window's pixels (cached)."""
        if cut is None:
            return self._returns, self.fixed_pattern
        parts = self._windows.get(cut)
        if parts is None:
            if len(self._windows) >= 8:
                self._windows.clear()
            parts = self._windows[cut] = (self._returns.crop(cut), self.fixed_pattern.crop(cut))
        return parts

    def _phasor_scale(self, integration_time_us: float) -> float:
        s = self.settings
        return s.signal_rate_e_per_s * integration_time_us * 1e-6 * s.modulation_depth**2 / s.gain_e_per_count

    def _mean_electrons(
        self,
        frequency_hz: float,
        integration_time_us: float,
        n_buckets: int,
        *,
        returns: SceneReturns | None = None,
        pattern: FixedPattern | None = None,
        **where: float | None,
    ) -> np.ndarray:
        """(N, P) float64 mean photo-electrons of ``returns`` (default: every pixel);
        ``where``: time_s, phase_shift_rad, temperature_c."""
        return mean_electrons(
            self._returns if returns is None else returns,
            settings=self.settings,
            response=self.response,
            waveform=self.waveform,
            pattern=self.fixed_pattern if pattern is None else pattern,
            frequency_hz=frequency_hz,
            integration_time_us=integration_time_us,
            n_buckets=n_buckets,
            **where,  # type: ignore[arg-type]
        )

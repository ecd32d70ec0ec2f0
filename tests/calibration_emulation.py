"""A board with fixed-pattern errors, emulated on arrays for the calibration tests.

The emulator's sensor renders the flat target with the square correlation and the
board's system response; this module adds what a real board adds on top, with a
truth the tests compare against:

* a delay map: the target is cut into 4 x 4 tiles, each an opaque layer at its own
  depth (a pixel's delay is a longer path, so harmonic m moves m times as far);
* gain and offset non-uniformity and a gain 1 + eps of the second tap (buckets
  q >= N/2), applied to the counts;
* a delay drift with temperature, as the phase shift it is (``w alpha (T - T0)``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mpitof.calibration.phasestep import PhaseStepFrames, phase_shift_plan
from mpitof.constants import BASE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S
from mpitof.emulator.response import SystemResponse
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.emulator.waveform import CorrelationWaveform

SERIAL = "EMU-00000001"
OFFSET = 1000.0
TILES = 4


@dataclasses.dataclass
class FixedPattern:
    """The truth of the emulated board's fixed-pattern errors."""

    delay_m: np.ndarray  # (H, W), per tile
    gain: np.ndarray  # (H, W)
    offset: np.ndarray  # (H, W) counts
    tap_eps: np.ndarray  # (H, W)
    alpha_m_per_c: float = 0.0
    tap_on_offset: bool = False  # the second tap's gain also scales the offset


def fixed_pattern(width: int, height: int, *, seed: int = 0, delay_rms_m: float = 0.03,
                  gain_rms: float = 0.01, offset_rms: float = 20.0, eps_rms: float = 0.01,
                  alpha_m_per_c: float = 0.0) -> FixedPattern:
    rng = np.random.default_rng([seed, 77])
    tiles = rng.normal(0.0, delay_rms_m, size=(TILES, TILES))
    ys, xs = tile_of(height), tile_of(width)
    return FixedPattern(
        delay_m=tiles[ys][:, xs],
        gain=1.0 + rng.normal(0.0, gain_rms, size=(height, width)),
        offset=OFFSET + rng.normal(0.0, offset_rms, size=(height, width)),
        tap_eps=rng.normal(0.0, eps_rms, size=(height, width)),
        alpha_m_per_c=alpha_m_per_c,
    )


def tile_of(size: int) -> np.ndarray:
    """Tile of each pixel along an axis: the one its centre falls in (as Region decides)."""
    return np.floor((np.arange(size) + 0.5) * TILES / size).astype(np.int64)


def tiled_scene(width: int, height: int, distance_m: float, pattern: FixedPattern, reflectance: float = 0.6) -> Scene:
    """The flat wall, tile (i, j) at ``distance_m`` plus its delay."""
    layers = []
    for i in range(TILES):
        for j in range(TILES):
            y = int(np.flatnonzero(tile_of(height) == i)[0])
            x = int(np.flatnonzero(tile_of(width) == j)[0])
            layers.append(
                {
                    "name": f"tile{i}{j}",
                    "depth_m": distance_m + float(pattern.delay_m[y, x]),
                    "reflectance": reflectance,
                    "transmittance": 0.0,
                    "coverage": {"x_min": j / TILES, "x_max": (j + 1) / TILES, "y_min": i / TILES, "y_max": (i + 1) / TILES},
                }
            )
    return Scene.model_validate({"name": "tiles", "width": width, "height": height, "ambient": 0.05, "layers": layers})


def sensor(width: int, height: int, distance_m: float, pattern: FixedPattern | None, *, seed: int = 0,
           correlation: str = "square") -> SensorModel:
    if pattern is None:
        scene = Scene.load("flat", {"distance_m": str(distance_m), "width": str(width), "height": str(height)})
    else:
        scene = tiled_scene(width, height, distance_m, pattern)
    return SensorModel(
        scene,
        seed=seed,
        response=SystemResponse.for_board(SERIAL),
        waveform=CorrelationWaveform.for_board(SERIAL, correlation),
    )


def apply_pattern(raw: np.ndarray, pattern: FixedPattern | None) -> np.ndarray:
    """Counts of the board with the fixed pattern, from counts of the ideal one (..., N, H, W)."""
    if pattern is None:
        return raw
    n = raw.shape[-3]
    tap = np.ones((n,) + pattern.gain.shape)
    tap[n // 2:] += pattern.tap_eps
    signal = raw.astype(np.float64) - OFFSET
    if pattern.tap_on_offset:
        out = (pattern.gain * signal + pattern.offset) * tap
    else:
        out = pattern.offset + pattern.gain * signal * tap
    return np.clip(np.rint(out), 0, 65535).astype(np.uint16)


def phase_step_frames(model: SensorModel, indices, integration_time_us: float, pattern: FixedPattern | None,
                      *, phase_steps: int = 32, temperature=None, monitor: bool = True,
                      dark_frames: int = 8) -> PhaseStepFrames:
    """The phase-step sweep the capture procedure takes, rendered directly.

    ``temperature`` maps the frame number to its temperature (default 30 C).
    """
    raws, idx, hz, shifts, temps = [], [], [], [], []
    reference = int(max(indices))
    alpha = pattern.alpha_m_per_c if pattern is not None else 0.0
    exposure = 0

    def take(n: int, shift: float) -> None:
        nonlocal exposure
        f = n * BASE_FREQUENCY_HZ
        t = 30.0 if temperature is None else float(temperature(len(raws)))
        drift = 4 * math.pi * f / SPEED_OF_LIGHT_M_S * alpha * (t - 30.0)
        raw = model.render(f, integration_time_us, frequency_index=n, exposure_number=exposure,
                           phase_shift_rad=shift + drift)
        raws.append(apply_pattern(raw, pattern))
        exposure += 1
        idx.append(n)
        hz.append(f)
        shifts.append(shift)
        temps.append(t)

    for n in indices:
        per_period = 8 * max(1, round(1.0e9 / (n * BASE_FREQUENCY_HZ)))  # about 8 C at a 1 GHz VCO
        for step in phase_shift_plan(per_period, phase_steps):
            take(int(n), 2 * math.pi * int(step) / per_period)
        if monitor:
            take(reference, 0.0)
    dark = None
    if dark_frames:
        dark = np.stack([model.render(BASE_FREQUENCY_HZ, 1.0, frequency_index=1, exposure_number=10_000 + i)
                         for i in range(dark_frames)])
        dark = apply_pattern(dark, pattern)
    return PhaseStepFrames(
        raw=np.stack(raws),
        frequency_index=np.array(idx),
        frequency_hz=np.array(hz),
        phase_shift_rad=np.array(shifts),
        temperature_c=np.array(temps),
        integration_time_us=integration_time_us,
        dark=dark,
        metadata={"device": {"serial_number": SERIAL, "firmware_version": "1.1.0"}, "source": "emulator"},
    )


def true_coefficients(frequency_hz: np.ndarray, orders: np.ndarray, response: np.ndarray) -> np.ndarray:
    """(F, M) b_s(f) the calibration should find, in the frame of ``response`` (its h).

    The board's harmonic m carries ``c_m |h| rot^m`` (rot = h/|h|) and the fold
    conjugates the orders m = -1 (mod N): relative to the fundamental ``h`` that is
    ``rot^(s-1) c_m`` for s = +m and ``rot^(s-1) conj(c_m)`` for s = -m.  With the
    calibration's own h (which holds the mean delay of the pixels) the rotation is
    the calibration's.
    """
    wave = CorrelationWaveform.for_board(SERIAL, "square")
    c = wave.coefficients(frequency_hz)  # (F, M_all) for m = 1, 3, 5, ...
    m_all = wave.harmonics()
    rot = response / np.abs(response)
    out = np.zeros((frequency_hz.size, orders.size), dtype=np.complex128)
    for j, s in enumerate(orders):
        col = c[:, int(np.flatnonzero(m_all == abs(int(s)))[0])]
        out[:, j] = rot ** (int(s) - 1) * (col if s > 0 else np.conj(col))
    return out


class PhaseShiftCamera:
    """A camera with the phase-shift commands of protocol 1.1, over the emulator's sensor.

    It answers what the capture procedure asks of a camera (``set_frequency``,
    ``phase_steps_per_period`` for the frequency set last, ``set_phase_shift``,
    ``capture_frame``, ``device_metadata``), renders every frame with the sensor
    model at the shift it was told and the fixed pattern, and warms up by
    ``warming_c_per_frame`` per frame.  Like the board, it keeps a shift over a
    change of frequency, and refuses one beyond the new frequency's reach.
    """

    def __init__(self, model: SensorModel, pattern: FixedPattern | None, *, warming_c_per_frame: float = 0.0) -> None:
        self.model = model
        self.pattern = pattern
        self.warming = warming_c_per_frame
        self.index = 1
        self.steps = 0
        self.counter = 0
        self.shifts_set: list[int] = []

    @property
    def phase_steps_per_period(self) -> int:
        return 8 * max(1, round(1.0e9 / (self.index * BASE_FREQUENCY_HZ)))

    def set_frequency(self, index: int) -> float:
        # As on the board, the shift wanted holds at the new frequency: in its reach.
        before = self.index
        self.index = int(index)
        if self.steps >= self.phase_steps_per_period:
            self.index = before
            raise ValueError(f"phase shift {self.steps} steps is beyond the PLL's reach at n={index}")
        return self.index * BASE_FREQUENCY_HZ

    def set_phase_shift(self, steps: int) -> None:
        if not 0 <= steps < self.phase_steps_per_period:
            raise ValueError(f"phase step {steps} outside 0..{self.phase_steps_per_period - 1}")
        self.steps = int(steps)
        self.shifts_set.append(self.steps)

    def device_metadata(self) -> dict:
        return {"serial_number": SERIAL, "firmware_version": "1.1.0", "source": "emulator"}

    def capture_frame(self, index: int, integration_time_us: float | None = None):
        from mpitof.driver.models import Frame

        if index != self.index:
            self.set_frequency(index)
        us = 47_000.0 if integration_time_us is None else float(integration_time_us)
        f = self.index * BASE_FREQUENCY_HZ
        temperature = 30.0 + self.warming * self.counter
        alpha = self.pattern.alpha_m_per_c if self.pattern is not None else 0.0
        shift = 2 * math.pi * self.steps / self.phase_steps_per_period
        shift += 4 * math.pi * f / SPEED_OF_LIGHT_M_S * alpha * (temperature - 30.0)
        raw = self.model.render(f, us, frequency_index=self.index, exposure_number=self.counter, phase_shift_rad=shift)
        self.counter += 1
        fields = {
            "buckets": apply_pattern(raw[None], self.pattern)[0],
            "frequency_index": self.index,
            "frequency_hz": f,
            "integration_time_us": us,
            "frame_counter": self.counter,
            "timestamp_s": 0.05 * self.counter,
            "temperature_c": temperature,
        }
        if "phase_shift_rad" in {field.name for field in dataclasses.fields(Frame)}:
            # Protocol 1.1 frames carry the shift they were taken at.
            fields["phase_shift_steps"] = self.steps
            fields["phase_shift_rad"] = 2 * math.pi * self.steps / self.phase_steps_per_period
        return Frame(**fields)

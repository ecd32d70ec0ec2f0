"""Auto-exposure: a short pre-exposure chooses the integration time of a sweep.

:func:`auto_exposure` takes a few frames that are not part of the sweep and sets
the integration time so that the brightest buckets of the scene stay below full
scale: the ``percentile`` (99.9th by default) of every pixel's brightest bucket is
at most ``target_fraction`` (80 %) of the ADC's full scale, ``2**adc_bits - 1``,
at *every* frequency of the plan.  :func:`saturated_frames` checks a sweep for
that afterwards.

Notes
-----
**The model.**  A bucket is ``o + t L``: the pixel's dark offset ``o`` plus the
integration time ``t`` times its light per microsecond ``L``.  A frame at the
board's shortest time ``t0`` and one at a probe time ``t1`` give both, bucket by
bucket: ``L = (B1 - B0) / (t1 - t0)``, ``o = B0 - t0 L``.

**Every frequency from one.**  Which bucket is brightest, and by how much, depends
on where the pixel's phase falls between the buckets, so it changes from frequency
to frequency (on the emulated paper scene the brightest raw frame is at n = 2; on
the flat wall at n = 7; the brightest is 6 to 22 % above n = 1).  The probe
therefore reads, per pixel, the level ``DC`` (the mean of the N buckets) and the
modulation amplitude ``A = 2 |sum_q B_q exp(-2 pi j q / N)| / N`` at the plan's
lowest frequency (where the contrast is highest: the board's response rolls off
with frequency), and bounds the brightest bucket that pixel can give at any phase
by ``DC + PEAK_FACTOR * A``.  For a sinusoidal correlation the bound is
``DC + A``; the board's square-wave drive makes the correlation a triangle whose
peak is ``pi^2/8`` of its fundamental, while N-bucket sampling folds the odd
harmonics (at most ``pi^2/8 - 1`` of the fundamental in all) into the measured
amplitude, so ``PEAK_FACTOR = (pi^2/8) / (2 - pi^2/8) = 1.61``.  On the emulated
real board the brightest bucket of any frequency reaches at most ``DC + 1.44 A``
(the moving scene; 1.29 to 1.39 on the others), so the chosen time leaves the
brightest frame of a sweep at 72 to 80 % of full scale.

**The choice.**  Each pixel reaches the target at ``t_p = (target - o) / (DC +
PEAK_FACTOR A)``; the integration time is the ``100 - percentile`` percentile of
``t_p`` (so that ``percentile`` % of the pixels stay at or below the target),
clamped to the board's range.

**The pre-exposures.**  The dark frame (at the shortest time) and a probe at
1/8 of the paper's 47 ms; a probe whose brightest buckets reach the target (it may
be clipped or in the ADC's non-linear top) is taken again shorter, one too dim to
measure (under 2 % of full scale above the dark level) longer.  Two frames on
every scene shipped; at most ``max_pre_exposures`` (6).  A clipped probe is taken
again at 1/16 of its time.

**Limits.**  If even the shortest time puts the percentile above the target, or the
scene is too dark to measure at the longest time, :class:`SettingError` says so in
one line.  A scene that is measurable but stays below the target at the longest
time gets the longest time, and ``reason`` says so.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from mpitof.constants import DEFAULT_INTEGRATION_TIME_US
from mpitof.errors import SettingError

__all__ = [
    "PEAK_FACTOR",
    "ExposureChoice",
    "PreExposure",
    "auto_exposure",
    "saturated_frames",
]

#: Brightest bucket over every phase, above the level, per unit of measured
#: modulation amplitude: ``(pi^2/8) / (2 - pi^2/8)`` (module Notes).
PEAK_FACTOR = (math.pi**2 / 8.0) / (2.0 - math.pi**2 / 8.0)
#: A probe is measurable when its percentile is at least this fraction of full
#: scale above the dark frame's.
MIN_SIGNAL_FRACTION = 0.02
#: The first probe's time, as a fraction of the paper's 47 ms.
FIRST_PROBE_FRACTION = 1.0 / 8.0


@dataclasses.dataclass(frozen=True)
class PreExposure:
    """One frame of the pre-exposure.

    Attributes
    ----------
    frequency_index : int
        The frequency index n it was taken at.
    integration_time_us : float
        Its integration time as the board applied it, microseconds.
    percentile_counts : float
        The ``percentile`` of every pixel's brightest bucket, counts.
    saturated_fraction : float
        The fraction of pixels with a bucket at full scale.
    """

    frequency_index: int
    integration_time_us: float
    percentile_counts: float
    saturated_fraction: float


@dataclasses.dataclass(frozen=True)
class ExposureChoice:
    """What :func:`auto_exposure` chose, and what it measured to choose it.

    Attributes
    ----------
    integration_time_us : float
        The integration time for the sweep, microseconds.
    pre_exposures : tuple of PreExposure
        The frames taken, in order (the first is the dark frame at the board's
        shortest time).
    reason : str
        One line: why this time.
    target_fraction, percentile : float
        The target: ``percentile`` of the brightest buckets at most
        ``target_fraction`` of full scale.
    full_scale_counts : int
        ``2**adc_bits - 1``.
    predicted_counts : float
        The ``percentile`` of every pixel's bound on its brightest bucket at the
        chosen time, at any frequency of the plan (module Notes), counts.
    elapsed_s : float
        Host time the pre-exposure took, seconds.
    exposure_s : float
        The pre-exposure frames' exposure time, seconds.
    """

    integration_time_us: float
    pre_exposures: tuple[PreExposure, ...]
    reason: str
    target_fraction: float
    percentile: float
    full_scale_counts: int
    predicted_counts: float
    elapsed_s: float
    exposure_s: float

    @property
    def frames(self) -> int:
        """Frames the pre-exposure took."""
        return len(self.pre_exposures)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (what a sweep file stores as ``/entry@auto_exposure``)."""
        out = dataclasses.asdict(self)
        out["pre_exposures"] = [dataclasses.asdict(p) for p in self.pre_exposures]
        out["frames"] = self.frames
        out["peak_factor"] = PEAK_FACTOR
        return out

    def to_json(self) -> str:
        """:meth:`to_dict` as compact JSON."""
        return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False)


def auto_exposure(
    camera: Any,
    frequencies: Sequence[int],
    *,
    target_fraction: float = 0.8,
    percentile: float = 99.9,
    longest_us: float | None = None,
    max_pre_exposures: int = 6,
) -> ExposureChoice:
    """Choose a sweep's integration time from a short pre-exposure.

    Parameters
    ----------
    camera : Camera
        An open camera; it is left at the plan's lowest frequency and the last
        pre-exposure's integration time (a sweep sets its own).
    frequencies : sequence of int
        The sweep's frequency indices; the pre-exposure is taken at the lowest.
    target_fraction : float, optional
        Largest allowed ``percentile`` of every pixel's brightest bucket, as a
        fraction of full scale, in (0, 1).
    percentile : float, optional
        The percentile of the pixels, in [50, 100].
    longest_us : float, optional
        The longest time to choose, microseconds; default: the board's longest.
    max_pre_exposures : int, optional
        Most frames to take, 2..16.

    Returns
    -------
    ExposureChoice

    Raises
    ------
    SettingError
        If an argument is out of range; if even the board's shortest time puts the
        percentile above the target (the message gives how far); if the scene is
        too dark to measure at the longest time; or if ``max_pre_exposures`` ran out
        before a probe was measurable.
    DeviceError
        If the camera fails.
    """
    indices = [int(n) for n in frequencies]
    if not indices:
        raise SettingError("auto-exposure needs the sweep's frequencies; none were given")
    if not (isinstance(target_fraction, (int, float)) and 0.0 < float(target_fraction) < 1.0):
        raise SettingError(f"target_fraction must be in (0, 1), got {target_fraction!r}")
    if not (isinstance(percentile, (int, float)) and 50.0 <= float(percentile) <= 100.0):
        raise SettingError(f"percentile must be in [50, 100], got {percentile!r}")
    if isinstance(max_pre_exposures, bool) or not isinstance(max_pre_exposures, int) or not 2 <= max_pre_exposures <= 16:
        raise SettingError(f"max_pre_exposures must be an integer in 2..16, got {max_pre_exposures!r}")
    info = camera.info
    shortest = float(info.min_integration_time_us)
    longest = float(info.max_integration_time_us)
    if longest_us is not None:
        if not (math.isfinite(float(longest_us)) and shortest < float(longest_us) <= longest):
            raise SettingError(
                f"longest_us {longest_us!r} is outside the board's range: give {shortest:g} < longest_us <= {longest:g}"
            )
        longest = float(longest_us)
    full = int(2 ** int(info.adc_bits) - 1)
    target = float(target_fraction) * full
    pct = float(percentile)
    index = min(indices)
    started = time.perf_counter()
    taken: list[PreExposure] = []

    def expose(t_us: float) -> tuple[np.ndarray, float]:
        frame = camera.capture_frame(index, t_us)
        buckets = np.asarray(frame.buckets, dtype=np.float64)
        brightest = buckets.max(axis=0)
        taken.append(PreExposure(
            frequency_index=index,
            integration_time_us=float(frame.integration_time_us),
            percentile_counts=float(np.percentile(brightest, pct)),
            saturated_fraction=float(np.mean(brightest >= full)),
        ))
        return buckets, float(frame.integration_time_us)

    dark, t_dark = expose(shortest)
    dark_level = taken[0].percentile_counts
    if dark_level >= target:
        raise SettingError(_too_bright(shortest, dark_level, full, target_fraction, pct))
    t = min(longest, max(shortest * 2.0, FIRST_PROBE_FRACTION * DEFAULT_INTEGRATION_TIME_US))
    while True:
        probe, t_probe = expose(t)
        level = taken[-1].percentile_counts
        signal = level - dark_level
        if level >= target:  # clipped or in the ADC's bend: shorter, with room for the clip
            if t_probe <= shortest * 2.0 + 1e-9:
                raise SettingError(_too_bright(t_probe, level, full, target_fraction, pct))
            scale = 1.0 / 16.0 if level >= full else 0.7 * (target - dark_level) / max(signal, 1.0)
            t_next = max(shortest * 2.0, t_probe * scale)
        elif signal < MIN_SIGNAL_FRACTION * full:  # too dim to measure: longer
            if t_probe >= longest * (1.0 - 1e-9):
                above = f"only {signal:.0f} counts above" if signal >= 1.0 else "no brighter than"
                raise SettingError(
                    f"the scene is too dark to set the exposure: at the longest integration time, "
                    f"{_time_text(t_probe)}, its {_pct_text(pct)} brightest bucket is {above} the dark level; "
                    "give the integration time instead (e.g. -t 47ms)"
                )
            t_next = min(longest, t_probe * min(64.0, 0.5 * (target - dark_level) / max(signal, 1.0)))
        else:
            break
        if len(taken) >= max_pre_exposures:
            raise SettingError(
                f"auto-exposure found no probe time in {max_pre_exposures} pre-exposures "
                f"(the last, {_time_text(t_probe)}, put the {_pct_text(pct)} brightest bucket at "
                f"{level / full:.0%} of full scale); allow more or give the integration time (-t)"
            )
        t = t_next
    light = (probe - dark) / (t_probe - t_dark)  # (N, H, W) counts per us
    offset = (dark - t_dark * light).max(axis=0)
    n = light.shape[0]
    turns = np.exp(-2j * np.pi * np.arange(n) / n)
    amplitude = 2.0 * np.abs(np.tensordot(turns, light, axes=1)) / n
    rate = light.mean(axis=0) + PEAK_FACTOR * amplitude  # the brightest bucket's growth, per us
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(rate > 0.0, (target - offset) / rate, np.inf)
    reach = np.where(offset >= target, 0.0, reach)
    chosen = float(np.percentile(reach, 100.0 - pct))
    if chosen < shortest:
        at_shortest = float(np.percentile(offset + shortest * rate, pct))
        raise SettingError(_too_bright(shortest, at_shortest, full, target_fraction, pct))
    if chosen > longest:
        chosen = longest
        reason = (
            f"the longest integration time, {_time_text(chosen)}: even there the {_pct_text(pct)} brightest "
            f"bucket stays below {target_fraction:.0%} of full scale"
        )
    else:
        chosen = math.floor(chosen) if chosen >= 10.0 else chosen
        chosen = max(chosen, shortest)
        reason = (
            f"{_time_text(chosen)} keeps the {_pct_text(pct)} brightest bucket within {target_fraction:.0%} "
            f"of full scale at every frequency ({len(taken)} pre-exposures at n = {index})"
        )
    predicted = float(np.percentile(offset + chosen * rate, pct))
    frame_scale = n / 4.0  # a frame takes N/4 integration times
    return ExposureChoice(
        integration_time_us=float(chosen),
        pre_exposures=tuple(taken),
        reason=reason,
        target_fraction=float(target_fraction),
        percentile=pct,
        full_scale_counts=full,
        predicted_counts=predicted,
        elapsed_s=time.perf_counter() - started,
        exposure_s=sum(p.integration_time_us for p in taken) * frame_scale * 1e-6,
    )


def saturated_frames(raw: np.ndarray, *, full_scale: float = 65535.0, percentile: float = 99.9) -> np.ndarray:
    """Which frames of a sweep are saturated at the given percentile.

    Parameters
    ----------
    raw : (F, N, H, W) array_like
        Raw counts.
    full_scale : float, optional
        The saturated value (65535 for a 16-bit ADC).
    percentile : float, optional
        Percentile of every pixel's brightest bucket, in [0, 100].

    Returns
    -------
    (F,) bool ndarray
        True where that percentile is at or above ``full_scale``.
    """
    raw = np.asarray(raw)
    if raw.ndim != 4:
        raise SettingError(f"raw must be (F, N, H, W), got shape {raw.shape}")
    brightest = raw.max(axis=1).reshape(raw.shape[0], -1)
    if brightest.shape[1] == 0:
        return np.zeros(raw.shape[0], dtype=bool)
    result: np.ndarray = np.percentile(brightest, float(percentile), axis=1) >= float(full_scale)
    return result


def _too_bright(t_us: float, level: float, full: int, target_fraction: float, pct: float) -> str:
    return (
        f"the scene is too bright for auto-exposure: even the shortest integration time, {_time_text(t_us)}, "
        f"puts its {_pct_text(pct)} brightest bucket at {level / full:.0%} of full scale "
        f"(target {target_fraction:.0%}); dim the illumination or cover the brightest object"
    )


def _pct_text(pct: float) -> str:
    return f"{pct:g}th-percentile"


def _time_text(t_us: float) -> str:
    if t_us >= 1000.0:
        return f"{t_us / 1000.0:.4g} ms"
    return f"{t_us:.4g} us"

"""The planner of an adaptive sweep: which frequencies to capture next, and when to stop.

:class:`AdaptivePlanner` decomposes every frame captured so far after each stage,
marks the pixels that are done (their path count is the same as after the stage
before, and every path's ``depth_std`` meets the target), and asks for more
frequencies for the others, the highest uncaptured ones first (depth information
grows with the square of the frequency), until every pixel is done or a budget is
spent.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpitof.capture.adaptive.types import AdaptiveSettings, StageDecision
from mpitof.capture.reader import Sweep
from mpitof.constants import DEFAULT_INTEGRATION_TIME_US
from mpitof.errors import SettingError

__all__ = ["AdaptivePlanner"]


class AdaptivePlanner:
    """Chooses the stages of an adaptive sweep (the :class:`Planner` protocol).

    Parameters
    ----------
    settings : AdaptiveSettings
    max_frequency_index : int
        The board's highest index (its candidates default to 1 .. this).
    calibration : Calibration, optional
        Applied when decomposing (as :func:`mpitof.capture.decompose.decompose_sweep`
        takes it, with ``harmonics`` and ``amplitudes``).
    integration_time_us : float, optional
        The frames' integration time, for the time budget (default 47 ms).

    Raises
    ------
    SettingError
        If the settings are out of range.
    """

    def __init__(
        self,
        settings: AdaptiveSettings,
        *,
        max_frequency_index: int = 77,
        calibration: Any = None,
        harmonics: str = "auto",
        amplitudes: str = "auto",
        integration_time_us: float | None = None,
    ) -> None:
        if not settings.target_depth_std_m > 0:
            raise SettingError(f"the target depth std must be > 0, got {settings.target_depth_std_m:g} m")
        candidates = settings.candidates or tuple(range(1, int(max_frequency_index) + 1))
        bad = [n for n in candidates if not 1 <= n <= max_frequency_index]
        if bad:
            raise SettingError(f"frequency index {bad[0]} is outside the board's range 1..{max_frequency_index}")
        self.settings = settings
        self.candidates = tuple(sorted(set(int(n) for n in candidates)))
        k = int(settings.max_components)
        if len(self.candidates) < 2 * k + 1:
            raise SettingError(
                f"{k} paths per pixel need at least {2 * k + 1} candidate frequencies, got {len(self.candidates)}"
            )
        self.calibration = calibration
        self.harmonics = harmonics
        self.amplitudes = amplitudes
        self.frame_s = float(integration_time_us or settings.integration_time_us or DEFAULT_INTEGRATION_TIME_US) * 1e-6
        self._decomposition: Any = None
        self._previous_count: np.ndarray | None = None

    @property
    def decomposition(self) -> Any:
        return self._decomposition

    def first_stage(self) -> StageDecision:
        k = int(self.settings.max_components)
        size = min(len(self.candidates), 2 * k + 3)
        if self.settings.max_frames is not None:
            size = min(size, int(self.settings.max_frames))
        picks = np.unique(np.round(np.linspace(0, len(self.candidates) - 1, size)).astype(int))
        freqs = tuple(self.candidates[i] for i in picks)
        return StageDecision(0, freqs, False, f"first stage: {len(freqs)} frequencies spanning the band")

    def next_stage(self, sweep: Sweep, *, stage: int, elapsed_s: float) -> StageDecision:
        from mpitof.capture.decompose import decompose_sweep

        k = int(self.settings.max_components)
        result, _ = decompose_sweep(
            sweep,
            max_components=min(k, (len(sweep) - 1) // 2),
            calibration=self.calibration,
            harmonics=self.harmonics,
            amplitudes=self.amplitudes,
        )
        self._decomposition = result
        count = np.asarray(result.count)
        std = np.asarray(result.depth_std, dtype=np.float64)
        settled = count == self._previous_count if self._previous_count is not None else np.zeros(count.shape, bool)
        self._previous_count = count
        worst = np.where(np.isfinite(std), std, np.where(np.isnan(std), 0.0, np.inf)).max(axis=-1)
        done = (count == 0) | np.asarray(result.invalid) | (settled & (worst <= self.settings.target_depth_std_m))
        n_done, n_pending = int(done.sum()), int((~done).sum())
        frames = len(sweep)
        common = {"pixels_done": n_done, "pixels_pending": n_pending, "frames_so_far": frames}
        if n_pending == 0:
            return StageDecision(stage, (), True, "every pixel meets the target", **common)
        captured = set(int(n) for n in sweep.frequency_index)
        left = [n for n in self.candidates if n not in captured]
        if not left:
            return StageDecision(stage, (), True, f"every candidate frequency is captured; {n_pending} pixels "
                                 "are short of the target", **common, budget_exhausted=True)
        size = max(2, k)
        if self.settings.max_frames is not None:
            room = int(self.settings.max_frames) - frames
            if room <= 0:
                return StageDecision(stage, (), True, f"frame budget of {self.settings.max_frames} spent; "
                                     f"{n_pending} pixels are short of the target", **common, budget_exhausted=True)
            size = min(size, room)
        if self.settings.max_time_s is not None:
            room = int((float(self.settings.max_time_s) - elapsed_s) // self.frame_s)
            if room <= 0:
                return StageDecision(stage, (), True, f"time budget of {self.settings.max_time_s:g} s spent; "
                                     f"{n_pending} pixels are short of the target", **common, budget_exhausted=True)
            size = min(size, room)
        picks = tuple(sorted(left, reverse=True)[:size])
        return StageDecision(stage, picks, False, f"{n_pending} pixels short of the target: "
                             f"{len(picks)} more of the highest frequencies", **common)

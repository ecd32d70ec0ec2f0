"""The planner of an adaptive sweep: which frequencies to capture next, and when to stop.

:class:`AdaptivePlanner` captures a first stage that spans the band (a ladder
whose gaps double from the lowest candidate up, so that paths a Rayleigh length
apart are resolved and no alias hides them), then after each stage:

1. decomposes every frame captured so far (with the calibration's model when
   one is given);
2. marks each pixel: *done* when its path count is the same as after the stage
   before, it is not a misfit and every path's ``depth_std`` meets the target;
   *nothing to do* when dark or invalid; *given up* when no frequency can help
   it (the bound with every candidate captured is still above the target, at
   its current estimate) or it was a misfit in two decompositions running (a
   model of up to K paths does not fit it: continuous multi-path, motion);
   *pending* otherwise;
3. for (a sample of) the pending pixels, adds candidates one at a time, each
   the one that lowers their depth bound most (:func:`mpitof.solver.design.greedy_design`,
   the expected Fisher information for depth at their current estimates), until
   every sampled pixel is predicted to meet the target with a margin, or the
   stage is full.

It stops when no pixel is pending, when a budget (frames, time) is spent, or
when every candidate is captured.  After the first stage it refuses
(:class:`~mpitof.errors.TargetUnreachable`) a target that the median pixel
cannot reach even with every candidate.  ``docs/adaptive.md`` explains the
choices.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mpitof.capture.adaptive.types import AdaptiveSettings, StageDecision
from mpitof.capture.reader import Sweep
from mpitof.constants import BASE_FREQUENCY_HZ, DEFAULT_INTEGRATION_TIME_US
from mpitof.errors import SettingError, TargetUnreachable
from mpitof.solver.phasors import _DETREND_SAMPLES

__all__ = ["AdaptivePlanner", "first_stage_indices"]

#: The sweep ends once no more than this fraction of the lit pixels is pending:
#: a last few pixels whose count flickers between stages are not worth a stage each.
DEFAULT_TOLERANCE = 0.002
#: The first stage's default size at least: from this many frames on, the noise
#: estimate takes each pixel's tap-mismatch leak out (``mpitof.solver.phasors``);
#: with fewer it reads the leak as noise, about 30 % high on the real board, and
#: every bound the design predicts from it is as far off.
FIRST_STAGE_NOISE_FRAMES = _DETREND_SAMPLES
#: A harmonic order whose coefficient stays below this at every candidate is
#: left out of the design's model (it changes the information by under 2 %).
DESIGN_HARMONIC_FLOOR = 0.01
#: Pending pixels whose information is modelled per stage (a random sample when more).
DEFAULT_SAMPLE_PIXELS = 600
#: A stage aims its predicted bound at this fraction of the target: the
#: estimates it predicts from are themselves uncertain.
DEFAULT_MARGIN = 0.97


def first_stage_indices(candidates: tuple[int, ...] | list[int], size: int) -> tuple[int, ...]:
    """A first stage of ``size`` candidates that spans them: a ladder of doubling gaps.

    From the lowest candidate, the gaps (in candidate positions) are 2, 4, 8, ...,
    capped at the smallest cap that reaches the highest candidate in ``size``
    picks (geometric steps when even uncapped doubling needs more picks); the
    highest is always included.  For 1..77 and 7 picks:
    1, 3, 7, 15, 31, 54, 77.  The small gaps at the bottom make the longest
    unambiguous range, the span resolves paths a Rayleigh length apart, and the
    unequal gaps leave no alias as strong as the path (a uniform subset of the
    same size does, at ``range / step``).

    Parameters
    ----------
    candidates : sequence of int
        Sorted, distinct frequency indices.
    size : int
        Picks wanted (all candidates when there are no more).

    Returns
    -------
    tuple of int
        The picks, ascending.
    """
    cand = sorted(int(n) for n in candidates)
    top = len(cand) - 1
    if size >= len(cand):
        return tuple(cand)
    if size <= 1:
        return (cand[-1],)
    best: list[int] = []
    for cap in range(1, top + 1):
        pos, gap, picks = 0, 2, [0]
        while pos < top:
            pos = min(pos + min(gap, cap), top)
            picks.append(pos)
            gap *= 2
        if len(picks) <= size:
            best = picks
            break
    if not best:  # fewer picks than pure doubling needs: geometric steps instead
        best = sorted(set(int(round((top + 1) ** (i / (size - 1)))) - 1 for i in range(size)))
    if len(best) < size:  # fill the widest gaps
        while len(best) < size:
            gaps = np.diff(best)
            i = int(np.argmax(gaps))
            if gaps[i] < 2:
                break
            best.insert(i + 1, best[i] + int(gaps[i]) // 2)
    return tuple(cand[p] for p in best)


class _CandidateModel:
    """What the design knows about each candidate: its frequency, ``h(f)`` and harmonics."""

    def __init__(self, candidates: tuple[int, ...], sweep: Sweep, calibration: Any, harmonics: str,
                 amplitudes: str) -> None:
        from mpitof.calibration import Calibration
        from mpitof.solver.harmonics import Harmonics, signed_orders

        self.index = np.asarray(candidates, dtype=np.int64)
        hz = self.index * BASE_FREQUENCY_HZ
        read_back = {int(n): float(f) for n, f in zip(sweep.frequency_index, sweep.frequency_hz, strict=True)}
        self.response: np.ndarray | None = None
        self.harmonics: Any = None
        self.amplitudes = "complex"
        if isinstance(calibration, Calibration):
            rows = {int(n): i for i, n in enumerate(calibration.frequency_index)}
            have = np.array([int(n) in rows for n in self.index])
            r = np.array([rows.get(int(n), 0) for n in self.index])
            hz = np.where(have, np.asarray(calibration.frequency_hz)[r], hz)
            self.response = np.where(have, np.asarray(calibration.response)[r], 0.0)
            self.amplitudes = "complex" if amplitudes == "complex" else "physical"
            measured = calibration.harmonics
            if measured is not None and harmonics != "off":
                top = int(np.max(np.abs(measured.orders))) if measured.orders.size else 1
                wanted = signed_orders(max(top, 1), sweep.buckets)
                position = {int(s): i for i, s in enumerate(measured.orders)}
                if all(int(s) in position for s in wanted) and wanted.size:
                    cols = np.array([position[int(s)] for s in wanted], dtype=np.int64)
                    coef = np.asarray(measured.coefficients)[np.ix_(r, cols)]
                    # Orders too weak to move the information are left out of the design.
                    keep = np.max(np.abs(coef), axis=0) >= DESIGN_HARMONIC_FLOOR
                    if keep.any():
                        self.harmonics = Harmonics(wanted[keep], coef[:, keep])
        self.frequency_hz = np.array([read_back.get(int(n), float(f)) for n, f in zip(self.index, hz, strict=True)])

    def subset(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, Any]:
        from mpitof.solver.harmonics import Harmonics

        harm = None
        if self.harmonics is not None:
            harm = Harmonics(self.harmonics.orders, self.harmonics.coefficients[positions])
        resp = None if self.response is None else self.response[positions]
        return self.frequency_hz[positions], resp, harm


class AdaptivePlanner:
    """Chooses the stages of an adaptive sweep (the :class:`Planner` protocol).

    Parameters
    ----------
    settings : AdaptiveSettings
    max_frequency_index : int
        The board's highest index (its candidates default to 1 .. this).
    calibration : Calibration, optional
        Applied when decomposing (as :func:`mpitof.capture.decompose.decompose_sweep`
        takes it, with ``harmonics`` and ``amplitudes``); its ``h(f)`` and
        harmonics also enter the design.
    harmonics, amplitudes : str
        The solver's model, as for :func:`~mpitof.capture.decompose.decompose_sweep`.
    integration_time_us : float, optional
        The frames' integration time, for the time budget (default 47 ms).
    first_stage_size : int, optional
        Frequencies of the first stage, at least 2K + 1 (default: 2K + 1, and
        at least 8, the frames the noise estimate needs to be right).
    max_stage_size : int, optional
        Most frequencies one later stage adds (default 8K; a stage stops
        earlier once its design predicts the target met, so the cap only
        matters far from the target, where one big stage costs one
        decomposition instead of several).
    sample_pixels : int, optional
        Pending pixels whose information the design models (a fixed-seed random
        sample when more are pending).
    margin : float, optional
        Each stage aims at this fraction of the target (0 < margin <= 1).
    tolerance : float, optional
        The sweep ends once at most this fraction of the lit pixels is pending
        (0: every one must be done or given up).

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
        first_stage_size: int | None = None,
        max_stage_size: int | None = None,
        sample_pixels: int = DEFAULT_SAMPLE_PIXELS,
        margin: float = DEFAULT_MARGIN,
        tolerance: float = DEFAULT_TOLERANCE,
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
        if not 0 < margin <= 1:
            raise SettingError(f"the design margin must be in (0, 1], got {margin:g}")
        if not 0 <= tolerance < 1:
            raise SettingError(f"the pending tolerance must be in [0, 1), got {tolerance:g}")
        if int(sample_pixels) < 1:
            raise SettingError(f"sample_pixels must be at least 1, got {sample_pixels}")
        self.calibration = calibration
        self.harmonics = harmonics
        self.amplitudes = amplitudes
        self.frame_s = float(integration_time_us or settings.integration_time_us or DEFAULT_INTEGRATION_TIME_US) * 1e-6
        self.first_stage_size = int(first_stage_size) if first_stage_size else max(2 * k + 1, FIRST_STAGE_NOISE_FRAMES)
        if self.first_stage_size < 2 * k + 1:
            raise SettingError(
                f"the first stage needs at least 2K+1 = {2 * k + 1} frequencies for {k} paths, "
                f"got {self.first_stage_size}"
            )
        self.max_stage_size = int(max_stage_size) if max_stage_size else 8 * k
        self.sample_pixels = int(sample_pixels)
        self.margin = float(margin)
        self.tolerance = float(tolerance)
        self._decomposition: Any = None
        self._previous_count: np.ndarray | None = None
        self._previous_misfit: np.ndarray | None = None
        self._model: _CandidateModel | None = None
        self._rng = np.random.default_rng(0)
        #: After each decision: pixels per state (done, nothing, unreachable, misfit, pending).
        self.last_states: dict[str, int] = {}

    @property
    def decomposition(self) -> Any:
        """The decomposition of every frame of the last sweep given to :meth:`next_stage`, or None."""
        return self._decomposition

    def first_stage(self) -> StageDecision:
        """The first stage: :func:`first_stage_indices` over the candidates."""
        size = self.first_stage_size
        if self.settings.max_frames is not None:
            size = min(size, int(self.settings.max_frames))
        freqs = first_stage_indices(self.candidates, size)
        return StageDecision(
            0, freqs, False,
            f"first stage: {len(freqs)} frequencies spanning the band in doubling steps "
            f"(n={','.join(map(str, freqs))})",
        )

    def next_stage(self, sweep: Sweep, *, stage: int, elapsed_s: float) -> StageDecision:
        """Decompose ``sweep``, judge every pixel and choose the next frequencies (module docstring).

        Raises
        ------
        TargetUnreachable
            After the first stage, if the median lit pixel cannot reach the
            target even with every candidate frequency.
        """
        from mpitof.capture.decompose import decompose_sweep

        k = int(self.settings.max_components)
        target = float(self.settings.target_depth_std_m)
        frames = len(sweep)
        room = self._room(frames, elapsed_s)
        if frames < 3:  # too few frames to fit even one path (a budget cut the first stage short)
            pixels = int(np.prod(sweep.raw.shape[2:])) if sweep.raw.ndim == 4 else 0
            common0: dict[str, Any] = {"pixels_pending": pixels, "frames_so_far": frames}
            if room[1] <= 0:
                return StageDecision(stage, (), True, f"{room[0]} spent; {pixels} pixels are short of "
                                     f"{_mm(target)} (too few frames to decompose)", **common0,
                                     budget_exhausted=True)
            captured0 = set(int(n) for n in sweep.frequency_index)
            rest = [n for n in first_stage_indices(self.candidates, self.first_stage_size) if n not in captured0]
            picks0 = tuple(rest[: min(room[1], self.max_stage_size)])
            return StageDecision(stage, picks0, not picks0, f"{len(picks0)} more of the first stage: "
                                 f"{frames} frames are too few to decompose", **common0)
        result, _ = decompose_sweep(
            sweep,
            max_components=max(1, min(k, (len(sweep) - 1) // 2)),
            calibration=self.calibration,
            harmonics=self.harmonics,
            amplitudes=self.amplitudes,
        )
        self._decomposition = result
        if self._model is None:
            self._model = _CandidateModel(self.candidates, sweep, self.calibration, self.harmonics, self.amplitudes)
        model = self._model
        count = np.asarray(result.count).astype(np.int64)
        misfit = np.asarray(result.misfit, dtype=bool)
        empty = (count == 0) | np.asarray(result.invalid, dtype=bool)
        std = np.asarray(result.depth_std, dtype=np.float64)
        present = np.isfinite(np.asarray(result.depth, dtype=np.float64))
        worst = np.max(np.where(present, np.nan_to_num(std, nan=np.inf), 0.0), axis=-1)
        settled = (count == self._previous_count) if self._previous_count is not None else np.zeros(count.shape, bool)
        misfit_twice = misfit & (self._previous_misfit if self._previous_misfit is not None else False)
        self._previous_count, self._previous_misfit = count, misfit

        # The best each lit pixel could reach with every candidate, at its estimate.
        depth = np.asarray(result.depth, dtype=np.float64)
        amp = np.asarray(result.complex_amplitude)
        sigma = np.asarray(result.noise_sigma, dtype=np.float64)
        lit = ~empty & np.isfinite(sigma) & (sigma > 0)
        done = empty | (settled & ~misfit & (worst <= target))
        best = np.full(count.shape, np.inf)
        every = np.arange(len(self.candidates))
        hz, resp, harm = model.subset(every)
        if lit.any():
            from mpitof.solver.design import design_depth_std

            # Every lit pixel after the first stage (for the median); later only those not done.
            idx = np.flatnonzero((lit if stage == 1 else lit & ~done).ravel())
            flat_best = best.reshape(-1)
            d2, a2, s2 = depth.reshape(-1, k_of(depth)), amp.reshape(-1, k_of(depth)), sigma.reshape(-1)
            c2 = count.reshape(-1)
            # By path count, each pixel with its own paths only (the absent ones come last).
            for c in range(1, k_of(depth) + 1):
                group = idx[c2[idx] == c]
                for start in range(0, group.size, 4096):
                    chunk = group[start : start + 4096]
                    b = design_depth_std(hz, d2[chunk, :c], a2[chunk, :c], s2[chunk], harmonics=harm,
                                         amplitudes=model.amplitudes, response=resp)
                    flat_best[chunk] = np.max(b, axis=-1)
        if stage == 1 and lit.any() and room[1] > 0:  # (a spent budget ends the sweep anyway)
            median_best = float(np.median(best[lit]))
            if not median_best <= target:
                raise TargetUnreachable(
                    f"target depth std {_mm(target)} is below what {len(self.candidates)} frequencies can reach "
                    f"in this scene (best {_mm(median_best)}, median pixel); raise --target-depth-std"
                )
        unreachable = lit & ~done & ~(best <= target)
        given_up = ~done & (unreachable | misfit_twice)
        pending = ~done & ~given_up
        n_done, n_pending = int(done.sum()), int(pending.sum())
        self.last_states = {
            "done": int((done & ~empty).sum()), "nothing": int(empty.sum()),
            "unreachable": int((given_up & unreachable).sum()),
            "misfit": int((given_up & ~unreachable).sum()), "pending": n_pending,
        }
        common: dict[str, Any] = {"pixels_done": n_done, "pixels_pending": n_pending, "frames_so_far": frames}
        note = ""
        if given_up.any():
            note = (f"; {int(given_up.sum())} given up ({self.last_states['unreachable']} cannot reach it with "
                    f"any frequency, {self.last_states['misfit']} misfit twice)")
        if n_pending == 0 and not given_up.any():
            return StageDecision(stage, (), True, f"every pixel meets the target of {_mm(target)}", **common)
        if room[1] <= 0:
            return StageDecision(stage, (), True, f"{room[0]} spent; {n_pending} pixels are short of "
                                 f"{_mm(target)}{note}", **common, budget_exhausted=True)
        if n_pending == 0:
            return StageDecision(stage, (), True, f"every pixel that can meets the target of {_mm(target)}{note}",
                                 **common)
        n_lit = int(lit.sum())
        if n_pending <= self.tolerance * n_lit:
            return StageDecision(
                stage, (), True,
                f"every pixel {'that can ' if given_up.any() else ''}but {n_pending} ({100 * n_pending / n_lit:.2f} % "
                f"of the lit ones, within the tolerance of {100 * self.tolerance:g} %) meets the target of "
                f"{_mm(target)}{note}",
                **common,
            )
        captured = set(int(n) for n in sweep.frequency_index)
        left = [i for i, n in enumerate(self.candidates) if n not in captured]
        if not left:
            return StageDecision(stage, (), True, f"every candidate frequency is captured; {n_pending} pixels "
                                 f"are short of {_mm(target)}{note}", **common)
        size = min(self.max_stage_size, room[1])
        picks = self._design(pending, depth, amp, sigma, captured, left, size)
        return StageDecision(
            stage, picks, False,
            f"{n_pending} pixels short of {_mm(target)}: {len(picks)} frequencies of most depth information "
            f"(n={','.join(map(str, picks))}){note}",
            **common,
        )

    def _room(self, frames: int, elapsed_s: float) -> tuple[str, int]:
        """The budget that leaves the fewest frames, and how many: ("frame budget of 40", 12)."""
        room: tuple[str, int] = ("", 1 << 30)
        if self.settings.max_frames is not None:
            room = (f"frame budget of {self.settings.max_frames}", int(self.settings.max_frames) - frames)
        if self.settings.max_time_s is not None:
            left = int(math.floor((float(self.settings.max_time_s) - elapsed_s) / self.frame_s + 1e-9))
            if left < room[1]:
                room = (f"time budget of {self.settings.max_time_s:g} s", left)
        return room

    def _design(self, pending: np.ndarray, depth: np.ndarray, amp: np.ndarray, sigma: np.ndarray,
                captured: set[int], left: list[int], size: int) -> tuple[int, ...]:
        """Greedy choice of up to ``size`` of the ``left`` candidates for a sample of the pending pixels."""
        from mpitof.solver.design import frequency_information, greedy_design

        assert self._model is not None
        k = k_of(depth)
        idx = np.flatnonzero(pending.ravel())
        if idx.size > self.sample_pixels:
            idx = np.sort(self._rng.choice(idx, self.sample_pixels, replace=False))
        d = depth.reshape(-1, k)[idx]
        a = amp.reshape(-1, k)[idx]
        s = sigma.reshape(-1)[idx]
        have = np.isfinite(d) & np.isfinite(a) & (a != 0)
        s = np.where(np.isfinite(s) & (s > 0), s, 1.0)
        width = max(1, int(have.sum(axis=-1).max()))  # paths of the busiest sampled pixel
        order = np.argsort(~have, axis=-1, kind="stable")[:, :width]
        d = np.take_along_axis(np.where(have, d, 0.0), order, -1)
        a = np.take_along_axis(np.where(have, a, 0.0), order, -1)
        have = np.take_along_axis(have, order, -1)
        used = np.array([i for i, n in enumerate(self.candidates) if n in captured], dtype=np.int64)
        every = np.concatenate([used, np.asarray(left, dtype=np.int64)])
        hz, resp, harm = self._model.subset(every)
        info = frequency_information(hz, d, a, s, harmonics=harm, amplitudes=self._model.amplitudes, response=resp)
        base = info[:, : used.size].sum(axis=1)
        chosen, _ = greedy_design(info[:, used.size :], base, have, self.settings.target_depth_std_m,
                                  max_size=size, margin=self.margin)
        return tuple(self.candidates[left[c]] for c in chosen)


def k_of(depth: np.ndarray) -> int:
    """K, the last axis of a (..., K) map."""
    return int(np.asarray(depth).shape[-1])


def _mm(metres: float) -> str:
    """A depth std for a message: ``9.8 mm``, ``0.52 mm``, ``1.2 cm`` past 10 cm."""
    if not math.isfinite(metres):
        return "inf"
    mm = metres * 1e3
    if mm >= 100:
        return f"{mm / 10:.1f} cm"
    return f"{mm:.2g} mm" if mm < 1 else f"{mm:.1f} mm"

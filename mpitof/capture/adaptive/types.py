"""What an adaptive sweep is asked for, what each of its stages decides, and what it returns.

An adaptive sweep captures in stages.  A :class:`Planner` chooses each stage's
frequencies from what the frames captured so far show; the loop
(:mod:`mpitof.capture.adaptive.loop`) captures them and asks again, until the
planner says it is finished.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Protocol

from mpitof.capture.reader import Sweep

__all__ = ["AdaptiveResult", "AdaptiveSettings", "Planner", "StageDecision"]

#: The default target: one-sigma depth uncertainty of every settled pixel, metres.
DEFAULT_TARGET_DEPTH_STD_M = 0.01


@dataclasses.dataclass(frozen=True)
class AdaptiveSettings:
    """What an adaptive sweep must reach, and what it may spend.

    Attributes
    ----------
    target_depth_std_m : float
        A pixel is done once its path count is settled and every path's
        ``depth_std`` is at most this, metres (> 0).
    max_frames : int or None
        The most frames the sweep may capture (its first stage included).
    max_time_s : float or None
        The most capture time, seconds (frames x integration time plus the
        measured host overhead).
    max_components : int
        K, the most paths per pixel.
    candidates : tuple of int
        The frequency indices it may capture, each at most once; empty: every
        index of the board, 1 .. max.
    integration_time_us : float or None
        The integration time of every frame; None: the default (47 ms), or the
        auto-exposure's choice when ``auto_exposure``.
    auto_exposure : bool
        Choose the integration time with a short pre-exposure first.
    """

    target_depth_std_m: float = DEFAULT_TARGET_DEPTH_STD_M
    max_frames: int | None = None
    max_time_s: float | None = None
    max_components: int = 3
    candidates: tuple[int, ...] = ()
    integration_time_us: float | None = None
    auto_exposure: bool = False

    def to_json(self) -> str:
        """The settings as a JSON object (stored in the sweep file)."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> AdaptiveSettings:
        """Settings from :meth:`to_json`'s output (unknown keys are ignored)."""
        data = json.loads(text)
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {k: v for k, v in data.items() if k in names}
        if "candidates" in kwargs:
            kwargs["candidates"] = tuple(int(n) for n in kwargs["candidates"])
        return cls(**kwargs)


@dataclasses.dataclass(frozen=True)
class StageDecision:
    """What a planner decided after a stage (or before the first one).

    Attributes
    ----------
    stage : int
        0 for the first stage, then 1, 2, ...: the stage whose frequencies these are.
    frequencies : tuple of int
        The indices to capture in this stage, in order; empty when ``finished``.
    finished : bool
        Nothing more is to be captured.
    reason : str
        One line: why these frequencies, or why the sweep ends (target met,
        budget spent and which, no candidate left).
    pixels_done, pixels_pending : int
        Pixels that meet the target (or need nothing: dark, invalid), and pixels
        that do not yet.
    frames_so_far : int
        Frames captured before this stage.
    budget_exhausted : bool
        The sweep ends because a budget (frames or time) is spent, not because
        every pixel met the target.
    """

    stage: int
    frequencies: tuple[int, ...]
    finished: bool
    reason: str
    pixels_done: int = 0
    pixels_pending: int = 0
    frames_so_far: int = 0
    budget_exhausted: bool = False

    def to_json(self) -> str:
        """The decision as a JSON object (one row of the file's stage log)."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> StageDecision:
        """A decision from :meth:`to_json`'s output."""
        data = json.loads(text)
        data["frequencies"] = tuple(int(n) for n in data.get("frequencies", ()))
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


class Planner(Protocol):
    """Chooses the stages of an adaptive sweep."""

    settings: AdaptiveSettings

    def first_stage(self) -> StageDecision:
        """The first stage: frequencies that span the band."""
        ...

    def next_stage(self, sweep: Sweep, *, stage: int, elapsed_s: float) -> StageDecision:
        """The stage after the frames in ``sweep`` (every frame captured so far).

        ``stage`` is the number of the stage to decide (1 after the first),
        ``elapsed_s`` the capture time spent so far.
        """
        ...

    @property
    def decomposition(self) -> Any:
        """The :class:`~mpitof.solver.Decomposition` of the last sweep it was given, or None."""
        ...


@dataclasses.dataclass(frozen=True)
class AdaptiveResult:
    """What an adaptive sweep returns.

    Attributes
    ----------
    sweep : Sweep
        Every frame captured, in capture order.
    stages : tuple of StageDecision
        Each stage's decision, the first stage first; the last one is ``finished``.
    decomposition : Decomposition or None
        The planner's decomposition of every captured frame.
    elapsed_s : float
        Capture time spent.
    """

    sweep: Sweep
    stages: tuple[StageDecision, ...]
    decomposition: Any
    elapsed_s: float

    @property
    def reason(self) -> str:
        """Why the sweep ended (the last stage's reason)."""
        return self.stages[-1].reason if self.stages else ""

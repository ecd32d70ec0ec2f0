"""The arithmetic of protocol 1.1's sampling settings: PLL phase steps and bucket counts.

The Stratix III PLL shifts an output's phase in steps of 1/8 of its VCO period.
The modulation is the VCO divided by ``C`` (``docs/protocol.md``, section 9), so one
step is ``2 pi / (8 C)`` of the modulation's period and a period is ``8 C`` steps.
IDENTIFY lists the bucket counts a board takes as a bit mask (bit ``N - 1`` for N).
Pure functions, no I/O: the driver and the emulator share them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

#: Phase steps of the PLL per period of its VCO.
PHASE_STEPS_PER_VCO_PERIOD = 8
#: Bucket count of a 1.0 board, and of a 1.1 board after power-on.
DEFAULT_BUCKETS = 4


def steps_per_period(pll_c: int) -> int:
    """Phase steps per modulation period with output divider ``pll_c`` (0 when 0)."""
    return PHASE_STEPS_PER_VCO_PERIOD * int(pll_c)


def phase_shift_rad(steps: int, per_period: int) -> float:
    """The phase of the fundamental that ``steps`` PLL steps shift, radians.

    ``2 pi steps / per_period``; 0.0 for 0 steps (or an unconfigured PLL).
    """
    if steps == 0 or per_period <= 0:
        return 0.0
    return 2.0 * math.pi * steps / per_period


def bucket_mask(counts: Iterable[int]) -> int:
    """IDENTIFY's ``bucket_counts`` field for these bucket counts (each 1..16)."""
    mask = 0
    for n in counts:
        if not 1 <= int(n) <= 16:
            raise ValueError(f"bucket count {n} outside 1..16")
        mask |= 1 << (int(n) - 1)
    return mask


def bucket_counts(mask: int, default: int = DEFAULT_BUCKETS) -> tuple[int, ...]:
    """The bucket counts a ``bucket_counts`` mask lists; ``(default,)`` for 0 (a 1.0 board)."""
    counts = tuple(n for n in range(1, 17) if mask >> (n - 1) & 1)
    return counts or (int(default),)

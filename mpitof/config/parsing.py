"""Reading numbers and frequency plans from text, with bounded work.

Owns the frequency grammar (:func:`parse_frequencies`, :func:`frequency_spec_text`),
integration times with units (:func:`parse_duration_us`), regions of interest
(:func:`parse_roi`) and the ASCII-only number
readers (:func:`ascii_int`, :func:`ascii_float`) that every number mpitof reads from
text goes through.  Every error is one line.
"""

from __future__ import annotations

import math
import re
from typing import Any

from mpitof.errors import ConfigError


def frequency_spec_text(value: Any, *, max_items: int | None = None) -> Any:
    """Turn an integer or a list of integers (from TOML or JSON) into the text form
    of a frequency specification; text is returned as it is.

    Integers are bounded before they are turned into text (a huge one is refused,
    not expanded), and booleans and floats are refused: ``true`` is not a count and
    ``3.0`` is not an index.

    Raises
    ------
    ValueError
        For a boolean, a float or any other non-integer, non-text value, an integer
        of more than :data:`MAX_INDEX_DIGITS` digits, or a list that holds anything
        but such integers (or more than ``max_items`` of them).
    """
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        raise ValueError("expected a count, a range 'a:b' or a list of indices, got a boolean")
    if isinstance(value, int):
        return _bounded_int_text(value)
    if isinstance(value, list):
        too_many = max_items is not None and len(value) > max_items
        if too_many or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ValueError("a list of frequencies must hold integer indices")
        return ",".join(_bounded_int_text(v) for v in value)
    raise ValueError(
        f"expected a count, a range 'a:b' or a list of indices, got a {type(value).__name__}"
    )


def _bounded_int_text(value: int) -> str:
    if abs(value) > MAX_PROTOCOL_INDEX:
        if value.bit_length() > 64:  # never turned into digits: it may have thousands
            shown = f"of about {int(value.bit_length() * 0.30103) + 1} digits"
        else:
            shown = str(value)
        raise ValueError(f"index {shown} is out of range; indices are 1..{MAX_PROTOCOL_INDEX} at most")
    return str(value)


#: Highest frequency index the wire protocol can carry (a u16); a board's own top
#: (``max_frequency_index``, 77 on the paper's board) is lower.
MAX_PROTOCOL_INDEX = 0xFFFF
#: Longest frequency specification accepted, characters.
MAX_SPEC_CHARS = 2_000
#: Most digits read as one number; longer ones are refused without conversion.
MAX_INDEX_DIGITS = 9

_GRAMMAR = "give a count (77), a range (3:40) or a list (1,2,5,9)"
_NUMBER = r"-?[0-9]+"
_RANGE = re.compile(rf"({_NUMBER})[ \t]*:[ \t]*({_NUMBER})")
_SINGLE = re.compile(_NUMBER)


def _short_number(digits: str) -> str:
    return digits if len(digits) <= 12 else f"{digits[:6]}...({len(digits)} digits)"


def _short_text(text: str) -> str:
    """``repr(text)``, cut to about 60 characters (control characters stay escaped)."""
    shown = repr(text)
    return shown if len(shown) <= 64 else shown[:60] + "..."


def parse_frequencies(spec: str, max_index: int | None = None) -> list[int]:
    """Parse a frequency-index specification.

    Every count, index and range is checked against the top index before anything
    is expanded, and overlaps are found by sorting the ranges, so the work is
    bounded by the length of the text and by the top index, whatever the text says.

    Parameters
    ----------
    spec : str
        ``"77"`` (a count: indices 1..77), ``"3:40"`` (inclusive range), or a
        comma-separated list of indices and ranges such as ``"1,2,5,9"`` or
        ``"1:10,20"``.  Digits are ASCII ``0-9`` only; at most
        :data:`MAX_SPEC_CHARS` characters.
    max_index : int, optional
        The board's highest index; indices above it are refused.  Without it the
        protocol's highest index, :data:`MAX_PROTOCOL_INDEX`, applies.

    Returns
    -------
    list of int
        Sorted, distinct indices, all >= 1.

    Raises
    ------
    ConfigError
        For text that is empty, too long or malformed, zero or negative indices,
        ranges that run backwards, duplicates or overlaps, or indices above the top.
    """
    if not isinstance(spec, str):
        try:
            spec = frequency_spec_text(spec)
        except ValueError as exc:
            raise ConfigError(f"frequencies: {exc}") from None
    if len(spec) > MAX_SPEC_CHARS:
        raise ConfigError(
            f"frequencies: the specification is {len(spec)} characters long, more than "
            f"{MAX_SPEC_CHARS}; use ranges (1:77)"
        )
    text = spec.strip()
    if not text:
        raise ConfigError(f"frequencies: empty; {_GRAMMAR}")
    top = MAX_PROTOCOL_INDEX if max_index is None else int(max_index)
    whose = "the protocol's" if max_index is None else "the board's"
    intervals: list[tuple[int, int]] = []
    if re.fullmatch("[0-9]+", text):
        count = _index(text, top, whose, text, what="count")
        if count < 1:
            raise ConfigError(f"frequencies: count {count} must be at least 1")
        intervals.append((1, count))
    else:
        for item in text.split(","):
            item = item.strip(" \t\r\n")
            m = _RANGE.fullmatch(item)
            if m:
                lo = _index(m.group(1), top, whose, text)
                hi = _index(m.group(2), top, whose, text)
                if lo > hi:
                    raise ConfigError(f"frequencies: range {item!r} runs backwards; write {hi}:{lo}")
                intervals.append((lo, hi))
            elif _SINGLE.fullmatch(item):
                n = _index(item, top, whose, text)
                intervals.append((n, n))
            else:
                where = "" if item == text else f" in {_short_text(text)}"
                raise ConfigError(f"frequencies: cannot read {_short_text(item)}{where}; {_GRAMMAR}")
    intervals.sort()
    for (_, prev_hi), (lo, _) in zip(intervals, intervals[1:], strict=False):
        if lo <= prev_hi:
            raise ConfigError(f"frequencies: index {lo} is given twice in {_short_text(text)}")
    indices: list[int] = []
    for lo, hi in intervals:  # distinct and within 1..top: at most `top` indices
        indices.extend(range(lo, hi + 1))
    return indices


def _index(digits: str, top: int, whose: str, text: str, *, what: str = "index") -> int:
    """One number of the grammar, checked against 1..top before it is used."""
    negative = digits.startswith("-")
    body = digits.lstrip("-")
    if negative:
        shown = _short_number(body)
        raise ConfigError(f"frequencies: index -{shown} is not allowed; indices start at 1 (f = n*f0)")
    if len(body.lstrip("0")) > MAX_INDEX_DIGITS:
        raise ConfigError(
            f"frequencies: {what} {_short_number(body)} is above {whose} highest index {top}; "
            f"allowed 1..{top}"
        )
    value = int(body, 10)
    if value == 0 and what == "index":
        raise ConfigError("frequencies: index 0 is not allowed; indices start at 1 (f = n*f0)")
    if value > top:
        raise ConfigError(
            f"frequencies: {what} {value} is above {whose} highest index {top}; allowed 1..{top}"
        )
    return value


_UNITS_US = {"us": 1.0, "µs": 1.0, "μs": 1.0, "ms": 1e3, "s": 1e6}


def parse_duration_us(text: str) -> float:
    """Parse an integration time such as ``47ms``, ``47000us``, ``0.047s`` or ``47000``.

    A bare number is microseconds.  Digits are ASCII only.  Raises
    :class:`ConfigError` for anything else, or for a value too large to be finite.
    """
    m = re.fullmatch(
        r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]{1,4})?)\s*([a-zµμ]*)\s*", str(text), flags=re.ASCII
    )
    if not m or m.group(2) not in {"", *_UNITS_US}:
        raise ConfigError(
            f"integration time: cannot read {_short_text(str(text))}; write e.g. 47ms, 47000us or 0.047s "
            "(a bare number is microseconds)"
        )
    value = float(m.group(1)) * _UNITS_US.get(m.group(2), 1.0)
    if not math.isfinite(value):
        raise ConfigError(f"integration time: {_short_text(str(text))} is too large; write e.g. 47ms")
    return value


def parse_integration_time(text: str) -> float | str:
    """Parse an integration time as :func:`parse_duration_us` does, or ``auto``.

    Returns
    -------
    float or "auto"
        Microseconds, or ``"auto"`` (any case) for a time chosen by auto-exposure
        (:func:`mpitof.capture.exposure.auto_exposure`).

    Raises
    ------
    ConfigError
        For anything else; the message says that ``auto`` is allowed too.
    """
    if str(text).strip().lower() == "auto":
        return "auto"
    try:
        return parse_duration_us(text)
    except ConfigError as exc:
        if "cannot read" in str(exc):
            raise ConfigError(f"{exc}, or auto") from None
        raise


_UNITS_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def parse_length_m(text: str, *, what: str = "length") -> float:
    """Parse a length with its unit, such as ``1cm``, ``10mm`` or ``0.01m``, into metres.

    The unit is required (a bare ``1`` could be any of them); digits are ASCII only.
    The sign is kept, so that the caller can say that a value must be positive.

    Raises
    ------
    ConfigError
        Naming ``what``, for anything else or a value too large to be finite.
    """
    m = re.fullmatch(r"\s*([-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]{1,4})?)\s*([a-z]*)\s*", str(text), flags=re.ASCII)
    if not m or m.group(2) not in _UNITS_M:
        raise ConfigError(
            f"{what}: cannot read {_short_text(str(text))}; write a length with its unit, e.g. 1cm, 10mm or 0.01m"
        )
    value = float(m.group(1)) * _UNITS_M[m.group(2)]
    if not math.isfinite(value):
        raise ConfigError(f"{what}: {_short_text(str(text))} is too large; write e.g. 1cm")
    return value


def parse_time_s(text: str, *, what: str = "time") -> float:
    """Parse a time budget such as ``5s``, ``500ms`` or ``5`` into seconds.

    Units as :func:`parse_duration_us` takes them (``us``, ``ms``, ``s``), but a bare
    number is seconds here: a budget is never microseconds long.

    Raises
    ------
    ConfigError
        Naming ``what``, for anything else.
    """
    body = str(text).strip()
    if re.fullmatch(r"[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]{1,4})?", body, flags=re.ASCII):
        body += "s"
    try:
        return parse_duration_us(body) * 1e-6
    except ConfigError:
        raise ConfigError(
            f"{what}: cannot read {_short_text(str(text))}; write a time, e.g. 5s, 500ms or 5 (seconds)"
        ) from None


#: Example of a region of interest, for messages (the quarter-area window of the 160x120 sensor).
ROI_EXAMPLE = "40:120,30:90"


def parse_roi(text: str) -> tuple[int, int, int, int]:
    """Parse a region of interest ``x0:x1,y0:y1`` in sensor pixels, half-open.

    Returns ``(x0, x1, y0, y1)``.  Whether the window lies inside the sensor is
    checked against the board at capture (:meth:`Camera.set_roi
    <mpitof.driver.Camera.set_roi>`), which knows its size.

    Raises
    ------
    ConfigError
        If the text is not two ``start:stop`` spans of ASCII digits, or a span is
        empty (``stop <= start``); one line that says how to write it.
    """
    raw = str(text)
    m = re.fullmatch(r"\s*([0-9]{1,5})\s*:\s*([0-9]{1,5})\s*,\s*([0-9]{1,5})\s*:\s*([0-9]{1,5})\s*", raw, flags=re.ASCII)
    if not m:
        shown = "an empty value" if not raw.strip() else _short_text(raw)
        raise ConfigError(
            f"region of interest: cannot read {shown}; write x0:x1,y0:y1 in sensor pixels, half-open "
            f"(e.g. {ROI_EXAMPLE}, the middle quarter of a 160x120 sensor)"
        )
    x0, x1, y0, y1 = (int(g, 10) for g in m.groups())
    for axis, start, stop in (("x", x0, x1), ("y", y0, y1)):
        if stop <= start:
            raise ConfigError(
                f"region of interest {x0}:{x1},{y0}:{y1} is empty along {axis} ({start}:{stop}); "
                f"give {axis}0 < {axis}1 (e.g. {ROI_EXAMPLE})"
            )
    return (x0, x1, y0, y1)


def ascii_int(text: str) -> int:
    """``int(text)`` for ASCII decimal digits only (an optional sign, no ``_``).

    Python's ``int()`` also reads other scripts' digits (``'٣'``) and underscores;
    every number mpitof reads from text goes through here or :func:`ascii_float`.

    Raises
    ------
    ValueError
        For anything else, or more than 18 digits.
    """
    if not re.fullmatch(r"\s*[-+]?[0-9]{1,18}\s*", str(text), flags=re.ASCII):
        raise ValueError(f"expected an integer written in ASCII digits 0-9, got {_short_text(str(text))}")
    return int(text, 10)


def ascii_float(text: str) -> float:
    """``float(text)`` for ASCII decimal notation only (``1.5``, ``-2e-3``), finite.

    Raises
    ------
    ValueError
        For anything else (other scripts' digits, ``_``, ``inf``, ``nan``, hex).
    """
    if not re.fullmatch(r"\s*[-+]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]{1,4})?\s*", str(text), flags=re.ASCII):
        raise ValueError(f"expected a number written in ASCII digits 0-9, got {_short_text(str(text))}")
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{_short_text(str(text))} is too large")
    return value

"""Making text from outside (a board, a file) safe to print on a terminal.

A serial number or an error message that a board sends is data, not markup: an
escape sequence in it must not recolour, retitle or rewrite the user's terminal,
nor a newline forge a log line.  :func:`printable` is the one place that turns
such text into something safe to print or log; the driver applies it to every
string it takes from the board.
"""

from __future__ import annotations

import unicodedata

#: Unicode categories escaped: controls, format characters (bidirectional
#: overrides, zero-width characters), surrogates, private use, unassigned, and
#: line or paragraph separators.
_UNSAFE = frozenset({"Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"})


def printable(text: str) -> str:
    """Return ``text`` with every control or invisible character escaped.

    Each such character becomes a Python-style escape (``\\x1b``, ``\\u202e``);
    everything else, including ordinary non-ASCII letters, is kept.

    Parameters
    ----------
    text : str
        Text from outside the program.

    Returns
    -------
    str
        The same text when it was already safe, else its escaped form.

    Examples
    --------
    >>> printable("EMU-1\\x1b[31m")
    'EMU-1\\\\x1b[31m'
    """
    if text.isprintable():
        return text
    return "".join(_escape(ch) if unicodedata.category(ch) in _UNSAFE else ch for ch in text)


def _escape(ch: str) -> str:
    code = ord(ch)
    if code <= 0xFF:
        return f"\\x{code:02x}"
    if code <= 0xFFFF:
        return f"\\u{code:04x}"
    return f"\\U{code:08x}"

"""Text rendered into a pixel mask with a small built-in 5x7 block font.

The wall of the paper's scene carries dark "MIT" lettering.  The emulator draws it
with this font rather than a system font so the mask is the same on every machine
and needs no font files or font cache.
"""

from __future__ import annotations

import numpy as np

from mpitof.errors import ConfigError

#: Glyph rows, top to bottom; ``#`` is ink.  Each glyph is 5 columns by 7 rows.
_GLYPH_ROWS: dict[str, tuple[str, ...]] = {
    " ": (".....", ".....", ".....", ".....", ".....", ".....", "....."),
    "-": (".....", ".....", ".....", "#####", ".....", ".....", "....."),
    ".": (".....", ".....", ".....", ".....", ".....", ".##..", ".##.."),
    "0": (".###.", "#...#", "#..##", "#.#.#", "##..#", "#...#", ".###."),
    "1": ("..#..", ".##..", "..#..", "..#..", "..#..", "..#..", ".###."),
    "2": (".###.", "#...#", "....#", "...#.", "..#..", ".#...", "#####"),
    "3": ("#####", "...#.", "..#..", "...#.", "....#", "#...#", ".###."),
    "4": ("...#.", "..##.", ".#.#.", "#..#.", "#####", "...#.", "...#."),
    "5": ("#####", "#....", "####.", "....#", "....#", "#...#", ".###."),
    "6": ("..##.", ".#...", "#....", "####.", "#...#", "#...#", ".###."),
    "7": ("#####", "....#", "...#.", "..#..", ".#...", ".#...", ".#..."),
    "8": (".###.", "#...#", "#...#", ".###.", "#...#", "#...#", ".###."),
    "9": (".###.", "#...#", "#...#", ".####", "....#", "...#.", ".##.."),
    "A": (".###.", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"),
    "B": ("####.", "#...#", "#...#", "####.", "#...#", "#...#", "####."),
    "C": (".###.", "#...#", "#....", "#....", "#....", "#...#", ".###."),
    "D": ("###..", "#..#.", "#...#", "#...#", "#...#", "#..#.", "###.."),
    "E": ("#####", "#....", "#....", "####.", "#....", "#....", "#####"),
    "F": ("#####", "#....", "#....", "####.", "#....", "#....", "#...."),
    "G": (".###.", "#...#", "#....", "#.###", "#...#", "#...#", ".####"),
    "H": ("#...#", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"),
    "I": (".###.", "..#..", "..#..", "..#..", "..#..", "..#..", ".###."),
    "J": ("..###", "...#.", "...#.", "...#.", "...#.", "#..#.", ".##.."),
    "K": ("#...#", "#..#.", "#.#..", "##...", "#.#..", "#..#.", "#...#"),
    "L": ("#....", "#....", "#....", "#....", "#....", "#....", "#####"),
    "M": ("#...#", "##.##", "#.#.#", "#.#.#", "#...#", "#...#", "#...#"),
    "N": ("#...#", "#...#", "##..#", "#.#.#", "#..##", "#...#", "#...#"),
    "O": (".###.", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."),
    "P": ("####.", "#...#", "#...#", "####.", "#....", "#....", "#...."),
    "Q": (".###.", "#...#", "#...#", "#...#", "#.#.#", "#..#.", ".##.#"),
    "R": ("####.", "#...#", "#...#", "####.", "#.#..", "#..#.", "#...#"),
    "S": (".####", "#....", "#....", ".###.", "....#", "....#", "####."),
    "T": ("#####", "..#..", "..#..", "..#..", "..#..", "..#..", "..#.."),
    "U": ("#...#", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."),
    "V": ("#...#", "#...#", "#...#", "#...#", "#...#", ".#.#.", "..#.."),
    "W": ("#...#", "#...#", "#...#", "#.#.#", "#.#.#", "#.#.#", ".#.#."),
    "X": ("#...#", "#...#", ".#.#.", "..#..", ".#.#.", "#...#", "#...#"),
    "Y": ("#...#", "#...#", ".#.#.", "..#..", "..#..", "..#..", "..#.."),
    "Z": ("#####", "....#", "...#.", "..#..", ".#...", "#....", "#####"),
}

GLYPH_WIDTH = 5
GLYPH_HEIGHT = 7
#: Blank columns between two glyphs.
GLYPH_SPACING = 1

#: The characters the font can draw (lower-case letters are drawn as upper case).
SUPPORTED_CHARACTERS = "".join(sorted(_GLYPH_ROWS))


def _glyph_bitmap(text: str) -> np.ndarray:
    """(7, n_cols) bool bitmap of ``text`` with one blank column between glyphs."""
    pitch = GLYPH_WIDTH + GLYPH_SPACING
    bitmap = np.zeros((GLYPH_HEIGHT, pitch * len(text) - GLYPH_SPACING), dtype=bool)
    for i, char in enumerate(text):
        rows = _GLYPH_ROWS[char]
        bitmap[:, i * pitch : i * pitch + GLYPH_WIDTH] = np.array(
            [[c == "#" for c in row] for row in rows], dtype=bool
        )
    return bitmap


def text_mask(
    text: str,
    *,
    height: int,
    width: int,
    center_x: float = 0.5,
    center_y: float = 0.5,
    text_height: float = 0.5,
) -> np.ndarray:
    """Mask of the pixels inked by ``text`` drawn in the block font.

    Parameters
    ----------
    text : str
        Characters from :data:`SUPPORTED_CHARACTERS`; lower case is drawn as upper.
    height, width : int
        Image size in pixels.
    center_x, center_y : float
        Centre of the text box in normalised image coordinates (0 = left/top edge,
        1 = right/bottom edge).
    text_height : float
        Glyph height as a fraction of the image height, in (0, 1].

    Returns
    -------
    mask : (height, width) bool ndarray
        True where a glyph has ink.  A pixel is inked when its centre falls in an
        inked cell of the glyph grid (square cells, ``text_height * height / 7``
        pixels on a side).  Text that runs past the image edge is cut off.

    Raises
    ------
    ConfigError
        If ``text`` holds a character the font lacks.
    """
    upper = text.upper()
    missing = sorted({c for c in upper if c not in _GLYPH_ROWS})
    if missing:
        raise ConfigError(
            f"text {text!r}: the block font cannot draw {''.join(missing)!r}; "
            f"supported characters are {SUPPORTED_CHARACTERS!r}"
        )
    if not 0.0 < text_height <= 1.0:
        raise ConfigError(f"text_height must be in (0, 1], got {text_height}")
    if not upper:
        return np.zeros((height, width), dtype=bool)
    bitmap = _glyph_bitmap(upper)
    cell_px = text_height * height / GLYPH_HEIGHT
    left_px = center_x * width - bitmap.shape[1] * cell_px / 2.0
    top_px = center_y * height - GLYPH_HEIGHT * cell_px / 2.0
    col = np.floor((np.arange(width) + 0.5 - left_px) / cell_px).astype(np.int64)
    row = np.floor((np.arange(height) + 0.5 - top_px) / cell_px).astype(np.int64)
    col_ok = (col >= 0) & (col < bitmap.shape[1])
    row_ok = (row >= 0) & (row < GLYPH_HEIGHT)
    mask = np.zeros((height, width), dtype=bool)
    inside = np.ix_(row_ok, col_ok)
    mask[inside] = bitmap[np.ix_(row[row_ok], col[col_ok])]
    return mask

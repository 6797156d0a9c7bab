"""A colour bar with labels for ``service.render``'s pictures, and the small bitmap
font it writes with (5x7 glyphs, upper case and ``t``, digits and a little punctuation:
no font file or imaging library needed).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# 5x7 glyphs, one string of 7 rows of 5 columns each ('#' = ink)
_GLYPHS: dict[str, str] = {
    "0": ".###.#...##..###.#.###..##...#.###.",
    "1": "..#...##....#....#....#....#...###.",
    "2": ".###.#...#....#...#...#...#...#####",
    "3": "#####...#...#.....#.....##...#.###.",
    "4": "...#...##..#.#.#..#.#####...#....#.",
    "5": "######....####.....#....##...#.###.",
    "6": "..##..#...#....####.#...##...#.###.",
    "7": "#####....#...#...#...#....#....#...",
    "8": ".###.#...##...#.###.#...##...#.###.",
    "9": ".###.#...##...#.####....#...#..##..",
    ".": "...............................##..",
    ",": ".....................##....#...#...",
    "-": "................###................",
    "+": ".......#....#..#####..#....#.......",
    "=": "..........#####.....#####..........",
    "(": "...#...#...#....#....#.....#.....#.",
    ")": ".#.....#.....#....#....#...#...#...",
    "%": "##...##..#...#...#...#...#..##...##",
    "/": ".....#...#...#...#...#...#.........",
    ":": ".....##...##.......##...##.........",
    " ": "...................................",
    "t": ".#....#...####..#....#....#..#..##.",
    "A": ".###.#...##...#######...##...##...#",
    "B": "####.#...##...#####.#...##...#####.",
    "C": ".###.#...##....#....#....#...#.###.",
    "D": "###..#..#.#...##...##...##..#.###..",
    "E": "######....#....####.#....#....#####",
    "F": "######....#....####.#....#....#....",
    "G": ".###.#...##....#.####...##...#.####",
    "H": "#...##...##...#######...##...##...#",
    "I": ".###...#....#....#....#....#...###.",
    "J": "..###...#....#....#....#.#..#..##..",
    "K": "#...##..#.#.#..##...#.#..#..#.#...#",
    "L": "#....#....#....#....#....#....#####",
    "M": "#...###.###.#.##...##...##...##...#",
    "N": "#...##...###..##.#.##..###...##...#",
    "O": ".###.#...##...##...##...##...#.###.",
    "P": "####.#...##...#####.#....#....#....",
    "Q": ".###.#...##...##...##.#.##..#..##.#",
    "R": "####.#...##...#####.#.#..#..#.#...#",
    "S": ".####.....#.....###.....#....#####.",
    "T": "#####..#....#....#....#....#....#..",
    "U": "#...##...##...##...##...##...#.###.",
    "V": "#...##...##...##...##...#.#.#...#..",
    "W": "#...##...##...##.#.##.#.##.#.#.#.#.",
    "X": "#...##...#.#.#...#...#.#.#...##...#",
    "Y": "#...##...#.#.#...#....#....#....#..",
    "Z": "#####....#...#...#...#...#....#####",
}
_FONT = {
    c: np.array([[ch == "#" for ch in g.ljust(35, ".")[r * 5 : r * 5 + 5]] for r in range(7)])
    for c, g in _GLYPHS.items()
}


def text_size(text: str, scale: int) -> tuple[int, int]:
    """(width, height) in pixels of ``text`` at ``scale`` (one glyph cell: 6 x 8)."""
    return 6 * scale * len(text) - scale, 7 * scale


def draw_text(
    img: np.ndarray, x: int, y: int, text: str, *, scale: int = 1, color=(0, 0, 0)
) -> None:
    """Write ``text`` (letters upper-cased but ``t``; unknown characters as spaces)
    with its top-left corner at (x, y), clipped to the image."""
    h, w = img.shape[:2]
    for i, ch in enumerate(text):
        glyph = _FONT.get(ch, _FONT.get(ch.upper(), _FONT[" "]))
        big = np.kron(glyph, np.ones((scale, scale), dtype=bool))
        gx, gy = x + i * 6 * scale, y
        x0, y0 = max(gx, 0), max(gy, 0)
        x1, y1 = min(gx + big.shape[1], w), min(gy + big.shape[0], h)
        if x0 >= x1 or y0 >= y1:
            continue
        sub = big[y0 - gy : y1 - gy, x0 - gx : x1 - gx]
        img[y0:y1, x0:x1][sub] = color


def format_value(v: float) -> str:
    """Compact label of a number: 4 significant digits, no trailing zeros."""
    if v == 0 or not np.isfinite(v):
        return "0" if v == 0 else str(v)
    s = f"{v:.4g}"
    if "e" in s:
        m, e = s.split("e")
        return f"{m}E{int(e)}"
    return s


@dataclass(frozen=True)
class ColorBar:
    """A vertical colour bar: ``colors(u)`` maps (n,) values in 0..1 (bottom..top)
    to (n, 3) RGB; ``ticks`` are (u, label) pairs; ``title`` (one or two lines)
    goes above the bar."""

    colors: Callable[[np.ndarray], np.ndarray]
    ticks: tuple[tuple[float, str], ...]
    title: tuple[str, ...] = ()

    def width(self, scale: int) -> int:
        """Pixels the bar takes at the right of the picture (labels included)."""
        label = max((text_size(t, scale)[0] for _, t in self.ticks), default=0)
        head = max((text_size(t, scale)[0] for t in self.title), default=0)
        return max(14 * scale + 6 * scale + label, head) + 12 * scale

    def draw(self, img: np.ndarray, scale: int) -> None:
        """Draw it into the right-hand ``width(scale)`` pixels of ``img``."""
        h, w = img.shape[:2]
        x0 = w - self.width(scale) + 4 * scale
        top = 10 * scale + len(self.title) * 10 * scale
        bottom = h - 12 * scale
        for i, line in enumerate(self.title):
            draw_text(img, x0, 6 * scale + i * 10 * scale, line, scale=scale, color=(40, 40, 40))
        if bottom - top < 8:
            return
        bw = 14 * scale
        u = np.linspace(1.0, 0.0, bottom - top)
        rgb = np.clip(self.colors(u), 0, 255).astype(np.uint8)
        img[top:bottom, x0 : x0 + bw] = rgb[:, None, :]
        frame = (90, 90, 90)
        img[top - 1, x0 - 1 : x0 + bw + 1] = frame
        img[bottom, x0 - 1 : x0 + bw + 1] = frame
        img[top - 1 : bottom + 1, x0 - 1] = frame
        img[top - 1 : bottom + 1, x0 + bw] = frame
        th = text_size("0", scale)[1]
        for pos, label in self.ticks:
            y = round(bottom - 1 - float(np.clip(pos, 0, 1)) * (bottom - top - 1))
            img[y, x0 + bw : x0 + bw + 3 * scale] = frame
            draw_text(img, x0 + bw + 5 * scale, y - th // 2, label, scale=scale, color=(30, 30, 30))

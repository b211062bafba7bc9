"""A few inline-SVG chart primitives for the self-contained HTML report.

Written by hand on purpose: the report must open offline with no external
resources, and matplotlib (the usual choice) is not a dependency of the
project. Only what the report needs is here: linear/log axes, polylines,
marks, box plots, and text. Coordinates in data units are mapped to pixels by
:class:`Axes`.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from html import escape
from typing import Iterable, Sequence

import numpy as np


def _f(v: float) -> str:
    return f"{v:.1f}"


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values covering ``[lo, hi]``."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    start = math.ceil(lo / step) * step
    out = []
    v = start
    while v <= hi + 1e-9 * step:
        out.append(round(v, 10))
        v += step
    return out


@dataclass
class Axes:
    """A plotting area of ``width`` x ``height`` px with margins, in data coordinates."""

    xlim: tuple[float, float]
    ylim: tuple[float, float]
    width: int = 360
    height: int = 260
    margin: tuple[int, int, int, int] = (20, 15, 40, 55)  #: top, right, bottom, left (px)
    logy: bool = False
    equal: bool = False
    title: str = ""
    xlabel: str = ""
    ylabel: str = ""
    clip: bool = False  #: clip what is drawn to the plotting area (lines that leave it are cut at its edge)
    parts: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.logy:
            self.ylim = (math.log10(self.ylim[0]), math.log10(self.ylim[1]))
        if self.equal:
            (x0, x1), (y0, y1) = self.xlim, self.ylim
            pw, ph = self._pw(), self._ph()
            sx, sy = (x1 - x0) / pw, (y1 - y0) / ph
            s = max(sx, sy)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            self.xlim = (cx - s * pw / 2, cx + s * pw / 2)
            self.ylim = (cy - s * ph / 2, cy + s * ph / 2)

    def _pw(self) -> float:
        return self.width - self.margin[1] - self.margin[3]

    def _ph(self) -> float:
        return self.height - self.margin[0] - self.margin[2]

    def px(self, x: np.ndarray | float) -> np.ndarray:
        x0, x1 = self.xlim
        return self.margin[3] + (np.asarray(x, dtype=float) - x0) / (x1 - x0) * self._pw()

    def py(self, y: np.ndarray | float) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        if self.logy:
            y = np.log10(np.maximum(y, 1e-300))
        y0, y1 = self.ylim
        return self.margin[0] + (1.0 - (y - y0) / (y1 - y0)) * self._ph()

    # -- drawing -----------------------------------------------------------
    def polyline(self, x: Sequence[float], y: Sequence[float], color: str, width: float = 1.5,
                 dash: str | None = None, opacity: float = 1.0) -> None:
        xs, ys = self.px(x), self.py(y)
        ok = np.isfinite(xs) & np.isfinite(ys)
        if ok.sum() < 2:
            return
        pts = " ".join(f"{_f(a)},{_f(b)}" for a, b in zip(xs[ok], ys[ok]))
        d = f' stroke-dasharray="{dash}"' if dash else ""
        self.parts.append(f'<polyline fill="none" stroke="{color}" stroke-width="{width}" '
                          f'stroke-opacity="{opacity}"{d} points="{pts}"/>')

    def marks(self, x: Sequence[float], y: Sequence[float], color: str, r: float = 2.0) -> None:
        xs, ys = self.px(x), self.py(y)
        # one path of tiny circles is far lighter than one element per mark
        segs = "".join(f"M{_f(a - r)},{_f(b)}a{r},{r} 0 1,0 {2 * r},0a{r},{r} 0 1,0 {-2 * r},0"
                       for a, b in zip(xs, ys) if math.isfinite(a) and math.isfinite(b))
        if segs:
            self.parts.append(f'<path fill="{color}" stroke="none" d="{segs}"/>')

    def hline(self, y: float, color: str, label: str = "", dash: str = "4,3") -> None:
        yy = float(self.py(y))
        x0, x1 = self.margin[3], self.width - self.margin[1]
        self.parts.append(f'<line x1="{x0}" x2="{x1}" y1="{_f(yy)}" y2="{_f(yy)}" stroke="{color}" '
                          f'stroke-dasharray="{dash}"/>')
        if label:
            self.text(x1 - 2, yy - 3, label, anchor="end", size=10, color=color, pixel=True)

    def rect(self, x0: float, x1: float, y0: float, y1: float, fill: str, stroke: str = "#000") -> None:
        a, b = sorted((float(self.px(x0)), float(self.px(x1))))
        c, d = sorted((float(self.py(y0)), float(self.py(y1))))
        self.parts.append(f'<rect x="{_f(a)}" y="{_f(c)}" width="{_f(b - a)}" height="{_f(d - c)}" '
                          f'fill="{fill}" stroke="{stroke}"/>')

    def segment(self, x0: float, y0: float, x1: float, y1: float, color: str = "#000", width: float = 1.0) -> None:
        self.parts.append(f'<line x1="{_f(float(self.px(x0)))}" y1="{_f(float(self.py(y0)))}" '
                          f'x2="{_f(float(self.px(x1)))}" y2="{_f(float(self.py(y1)))}" stroke="{color}" '
                          f'stroke-width="{width}"/>')

    def text(self, x: float, y: float, s: str, anchor: str = "middle", size: int = 11, color: str = "#222",
             pixel: bool = False, rotate: float = 0.0) -> None:
        if not pixel:
            x, y = float(self.px(x)), float(self.py(y))
        rot = f' transform="rotate({rotate} {_f(x)} {_f(y)})"' if rotate else ""
        self.parts.append(f'<text x="{_f(x)}" y="{_f(y)}" font-size="{size}" text-anchor="{anchor}" '
                          f'fill="{color}"{rot}>{escape(s)}</text>')

    def spans(self, x0: Sequence[float], x1: Sequence[float], y0: float, y1: float, fill: str) -> None:
        """Filled rectangles ``[x0[i], x1[i]] x [y0, y1]`` (data units) as one path: a timeline strip."""
        a, b = self.px(np.asarray(x0, float)), self.px(np.asarray(x1, float))
        top, bot = sorted((float(self.py(y0)), float(self.py(y1))))
        segs = "".join(f"M{_f(u)},{_f(top)}H{_f(max(v, u + 0.6))}V{_f(bot)}H{_f(u)}Z"
                       for u, v in zip(a, b) if math.isfinite(u) and math.isfinite(v))
        if segs:
            self.parts.append(f'<path fill="{fill}" stroke="none" d="{segs}"/>')

    def box(self, x: float, samples: np.ndarray, width: float, fill: str) -> None:
        """Box (quartiles), median line, whiskers at the 1st/99th percentiles."""
        q1, q2, q3, lo, hi = np.percentile(samples, [25, 50, 75, 1, 99])
        self.segment(x, lo, x, q1)
        self.segment(x, q3, x, hi)
        self.segment(x - width / 4, lo, x + width / 4, lo)
        self.segment(x - width / 4, hi, x + width / 4, hi)
        self.rect(x - width / 2, x + width / 2, q1, q3, fill)
        self.segment(x - width / 2, q2, x + width / 2, q2, color="#000", width=2.0)

    def svg(self, xticks: Iterable[tuple[float, str]] | None = None,
            yticks: Iterable[float | tuple[float, str]] | None = None) -> str:
        """The chart as one ``<svg>``; axis titles carry ``class="xlabel"`` / ``class="ylabel"``."""
        w, h = self.width, self.height
        top, right, bottom, left = self.margin
        out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" '
               f'font-family="sans-serif" role="img" aria-label="{escape(self.title)}">']
        out.append(f'<rect x="{left}" y="{top}" width="{w - left - right}" height="{h - top - bottom}" '
                   f'fill="#fff" stroke="#888"/>')
        if xticks is None:
            xticks = [(v, f"{v:g}") for v in nice_ticks(*self.xlim)]
        for v, lab in xticks:
            xx = float(self.px(v))
            if left - 0.5 <= xx <= w - right + 0.5:
                out.append(f'<line x1="{_f(xx)}" x2="{_f(xx)}" y1="{h - bottom}" y2="{h - bottom + 4}" stroke="#444"/>')
                out.append(f'<text x="{_f(xx)}" y="{h - bottom + 15}" font-size="10" text-anchor="middle">{escape(lab)}</text>')
        if yticks is None:
            if self.logy:
                yticks = [10.0 ** e for e in range(math.floor(self.ylim[0]), math.ceil(self.ylim[1]) + 1)]
            else:
                yticks = nice_ticks(*self.ylim)
        for tick in yticks:
            v, lab = tick if isinstance(tick, tuple) else (tick, f"{tick:g}")
            yy = float(self.py(v))
            if top - 0.5 <= yy <= h - bottom + 0.5:
                out.append(f'<line x1="{left}" x2="{w - right}" y1="{_f(yy)}" y2="{_f(yy)}" stroke="#eee"/>')
                out.append(f'<text x="{left - 4}" y="{_f(yy + 3)}" font-size="10" text-anchor="end">{escape(lab)}</text>')
        if self.clip:
            body = "".join(self.parts)
            cid = f"clip{zlib.crc32(body.encode()):08x}"  # deterministic, distinct per drawing
            out.append(f'<clipPath id="{cid}"><rect x="{left}" y="{top}" width="{w - left - right}" '
                       f'height="{h - top - bottom}"/></clipPath><g clip-path="url(#{cid})">{body}</g>')
        else:
            out.extend(self.parts)
        if self.title:
            out.append(f'<text x="{left + (w - left - right) / 2:.1f}" y="{top - 6}" font-size="12" '
                       f'text-anchor="middle" font-weight="bold">{escape(self.title)}</text>')
        if self.xlabel:
            out.append(f'<text class="xlabel" x="{left + (w - left - right) / 2:.1f}" y="{h - 6}" font-size="11" '
                       f'text-anchor="middle">{escape(self.xlabel)}</text>')
        if self.ylabel:
            cy = top + (h - top - bottom) / 2
            out.append(f'<text class="ylabel" x="12" y="{cy:.1f}" font-size="11" text-anchor="middle" '
                       f'transform="rotate(-90 12 {cy:.1f})">{escape(self.ylabel)}</text>')
        out.append("</svg>")
        return "".join(out)


def zero_based_ticks(hi: float, n: int = 5) -> list[float]:
    """Ticks from 0 up to the first round value at or above ``hi`` (so both ends of the axis are labelled)."""
    hi = hi if math.isfinite(hi) and hi > 0 else 1.0
    ticks = nice_ticks(0.0, hi, n)
    if ticks[-1] < hi - 1e-12:
        step = ticks[1] - ticks[0] if len(ticks) > 1 else hi
        ticks.append(round(ticks[-1] + step, 10))
    return ticks

"""Small line charts as PNG with OpenCV (matplotlib is not a dependency): panels side by side."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148)]  # BGR
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass
class Panel:
    title: str
    xlabel: str
    ylabel: str
    series: dict[str, tuple[list[float], list[float]]]
    hlines: dict[str, float] = field(default_factory=dict)  # label → y (a target)
    logx: bool = False
    logy: bool = False


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if hi <= lo:
        hi = lo + 1
    raw = (hi - lo) / n
    mag = 10 ** np.floor(np.log10(raw))
    step = min((s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw), default=raw)
    start = np.floor(lo / step) * step
    return [float(x) for x in np.arange(start, hi + step * 0.5, step)]


def _label(v: float) -> str:
    return f"{v:g}" if abs(v) < 1e6 else f"{v:.0e}"


def draw(panels: list[Panel], path: Path, *, width: int = 520, height: int = 400, title: str = "") -> None:
    top = 40 if title else 10
    img = np.full((height + top, width * len(panels), 3), 255, np.uint8)
    if title:
        cv2.putText(img, title, (12, 28), FONT, 0.65, (0, 0, 0), 1, cv2.LINE_AA)
    for k, panel in enumerate(panels):
        _panel(img, panel, k * width, top, width, height)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def _panel(img, p: Panel, x0: int, y0: int, w: int, h: int) -> None:
    left, right, top, bottom = 62, 16, 48, 52
    ax0, ay0, ax1, ay1 = x0 + left, y0 + top, x0 + w - right, y0 + h - bottom
    xs = [x for xs_, _ in p.series.values() for x in xs_]
    ys = [y for _, ys_ in p.series.values() for y in ys_ if y is not None] + list(p.hlines.values())
    if not xs or not ys:
        return
    fx = np.log2 if p.logx else (lambda v: np.asarray(v, float))
    xlo, xhi = float(np.min(fx(xs))), float(np.max(fx(xs)))
    if xhi == xlo:
        xhi = xlo + 1
    if p.logy:
        pos = [y for y in ys if y > 0] or [1.0]
        lo, hi = np.floor(np.log10(min(pos))), np.ceil(np.log10(max(pos) * 1.01))
        hi = max(hi, lo + 1)
        yticks = [float(10**e) for e in np.arange(lo, hi + 1)]
        fy = lambda y: np.log10(max(y, yticks[0]))  # noqa: E731
    else:
        yticks = _nice_ticks(0.0, max(ys) * 1.08)
        fy = lambda y: y  # noqa: E731
    ylo, yhi = fy(yticks[0]), fy(yticks[-1])

    def px(x: float, y: float) -> tuple[int, int]:
        u = (float(fx([x])[0]) - xlo) / (xhi - xlo)
        v = (fy(y) - ylo) / (yhi - ylo)
        return int(ax0 + u * (ax1 - ax0)), int(ay1 - v * (ay1 - ay0))

    cv2.putText(img, p.title, (x0 + 10, y0 + 18), FONT, 0.52, (0, 0, 0), 1, cv2.LINE_AA)
    for t in yticks:
        _, yy = px(xs[0], t)
        cv2.line(img, (ax0, yy), (ax1, yy), (228, 228, 228), 1)
        cv2.putText(img, _label(t), (x0 + 6, yy + 4), FONT, 0.38, (60, 60, 60), 1, cv2.LINE_AA)
    for x in sorted(set(xs)):
        xx, _ = px(x, yticks[0])
        cv2.line(img, (xx, ay1), (xx, ay1 + 4), (60, 60, 60), 1)
        cv2.putText(img, _label(x), (xx - 8, ay1 + 18), FONT, 0.38, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, (ax0, ay0), (ax1, ay1), (90, 90, 90), 1)
    cv2.putText(img, p.xlabel, (ax0 + (ax1 - ax0) // 2 - 40, ay1 + 40), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, p.ylabel, (ax0 + 4, ay0 - 6), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for label, y in p.hlines.items():
        _, yy = px(xs[0], y)
        for xx in range(ax0, ax1, 10):
            cv2.line(img, (xx, yy), (min(xx + 5, ax1), yy), (0, 0, 200), 1)
        cv2.putText(img, label, (ax1 - 120, yy - 5), FONT, 0.38, (0, 0, 200), 1, cv2.LINE_AA)
    legend_y = ay0 + 16
    for i, (label, (sx, sy)) in enumerate(p.series.items()):
        colour = COLOURS[i % len(COLOURS)]
        pts = [px(x, y) for x, y in zip(sx, sy, strict=True) if y is not None]
        for a, b in itertools.pairwise(pts):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for q in pts:
            cv2.circle(img, q, 4, colour, -1, cv2.LINE_AA)
        cv2.line(img, (ax0 + 8, legend_y - 4), (ax0 + 28, legend_y - 4), colour, 2)
        cv2.putText(img, label, (ax0 + 34, legend_y), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        legend_y += 16

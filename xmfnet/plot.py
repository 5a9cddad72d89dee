"""Training-curve PNGs drawn with numpy + OpenCV (no matplotlib dependency)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import cv2
import numpy as np

_COLOURS = [(200, 90, 30), (40, 140, 40), (30, 30, 200), (160, 60, 160), (20, 150, 190), (90, 90, 90),
            (0, 200, 255), (120, 40, 0), (180, 180, 0)]  # BGR
_SKIP = {"kind", "epoch", "step", "phase", "lr", "samples_per_s", "epoch_time_s", "val_pairs"}


def _nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    span = hi - lo
    step = 10 ** math.floor(math.log10(span / n)) if span > 0 else 1.0
    for m in (1, 2, 5, 10):
        if span / (m * step) <= n:
            step *= m
            break
    return np.arange(math.ceil(lo / step) * step, hi + 1e-12, step)


def _panel(series: dict[str, tuple[np.ndarray, np.ndarray]], title: str, xlabel: str,
           size: tuple[int, int] = (480, 640)) -> np.ndarray:
    """One line chart. series: name -> (x (n,), y (n,)). Returns (H, W, 3) uint8 BGR."""
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 40, 50
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, title, (left, 25), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    pts = [(x, y) for x, y in series.values() if len(x)]
    if not pts:
        return img
    xs = np.concatenate([p[0] for p in pts]).astype(float)
    ys = np.concatenate([p[1] for p in pts]).astype(float)
    finite = np.isfinite(ys)
    x0, x1 = float(xs.min()), float(xs.max())
    y0, y1 = (float(ys[finite].min()), float(ys[finite].max())) if finite.any() else (0.0, 1.0)
    if x1 == x0:
        x1 = x0 + 1
    if y1 == y0:
        y0, y1 = y0 - 0.5, y1 + 0.5
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def to_px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        px = left + (x - x0) / (x1 - x0) * (w - left - right)
        py = h - bottom - (y - y0) / (y1 - y0) * (h - top - bottom)
        return np.stack([px, py], -1).round().astype(np.int32)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for ty in _nice_ticks(y0, y1):
        p = to_px(np.array([x0]), np.array([ty]))[0]
        cv2.line(img, (left, p[1]), (w - right, p[1]), (225, 225, 225), 1)
        cv2.putText(img, f"{ty:.3g}", (5, p[1] + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for tx in _nice_ticks(x0, x1):
        p = to_px(np.array([tx]), np.array([y0]))[0]
        cv2.putText(img, f"{tx:.4g}", (p[0] - 10, h - bottom + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (w // 2 - 20, h - 10), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, (x, y)) in enumerate(series.items()):
        colour = _COLOURS[i % len(_COLOURS)]
        keep = np.isfinite(y)
        if keep.sum() >= 2:
            cv2.polylines(img, [to_px(x[keep].astype(float), y[keep].astype(float))], False, colour, 1, cv2.LINE_AA)
        elif keep.sum() == 1:
            cv2.circle(img, tuple(int(v) for v in to_px(x[keep].astype(float), y[keep].astype(float))[0]), 3, colour, -1)
        cv2.putText(img, name, (w - right - 150, top + 18 + 16 * i), font, 0.45, colour, 1, cv2.LINE_AA)
    return img


def line_chart(series: dict[str, tuple[np.ndarray, np.ndarray]], title: str, xlabel: str,
               size: tuple[int, int] = (480, 640)) -> np.ndarray:
    """A line chart with a legend: series maps a name to (x (n,), y (n,)). Returns (H, W, 3)
    uint8 BGR (``cv2.imwrite`` it)."""
    return _panel(series, title, xlabel, size)


def plot_training_curves(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Draw a trainer's ``metrics.jsonl`` as four line charts side by side.

    Panels: the per-step losses against the step (the combined "loss" only when it is the
    single term, since weak-mode phases alternate between different losses); the epoch
    means of the losses; the validation CD x 10^3 per epoch; the validation F-score per epoch
    (each on its own axis: their scales differ by orders of magnitude).

    Returns:
        The PNG path (1920 x 480).
    """
    steps: dict[str, list[tuple[float, float]]] = {}
    epochs: dict[str, list[tuple[float, float]]] = {}
    val: dict[str, list[tuple[float, float]]] = {}
    for line in Path(metrics_path).read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        is_step = rec.get("kind") == "step"
        for k, v in rec.items():
            if k in _SKIP or not isinstance(v, (int, float)):
                continue
            dest = steps if is_step else (val if k.startswith("val_") else epochs)
            dest.setdefault(k, []).append((rec["step"] if is_step else rec["epoch"], v))
    for d in (steps, epochs):
        if len(d) > 1:
            d.pop("loss", None)

    def arrays(d: dict[str, list[tuple[float, float]]]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {k: (np.array([a for a, _ in v]), np.array([b for _, b in v])) for k, v in d.items()}

    size = (480, 480)
    val_cd = {k: v for k, v in val.items() if k == "val_cd"}
    val_f = {k: v for k, v in val.items() if k == "val_fscore"}
    img = np.concatenate([_panel(arrays(steps), "training losses per step", "step", size),
                          _panel(arrays(epochs), "epoch mean losses", "epoch", size),
                          _panel(arrays(val_cd), "validation CD x1e3" if val_cd else "no validation", "epoch", size),
                          _panel(arrays(val_f), "validation F-score" if val_f else "no validation", "epoch", size)],
                         axis=1)
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(png_path), img):
        raise OSError(f"could not write {png_path}")
    return png_path

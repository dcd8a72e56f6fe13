"""Pictures of plans: the map, log-μ as a colour map, the path, start and goal."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw

# viridis anchors (matplotlib's perceptually uniform map, sampled at 9 points)
_ANCHORS = np.array([
    [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
    [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37],
], dtype=np.float64)


def colormap(t: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] to RGB uint8 (viridis)."""
    t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0) * (len(_ANCHORS) - 1)
    i = np.minimum(t.astype(np.int64), len(_ANCHORS) - 2)
    f = (t - i)[..., None]
    rgb = _ANCHORS[i] * (1 - f) + _ANCHORS[i + 1] * f
    return rgb.astype(np.uint8)


def render(
    occupied: np.ndarray,
    log_mu: np.ndarray | None = None,
    paths: Sequence[tuple[Sequence[tuple[int, int]], tuple[int, int, int]]] = (),
    start: tuple[int, int] | None = None,
    goals: Sequence[tuple[int, int]] = (),
    scale: int | None = None,
) -> Image.Image:
    """An RGB picture: obstacles black, free cells coloured by log μ (or white),
    unreachable free cells grey, each path drawn in its colour, start green,
    goals red."""
    occ = np.asarray(occupied, dtype=bool)
    h, w = occ.shape
    if scale is None:
        scale = max(1, min(16, 768 // max(h, w)))
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    if log_mu is not None:
        fin = np.isfinite(log_mu) & ~occ
        if fin.any():
            lo = float(log_mu[fin].min())
            t = np.zeros((h, w))
            if lo < 0:
                t[fin] = 1.0 - log_mu[fin] / lo
            else:
                t[fin] = 1.0
            img[fin] = colormap(t[fin])
        img[~fin & ~occ] = (170, 170, 170)
    img[occ] = (0, 0, 0)
    im = Image.fromarray(img, "RGB").resize((w * scale, h * scale), Image.NEAREST)
    d = ImageDraw.Draw(im)

    def centre(rc: tuple[int, int]) -> tuple[float, float]:
        return (rc[1] + 0.5) * scale, (rc[0] + 0.5) * scale

    for cells, colour in paths:
        pts = [centre(tuple(c)) for c in cells]
        if len(pts) >= 2:
            d.line(pts, fill=colour, width=max(1, scale // 3))
    rad = max(2, scale // 2 + 1)
    for g in goals:
        x, y = centre(tuple(g))
        d.rectangle([x - rad, y - rad, x + rad, y + rad], fill=(230, 30, 30), outline=(255, 255, 255))
    if start is not None:
        x, y = centre(tuple(start))
        d.ellipse([x - rad, y - rad, x + rad, y + rad], fill=(30, 200, 30), outline=(255, 255, 255))
    return im


def save_plan_png(path: str | Path, occupied: np.ndarray, log_mu: np.ndarray | None,
                  cells: Sequence[tuple[int, int]], start: tuple[int, int],
                  goals: Sequence[tuple[int, int]]) -> None:
    render(occupied, log_mu, [(cells, (255, 40, 40))], start, goals).save(str(path))


__all__ = ["colormap", "render", "save_plan_png"]

"""Small geometric helpers shared by planning, metrics and figures.

Coordinates are image pixels, (x, y), x to the right, y down, origin at the
top-left pixel's centre (OpenCV's convention: pixel (i, j) is centred on x=j, y=i).
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["polyline_length", "arc_length", "resample_polyline", "swept_mask", "point_segment_distance", "distance_to_path"]


def polyline_length(points: np.ndarray) -> float:
    """Length in pixels of a polyline given as an (N, 2) array (0 for N < 2)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return 0.0
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative length (px) along a polyline at each of its (N, 2) points, 0 at the first."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])


def resample_polyline(points: np.ndarray, step_px: float) -> np.ndarray:
    """Points along the polyline at most ``step_px`` apart, vertices kept, ends included."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return pts.copy()
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    counts = np.maximum(1, np.ceil(seg_len / step_px).astype(int))
    # t in [0, 1) for each sub-step of each segment, then the final vertex.
    idx = np.repeat(np.arange(len(seg)), counts)
    t = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)) / np.repeat(counts, counts)
    out = pts[idx] + seg[idx] * t[:, None]
    return np.vstack([out, pts[-1:]])


def swept_mask(shape: Sequence[int], polylines: Iterable[np.ndarray], radius_px: float) -> np.ndarray:
    """Boolean (H, W) image of the pixels whose centre lies within ``radius_px`` of any polyline.

    This is what a laser spot of diameter ``2 * radius_px`` sweeps when its centre
    follows the polylines. A one-point polyline is a single shot.
    """
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w), dtype=bool)
    # Sampling at radius/10 keeps the distance error below radius/800 (chord sagitta).
    step = max(0.05, radius_px / 10.0)
    samples = [resample_polyline(p, step) for p in polylines if len(np.asarray(p).reshape(-1, 2))]
    if not samples:
        return out
    pts = np.vstack(samples)
    x0 = max(0, int(np.floor(pts[:, 0].min() - radius_px)))
    x1 = min(w - 1, int(np.ceil(pts[:, 0].max() + radius_px)))
    y0 = max(0, int(np.floor(pts[:, 1].min() - radius_px)))
    y1 = min(h - 1, int(np.ceil(pts[:, 1].max() + radius_px)))
    if x1 < x0 or y1 < y0:
        return out
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    centres = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
    dist, _ = cKDTree(pts).query(centres, distance_upper_bound=radius_px + 1e-9)
    out[y0 : y1 + 1, x0 : x1 + 1] = (dist <= radius_px + 1e-9).reshape(ys.shape)
    return out


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each of the (N, 2) ``points`` to the segments a[i]-b[i], as an (N, M) array."""
    p = np.asarray(points, dtype=float)[:, None, :]
    a = np.asarray(a, dtype=float)[None, :, :]
    b = np.asarray(b, dtype=float)[None, :, :]
    ab = b - a
    denom = np.maximum((ab**2).sum(-1), 1e-12)
    t = np.clip(((p - a) * ab).sum(-1) / denom, 0.0, 1.0)
    proj = a + t[..., None] * ab
    return np.hypot(*(p - proj).transpose(2, 0, 1))


def distance_to_path(path: np.ndarray, points: np.ndarray, step_px: float = 0.1) -> np.ndarray:
    """Distance (px) of each of the (N, 2) ``points`` to the polyline ``path`` (exact to ~step_px^2)."""
    pts = np.asarray(points, float).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros(0)
    return cKDTree(resample_polyline(path, step_px)).query(pts)[0]

"""Random region shapes for tests, benchmarks and built-in scenes (seeded, no global state)."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["random_blob", "random_labels"]


def random_blob(rng: np.random.Generator, centre_xy, mean_radius_px: float, *, irregularity: float = 0.35,
                elongation: float = 1.0, harmonics: int = 5, angle_rad: float | None = None) -> np.ndarray:
    """Outline (N, 2) of a smooth random star-shaped blob.

    ``irregularity`` scales random Fourier terms of the radius (0: an ellipse;
    >0.3 gives non-convex lobes); ``elongation`` stretches it along ``angle_rad``.
    """
    theta = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    radius = np.ones_like(theta)
    for k in range(2, harmonics + 2):
        amp = irregularity * rng.normal() / k
        radius += amp * np.cos(k * theta + rng.uniform(0, 2 * np.pi))
    radius = np.clip(radius, 0.25, None) * mean_radius_px
    x = radius * np.cos(theta) * np.sqrt(elongation)
    y = radius * np.sin(theta) / np.sqrt(elongation)
    a = rng.uniform(0, np.pi) if angle_rad is None else angle_rad
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return np.column_stack([x, y]) @ rot.T + np.asarray(centre_xy, float)


def random_labels(rng: np.random.Generator, shape_hw=(576, 768), n_regions: int = 5, *,
                  radius_px=(12.0, 30.0), irregularity: float = 0.35, hole_chance: float = 0.0,
                  margin_px: int = 40) -> np.ndarray:
    """A uint8 label image with ``n_regions`` non-overlapping random blobs labelled 1..n.

    Blobs are placed by rejection so that they neither touch nor overlap.
    """
    h, w = shape_hw
    labels = np.zeros((h, w), np.uint8)
    placed = 0
    for _ in range(400 * n_regions):
        if placed == n_regions:
            break
        r = rng.uniform(*radius_px)
        c = (rng.uniform(margin_px + r, w - margin_px - r), rng.uniform(margin_px + r, h - margin_px - r))
        blob = random_blob(rng, c, r, irregularity=irregularity, elongation=rng.uniform(1.0, 3.0))
        m = np.zeros((h, w), np.uint8)
        cv2.fillPoly(m, [np.round(blob).astype(np.int32)], 1)
        if rng.uniform() < hole_chance:
            hole = random_blob(rng, c, r * 0.3, irregularity=0.1)
            cv2.fillPoly(m, [np.round(hole).astype(np.int32)], 0)
        grown = cv2.dilate(m, np.ones((7, 7), np.uint8))
        if (labels[grown > 0] != 0).any():
            continue
        placed += 1
        labels[m > 0] = placed
    return labels

"""Built-in example scenes (seeded) until the synthetic endoscope renderer lands.

The background is a plain, smoothly shaded mucosa-pink field; the regions are
whitish. It is enough to show a plan over an image; it is not a vision test.
"""

from __future__ import annotations

import cv2
import numpy as np

from .shapes import random_labels

__all__ = ["example_scene"]


def example_scene(seed: int = 0, n_regions: int = 5, shape_hw=(576, 768)) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """(image BGR uint8, labels uint8, start (x, y)) for a reproducible example of ``n_regions`` regions."""
    rng = np.random.default_rng(seed)
    h, w = shape_hw
    labels = random_labels(rng, shape_hw, n_regions, radius_px=(14.0, 34.0))
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot((xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2))
    shade = np.clip(1.0 - 0.45 * r**2, 0.3, 1.0)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 6)
    noise = noise / (np.abs(noise).max() + 1e-9)
    base = np.array([120, 110, 200], np.float32)  # BGR pink mucosa
    img = base[None, None, :] * (shade * (1 + 0.08 * noise))[..., None]
    white = np.array([215, 225, 235], np.float32)
    soft = cv2.GaussianBlur((labels > 0).astype(np.float32), (0, 0), 1.2)[..., None]
    img = img * (1 - soft) + white * shade[..., None] * soft
    start = (float(rng.uniform(0.1, 0.2) * w), float(rng.uniform(0.8, 0.9) * h))
    return np.clip(img, 0, 255).astype(np.uint8), labels, start

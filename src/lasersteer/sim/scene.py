"""Built-in example scenes for the demo and the docs: one rendered endoscope frame with its truth."""

from __future__ import annotations

import numpy as np

from .endoscope import make_scene

__all__ = ["example_scene"]


def example_scene(seed: int = 0, n_regions: int = 5) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """(image BGR uint8, labels uint8, start (x, y)) of a reproducible synthetic view.

    The image shows the aiming laser at ``start``, on healthy mucosa near the
    bottom-left of the view, so that planning can also find it by itself.
    """
    scene = make_scene(seed, n_regions=n_regions)
    rng = np.random.default_rng(seed)
    w, h = scene.size_wh
    for _ in range(100):
        start = (float(rng.uniform(0.25, 0.4) * w), float(rng.uniform(0.7, 0.8) * h))
        x, y = int(start[0]), int(start[1])
        if scene.labels[max(0, y - 6) : y + 7, max(0, x - 6) : x + 7].max() == 0 and \
                not scene.glints[max(0, y - 6) : y + 7, max(0, x - 6) : x + 7].any():
            break
    frame = scene.render(start, laser="aim", rng=rng)
    return frame.image, frame.labels, start

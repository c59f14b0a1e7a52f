"""The endoscope's lit view: the part of the frame inside its circular field stop.

A rigid endoscope images a disc; outside it the sensor sees black. That border is
not tissue: a laser start, a region or a tracking window there is a mistake. The
border is found as it is, not assumed: the very dark pixels connected to the
frame's corners. Frames with no border (a crop, a flexible scope's square
sensor, the vocal-fold frames) come back all lit; a dark recess inside the view
(the glottis, a niche) is not border, because it does not reach a corner
through black.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["lit_view_mask"]


def lit_view_mask(image: np.ndarray, dark_share: float = 0.08, min_level: float = 6.0) -> np.ndarray:
    """(H, W) bool: True inside the lit view.

    Args:
        image: (H, W, 3) uint8 BGR frame (a grey (H, W) frame works too).
        dark_share: a pixel is black when its (blurred) brightest channel is under this share
            of the view's median brightness ...
        min_level: ... or under this many grey levels, whichever is larger.
    """
    img = np.asarray(image)
    value = img.max(axis=2) if img.ndim == 3 else img
    value = cv2.GaussianBlur(value.astype(np.float32), (0, 0), 2.0)
    level = max(min_level, dark_share * float(np.median(value)))
    dark = (value < level).astype(np.uint8)
    h, w = dark.shape
    n, lab = cv2.connectedComponents(dark, connectivity=8)
    border = np.zeros(n, bool)
    for y, x in ((0, 0), (0, w - 1), (h - 1, 0), (h - 1, w - 1)):
        if dark[y, x]:
            border[lab[y, x]] = True
    outside = border[lab] & (dark > 0)
    return ~outside

"""Per-pixel colour and texture features for the learned detector, free of the light's colour and level.

What tells a residue from mucosa, an instrument or a tube is relative: whiter
and more granular than the tissue around it, at the scale of a residue; an
instrument is grey (unsaturated) and smooth with sharp highlights; a tube is
large and ribbed. Each feature is therefore measured against the frame's own
statistics (medians over the lit view) and against local surroundings at several
scales, never against absolute colours, so that another camera, light or
renderer moves them little. Computed at ``scale`` of the frame's resolution.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["FEATURE_NAMES", "pixel_features", "WORK_SCALE"]

#: The detector works at this share of the frame's resolution (the outline is refined at full size).
WORK_SCALE = 0.5

FEATURE_NAMES = (
    "blue share", "green share", "whiteness", "whiteness - frame", "whiteness - local 4", "whiteness - local 12",
    "whiteness - local 30", "brightness / frame", "brightness / local 12", "brightness / local 30", "saturation",
    "saturation - local 12", "texture 1", "texture 3", "whiteness texture 2", "a* - frame", "b* - frame",
    "glint", "glint nearby", "darkness nearby", "edges 1.5", "edges 4", "hue cos", "hue sin",
    "whiteness - local 60", "whiteness 4 - local 30", "brightness / local 60", "saturation - local 60",
    "whiteness ridge 2", "whiteness ridge 5",
)


def _blur(x: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 6:
        return cv2.GaussianBlur(x, (0, 0), sigma)
    # Wide windows: blur at a quarter size and bring it back (the same smooth field, a tenth the cost).
    h, w = x.shape[:2]
    small = cv2.resize(x, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / 4)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _ridge(x: np.ndarray, sigma: float) -> np.ndarray:
    """How line-like the whiteness is at ``sigma`` (fibres, cords, glint streaks): the Hessian's
    larger eigenvalue magnitude minus the smaller (0 for a round blob or a flat field)."""
    s = cv2.GaussianBlur(x, (0, 0), sigma)
    xx = cv2.Sobel(s, cv2.CV_32F, 2, 0, ksize=3)
    yy = cv2.Sobel(s, cv2.CV_32F, 0, 2, ksize=3)
    xy = cv2.Sobel(s, cv2.CV_32F, 1, 1, ksize=3)
    root = np.sqrt((xx - yy) ** 2 + 4 * xy * xy)
    return root * (sigma * sigma)


def _median(x: np.ndarray, mask: np.ndarray) -> float:
    # Every 3rd pixel of the lit view is plenty for a frame statistic.
    v = x[::3, ::3][mask[::3, ::3]]
    return float(np.median(v)) if v.size else 0.0


def pixel_features(image: np.ndarray, scale: float = WORK_SCALE, *, with_lit: bool = False):
    """(h, w, F) float32 features of a BGR uint8 frame at ``scale`` of its size (F = len(FEATURE_NAMES)).

    Sizes of the local windows are in pixels of the working resolution. Outside the lit view every
    feature is 0; ``with_lit`` also returns that (h, w) bool view.
    """
    img = image if scale == 1.0 else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    f = img.astype(np.float32) * (1.0 / 255.0)
    b, g, r = cv2.split(f)
    total = b + g + r + 1e-3
    value = cv2.max(cv2.max(b, g), r)
    fmin = cv2.min(cv2.min(b, g), r)
    lit = value > 0.06
    if lit.sum() < 100:
        lit = np.ones_like(lit)
    white = (g + b) / (2 * r + 0.05)
    sat = 1.0 - fmin / (value + 1e-3)
    med_w = _median(white, lit)
    med_v = _median(value, lit) + 1e-3
    lab = cv2.cvtColor(img, cv2.COLOR_BGR2LAB)
    a_star = (lab[..., 1].astype(np.float32) - _median(lab[..., 1], lit)) / 50.0
    b_star = (lab[..., 2].astype(np.float32) - _median(lab[..., 2], lit)) / 50.0
    litf = lit.astype(np.float32)
    norm = {s: np.maximum(_blur(litf, s), 1e-3) for s in (4, 12, 30, 60)}

    def local(x, s):
        # Mean over the lit view only: the black border outside the field stop is not tissue.
        return _blur(x * litf, s) / norm[s]

    v_rel = value / med_v

    def local_std(x, s):
        m = cv2.GaussianBlur(x, (0, 0), s)
        return np.sqrt(np.maximum(cv2.GaussianBlur(x * x, (0, 0), s) - m * m, 0.0))

    glint = (fmin >= 0.85).astype(np.float32)
    dark = (value < 0.25 * med_v).astype(np.float32)
    v15 = cv2.GaussianBlur(v_rel, (0, 0), 1.5)
    v4 = cv2.GaussianBlur(v_rel, (0, 0), 4.0)
    hue = cv2.cvtColor(img, cv2.COLOR_BGR2HSV_FULL)[..., 0].astype(np.float32) * (2 * np.pi / 256.0)
    cols = [
        lambda: b / total, lambda: g / total, lambda: white, lambda: white - med_w,
        lambda: white - local(white, 4), lambda: white - local(white, 12), lambda: white - local(white, 30),
        lambda: v_rel, lambda: value / (local(value, 12) + 1e-3), lambda: value / (local(value, 30) + 1e-3),
        lambda: sat, lambda: sat - local(sat, 12), lambda: local_std(v_rel, 1.0), lambda: local_std(v_rel, 3.0),
        lambda: local_std(white, 2.0), lambda: a_star, lambda: b_star, lambda: glint,
        lambda: cv2.GaussianBlur(glint, (0, 0), 3.0), lambda: cv2.GaussianBlur(dark, (0, 0), 6.0),
        lambda: np.hypot(cv2.Sobel(v15, cv2.CV_32F, 1, 0), cv2.Sobel(v15, cv2.CV_32F, 0, 1)),
        lambda: np.hypot(cv2.Sobel(v4, cv2.CV_32F, 1, 0), cv2.Sobel(v4, cv2.CV_32F, 0, 1)),
        lambda: np.cos(hue) * sat, lambda: np.sin(hue) * sat,
        lambda: white - local(white, 60), lambda: local(white, 4) - local(white, 30),
        lambda: value / (local(value, 60) + 1e-3), lambda: sat - local(sat, 60),
        lambda: _ridge(white, 2.0), lambda: _ridge(white, 5.0),
    ]
    # One interleaving merge of the planes: writing them one by one into the (h, w, F) array
    # strides across it F times (7.1 against 2.7 ms a frame).
    out = cv2.merge([np.asarray(col(), np.float32) for col in cols])
    out[~lit] = 0.0
    return (out, lit) if with_lit else out

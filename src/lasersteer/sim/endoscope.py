"""A synthetic endoscope: middle-ear cavity views with ground truth (seeded, no global state).

What it draws, because the vision has to cope with each:
* mucosa: pink, with low-frequency colour variation and red vessels;
* residual cholesteatoma: whitish-pink patches of varied size and irregular shape,
  soft edges and a granular texture of their own;
* wet specular glints: small, saturated, white dots and streaks (not tissue to burn);
* optionally (``n_confusers``) whitish structures that are not residues either: thin
  cords (the chorda tympani, a bony ridge) and the lit rim of a dark recess (a niche,
  the tympanic orifice), both long and narrow;
* the endoscope's light fall-off and circular field stop;
* sensor blur and noise, 8-bit quantisation;
* the laser spot at any sub-pixel position: the green aiming beam, or the
  surgical beam (saturated core, wider green halo).

A scene is built once (:func:`make_scene`) and rendered per frame
(:meth:`EndoscopeScene.render`), optionally with the tissue shifted, which is
what tracking and the closed loop need. Rendering a frame reuses the static
tissue image, pre-rendered with each of a few sensor-noise realisations, so that
a frame costs a copy and the spot: well under a millisecond.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .shapes import random_blob

__all__ = ["EndoscopeScene", "Frame", "make_scene", "CAMERA_SIZE_WH"]

#: The paper's camera: 768 x 576 pixels at 25 frames/s.
CAMERA_SIZE_WH = (768, 576)


@dataclass(frozen=True, eq=False)
class Frame:
    """One rendered frame and its ground truth.

    image: (H, W, 3) uint8 BGR; labels: (H, W) uint8 region ids (0 = healthy);
    glints: (H, W) bool specular highlights; spot_xy: true spot centre or None;
    fov: (H, W) bool, inside the field stop.
    """

    image: np.ndarray
    labels: np.ndarray
    glints: np.ndarray
    spot_xy: tuple[float, float] | None
    fov: np.ndarray


@dataclass(frozen=True, eq=False)
class EndoscopeScene:
    """Static content of a view: tissue albedo (float32 RGB), region labels and glints."""

    albedo: np.ndarray
    labels: np.ndarray
    glint_gain: np.ndarray
    glints: np.ndarray
    illumination: np.ndarray
    fov: np.ndarray
    noise_bank: np.ndarray
    spot_diameter_px: float = 5.0
    noise_sigma: float = 2.0
    blur_sigma_px: float = 0.6
    confusers: np.ndarray | None = None  # (H, W) bool: whitish tissue that is not a residue
    #: The aiming beam's colour, 'green' or 'red' (the surgical beam's halo takes it too).
    aim_colour: str = "green"
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def size_wh(self) -> tuple[int, int]:
        return self.labels.shape[1], self.labels.shape[0]

    def _base(self, offset_px: tuple[float, float]):
        key = (round(float(offset_px[0]), 3), round(float(offset_px[1]), 3))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        dx, dy = key
        albedo, labels, gain, glints = self.albedo, self.labels, self.glint_gain, self.glints
        if dx or dy:
            m = np.float32([[1, 0, dx], [0, 1, dy]])
            h, w = labels.shape
            albedo = cv2.warpAffine(albedo, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            gain = cv2.warpAffine(gain, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            labels = cv2.warpAffine(labels, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
            glints = cv2.warpAffine(glints.astype(np.uint8), m, (w, h), flags=cv2.INTER_NEAREST) > 0
        lit = albedo * self.illumination[..., None]
        lit = lit + gain[..., None] * self.illumination[..., None]
        base = cv2.GaussianBlur(lit, (0, 0), self.blur_sigma_px)
        # One noisy 8-bit frame per noise realisation: a frame then costs a copy and a spot.
        fov = self.fov[..., None]
        # Sensor noise must not move with the tissue, nor stay put across views (a fixed pattern
        # would pull image registration towards zero shift): shift it per view.
        roll = np.random.default_rng(abs(hash(key)) % (2**32)).integers(0, 97, size=(len(self.noise_bank), 2))
        noisy = [np.ascontiguousarray((np.clip(base * 255.0 + np.roll(n, tuple(int(v) for v in r), axis=(0, 1))
                                               * self.noise_sigma, 0, 255) * fov)[..., ::-1].astype(np.uint8))
                 for n, r in zip(self.noise_bank, roll)]
        if len(self._cache) > 16:
            self._cache.clear()
        self._cache[key] = (noisy, labels, glints & self.fov)
        return self._cache[key]

    def render(self, spot_xy=None, laser: str = "aim", offset_px=(0.0, 0.0),
               rng: np.random.Generator | None = None) -> Frame:
        """Render a frame with the tissue shifted by ``offset_px`` and the laser spot at ``spot_xy``.

        ``laser`` is 'aim' (green aiming beam), 'surgical' or 'off'; ``rng`` picks the
        sensor noise (default: a fixed generator, so the same call gives the same frame).
        """
        rng = np.random.default_rng(0) if rng is None else rng
        noisy, labels, glints = self._base(offset_px)
        img = noisy[int(rng.integers(len(noisy)))].copy()
        spot = self.draw_spot(img, spot_xy, laser)
        return Frame(img, labels, glints, spot, self.fov)

    def draw_spot(self, image: np.ndarray, spot_xy, laser: str = "aim") -> tuple[float, float] | None:
        """Draw the laser spot into ``image`` in place (on whatever covers the tissue there);
        returns its centre, or None when it is off or outside the field of view."""
        if spot_xy is None or laser == "off":
            return None
        x, y = float(spot_xy[0]), float(spot_xy[1])
        h, w = self.labels.shape
        if not (0 <= x < w and 0 <= y < h and self.fov[int(y), int(x)]):
            return None
        _add_spot(image, x, y, self.spot_diameter_px, laser, self.aim_colour)
        return (x, y)


#: (halo, core) of the surgical beam and the aiming beam's colour, RGB, per aiming colour. A red
#: beam on red mucosa clips its red channel sooner: it stands out less than a green one.
_SPOT_RGB = {"green": ((0.2, 0.8, 0.25), (0.5, 0.6, 0.5), (0.0, 0.6, 0.1)),
             "red": ((0.8, 0.2, 0.25), (0.6, 0.5, 0.5), (0.6, 0.05, 0.1))}


def _add_spot(img: np.ndarray, x: float, y: float, d: float, laser: str, colour: str = "green") -> None:
    """Add a Gaussian laser spot (sub-pixel centre) to the uint8 BGR frame, in place."""
    sigma = d / 4.0
    reach = int(np.ceil(4 * sigma)) + 3
    h, w = img.shape[:2]
    x0, x1 = max(0, int(x) - reach), min(w, int(x) + reach + 1)
    y0, y1 = max(0, int(y) - reach), min(h, int(y) + reach + 1)
    # Broadcast ranges, not np.mgrid: the same values, without mgrid's ~35 µs of overhead per frame.
    yy, xx = np.arange(y0, y1)[:, None], np.arange(x0, x1)[None, :]
    r2 = (xx - x) ** 2 + (yy - y) ** 2
    core = np.exp(-r2 / (2 * sigma**2))[..., None]
    halo_rgb, core_rgb, aim_rgb = _SPOT_RGB[colour]
    if laser == "surgical":
        halo = np.exp(-r2 / (2 * (1.8 * sigma) ** 2))[..., None]
        add_rgb = halo * np.array(halo_rgb) + core * np.array(core_rgb)
    else:
        add_rgb = core * np.array(aim_rgb)
    # The beam's power does not depend on the endoscope's light.
    patch = img[y0:y1, x0:x1].astype(np.float32) + 255.0 * add_rgb[..., ::-1]
    img[y0:y1, x0:x1] = np.clip(patch, 0, 255).astype(np.uint8)


def _smooth_noise(rng, shape, sigma):
    n = cv2.GaussianBlur(rng.normal(0, 1, shape).astype(np.float32), (0, 0), sigma)
    return n / (np.abs(n).max() + 1e-9)


def _vessels(rng, h, w, n):
    m = np.zeros((h, w), np.float32)
    for _ in range(n):
        p = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        ang = rng.uniform(0, 2 * np.pi)
        pts = [p.copy()]
        for _ in range(int(rng.integers(20, 80))):
            ang += rng.normal(0, 0.25)
            p = p + 6 * np.array([np.cos(ang), np.sin(ang)])
            pts.append(p.copy())
        cv2.polylines(m, [np.round(np.array(pts)).astype(np.int32)], False, float(rng.uniform(0.4, 1.0)),
                      int(rng.integers(1, 3)), cv2.LINE_AA)
    return cv2.GaussianBlur(m, (0, 0), 0.8)


def make_scene(seed: int | np.random.Generator = 0, *, n_regions: int = 5, n_glints: int = 14,
               size_wh=CAMERA_SIZE_WH, radius_px=(10.0, 34.0), spot_diameter_px: float = 5.0,
               noise_sigma: float = 2.0, field_stop: bool = True, irregularity: float = 0.4,
               n_confusers: int = 0, keep_clear_xy=None, keep_clear_px: float = 0.0,
               aim_colour: str = "green") -> EndoscopeScene:
    """Build a reproducible scene: mucosa, ``n_regions`` residues, ``n_glints`` glints.

    ``n_confusers`` whitish non-residue structures (cords, lit rims of dark recesses) are
    added last, from the same generator, so a scene without them is unchanged.
    ``seed`` may be an int or a ``numpy.random.Generator``. Sizes in pixels. ``keep_clear_xy``:
    no residue comes within ``keep_clear_px`` of this point (where the laser spot starts), and no
    glint within three spot diameters of it. ``aim_colour``: the aiming beam's, 'green' or 'red'
    (drawn only: the scene is the same either way).
    """
    if aim_colour not in _SPOT_RGB:
        from ..errors import InputError

        raise InputError(f"aim_colour must be one of {', '.join(_SPOT_RGB)}, got {aim_colour!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    w, h = size_wh
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    # Mucosa: pink, a little darker and redder in places, with vessels.
    low = _smooth_noise(rng, (h, w), 40)
    mid = _smooth_noise(rng, (h, w), 8)
    base = np.array([0.70, 0.38, 0.36], np.float32) * rng.uniform(0.9, 1.1, 3).astype(np.float32)
    albedo = base[None, None, :] * (1 + 0.12 * low[..., None] + 0.05 * mid[..., None])
    albedo[..., 1:] *= (1 - 0.1 * low[..., None])
    ves = _vessels(rng, h, w, int(rng.integers(6, 14)))[..., None]
    albedo = albedo * (1 - ves * np.array([0.25, 0.55, 0.5], np.float32))

    # Illumination fall-off around an off-centre light axis, and the field stop.
    cx, cy = w / 2 + rng.uniform(-0.08, 0.08) * w, h / 2 + rng.uniform(-0.08, 0.08) * h
    r = np.hypot((xx - cx) / (0.62 * w), (yy - cy) / (0.62 * w))
    illumination = np.clip(1.0 - 0.7 * r**2, 0.2, 1.0).astype(np.float32)
    if field_stop:
        stop = np.hypot(xx - w / 2, yy - h / 2)
        fov = stop <= 0.56 * w
    else:
        fov = np.ones((h, w), bool)

    # Residues: non-overlapping blobs inside the field of view, away from its rim.
    labels = np.zeros((h, w), np.uint8)
    placed = 0
    for _ in range(500 * max(n_regions, 1)):
        if placed >= n_regions:
            break
        rad = rng.uniform(*radius_px)
        c = np.array([rng.uniform(rad + 30, w - rad - 30), rng.uniform(rad + 30, h - rad - 30)])
        if np.hypot(c[0] - w / 2, c[1] - h / 2) > 0.5 * w - rad - 10:
            continue
        if keep_clear_xy is not None and np.hypot(c[0] - keep_clear_xy[0], c[1] - keep_clear_xy[1]) < \
                keep_clear_px + 1.6 * rad:
            continue
        blob = random_blob(rng, c, rad, irregularity=irregularity, elongation=rng.uniform(1.0, 2.5))
        m = np.zeros((h, w), np.uint8)
        cv2.fillPoly(m, [np.round(blob).astype(np.int32)], 1)
        if (labels[cv2.dilate(m, np.ones((9, 9), np.uint8)) > 0] != 0).any():
            continue
        placed += 1
        labels[m > 0] = placed
    lesion = labels > 0
    alpha = cv2.GaussianBlur(lesion.astype(np.float32), (0, 0), 1.2)[..., None]
    grain = _smooth_noise(rng, (h, w), 1.5)[..., None]
    # Exposure keeps tissue below saturation (as an endoscope's auto-exposure does); glints clip.
    # Residues are whitish-pink, some whiter than others; a per-region tint varies that.
    tint = np.zeros((h, w), np.float32)
    for k in range(1, placed + 1):
        tint[labels == k] = rng.uniform(0.0, 1.0)
    tint = cv2.GaussianBlur(tint, (0, 0), 1.2)[..., None]
    pink = np.array([0.80, 0.55, 0.52], np.float32)
    white = np.array([0.80, 0.70, 0.67], np.float32)
    pearl = pink * (1 - tint) + white * tint
    lesion_albedo = pearl * (1 + 0.09 * grain + 0.04 * mid[..., None])
    albedo = albedo * (1 - alpha) + lesion_albedo * alpha

    # Glints: saturated white dots and short streaks, anywhere in view (lesions too).
    glint_gain = np.zeros((h, w), np.float32)
    for _ in range(n_glints):
        g = np.zeros((h, w), np.float32)
        p = np.array([rng.uniform(0.1 * w, 0.9 * w), rng.uniform(0.1 * h, 0.9 * h)])
        if rng.uniform() < 0.5:
            ax = (int(rng.integers(1, 5)), int(rng.integers(1, 3)))
            cv2.ellipse(g, tuple(int(v) for v in p), ax, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
        else:
            ang = rng.uniform(0, np.pi)
            length = rng.uniform(6, 30)
            q = p + length * np.array([np.cos(ang), np.sin(ang)])
            cv2.line(g, tuple(int(v) for v in p), tuple(int(v) for v in q), 1.0, int(rng.integers(1, 4)), cv2.LINE_AA)
        glint_gain = np.maximum(glint_gain, g)
    if keep_clear_xy is not None and keep_clear_px > 0:
        # Nor a glint over the spot's start: a spot invisible from the first frame cannot be
        # planned from (the pipeline says so and stops; family member 4324 drew that). Clearing
        # it, not drawing again, leaves every other scene as it was.
        yy, xx = np.ogrid[:h, :w]
        near = (xx - keep_clear_xy[0]) ** 2 + (yy - keep_clear_xy[1]) ** 2 <= (3.0 * spot_diameter_px) ** 2
        glint_gain[near] = 0.0
    glints = glint_gain > 0.5
    halo = cv2.GaussianBlur(glint_gain, (0, 0), 1.5)
    glint_gain = np.clip(1.4 * glint_gain + 0.4 * halo, 0, 1.6).astype(np.float32)

    bank_rng = np.random.default_rng(rng.integers(2**63))
    noise_bank = bank_rng.normal(0, 1, (4, h, w, 3)).astype(np.float32)
    confusers = None
    if n_confusers > 0:
        albedo, confusers = _add_confusers(rng, albedo, labels, fov, n_confusers, white)
        confusers &= ~glints
    return EndoscopeScene(albedo.astype(np.float32), labels, glint_gain, glints & fov, illumination,
                          fov, noise_bank, float(spot_diameter_px), float(noise_sigma), confusers=confusers,
                          aim_colour=aim_colour)


def _curve(rng: np.random.Generator, start, length_px: float, max_turn_rad: float) -> np.ndarray:
    """A smooth random curve from ``start``, (N, 2), in 2 px steps."""
    pts = [np.asarray(start, float)]
    ang, turn = rng.uniform(0, 2 * np.pi), 0.0
    for _ in range(int(length_px / 2)):
        turn = 0.8 * turn + rng.normal(0, max_turn_rad / 4)
        ang += float(np.clip(turn, -max_turn_rad, max_turn_rad))
        pts.append(pts[-1] + 2.0 * np.array([np.cos(ang), np.sin(ang)]))
    return np.array(pts)


def _add_confusers(rng: np.random.Generator, albedo: np.ndarray, labels: np.ndarray, fov: np.ndarray,
                   n: int, white: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitish structures a detector must not take for residues; returns (albedo, their mask).

    Half are cords 4-9 px wide and 80-250 px long (a nerve, a bony ridge); half the lit rim
    of a dark recess: a shadowed ellipse whose near edge catches the light in a 4-8 px band.
    They keep clear of the residues (an 8 px gap) so that the truth stays unambiguous.
    """
    h, w = labels.shape
    keep_out = cv2.dilate((labels > 0).astype(np.uint8), np.ones((17, 17), np.uint8)) > 0
    mask = np.zeros((h, w), bool)
    albedo = albedo.copy()
    shade = np.ones((h, w), np.float32)
    whiten = np.zeros((h, w), np.float32)
    for _ in range(40 * n):
        if n <= 0:
            break
        m = np.zeros((h, w), np.uint8)
        start = (rng.uniform(0.15 * w, 0.85 * w), rng.uniform(0.15 * h, 0.85 * h))
        if rng.uniform() < 0.5:
            pts = _curve(rng, start, rng.uniform(80, 250), 0.15)
            cv2.polylines(m, [np.round(pts).astype(np.int32)], False, 1, int(rng.integers(4, 10)), cv2.LINE_AA)
            recess = None
        else:
            ax = (int(rng.uniform(40, 90)), int(rng.uniform(20, 50)))
            rot, a0 = float(rng.uniform(0, 180)), float(rng.uniform(0, 360))
            c = tuple(int(v) for v in start)
            recess = np.zeros((h, w), np.uint8)
            cv2.ellipse(recess, c, ax, rot, 0, 360, 1, -1)
            band = int(rng.integers(4, 9))
            cv2.ellipse(m, c, (ax[0] + band // 2 + 1, ax[1] + band // 2 + 1), rot, a0,
                        a0 + float(rng.uniform(90, 200)), 1, band)
        if not m.any() or (keep_out & ((m > 0) | (recess > 0 if recess is not None else False))).any():
            continue
        if not fov[m > 0].all():
            continue
        if recess is not None:
            shade = np.minimum(shade, np.where(recess > 0, np.float32(rng.uniform(0.08, 0.2)), 1.0))
        whiten = np.maximum(whiten, m.astype(np.float32) * np.float32(rng.uniform(0.6, 1.0)))
        mask |= m > 0
        n -= 1
    alpha = cv2.GaussianBlur(whiten, (0, 0), 1.0)[..., None]
    shade = cv2.GaussianBlur(shade, (0, 0), 2.0)[..., None]
    albedo = (albedo * (1 - alpha) + white * 0.95 * alpha) * shade
    return albedo, mask

"""Domain-randomised endoscope views, to train and test detectors on more than one look.

One renderer, one look: a detector tuned on it learns how that renderer draws a
residue. :func:`random_view` draws a view whose every appearance parameter is
random within :class:`ViewRanges`: the mucosa's colour (pink to red to pale),
the residues' tint (white to pink to yellowish) and contrast, the light's colour
and fall-off, vignetting, exposure, white balance, blur, noise and JPEG
compression, glints, whitish cords and lit rims, blood, smoke, the aiming spot,
and instruments (metal shafts, a suction tip) and the intubation tube (a ribbed
translucent band). It returns the image and the truth: residue labels and the
instrument/tube mask.

:data:`TRAIN_RANGES` is what the shipped detector was trained on;
:data:`HELD_OUT_RANGES` are ranges it never saw (a cooler light, darker
exposure, a redder mucosa, lower-contrast residues), used only to test it, and
:data:`BRIGHT_RANGES` white residues in light strong enough to saturate them, and
:data:`SOFT_RANGES` frames softened after the sensor clipped them (soft glints).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from .endoscope import make_scene

__all__ = ["ViewRanges", "RandomView", "CameraLook", "random_view", "random_look", "native_view", "TRAIN_RANGES",
           "HELD_OUT_RANGES", "BRIGHT_RANGES", "SOFT_RANGES", "LOOKS"]


@dataclass(frozen=True)
class ViewRanges:
    """Ranges (low, high) of the randomised appearance; shares are 0-1, sizes in pixels."""

    n_regions: tuple[int, int] = (0, 6)
    radius_px: tuple[float, float] = (8.0, 30.0)
    tissue_red: tuple[float, float] = (0.55, 0.85)  # mucosa albedo, red channel
    tissue_green_share: tuple[float, float] = (0.40, 0.70)  # green / red of the mucosa
    tissue_blue_share: tuple[float, float] = (0.38, 0.68)
    pale_tissue: float = 0.25  # chance of a whitish mucosa (pale vocal folds)
    residue_whiteness: tuple[float, float] = (0.25, 1.0)  # how far a residue lies from the mucosa towards white
    residue_yellow: tuple[float, float] = (0.0, 0.25)
    light_gain: tuple[tuple[float, float], ...] = ((0.85, 1.15), (0.85, 1.1), (0.75, 1.1))  # B, G, R
    exposure: tuple[float, float] = (0.75, 1.25)
    vignetting: tuple[float, float] = (0.0, 0.45)
    blur_sigma_px: tuple[float, float] = (0.4, 1.4)
    noise_sigma: tuple[float, float] = (1.0, 5.0)
    jpeg_quality: tuple[int, int] = (45, 100)
    glints: tuple[int, int] = (4, 36)
    confusers: tuple[int, int] = (0, 3)
    tools: tuple[int, int] = (0, 2)
    tube: float = 0.6
    blood: float = 0.25
    smoke: float = 0.15
    spot: float = 0.5
    field_stop: float = 0.6
    striations: float = 0.4  # chance of whitish fibres over the mucosa (pale folds have them)
    #: Chance of a frame softened after the sensor clipped it (an image pipeline's smoothing or
    #: scaling, another renderer's post-blur): glints lose their saturated cores and become soft
    #: white blobs, which the optical blur above never makes. 0: no draw at all, so the views of
    #: ranges without it are the same as before the field existed.
    soft: float = 0.0
    soft_sigma_px: tuple[float, float] = (1.0, 3.0)


TRAIN_RANGES = ViewRanges()

#: Appearance never seen in training: cooler light, darker exposure, redder mucosa, fainter residues.
HELD_OUT_RANGES = ViewRanges(tissue_red=(0.80, 0.95), tissue_green_share=(0.30, 0.42), tissue_blue_share=(0.30, 0.40),
                             pale_tissue=0.0, residue_whiteness=(0.22, 0.45),
                             light_gain=((1.1, 1.3), (1.0, 1.15), (0.7, 0.85)), exposure=(0.55, 0.75),
                             jpeg_quality=(35, 60))

#: White residues in strong light (exposure beyond the training range): much of each residue
#: saturates, as a glint does. A stress set for the detector, never trained on.
BRIGHT_RANGES = ViewRanges(residue_whiteness=(0.85, 1.0), exposure=(1.2, 1.5), pale_tissue=0.0)

#: Every frame softened after clipping (Gaussian, sigma 1.5-3 px): soft glints beside the
#: residues. A stress set for the detector.
SOFT_RANGES = ViewRanges(soft=1.0, soft_sigma_px=(1.5, 3.0))


@dataclass(frozen=True, eq=False)
class RandomView:
    """A randomised view: image (H, W, 3) BGR uint8, residue labels (H, W) uint8 (ids 1..n),
    instruments and tube (H, W) bool, glints (H, W) bool, and the parameters drawn."""

    image: np.ndarray
    labels: np.ndarray
    tools: np.ndarray
    glints: np.ndarray
    params: dict


def _u(rng, lo_hi):
    return float(rng.uniform(*lo_hi))


@dataclass(frozen=True)
class CameraLook:
    """How one camera and its light render every frame of a view: the light's colour (a gain per
    channel, RGB), the exposure, vignetting (a quadratic fall-off to ``1 - vignetting`` at 0.6 of
    the width from the centre), optical blur, sensor noise (grey levels, drawn afresh per frame),
    JPEG compression (100: none) and, where ``soft_sigma_px`` is set, a blur after the sensor
    clipped (an image pipeline's smoothing). The laser spot passes through it as the tissue does."""

    gain_rgb: tuple[float, float, float]
    exposure: float
    vignetting: float
    blur_sigma_px: float
    noise_sigma: float
    jpeg_quality: int = 100
    soft_sigma_px: float | None = None

    def sensor(self, img_rgb: np.ndarray, rng: np.random.Generator, fov: np.ndarray | None = None) -> np.ndarray:
        """BGR uint8 sensor output of a float RGB (0-1) scene image: light, exposure, vignetting,
        blur, noise, then clipping (black outside ``fov``)."""
        h, w = img_rgb.shape[:2]
        gain = np.asarray(self.gain_rgb, np.float32)
        r = _vignette_radius(h, w)
        vig = 1.0 - self.vignetting * r * r
        img = img_rgb * gain[None, None, :] * self.exposure * vig[..., None]
        img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px)
        img = img + rng.normal(0, self.noise_sigma / 255.0, img.shape).astype(np.float32)
        if fov is not None and not fov.all():
            img = img * fov[..., None]
        return np.clip(img[..., ::-1] * 255.0, 0, 255).astype(np.uint8)

    def post(self, image: np.ndarray) -> np.ndarray:
        """The image pipeline after the sensor: the soft blur, then JPEG (BGR uint8 in and out)."""
        out = image
        if self.soft_sigma_px is not None:
            out = cv2.GaussianBlur(out, (0, 0), self.soft_sigma_px)
        if self.jpeg_quality < 100:
            _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out

    def apply(self, image: np.ndarray, rng: np.random.Generator, fov: np.ndarray | None = None) -> np.ndarray:
        """A rendered BGR uint8 frame as this camera delivers it (``rng`` draws its noise)."""
        return self.post(self.sensor(image[..., ::-1].astype(np.float32) / 255.0, rng, fov))


@lru_cache(maxsize=4)
def _vignette_radius(h: int, w: int) -> np.ndarray:
    # Every frame of a looked run needs it; the same for every frame of one size (read-only).
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot(xx - w / 2, yy - h / 2) / (0.6 * w)
    r.flags.writeable = False
    return r


def _draw_camera(rng: np.random.Generator, ranges: ViewRanges) -> CameraLook:
    # The draws' order is random_view's: the shipped models were trained on those views.
    gain = tuple(_u(rng, g) for g in ranges.light_gain[::-1])  # RGB
    vig = _u(rng, ranges.vignetting)
    return CameraLook(gain, _u(rng, ranges.exposure), vig, _u(rng, ranges.blur_sigma_px), _u(rng, ranges.noise_sigma))


def _draw_pipeline(rng: np.random.Generator, ranges: ViewRanges, camera: CameraLook) -> CameraLook:
    """``camera`` with the image pipeline after its sensor drawn: JPEG quality, then the soft blur."""
    q = int(rng.integers(ranges.jpeg_quality[0], ranges.jpeg_quality[1] + 1))
    soft = _u(rng, ranges.soft_sigma_px) if ranges.soft > 0 and rng.uniform() < ranges.soft else None
    return replace(camera, jpeg_quality=q, soft_sigma_px=soft)


def _tool(rng, h: int, w: int, layer: np.ndarray, mask: np.ndarray) -> None:
    """A metal shaft entering from the image edge: grey, with a lengthwise highlight and a dark rim."""
    side = int(rng.integers(4))
    t = rng.uniform(0.15, 0.85)
    start = {0: (t * w, -10), 1: (w + 10, t * h), 2: (t * w, h + 10), 3: (-10, t * h)}[side]
    centre = np.array([w / 2, h / 2]) + rng.normal(0, 0.18, 2) * (w, h)
    direction = centre - np.array(start)
    direction /= np.linalg.norm(direction)
    length = rng.uniform(0.25, 0.7) * np.hypot(w, h)
    end = np.array(start) + direction * length
    width = rng.uniform(14, 60)
    normal = np.array([-direction[1], direction[0]])
    m = np.zeros((h, w), np.uint8)
    tip_w = width * rng.uniform(0.4, 1.0)
    poly = np.array([np.array(start) + normal * width / 2, end + normal * tip_w / 2, end - normal * tip_w / 2,
                     np.array(start) - normal * width / 2])
    cv2.fillPoly(m, [np.round(poly).astype(np.int32)], 1)
    if rng.uniform() < 0.4:  # a jaw or a hook at the tip
        cv2.circle(m, tuple(int(v) for v in end), int(tip_w * rng.uniform(0.5, 0.9)), 1, -1)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    across = ((xx - start[0]) * normal[0] + (yy - start[1]) * normal[1]) / max(width / 2, 1.0)
    grey = rng.uniform(0.35, 0.75)
    tint = np.array([rng.uniform(0.95, 1.08), 1.0, rng.uniform(0.92, 1.05)], np.float32)
    shade = grey * (0.75 + 0.25 * np.cos(np.clip(across, -1.5, 1.5) * 1.4))
    highlight = np.exp(-((across - rng.uniform(-0.4, 0.4)) ** 2) / 0.02) * rng.uniform(0.2, 0.6)
    metal = (shade + highlight)[..., None] * tint[None, None, :]
    sel = m > 0
    layer[sel] = metal[sel]
    mask |= sel


def _tube(rng, h: int, w: int, image: np.ndarray, mask: np.ndarray) -> None:
    """The intubation tube: a wide translucent, ribbed band from one edge."""
    m = np.zeros((h, w), np.uint8)
    side = int(rng.integers(4))
    width = rng.uniform(0.2, 0.45) * min(h, w)
    c = rng.uniform(0.25, 0.75)
    if side in (0, 2):
        x = c * w
        y0, y1 = (0, rng.uniform(0.3, 0.6) * h) if side == 0 else (rng.uniform(0.4, 0.7) * h, h)
        cv2.ellipse(m, (int(x), int(y1 if side == 0 else y0)), (int(width / 2), int(width / 3)), 0, 0, 360, 1, -1)
        cv2.rectangle(m, (int(x - width / 2), int(y0)), (int(x + width / 2), int(y1)), 1, -1)
        ribs_axis = 1
    else:
        y = c * h
        x0, x1 = (0, rng.uniform(0.3, 0.6) * w) if side == 3 else (rng.uniform(0.4, 0.7) * w, w)
        cv2.ellipse(m, (int(x1 if side == 3 else x0), int(y)), (int(width / 3), int(width / 2)), 0, 0, 360, 1, -1)
        cv2.rectangle(m, (int(x0), int(y - width / 2)), (int(x1), int(y + width / 2)), 1, -1)
        ribs_axis = 0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    period = rng.uniform(6, 18)
    phase = 2 * np.pi * (yy if ribs_axis == 1 else xx) / period
    ribs = 0.5 + 0.5 * np.cos(phase)
    # Corrugations catch the light in sharp crests.
    crest = np.clip(np.cos(phase), 0, 1) ** rng.uniform(4, 12)
    colour = np.array(rng.choice([[0.85, 0.88, 0.86], [0.55, 0.75, 0.6], [0.45, 0.45, 0.5], [0.8, 0.82, 0.9],
                                  [0.7, 0.7, 0.72]]), np.float32)
    alpha = rng.uniform(0.6, 1.0)
    tube = colour[None, None, :] * (0.4 + 0.4 * ribs[..., None]) + 0.5 * crest[..., None]
    sel = m > 0
    image[sel] = (1 - alpha) * image[sel] + alpha * tube[sel]
    mask |= sel


def _recolour(rng: np.random.Generator, scene, ranges: ViewRanges):
    """``scene`` with its mucosa and residues recoloured independently (the renderer's own colours
    are one look), its sensor noise off (the camera adds its own): (scene, pale mucosa, whiteness)."""
    labels = scene.labels
    h, w = labels.shape
    alb = scene.albedo.copy()
    lesion = labels > 0
    soft = cv2.GaussianBlur(lesion.astype(np.float32), (0, 0), 1.2)[..., None]
    lum = alb.mean(axis=2, keepdims=True) / max(float(alb[~lesion].mean()), 1e-3)
    red = _u(rng, ranges.tissue_red)
    tissue = np.array([red * _u(rng, ranges.tissue_blue_share), red * _u(rng, ranges.tissue_green_share), red],
                      np.float32)[::-1]  # RGB
    pale = rng.uniform() < ranges.pale_tissue
    if pale:
        tissue = tissue * 0.45 + np.array([0.8, 0.66, 0.6], np.float32) * 0.55
    texture = (alb / np.maximum(alb.mean(axis=(0, 1), keepdims=True), 1e-3))
    mucosa = texture * tissue[None, None, :] / max(float(texture.mean()), 1e-3)
    whiteness = _u(rng, ranges.residue_whiteness)
    yellow = _u(rng, ranges.residue_yellow)
    residue_col = tissue + whiteness * (np.array([0.86, 0.82, 0.76 - 0.3 * yellow], np.float32) - tissue)
    grain = np.clip(lum, 0.7, 1.3)
    residue = residue_col[None, None, :] * grain
    if rng.uniform() < ranges.striations:
        # Fine whitish fibres along the tissue (not residue): thin, long, a little lighter.
        fib = np.zeros((h, w), np.float32)
        ang0 = rng.uniform(0, np.pi)
        for _ in range(int(rng.integers(20, 90))):
            p0 = np.array([rng.uniform(0, w), rng.uniform(0, h)])
            ang = ang0 + rng.normal(0, 0.25)
            ln = rng.uniform(15, 120)
            p1 = p0 + ln * np.array([np.cos(ang), np.sin(ang)])
            cv2.line(fib, tuple(int(v) for v in p0), tuple(int(v) for v in p1), float(rng.uniform(0.3, 1.0)),
                     int(rng.integers(1, 4)), cv2.LINE_AA)
        fib = cv2.GaussianBlur(fib, (0, 0), rng.uniform(0.6, 1.5))[..., None] * rng.uniform(0.2, 0.6)
        fib = fib * (1 - soft)
        mucosa = mucosa * (1 - fib) + np.array([0.85, 0.8, 0.75], np.float32) * fib
    new_alb = mucosa * (1 - soft) + residue * soft
    return replace(scene, albedo=new_alb.astype(np.float32), noise_sigma=0.0, _cache={}), pale, whiteness


def random_view(seed: int | np.random.Generator, ranges: ViewRanges = TRAIN_RANGES,
                size_wh: tuple[int, int] = (768, 576)) -> RandomView:
    """A domain-randomised endoscope view with its truth (seeded; see the module docstring)."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    w, h = size_wh
    n_reg = int(rng.integers(ranges.n_regions[0], ranges.n_regions[1] + 1))
    scene = make_scene(rng, n_regions=n_reg, n_glints=int(rng.integers(*ranges.glints)), size_wh=size_wh,
                       radius_px=ranges.radius_px, noise_sigma=0.0, field_stop=bool(rng.uniform() < ranges.field_stop),
                       n_confusers=int(rng.integers(ranges.confusers[0], ranges.confusers[1] + 1)))
    labels = scene.labels
    scene, pale, whiteness = _recolour(rng, scene, ranges)
    spot = None
    if rng.uniform() < ranges.spot:
        spot = (rng.uniform(0.2 * w, 0.8 * w), rng.uniform(0.2 * h, 0.8 * h))
    frame = scene.render(spot, laser=str(rng.choice(["aim", "surgical"])) if spot else "off", rng=rng)
    img = frame.image[..., ::-1].astype(np.float32) / 255.0  # RGB, 0-1
    tools = np.zeros((h, w), bool)
    layer = np.zeros_like(img)
    for _ in range(int(rng.integers(ranges.tools[0], ranges.tools[1] + 1))):
        _tool(rng, h, w, layer, tools)
    if tools.any():
        img[tools] = layer[tools]
    if rng.uniform() < ranges.tube:
        _tube(rng, h, w, img, tools)
    if rng.uniform() < ranges.blood:
        m = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(1, 4))):
            cv2.ellipse(m, (int(rng.uniform(0, w)), int(rng.uniform(0, h))),
                        (int(rng.uniform(8, 40)), int(rng.uniform(5, 25))), float(rng.uniform(0, 180)), 0, 360, 1, -1)
        a = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 2.0)[..., None] * rng.uniform(0.6, 1.0)
        img = img * (1 - a) + np.array([0.35, 0.05, 0.06], np.float32) * a
    if rng.uniform() < ranges.smoke:
        haze = cv2.resize(rng.uniform(0.5, 1.0, (5, 7)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        a = (rng.uniform(0.15, 0.5) * haze)[..., None]
        img = img * (1 - a) + 0.8 * a
    # The camera: light colour, exposure, vignetting, blur, noise, JPEG.
    camera = _draw_camera(rng, ranges)
    out = camera.sensor(img, rng, frame.fov)
    camera = _draw_pipeline(rng, ranges, camera)
    out = camera.post(out)
    labels = np.where(tools, 0, labels).astype(np.uint8)
    return RandomView(out, labels, tools & frame.fov, frame.glints & ~tools,
                      {"pale": bool(pale), "whiteness": whiteness, "jpeg": camera.jpeg_quality, "regions": n_reg})


#: The ranges a closed loop's look is drawn from, by name (``SimConfig.look``); '-raw': the same
#: without JPEG compression (a control loop's camera usually hands over raw frames; JPEG's chroma
#: subsampling smears a spot's colour, which is what the spot is found by).
LOOKS = {"train": TRAIN_RANGES, "held-out": HELD_OUT_RANGES, "bright": BRIGHT_RANGES, "soft": SOFT_RANGES}
LOOKS.update({f"{k}-raw": replace(v, jpeg_quality=(100, 100)) for k, v in list(LOOKS.items())})


def random_look(scene, seed: int | np.random.Generator, ranges: ViewRanges = TRAIN_RANGES):
    """Another look for a whole run: ``scene`` (:func:`~lasersteer.sim.endoscope.make_scene`) with
    its mucosa and residues recoloured, and the camera that renders every frame of it, both drawn
    from ``ranges`` (seeded) as :func:`random_view` draws them. Returns (scene, :class:`CameraLook`);
    pass each rendered frame through ``look.apply`` (its own generator for the noise).

    The closed loop's frames otherwise all come from one renderer's colours and one camera; the
    detector is measured on other looks frame by frame, the spot's tracking and the steering here.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    scene, _, _ = _recolour(rng, scene, ranges)
    return scene, _draw_pipeline(rng, ranges, _draw_camera(rng, ranges))


def native_view(seed: int | np.random.Generator, size_wh: tuple[int, int] = (768, 576)) -> RandomView:
    """A view of :func:`~lasersteer.sim.endoscope.make_scene` in the renderer's own colours (seeded):
    1-6 residues, 0-3 whitish confusers, the aiming spot somewhere in view, sensor noise 1-3 grey levels.

    The randomised views recolour every residue of a view alike; the renderer tints each residue
    on its own, pale pink ones among white ones, and a detector must find those too.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    w, h = size_wh
    scene = make_scene(rng, n_regions=int(rng.integers(1, 7)), n_glints=int(rng.integers(6, 24)), size_wh=size_wh,
                       radius_px=(8.0, 30.0), noise_sigma=float(rng.uniform(1.0, 3.0)),
                       n_confusers=int(rng.integers(0, 4)))
    spot = (rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h)
    frame = scene.render(spot, laser="aim", rng=rng)
    tools = np.zeros((h, w), bool)
    return RandomView(frame.image, scene.labels, tools, scene.glints.copy(), {"native": True})

"""The classic residue rules and the laser spot's detection in one endoscope frame (paper §II-A).

The learned detector (:mod:`.residues`, the default) replaced these rules for residues;
they stay as ``method="classic"``, measured beside it in ``benchmarks/bench_vision.py``.

Regions (classic)
-----------------
Residues are whiter than the mucosa around them: their green and blue are
closer to their red. The detector works on the whiteness ``w = (g + b) / 2r``,
which does not depend on the light falling on the tissue, smoothed over a few
pixels to average out the residues' granular texture:

1. glints (all three channels near saturation) are masked out, with a margin;
2. seeds: pixels whose whiteness exceeds the frame's tissue median by a clear
   margin (robust: median + max(delta, k * MAD)) and that are not in shadow;
3. hysteresis: seeds grow through pixels with a smaller margin;
4. each grown component is refined by a two-class (Otsu) split of the
   whiteness in a window around it, unless that split runs away (then it
   separated lit tissue from shadow, not a residue from tissue);
5. glints touching a candidate rejoin it (a glint across a residue would split
   it), then closing, hole filling (glints inside a residue are holes), opening;
6. components are kept when large enough, thick enough (no slivers), not long and
   narrow (cords, lit rims), seeded enough, not mostly glint, and whiter and brighter
   than a ring of tissue around them;
7. each outline is moved to where the whiteness is halfway between the
   residue's inside and the tissue around it (the laser must not overshoot).

Glints never become regions: they are removed in step 1 and a component that
is mostly glint is dropped in step 6. The method and its numbers were chosen
on the project's synthetic endoscope (``lasersteer.sim.endoscope``); the real
vocal-fold frames only measure it (see benchmarks/RESULTS.md).

Spot
----
The aiming beam is green (or red, or blue: ``DetectorConfig.spot_colour``): it
raises a frame's green far more than its red or blue, unlike glints (all three)
and residues (white). The spot score is ``dG - max(dR, dB)`` against a local
background; a peak is a spot when it clears an absolute threshold with the
beam's colour its own (under a tinted light white tissue scores too, but its
rise is shared by every channel), or, in the beam's known colour, when it is
fainter but stands far above the frame's own score noise; else there is no spot
(``None``, never a guess). The centre is the score-weighted centroid around the
peak (sub-pixel), refined by a round fit to the unclipped pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from ..errors import ImageError
from ..regions import label_components

__all__ = ["DetectorConfig", "SpotMeasurement", "region_mask", "glint_mask", "detect_spot", "find_spot",
           "find_moved_spot", "SPOT_COLOURS", "with_spot_colour", "fill_spot", "beam_blind"]

#: Aiming-beam colours the spot search knows, and the BGR channel each stands out in. Green is the
#: project's renderer's (and a KTP or green-diode aiming beam's); many CO2 and diode lasers aim red.
SPOT_COLOURS = {"blue": 0, "green": 1, "red": 2}
_AUTO_ORDER = ("green", "red", "blue")  # on a tie (never seen), the renderer's colour
#: Where a remembered-tissue tracker centres a spot found by its colour (``DetectorConfig.spot_centre``).
SPOT_CENTRES = ("colour", "added light")


@dataclass(frozen=True)
class DetectorConfig:
    """Parameters of residue detection (:func:`lasersteer.vision.detect_regions`) and :func:`find_spot`
    (pixels, intensities in [0, 1]).

    method: 'learned' (the per-pixel classifier, default), 'cnn' (the U-Net alone) or 'classic'
    (the rules below).
    residue_threshold, instrument_threshold: a pixel is residue (instrument) when the model's
        probability for it is at least this.
    min_confidence: a candidate residue is kept when its score (mean residue probability) is at
        least this (``plan --min-confidence``).
    min_instrument_area_px, instrument_grow_px: instruments smaller than this are noise; the rest
        are grown by this much into the keep-out zone.
    refine_edges: move each learned outline to the half-contrast edge of its whiteness (the
        probability map is computed at half size).
    cnn_veto: method 'learned': a candidate the convolutional model (:mod:`.cnn`) gives a mean
        residue probability under this is dropped (0: no second opinion). The per-pixel model
        draws the better outlines, the U-Net tells residue from instruments, tubes and pale
        tissue better on real frames it never saw (RESULTS.md); 0.2 is the highest of
        0.2/0.35/0.5 that dropped no residue of the synthetic sets.
    sure_score: methods 'learned' and 'cnn': a candidate whose second-stage score is at least this
        is kept though more than ``max_glint_share`` saturated (all three channels at least
        ``glint_min_channel``) or more than 30 % on the (grown) instrument mask; the classic rules
        drop such candidates whatever. A glint is saturated, but so is a bright white residue
        under strong light, and a residue right against an instrument lies partly under its
        grown mask; the second stage sees both shares among its features and tells them apart
        (RESULTS.md, vision, 2026-12-17 late). The instrument stays keep-out for the planner. 1.01:
        drop every such candidate, as before.
    work_area_px: (smallest, largest) frame area in pixels judged as it is; a frame outside is
        resampled to the nearest end for detection and the result mapped back (the detector's
        sizes are pixels of the frames it learnt from: judged as they were, 1536x1152 views made
        the shipped one raise 111 false regions in 20, and on 384x288 views it found 64 % of the
        residues; RESULTS.md, vision, 2026-12-17 late). None: the model's
        record of its training frames, else 512x512 to 768x576 (the shipped models').
    spot_colour: the aiming beam's colour: 'green', 'red' or 'blue' (the spot is the pixel blob
        that stands out in that channel over the other two, against its surroundings), or 'auto'
        (the default): each search tries all three and takes the colour whose spot stands out
        most; a tracker fixes it at its first clear spot (:func:`with_spot_colour`).
        Give it where it is known: a frame with no spot may show a faint blob in some colour.
    spot_centre: where a tracker that remembers the tissue (:class:`lasersteer.vision.SpotTracker`)
        puts a spot found by its colour: 'added light' (the default: a round fit to the light the
        spot adds to the remembered tissue, free of the tissue's texture: RMS 0.043 against 0.107 px
        on the renderer's frames; on the Panda bench 11.5 against 12.7 µm, collateral 0.20 against
        0.60 %) or 'colour' (the colour score's round fit). Where the added light's fit does not
        hold (pixels clipped or the tissue not known there), the colour's fit stands. RESULTS.md, vision, 2026-12-24
        evening and closed loop, 2026-12-24 (night).
    The other fields are the classic rules' (see the module docstring) and the spot's.
    """

    method: str = "learned"
    residue_threshold: float = 0.5
    min_confidence: float = 0.6
    cnn_veto: float = 0.2
    sure_score: float = 0.9
    work_area_px: tuple[float, float] | None = None
    instrument_threshold: float = 0.5
    min_instrument_area_px: float = 400.0
    instrument_grow_px: int = 3
    refine_edges: bool = True

    smooth_sigma_px: float = 3.0
    # Whiteness above the tissue median that seeds a residue. 0.12 missed the pinkest residues
    # (contrast 0.10-0.12): held-out synthetic seeds 3000-3049, recall 0.898 -> 0.955 at 0.10,
    # no false region either way; the real frames' seeds are set by their spread (the MAD term).
    seed_margin: float = 0.10
    seed_mad_k: float = 2.5
    grow_margin: float = 0.04
    grow_mad_k: float = 1.0
    min_brightness: float = 0.8  # times the frame's median brightness: no residue in shadow
    dark_level: float = 0.1
    glint_min_channel: float = 0.85
    glint_margin_px: int = 2
    min_area_px: float = 80.0
    max_glint_share: float = 0.3
    min_seed_share: float = 0.15
    ring_px: int = 8
    min_thickness_px: float = 3.5  # inscribed radius
    max_elongation: float = 8.0  # area / (pi * inscribed radius^2): cords and rims, not residues
    edge_band_px: int = 3
    edge_sigma_px: float = 1.0
    min_ring_whiteness: float = 0.06
    min_ring_brightness: float = 1.0
    spot_min_score: float = 0.08
    spot_search_radius_px: float = 40.0
    spot_colour: str = "auto"
    spot_centre: str = "added light"

    def __post_init__(self):
        if self.spot_centre not in SPOT_CENTRES:
            from ..errors import InputError

            raise InputError(f"spot_centre must be one of {', '.join(SPOT_CENTRES)}, got {self.spot_centre!r}")
        if self.spot_colour != "auto" and self.spot_colour not in SPOT_COLOURS:
            from ..errors import InputError

            raise InputError(f"spot_colour must be 'auto' or one of {', '.join(SPOT_COLOURS)}, "
                             f"got {self.spot_colour!r}")


#: A channel at or above this share of full scale is taken as clipped (the sensor's or the 8-bit
#: code's ceiling; a JPEG's ringing leaves clipped areas a few codes under 255).
_CLIP = 0.985


def _as_float_bgr(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ImageError(f"frame must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise ImageError(f"frame is empty (shape {image.shape}); give an (H, W, 3) colour frame")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"frame has shape {image.shape}; detection needs an (H, W, 3) BGR colour frame, "
                         "not a grey image")
    if image.dtype == np.uint8:
        return image.astype(np.float32) * (1.0 / 255.0)
    if image.dtype == np.uint16:
        return image.astype(np.float32) * (1.0 / 65535.0)
    if image.dtype in (np.float32, np.float64):
        if not np.all(np.isfinite(image)):
            raise ImageError("frame holds NaN or infinite values")
        return image.astype(np.float32)
    raise ImageError(f"frame has dtype {image.dtype}; give uint8, uint16 or float pixels")


def channel_max(x: np.ndarray) -> np.ndarray:
    """The largest channel of an (..., C) array: the same values as ``x.max(axis=-1)``, which NumPy
    reduces 20 times slower over a last axis of 3 (260 against 13 µs on an 81x81 crop, the spot's
    search window, several times a frame)."""
    out = np.maximum(x[..., 0], x[..., 1])
    for c in range(2, x.shape[-1]):
        np.maximum(out, x[..., c], out=out)
    return out


def channel_min(x: np.ndarray) -> np.ndarray:
    """The smallest channel of an (..., C) array (``x.min(axis=-1)``'s values; see :func:`channel_max`)."""
    out = np.minimum(x[..., 0], x[..., 1])
    for c in range(2, x.shape[-1]):
        np.minimum(out, x[..., c], out=out)
    return out


def median_1d(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array of finite values, bit for bit, by a partition: the per-frame spot
    search takes several medians of a few hundred values, where np.median's own overhead is most
    of the cost."""
    n = len(x)
    if n == 0:
        return float("nan")  # as np.median of nothing (without its warning)
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    if np.issubdtype(x.dtype, np.integer):  # NumPy averages integers in float64
        return (float(part[k - 1]) + float(part[k])) / 2
    return float((part[k - 1] + part[k]) / 2)


def percentile_1d(x: np.ndarray, q: float) -> float:
    """``np.percentile(x, q)`` (linear interpolation) of a 1-D array of finite values, bit for bit,
    by a partition (see :func:`median_1d`)."""
    n = len(x)
    v = (n - 1) * (q / 100.0)
    i = int(np.floor(v))
    j = min(i + 1, n - 1)
    g = v - i
    part = np.partition(x, (i, j) if j != i else i)
    a, b = part[i], part[j]
    diff = b - a
    # NumPy's own lerp: from the nearer end, so that g = 1 gives b exactly.
    return float(a + diff * g if g < 0.5 else b - diff * (1 - g))


@lru_cache(maxsize=1)
def _gesv():
    from scipy.linalg.lapack import dgesv

    return dgesv


def glint_mask(image: np.ndarray, config: DetectorConfig = DetectorConfig()) -> np.ndarray:
    """Boolean mask of specular glints: all three channels near saturation."""
    im = _as_float_bgr(image)
    return channel_min(im) >= config.glint_min_channel


def _masked_blur(x: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    num = cv2.GaussianBlur(np.where(valid, x, 0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    return num / np.maximum(den, 1e-3)


def region_mask(image: np.ndarray, config: DetectorConfig = DetectorConfig()) -> np.ndarray:
    """Boolean (H, W) mask of the residues found in ``image`` (steps 1-6 of the module docstring)."""
    im = _as_float_bgr(image)
    b, g, r = im[..., 0], im[..., 1], im[..., 2]
    value = channel_max(im)
    glint = channel_min(im) >= config.glint_min_channel
    k = 2 * config.glint_margin_px + 1
    near_glint = cv2.dilate(glint.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    valid = (value > config.dark_level) & ~near_glint
    if valid.sum() < 100:
        return np.zeros(value.shape, bool)
    whiteness = _masked_blur((g + b) / (2 * r + 0.02), valid, config.smooth_sigma_px)
    vals = whiteness[valid]
    med = float(np.median(vals))
    mad = float(np.median(np.abs(vals - med))) * 1.4826
    bright = value > config.min_brightness * float(np.median(value[valid]))
    seeds = (whiteness > med + max(config.seed_margin, config.seed_mad_k * mad)) & bright & valid
    grow = (whiteness > med + max(config.grow_margin, config.grow_mad_k * mad)) & bright
    n, lab = cv2.connectedComponents(grow.astype(np.uint8), connectivity=8)
    seeded = np.zeros(n, bool)
    seeded[np.unique(lab[seeds])] = True
    seeded[0] = False
    cand = seeded[lab].astype(np.uint8)
    cand = _refine(cand, whiteness, valid & bright, seeds)
    ell = cv2.getStructuringElement
    # A glint lying on a residue was masked out above and would split it or notch it: the
    # glint pixels that a closing of the candidate covers rejoin it. Not the whole glint: one
    # that sits on the rim sticks out onto healthy tissue, where the laser must not follow.
    k_close = 2 * (2 * config.glint_margin_px + 3) + 1
    closed = cv2.morphologyEx(cand, cv2.MORPH_CLOSE, ell(cv2.MORPH_ELLIPSE, (k_close, k_close))).astype(bool)
    cand = cand | (near_glint & closed).astype(np.uint8)
    cand = cv2.morphologyEx(cand, cv2.MORPH_CLOSE, ell(cv2.MORPH_ELLIPSE, (7, 7)))
    contours, _ = cv2.findContours(cand, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cand = np.zeros_like(cand)
    cv2.drawContours(cand, contours, -1, 1, -1)
    cand = cv2.morphologyEx(cand, cv2.MORPH_OPEN, ell(cv2.MORPH_ELLIPSE, (5, 5)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(cand, connectivity=8)
    if n <= 1:
        return np.zeros(value.shape, bool)
    area = stats[:, cv2.CC_STAT_AREA].astype(float)
    glint_share = np.bincount(lab.ravel(), weights=glint.ravel(), minlength=n) / np.maximum(area, 1)
    seed_share = np.bincount(lab.ravel(), weights=seeds.ravel(), minlength=n) / np.maximum(area, 1)
    keep = (area >= config.min_area_px) & (glint_share <= config.max_glint_share) & \
           (seed_share >= config.min_seed_share)
    keep[0] = False
    keep &= _shape_ok(cand, lab, n, area, config)
    # A residue stands out from the tissue right around it: brighter and whiter than a ring
    # around it. Grey instruments and tubes in shadow, or broad pale tissue, do not.
    for i in np.flatnonzero(keep):
        x, y, bw, bh, _ = stats[i]
        pad = config.ring_px + 2
        x0, y0 = max(0, x - pad), max(0, y - pad)
        x1, y1 = min(lab.shape[1], x + bw + pad), min(lab.shape[0], y + bh + pad)
        own = (lab[y0:y1, x0:x1] == i).astype(np.uint8)
        k = 2 * config.ring_px + 1
        ring = cv2.dilate(own, np.ones((k, k), np.uint8)).astype(bool) & ~own.astype(bool) & valid[y0:y1, x0:x1] \
            & (lab[y0:y1, x0:x1] == 0)
        inner = own.astype(bool) & valid[y0:y1, x0:x1]
        if ring.sum() < 10 or inner.sum() < 10:
            continue
        wv, vv = whiteness[y0:y1, x0:x1], value[y0:y1, x0:x1]
        if (wv[inner].mean() - wv[ring].mean() < config.min_ring_whiteness or
                vv[inner].mean() < config.min_ring_brightness * vv[ring].mean()):
            keep[i] = False
    refined = _half_contrast_edges(keep[lab], (g + b) / (2 * r + 0.02), valid, config)
    # The outline moved: what is left must still be a residue, not the glint (and its halo,
    # which the detector masked out with a margin) beside it.
    n, lab, stats, _ = cv2.connectedComponentsWithStats(refined.astype(np.uint8), connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA].astype(float)
    glint_share = np.bincount(lab.ravel(), weights=near_glint.ravel(), minlength=n) / np.maximum(area, 1)
    keep = (area >= config.min_area_px) & (glint_share <= config.max_glint_share)
    # ... and still shaped like one: the refinement can leave a rim or a cord where a blob was.
    keep &= _shape_ok(refined.astype(np.uint8), lab, n, area, config)
    keep[0] = False
    return keep[lab]


def _shape_ok(mask: np.ndarray, lab: np.ndarray, n: int, area: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """Per component of ``lab`` (n labels, areas in px): thick enough and not long and narrow."""
    # Slivers (a bright fold rim against shadow, a glint's halo) are thin; residues are not.
    depth = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
    thickness = np.zeros(n)
    if n > 1:
        # Over the foreground pixels only (scipy's per-label maximum sorts the whole frame: 27 ms).
        fg = lab > 0
        np.maximum.at(thickness, lab[fg], depth[fg])
    # Cords (a nerve, a bony ridge) and a fold's lit rim against a dark recess are whitish too,
    # but long and narrow: their area is many times the largest disc inside them. A residue's
    # is not (at most 5.3 over 184 synthetic residues of elongation up to 2.5).
    return (thickness >= config.min_thickness_px) & \
        (area <= config.max_elongation * np.pi * np.maximum(thickness, 1e-6) ** 2)


def _half_contrast_edges(mask: np.ndarray, whiteness_raw: np.ndarray, valid: np.ndarray,
                         config: DetectorConfig) -> np.ndarray:
    """Put each residue's outline where its whiteness is halfway between inside and outside.

    The smoothing, hysteresis and closing above leave the outline a pixel or two
    outside the true edge; the laser would then sweep healthy tissue. Each
    component's pixels within ``edge_band_px`` of its outline are re-decided
    against the midpoint of its interior and its surrounding ring, on a lightly
    smoothed whiteness.
    """
    if not mask.any():
        return mask
    fine = _masked_blur(whiteness_raw, valid, config.edge_sigma_px)
    n, lab, stats, _ = label_components(mask)
    out = np.zeros_like(mask)
    band = config.edge_band_px
    k = 2 * band + 1
    kernel = np.ones((k, k), np.uint8)
    pad = 2 * k  # the ring's reach: each component is worked on in its box, not the whole frame
    H, W = mask.shape
    for i in range(1, n):
        x, y, bw, bh, _ = stats[i]
        x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(W, x + bw + pad), min(H, y + bh + pad)
        lab_c, fine_c, valid_c = lab[y0:y1, x0:x1], fine[y0:y1, x0:x1], valid[y0:y1, x0:x1]
        own = (lab_c == i).astype(np.uint8)
        inner = cv2.erode(own, kernel).astype(bool)
        outer = cv2.dilate(own, kernel).astype(bool)
        # The tissue ring lies beyond the band: a (4 band + 1) square. (It was written as the band's
        # kernel dilated by itself, which is the same 7x7 square, so the ring was empty and this
        # refinement never ran: detected outlines overshot, 6.8 % of their pixels outside the truth.)
        ring = cv2.dilate(own, np.ones((2 * k - 1, 2 * k - 1), np.uint8)).astype(bool) & ~outer & (lab_c == 0) \
            & valid_c
        core = inner & valid_c
        if core.sum() < 10 or ring.sum() < 10:
            out[y0:y1, x0:x1] |= own.astype(bool)
            continue
        mid = 0.5 * (float(np.median(fine_c[core])) + float(np.median(fine_c[ring])))
        edge = outer & ~inner
        refined = inner | (edge & (fine_c > mid)) | (edge & ~valid_c & own.astype(bool))
        # Keep it one piece: the part connected to the interior.
        m, ll = cv2.connectedComponents(refined.astype(np.uint8), connectivity=8)
        ids = np.unique(ll[inner])
        out[y0:y1, x0:x1] |= np.isin(ll, ids[ids > 0])
    contours, _ = cv2.findContours(out.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros(out.shape, np.uint8)
    cv2.drawContours(filled, contours, -1, 1, -1)
    return filled.astype(bool)


def _refine(cand: np.ndarray, whiteness: np.ndarray, usable: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(cand, connectivity=8)
    out = np.zeros_like(cand)
    h, w = cand.shape
    for i in range(1, n):
        x, y, bw, bh, _ = stats[i]
        pad = max(12, int(0.5 * max(bw, bh)))
        x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(w, x + bw + pad), min(h, y + bh + pad)
        own = lab[y0:y1, x0:x1] == i
        roi = whiteness[y0:y1, x0:x1]
        use = usable[y0:y1, x0:x1]
        if use.sum() < 20:
            out[y0:y1, x0:x1] |= own.astype(np.uint8)
            continue
        v8 = np.clip(roi[use] * 255, 0, 255).astype(np.uint8).reshape(-1, 1)
        t, _ = cv2.threshold(v8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        local = ((roi * 255 > t) & use).astype(np.uint8)
        _, ll = cv2.connectedComponents(local, connectivity=8)
        ids = np.unique(ll[own & seeds[y0:y1, x0:x1]])
        ref = np.isin(ll, ids[ids > 0])
        runaway = ref.sum() > 2 * own.sum() or ref[0].any() or ref[-1].any() or ref[:, 0].any() or ref[:, -1].any()
        out[y0:y1, x0:x1] |= (own if runaway else ref).astype(np.uint8)
    return out


@dataclass(frozen=True)
class SpotMeasurement:
    """A detected laser spot: centre (x, y) in pixels and a score (peak spot contrast, ~0.1-1).

    sigma_px: the width of the round profile fitted to it (None where the fit did not hold; clipped
    pixels are left out of the fit); partial: the spot is partly behind clipped pixels off its
    centre (a glint) and no round profile fitted what is left: ``xy`` is the centroid of
    the visible part, pixels off (2-2.6 px on family member 4180). Steer by it if nothing
    better is at hand, but do not take its motion as evidence (of a fault, of the Jacobian).
    """

    xy: tuple[float, float]
    score: float
    sigma_px: float | None = None
    partial: bool = False
    #: The aiming beam's colour it was found in (one of :data:`SPOT_COLOURS`).
    colour: str = "green"
    #: How it was found: 'colour' (the beam's colour against the tissue round it), 'added light'
    #: (against the same view without the spot: see ``tissue`` of :func:`find_spot`) or 'ring'
    #: (a clipped core's halo near the last spot) or 'motion' (the light that moved as the drive
    #: was told to move the spot: :func:`find_moved_spot`). Only a 'colour' spot tells the beam's colour.
    method: str = "colour"
    #: How far the spot stands above its own frame's noise: robust standard deviations (1.4826
    #: MAD over the lit view) of the score it was found by ('colour', 'ring': the colour's score;
    #: 'added light', 'motion': the frame's difference from the tissue or the frame before).
    #: Scale-free (a camera's gain, exposure and noise cancel), unlike ``score``; None where not measured.
    z: float | None = None


def with_spot_colour(config: DetectorConfig, spot: SpotMeasurement | None) -> DetectorConfig:
    """``config`` with an 'auto' spot colour fixed to the colour ``spot`` was found in, once that
    spot is clear (its score at least twice ``spot_min_score``); else ``config`` itself. A tracker
    calls it on each whole-frame find until the colour is fixed: the beam's colour does not change,
    and a fixed colour cannot take a faint blob of another colour for the spot."""
    if (config.spot_colour != "auto" or spot is None or spot.method != "colour"
            or spot.score < 2.0 * config.spot_min_score):
        return config
    import dataclasses

    return dataclasses.replace(config, spot_colour=spot.colour)


def _spot_score(diff: np.ndarray, colour: str) -> np.ndarray:
    """How much a pixel stands out in ``colour``'s channel over the other two (against its surroundings)."""
    k = SPOT_COLOURS[colour]
    a, b = [c for c in range(3) if c != k]
    others = np.maximum(diff[..., a], diff[..., b])
    if colour != "green":
        # A vessel is redder than the mucosa round it (darker in green and blue, less so in red):
        # a red beam must be brighter in red, not only less dark. Green keeps its score as it was,
        # so that every number measured with the green beam stands (and it found no false spot in
        # 30 spotless frames of the simulator's: RESULTS.md, vision, 2026-12-22 night).
        others = np.maximum(others, 0.0)
    return diff[..., k] - others


#: The spot's tests (see :func:`_spot_peak`), chosen on the simulator's looks (development seeds
#: 0-39 of :data:`lasersteer.sim.randomize.LOOKS`; RESULTS.md, vision, 2026-12-24): the share of
#: the beam channel's rise that the other two channels do not share (:func:`_purity`: a beam adds
#: one colour; white tissue and glints under a tinted light add all three, 0.02-0.5) must be at
#: least _MIN_PURITY for a spot that clears ``spot_min_score`` over the whole frame (a surgical
#: spot's halo round its clipped core: 0.3-0.5 unclipped), and _FAINT_PURITY for a fainter spot
#: (whole frame or near the last spot), which must also stand _FAINT_Z
#: times the frame's own score noise (robust spread) above its median, raise its own channel
#: _FAINT_RISE_Z times that channel's noise and reach _FAINT_SCORE in absolute terms.
_MIN_PURITY = 0.3
#: The share of the purity's weight that must fall on unclipped pixels for the colour to be judged.
_MIN_UNCLIPPED = 0.5
_FAINT_PURITY = 0.65
_FAINT_Z = 15.0
_FAINT_RISE_Z = 20.0
_FAINT_SCORE = 0.025
_MAX_PURITY = 1.1
#: Local maxima of the score tried per colour, strongest first.
_SPOT_CANDIDATES = 8


def _purity(score: np.ndarray, channel_diff: np.ndarray, tells: np.ndarray, i: int, sigma: float) -> float | None:
    """The share of the beam channel's rise at flat index ``i`` that the other channels do not
    share: ``score`` over ``channel_diff``, both Gaussian-weighted (``sigma`` px) round it. A clipped
    pixel tells nothing of colour (a glint over the spot, a surgical spot's white core, a glint's own
    core), so only the pixels that tell it count (``tells``, bool, the score's shape: see
    :func:`_spot_peak`): None where they are too few to tell (a surgical spot on a white residue in
    strong light clips nearly whole), 0 where the channel does not rise."""
    h, w = score.shape
    iy, ix = divmod(int(i), w)
    r = int(np.ceil(3 * sigma))
    ya, yb, xa, xb = max(0, iy - r), min(h, iy + r + 1), max(0, ix - r), min(w, ix + r + 1)
    yy, xx = np.arange(ya, yb)[:, None] - iy, np.arange(xa, xb)[None, :] - ix
    g = np.exp(-(xx * xx + yy * yy) / (2 * sigma * sigma))
    wts = g * tells[ya:yb, xa:xb]
    if float(wts.sum()) < _MIN_UNCLIPPED * float(g.sum()):
        return None
    rise = float((wts * channel_diff[ya:yb, xa:xb]).sum())
    return float((wts * score[ya:yb, xa:xb]).sum()) / rise if rise > 1e-4 * float(wts.sum()) else 0.0


def _robust_z(x: np.ndarray, valid: np.ndarray, floor: float = 0.0):
    """z(value): how many robust standard deviations (1.4826 MAD, at least ``floor``) of
    ``x[::3, ::3]`` over ``valid`` (the lit view, subsampled alike; all of it where it is tiny) a
    value lies above their median."""
    vals = x[::3, ::3][valid] if valid.sum() >= 50 else x[::3, ::3].ravel()
    med = median_1d(vals)
    sig = max(1.4826 * median_1d(np.abs(vals - med)), floor) + 1e-6
    return lambda value: (value - med) / sig


def _spot_peak(sm: np.ndarray, score: np.ndarray, channel_diff: np.ndarray, lit: np.ndarray, unclipped: np.ndarray,
               d: float, config: DetectorConfig, judge_colour: bool = True, tells: np.ndarray | None = None,
               clipped_ok: bool = True) -> tuple[float, int, float] | None:
    """The strongest local maximum of the smoothed spot score ``sm`` that passes the spot's tests:
    (its score, its flat index, its z over ``sm``'s own noise: :attr:`SpotMeasurement.z`), or None.

    A spot clears ``config.spot_min_score`` with the beam's colour its own (purity at least
    _MIN_PURITY; judged in whole-frame searches only, ``judge_colour``: near the last spot the
    test lost a third of the surgical spots on residues under other looks, where the loop lases,
    for few false spots), or it is fainter (a darker exposure, a softer camera) but stands far above the
    frame's score noise with a purer colour, and only in the beam's known colour (``config.spot_colour``
    given, or fixed by a tracker at a clear spot): with the colour open, a faint blob of some colour
    is what a JPEG frame's chroma makes of red mucosa (21 of 40 spotless held-out views). The noise
    is the frame's, measured here: a threshold fixed in grey levels is one camera's.

    A strong spot's colour is judged where another channel than the beam's is below clipping
    (``tells``; default ``unclipped``), and where too little is, it counts only if ``clipped_ok``
    (its added light will be judged). A faint spot's is judged where no channel clips
    (``unclipped``): a faint beam clips nothing, and beside a glint a channel clipped on one side
    of the peak hides its rise there, making the glint's halo look purer than it is (the Panda
    bench's scenario 104 took one 3 px off the spot so).
    """
    tells = unclipped if tells is None else tells
    faint_ok = config.spot_colour != "auto"
    floor = min(config.spot_min_score, _FAINT_SCORE) if faint_ok else config.spot_min_score
    if float(sm.max()) < floor:
        return None
    k = max(3, int(round(2 * d)) | 1)
    local = (sm >= cv2.dilate(sm, np.ones((k, k), np.uint8))) & (sm >= floor)
    idx = np.flatnonzero(local)
    if not len(idx):
        return None
    idx = idx[np.argsort(-sm.flat[idx])[:_SPOT_CANDIDATES]]
    z_sm = z_rise = rise = None
    for i in idx:
        v = float(sm.flat[i])
        if z_sm is None:
            z_sm = _robust_z(sm, lit)
        if v >= config.spot_min_score:
            if not judge_colour:
                return v, int(i), float(z_sm(v))
            purity = _purity(score, channel_diff, tells, i, max(0.8, d / 4))
            # Too clipped to tell its colour: a strong peak counts as it always did where the light
            # it adds will be judged (``clipped_ok``: a tracker's memory of the tissue). Without a
            # memory, over the whole frame, a clipped white blob is as likely a glint: after a spot
            # lost on a residue the camera clips, the search took one 160 px off for the beam and
            # the procedure stopped as a stall (`bright-raw` 2012).
            if purity >= _MIN_PURITY if purity is not None else clipped_ok:
                return v, int(i), float(z_sm(v))
            continue
        purity = _purity(score, channel_diff, unclipped, i, max(0.8, d / 4))
        if purity is None:
            continue  # too clipped to tell: a faint peak never counts
        # A beam adds light: it never darkens the other channels (purity above 1: a JPEG block's
        # chroma, a vessel's rim), and a faint one must be all its own colour.
        if faint_ok and _FAINT_PURITY <= purity <= _MAX_PURITY and v >= _FAINT_SCORE:
            if z_rise is None:
                rise = cv2.GaussianBlur(np.ascontiguousarray(channel_diff), (0, 0), max(0.8, d / 4))
                z_rise = _robust_z(rise, lit)
            # The beam adds light in its colour: its own channel rises far above that channel's
            # noise too (a JPEG frame's chroma shifts a channel without the light: 10-16 times its
            # noise on held-out views, faint spots 21-53 on soft ones).
            if z_sm(v) >= _FAINT_Z and z_rise(float(rise.flat[i])) >= _FAINT_RISE_Z:
                return v, int(i), float(z_sm(v))
    return None


def beam_blind(image: np.ndarray, colour: str = "auto", headroom: float = 1.0 - _CLIP) -> np.ndarray:
    """(H, W) bool: where the camera cannot show the aiming beam's light, because the beam's own
    channel (one of :data:`SPOT_COLOURS`) is within ``headroom`` (a share of the full scale) of
    clipping already; ``'auto'`` (the colour not known yet): where every channel is, a white
    that no beam's colour shows on. A spot on such pixels adds too little light for the image to
    hold: a residue that bright cannot be steered on. The default headroom is clipping itself;
    what a spot needs to be found is more (:attr:`lasersteer.control.ControlConfig.min_headroom`)."""
    if not 0.0 <= headroom < 1.0:
        from ..errors import InputError

        raise InputError(f"headroom is a share of the full scale in [0, 1), got {headroom!r}")
    im = _as_float_bgr(image)
    level = min(_CLIP, 1.0 - float(headroom))
    if colour == "auto":
        return channel_min(im) >= level
    if colour not in SPOT_COLOURS:
        from ..errors import InputError

        raise InputError(f"unknown beam colour {colour!r}; give 'auto' or one of {', '.join(SPOT_COLOURS)}")
    return im[..., SPOT_COLOURS[colour]] >= level


def find_spot(image: np.ndarray, near=None, spot_diameter_px: float = 5.0,
              config: DetectorConfig = DetectorConfig(), tissue: np.ndarray | None = None,
              tissue_known: np.ndarray | None = None, tissue_kept: np.ndarray | None = None) -> SpotMeasurement | None:
    """Find the aiming/surgical laser spot; search only within the search radius of ``near`` if given.

    None when there is no spot. A spot partly behind a glint whose round fit fails is returned
    with ``partial`` set (see :class:`SpotMeasurement`).

    ``tissue``: the same view without the spot on it (BGR uint8, the image's shape; a tracker's
    memory of the tissue, see :class:`lasersteer.vision.SpotTracker`). Near ``near``, where the
    beam's colour does not show (a surgical spot clipping a white residue under another light:
    the camera's white balance tints what clipped), the spot is then the light the laser adds:
    the image less ``tissue``, at the spot's scale, far above that difference's own noise; over
    the whole frame, a spot found by its colour must add such light too, and where the light
    added makes a spot of its own more than a quarter of the spot's diameter from the colour's, that
    is the spot (the colour's score kept: the beam's presence is its word). ``tissue_known``: (H, W)
    bool, where ``tissue`` holds tissue seen without the spot (default: everywhere); elsewhere
    nothing is judged by it. ``tissue_kept``: (H, W) bool, where ``tissue`` is older than the rest
    of it (a tracker keeps the disc round the spot from before the spot came): where the rest of
    the difference is exactly zero (a camera whose frames repeat their noise: a temporal noise
    filter; the project's renderer draws each frame's noise from four), the light added is judged
    against the noise of that part's rim, beyond two diameters of its middle, too. Judged by the
    window's alone, whose noise is then zero, the kept part's old noise stood as a spot 15 000
    robust sigmas clear (family member 5359). Where nothing else is found, a colour peak that adds no light (a glint
    brighter than a faint beam, in the memory as it is in the frame) is left out and the next
    strongest tried, up to :data:`_SKIPPED_PEAKS` of them: without it a glint beside a faint spot
    hid the spot for good (``bright-raw`` closed loop, seed 2001).
    """
    scores = _spot_scores(image, near, spot_diameter_px, config)
    if scores is None:
        return None
    found, rejected = _find_spot(image, near, spot_diameter_px, config, tissue, tissue_known, scores, (),
                                 tissue_kept)
    skipped: list = []
    while found is None and rejected is not None and len(skipped) < _SKIPPED_PEAKS:
        skipped.append(rejected)
        found, rejected = _find_spot(image, near, spot_diameter_px, config, tissue, tissue_known, scores, skipped,
                                     tissue_kept)
    return found


#: Colour peaks that add no light left out, one after the other, before a search gives up (:func:`find_spot`).
_SKIPPED_PEAKS = 3


def _spot_scores(image, near, spot_diameter_px, config):
    """What every try of :func:`find_spot` on one frame shares: the search window's origin (x0,
    y0), the window as float BGR, its centre-surround difference, its unclipped pixels, and per
    beam colour tried (colour, score, smoothed score, the pixels that tell its colour, see
    :func:`_spot_peak`, None near ``near``), and its lit pixels subsampled by 3 (what the
    scores' noise is measured over); None where the window is too small."""
    h, w = image.shape[:2] if isinstance(image, np.ndarray) and image.ndim >= 2 else (0, 0)
    if near is not None and h and w:
        rad = int(np.ceil(config.spot_search_radius_px))
        cx, cy = int(round(near[0])), int(round(near[1]))
        x0, x1 = max(0, cx - rad), min(w, cx + rad + 1)
        y0, y1 = max(0, cy - rad), min(h, cy + rad + 1)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        im = _as_float_bgr(image[y0:y1, x0:x1])
    else:
        im = _as_float_bgr(image)
        x0 = y0 = 0
    d = float(spot_diameter_px)
    bk = int(2 * np.ceil(2 * d) + 1)
    bg = cv2.blur(im, (bk, bk))
    diff = im - bg
    # A spot on whitish tissue saturates its core (the surgical beam's always): clipped pixels say
    # nothing of colour, and the round fit below leaves them out.
    below = im < _CLIP
    unclipped = below[..., 0] & below[..., 1] & below[..., 2]
    per_colour = []
    for colour in (_AUTO_ORDER if config.spot_colour == "auto" else (config.spot_colour,)):
        sc = _spot_score(diff, colour)
        # Where another channel than the beam's is below clipping, the colour can be told: a beam
        # that clips its own channel still leaves the others as they were, a white blob clips them
        # all. (A channel the light clips everywhere, the red of mucosa in strong light, says
        # nothing either way; judged by every channel, no pixel of such a frame told a colour and
        # a white glint was taken for the green beam, `bright-raw` 2012.) Only a whole-frame search
        # judges a strong spot's colour: near the last spot (every frame of a tracker) it is not made.
        tells = None
        if near is None:
            a, b = [c for c in range(3) if c != SPOT_COLOURS[colour]]
            tells = below[..., a] | below[..., b]
        # Smoothing at the spot's own scale merges a surgical spot's ring-shaped score at its centre.
        per_colour.append((colour, sc, cv2.GaussianBlur(sc, (0, 0), max(0.8, d / 4)), tells))
    return x0, y0, im, diff, unclipped, per_colour, channel_max(im[::3, ::3]) > _LIT_MIN


def _find_spot(image, near, spot_diameter_px, config, tissue, tissue_known, scores, skip, tissue_kept=None):
    """:func:`find_spot` on ``scores`` (:func:`_spot_scores`) with the colour peaks at ``skip`` ((x,
    y) full-frame px) left out: (the spot or None, the colour peak the light test refused where it
    gave None, else None)."""
    x0, y0, im, diff, unclipped, per_colour, lit = scores
    d = float(spot_diameter_px)
    cands = []
    for colour, sc, sm_c, tells in per_colour:
        if skip:
            sm_c = sm_c.copy()
            for sx, sy in skip:
                cv2.circle(sm_c, (int(round(sx - x0)), int(round(sy - y0))), int(np.ceil(d)), -1.0, -1)
        cands.append((colour, sc, sm_c, _spot_peak(sm_c, sc, diff[..., SPOT_COLOURS[colour]], lit, unclipped, d,
                                                   config, judge_colour=near is None, tells=tells,
                                                   clipped_ok=tissue is not None)))
    passed = [c for c in cands if c[3] is not None]
    found = None
    if passed:
        colour, score, sm, (peak, i, z) = max(passed, key=lambda c: c[3][0])
        iy, ix = np.unravel_index(i, sm.shape)
        # With the tissue remembered the centre comes from the light added (below): the colour's
        # own round fit only where that fit fails.
        found = _locate(score, unclipped, iy, ix, d, peak, colour, "colour", fit=tissue is None)
        found = None if found is None else replace(found, z=z)
    elif near is not None and tissue is None:
        # A surgical spot on bright tissue clips to white in its core; its unclipped green halo is a
        # ring. Near where the spot was, a ring at the spot's scale counts (not over the whole frame,
        # where a clipped white blob may as well be a glint), in the colour whose score peaks highest.
        colour, score, _, _ = max(cands, key=lambda c: float(c[2].max()))
        ring = cv2.GaussianBlur(score, (0, 0), max(1.2, d / 2))
        iy, ix = np.unravel_index(int(np.argmax(ring)), ring.shape)
        if float(ring[iy, ix]) >= 0.5 * config.spot_min_score:
            found = _locate(score, unclipped, iy, ix, d, config.spot_min_score, colour, "ring")
            if found is not None:
                found = replace(found, z=float(_robust_z(ring, lit)(ring[iy, ix])))
    if found is not None:
        found = replace(found, xy=(found.xy[0] + x0, found.xy[1] + y0))
    if tissue is None:
        return found, None
    # A colour can be anything's (white tissue under a tinted light, a glint, a white residue's
    # rim): the spot is also light the laser adds to the tissue remembered without it.
    judged = None if found is None else _adds_light(image, tissue, tissue_known, found.xy, d,
                                                    min(config.spot_search_radius_px, 4 * d), tissue_kept)
    if judged:
        # Centred on the light it adds (``spot_centre``), the tissue's own texture is gone from it.
        refit = _refit_added(image, tissue, tissue_known, found, d) if config.spot_centre == "added light" else None
        if refit is None:
            refit = _locate(score, unclipped, iy, ix, d, found.score, found.colour, "colour")
            refit = None if refit is None else replace(refit, xy=(refit.xy[0] + x0, refit.xy[1] + y0), z=found.z)
        answer = refit or found
        own = judged[1]
        if judged[2] is not None:
            # The light it adds stands out too: a surgical spot's clipped core on a white residue
            # leaves its colour 9-12 sigmas clear of the window's noise, its added light 140-300
            # (the Panda bench's scenarios 102 and 106, where the gate refused ~200 frames of a
            # spot followed to 11 um). Either clears it: a glint adds nothing.
            answer = replace(answer, z=max(answer.z or 0.0, judged[2]))
        if own is not None and np.hypot(own.xy[0] - answer.xy[0], own.xy[1] - answer.xy[1]) > _DISAGREE * d:
            # Light is added, but its own spot lies elsewhere than the colour's: the colour's peak
            # is something else's beside the spot (a clipped white residue's rim against pink
            # tissue scores as the beam's colour in the centre-surround; with the spot on that rim
            # it was measured 2-3 px off for seconds and the gate burned outside the allowed area:
            # RESULTS.md, vision, 2026-12-24 late), or a fit started there slid onto a wider blob.
            # The light added is the spot; that a beam is there is the colour's word (its score).
            return replace(own, colour=found.colour, score=found.score, z=own.z), None
        return answer, None
    rejected = None if found is None else found.xy
    if near is None or skip:
        # (A try that left peaks out: the light added round the last spot does not depend on them,
        # and the first try found none.)
        return None, rejected
    # Near the last spot, where the beam's colour does not show (or shows elsewhere), the light
    # added is the spot; it stands in for the ring of a clipped core too.
    ys, xs = slice(y0, y0 + im.shape[0]), slice(x0, x0 + im.shape[1])
    added = _added_light_spot(im, tissue[ys, xs], None if tissue_known is None else tissue_known[ys, xs],
                              unclipped, d, kept=None if tissue_kept is None else tissue_kept[ys, xs])
    if added is None:
        return None, rejected
    (x, y, sigma), peak, partial, z = added
    colour = config.spot_colour if config.spot_colour != "auto" else _AUTO_ORDER[0]
    return SpotMeasurement((x + x0, y + y0), peak, sigma, partial, colour, "added light", z), None


def _locate(score: np.ndarray, unclipped: np.ndarray, iy: int, ix: int, d: float, peak: float, colour: str,
            method: str, fit: bool = True) -> SpotMeasurement | None:
    """The spot's centre round the score's peak (iy, ix): the score-weighted centroid, refined by
    a round fit to the unclipped pixels (``fit``); None where nothing is left to weigh."""
    rad = int(np.ceil(d)) + 1
    ya, yb = max(0, iy - rad), min(score.shape[0], iy + rad + 1)
    xa, xb = max(0, ix - rad), min(score.shape[1], ix + rad + 1)
    win = score[ya:yb, xa:xb]
    wts = np.clip(win - 0.2 * float(win.max()), 0, None)
    total = float(wts.sum())
    if total <= 0:
        return None
    yy, xx = np.arange(ya, yb)[:, None], np.arange(xa, xb)[None, :]  # np.mgrid's values, cheaper
    x = float((wts * xx).sum() / total)
    y = float((wts * yy).sum() / total)
    if not fit:
        return SpotMeasurement((x, y), peak, None, False, colour, method)
    # A centroid of what a clipped core leaves leans away from the clipped side: fit a round
    # profile to the pixels that are not clipped instead (the centroid stays when the fit does not hold).
    got = _fit_round_spot(score, unclipped, x, y, d)
    sigma, partial = None, False
    if got is not None:
        x, y, sigma = got
    else:
        partial = _partly_clipped(unclipped, x, y, d)
    return SpotMeasurement((x, y), peak, sigma, partial, colour, method)


#: The added light's tests (:func:`_added_light`), set before the development runs and kept after
#: them (seeds 0-39 of the looks; RESULTS.md, vision, 2026-12-24 evening): its peak at the spot's scale must stand
#: _ADDED_Z robust standard deviations of the difference's own noise above its median and add at
#: least _ADDED_MIN (3 grey levels: under that an 8-bit frame cannot tell a spot from rounding).
_ADDED_Z = 10.0
_ADDED_MIN = 3.0 / 255.0
#: The least of a kept part's pixels its own noise is measured over.
_KEPT_MIN_PX = 30
#: The share of a window's lit, known pixels outside the kept part whose added light is exactly
#: zero above which the difference is degenerate (a frame that repeats the memory's noise: all of
#: them; fresh noise, measured over the looks' frames: 5-65 %, the most in JPEG's and softened ones).
_DEGENERATE = 0.9
#: Below this (0-1, every channel) a pixel is unlit: the view's black border and vignette (its
#: difference is zero because it is black, not repeated; its noise is no camera's).
_LIT_MIN = 0.04
#: Where the light added makes a spot of its own more than this share of the spot's diameter from
#: a colour spot's centre, the colour's is not the spot (:func:`find_spot`). Measured before it was
#: set (the closed loop's frames under the `train-raw` look, seed 2001): where the colour's centre
#: and the added light's own spot lay more than 0.75 px apart, the colour's was 1.4-2.8 px off
#: (median) and the added light's 0.06-0.7 px; on the renderer's own frames of that seed they lie
#: over 0.75 px apart in 2 of 746 colour spots and never over 1.25. It errs too: in the Panda
#: bench's scenario 105 it took 2 of 999 spots partly behind a glint from the added light, flagged
#: ``partial`` and 1.3-1.7 px off, where the colour's was right (RESULTS.md, vision, 2026-12-24 late).
_DISAGREE = 0.25


def _added_light(im: np.ndarray, tissue: np.ndarray, known: np.ndarray | None, d: float,
                 kept: np.ndarray | None = None):
    """The light added to ``tissue`` (the same window without the spot, BGR uint8; ``known``:
    where it holds tissue, None: everywhere) in ``im`` (float BGR 0-1) at the spot's scale: (the
    most-risen channel's rise per pixel, 0 where not known; its centre-surround at the spot's
    scale, 0 within the spot's radius of anything not known; a test of a value of that: whether it
    stands clear of the difference's own noise; and that value's z over the same noise), or None
    where the shapes differ. ``kept``: where ``tissue`` is older than the rest of it; where the
    rest of the difference is degenerate, the noise is the larger of the window's and that of the
    kept part's rim (:func:`find_spot`).

    Colour-blind on purpose: whatever the beam's colour and whatever clipping and white balance
    made of it, a laser adds light where it falls, and nothing else in a frame or two does so at
    the spot's scale: haze and exposure changes are smooth (the centre-surround takes them out),
    and the tissue's texture, its residues and glints are in ``tissue`` too.
    """
    ref = _as_float_bgr(tissue)
    if ref.shape != im.shape:
        return None
    added = channel_max(im - ref)
    bk = int(2 * np.ceil(2 * d) + 1)
    if known is not None and not known.all():
        added[~known] = 0.0
    dog = cv2.GaussianBlur(added, (0, 0), max(0.8, d / 4)) - cv2.blur(added, (bk, bk))
    full = np.ones(dog[::3, ::3].shape, bool)
    if known is not None and not known.all():
        k = 2 * int(np.ceil(d)) + 1
        usable = cv2.erode(known.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        dog[~usable] = 0.0
        full = usable[::3, ::3]
    floor = 0.0
    if kept is not None and kept.any():
        partial = known is not None and not known.all()
        # Only where the rest of the difference is degenerate (exactly zero: the frame repeats the
        # memory's noise) is the kept part the one measure of the noise left. A real camera's
        # differences are zero on a share of the pixels at most (measured: 5-65 % across the looks,
        # JPEG's and softened frames the most), and a blurred surgical spot's tail reaches the kept
        # part's rim (train-raw: its MAD 1.2-2.5 grey levels against the window's 0.6-0.9), so
        # elsewhere the floor would only hide spots.
        brightest = channel_max(ref)
        rest = ~kept & (brightest > _LIT_MIN) & (brightest < _CLIP)
        if partial:
            rest &= known
        n_rest = int(rest.sum())
        if n_rest >= _KEPT_MIN_PX and np.count_nonzero(added[rest] == 0.0) > _DEGENERATE * n_rest:
            # The kept part's rim, beyond two diameters of its middle (where the spot is: its light
            # is not the camera's noise).
            depth = cv2.distanceTransform(np.pad(kept, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
            rim = kept & (depth <= depth.max() - 2.0 * d)
            old = dog[rim & usable] if partial else dog[rim]
            if len(old) >= _KEPT_MIN_PX:
                floor = 1.4826 * median_1d(np.abs(old - median_1d(old)))
    z = _robust_z(dog, full, floor)
    return added, dog, ref, (lambda v: v >= _ADDED_MIN and z(v) >= _ADDED_Z), z


def _added_light_spot(im: np.ndarray, tissue: np.ndarray, known: np.ndarray | None, unclipped: np.ndarray,
                      d: float, got=None, kept: np.ndarray | None = None) -> tuple[tuple[float, float, float | None], float, bool, float] | None:
    """The spot as the strongest light the laser adds to ``tissue`` (see :func:`_added_light`):
    ((x, y, fitted width or None), peak added light 0-1, partly behind clipped pixels, the peak's z
    over the difference's noise) in window
    pixels, or None. Pixels clipped in either frame say nothing of how much was added and are left
    out of the fit; where they cover part of the spot off its centre (a glint), it is ``partial``
    (:class:`SpotMeasurement`). ``got``: :func:`_added_light` of the same window, where already made."""
    got = _added_light(im, tissue, known, d, kept) if got is None else got
    if got is None:
        return None
    added, dog, ref, clear, z = got
    iy, ix = np.unravel_index(int(np.argmax(dog)), dog.shape)
    peak = float(dog[iy, ix])
    if not clear(peak) or not _compact(added, iy, ix, d):
        return None
    valid = unclipped & (channel_max(ref) < _CLIP)
    fit = _fit_round_spot(added, valid if known is None else valid & known, float(ix), float(iy), d)
    if fit is not None:
        return fit, peak, _partly_clipped(valid, fit[0], fit[1], d), float(z(peak))
    # Where the round fit fails, the added light's weighted centroid (the colour's rule).
    c = _locate(added, valid, iy, ix, d, peak, "", "added light", fit=False)
    if c is None:
        return None
    x, y = c.xy
    return (x, y, None), peak, _partly_clipped(valid, x, y, d), float(z(peak))


def _refit_added(image: np.ndarray, tissue: np.ndarray, known: np.ndarray | None, found: SpotMeasurement,
                 d: float) -> SpotMeasurement | None:
    """``found`` re-centred by a round fit to the light it adds to ``tissue`` (pixels clipped in
    either frame or not known left out); None where that fit does not hold."""
    h, w = image.shape[:2]
    r = int(np.ceil(3 * d))
    cx, cy = int(round(found.xy[0])), int(round(found.xy[1]))
    x0, x1, y0, y1 = max(0, cx - r), min(w, cx + r + 1), max(0, cy - r), min(h, cy + r + 1)
    im = _as_float_bgr(image[y0:y1, x0:x1])
    ref = _as_float_bgr(tissue[y0:y1, x0:x1])
    added = channel_max(im - ref)
    unclipped = (channel_max(im) < _CLIP) & (channel_max(ref) < _CLIP)
    # Partly behind a glint, the visible part's fit leans away from it (1-3 px in the paper
    # mode's sweeps over glints): the colour's centre and its ``partial`` flag stand.
    if _partly_clipped(unclipped, found.xy[0] - x0, found.xy[1] - y0, d):
        return None
    valid = unclipped if known is None else unclipped & known[y0:y1, x0:x1]
    fit = _fit_round_spot(added, valid, found.xy[0] - x0, found.xy[1] - y0, d)
    if fit is None:
        return None
    return replace(found, xy=(fit[0] + x0, fit[1] + y0), sigma_px=fit[2])


def _compact(added: np.ndarray, iy: int, ix: int, d: float) -> bool:
    """Whether the light added round (iy, ix) is a spot's, not the edge of something larger (a
    burst of glare, a lit instrument coming into view): at 1.6-2.4 d from its centre, at most
    half of what it adds within d/2 of it (a spot's Gaussian, even one as wide as d/1.2, adds a
    twentieth there)."""
    r = int(np.ceil(2.4 * d))
    h, w = added.shape
    ya, yb, xa, xb = max(0, iy - r), min(h, iy + r + 1), max(0, ix - r), min(w, ix + r + 1)
    yy, xx = np.arange(ya, yb)[:, None] - iy, np.arange(xa, xb)[None, :] - ix
    rr = np.hypot(xx, yy)
    win = added[ya:yb, xa:xb]
    inner, outer = win[rr <= max(1.0, d / 2)], win[(rr >= 1.6 * d) & (rr <= 2.4 * d)]
    return not len(outer) or float(outer.mean()) <= 0.5 * float(inner.mean())


def _adds_light(image: np.ndarray, tissue: np.ndarray, known: np.ndarray | None, xy, d: float,
                radius_px: float, kept: np.ndarray | None = None) -> tuple[bool, SpotMeasurement | None] | None:
    """Whether light is added to ``tissue`` within the spot's radius of ``xy`` (full-frame pixels),
    judged in a window of ``radius_px`` round it (see :func:`_added_light`): None where not (a
    falsy value), else (True, the spot the light added in that window makes by itself, full-frame
    pixels, or None where it makes none: :func:`_added_light_spot`, the added light's z there over
    the difference's noise). (True, None, None) where the tissue there is not known (nothing to
    judge by: the colour's word stands)."""
    h, w = image.shape[:2]
    r = int(np.ceil(radius_px))
    cx, cy = int(round(xy[0])), int(round(xy[1]))
    x0, x1, y0, y1 = max(0, cx - r), min(w, cx + r + 1), max(0, cy - r), min(h, cy + r + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return True, None, None  # too little to judge by: the colour's word stands
    kn = None if known is None else known[y0:y1, x0:x1]
    lx, ly = cx - x0, cy - y0
    rd = int(np.ceil(d))
    if kn is not None and kn[max(0, ly - rd):ly + rd + 1, max(0, lx - rd):lx + rd + 1].mean() < 0.99:
        return True, None, None
    im = _as_float_bgr(image[y0:y1, x0:x1])
    got = _added_light(im, tissue[y0:y1, x0:x1], kn, d, None if kept is None else kept[y0:y1, x0:x1])
    if got is None:
        return True, None, None
    _, dog, _, clear, z_added = got
    k = int(np.ceil(d / 2))
    here = float(dog[max(0, ly - k):ly + k + 1, max(0, lx - k):lx + k + 1].max())
    if not clear(here):
        return None
    own = _added_light_spot(im, tissue[y0:y1, x0:x1], kn, channel_max(im) < _CLIP, d, got)
    if own is None:
        return True, None, float(z_added(here))
    (x, y, sigma), peak, partial, z = own
    return True, SpotMeasurement((x + x0, y + y0), peak, sigma, partial, "", "added light", z), float(z_added(here))


def _partly_clipped(unclipped: np.ndarray, x: float, y: float, d: float) -> bool:
    """Whether clipped pixels lie within the spot's diameter of (x, y) on one side of it: a glint
    over part of the spot. A clipped core centred on the spot (the surgical beam on whitish
    tissue) hides nothing the centroid needs."""
    r = int(np.ceil(d))
    h, w = unclipped.shape
    cx, cy = int(round(x)), int(round(y))
    ya, yb, xa, xb = max(0, cy - r), min(h, cy + r + 1), max(0, cx - r), min(w, cx + r + 1)
    iy, ix = np.nonzero(~unclipped[ya:yb, xa:xb])
    if len(ix) == 0:
        return False
    dx, dy = ix + xa - x, iy + ya - y
    inside = dx * dx + dy * dy <= d * d
    if not inside.any():
        return False
    # Off-centre: the clipped pixels' mean lies a quarter of the spot or more from its centre.
    return float(np.hypot(dx[inside].mean(), dy[inside].mean())) >= 0.25 * d


#: The most a round fit's centre may be uncertain (its standard error, px) and still count. Fits
#: are either sure or degenerate: over `bright-raw` 2044's first 20 s, 91 % of 192 fits were within
#: 1 px and 6 % beyond 2; over `train` 2027's first 40 s, 49 % beyond 2 (a clipped red channel).
#: At 0.5 px the centroid that stood in for the uncertain ones put a surgical frame 3 px off,
#: outside the allowed area (`bright-raw` 2044).
_FIT_MAX_SE_PX = 2.0


def _fit_round_spot(score: np.ndarray, valid: np.ndarray, x: float, y: float, d: float,
                    iterations: int = 5) -> tuple[float, float, float] | None:
    """Centre and width (x, y, s) of b + A exp(-r^2 / 2 s^2) fitted by Gauss-Newton to ``score`` on
    ``valid`` pixels near (x, y)."""
    rad = int(np.ceil(1.6 * d)) + 2
    h, w = score.shape
    cx, cy = int(round(x)), int(round(y))
    ya, yb, xa, xb = max(0, cy - rad), min(h, cy + rad + 1), max(0, cx - rad), min(w, cx + rad + 1)
    if yb - ya < 5 or xb - xa < 5:
        return None
    ok = valid[ya:yb, xa:xb]
    if ok.sum() < 12:
        return None
    iy, ix = np.nonzero(ok)
    Z = score[ya:yb, xa:xb][iy, ix].astype(np.float64)
    X, Y = ix + float(xa), iy + float(ya)
    b = percentile_1d(Z, 20)
    p = np.array([x, y, max(0.6, d / 3.0), float(Z.max() - b), b])
    gesv = _gesv()
    for _ in range(iterations):
        dx, dy = X - p[0], Y - p[1]
        r2 = dx * dx + dy * dy
        inv_s2 = 1.0 / (p[2] * p[2])
        e = np.exp(-0.5 * r2 * inv_s2)
        ae = p[3] * e
        res = Z - p[4] - ae
        Jm = np.empty((len(Z), 5))
        Jm[:, 0] = ae * dx * inv_s2
        Jm[:, 1] = ae * dy * inv_s2
        Jm[:, 2] = ae * r2 * inv_s2 / p[2]
        Jm[:, 3] = e
        Jm[:, 4] = 1.0
        H = Jm.T @ Jm
        # LAPACK's gesv, as np.linalg.solve calls it (the same step, bit for bit), without its
        # wrapper's 40 µs: a fit takes 3-5 steps, twice a frame.
        H.flat[::6] += 1e-9 * np.trace(H)  # H + 1e-9 tr(H) I, in place
        _, _, step, info = gesv(H, Jm.T @ res)
        if info != 0:  # a singular system: np.linalg.solve's LinAlgError
            return None
        p = p + step
        if not np.isfinite(p).all() or p[2] <= 0.2 or p[3] <= 0:
            return None
        if abs(step[0]) + abs(step[1]) < 2e-3:
            break
    if np.hypot(p[0] - x, p[1] - y) > 0.5 * d or not (0.15 * d <= p[2] <= 1.2 * d):
        return None
    # The centre's standard error from the last step's normal equations: where the pixels that
    # count hold nothing of the spot (clipped round its centre), the steps are ~0 and the start
    # came back as the fit, a whole pixel, frame after frame (`train` 2027: a residue clipping red,
    # the spot measured 2-3 px to and fro while it stood, the gate's jump test refusing it for 30 s).
    _, _, cov, info = gesv(H, np.eye(5))
    var = float(res @ res) / max(1, len(Z) - 5)
    if info != 0 or not var * max(cov[0, 0], cov[1, 1]) <= _FIT_MAX_SE_PX ** 2:
        return None
    return float(p[0]), float(p[1]), float(p[2])


#: The moved light's tests (:func:`find_moved_spot`): the light that appeared and the light that
#: went must each stand this many robust standard deviations of the frame difference's own noise
#: above its median. The difference of two frames of one still view is the camera's noise, JPEG's
#: blocks, a glint's flicker: an aiming spot moved 8 px stands 15-110 above it under the looks'
#: development seeds 0-9, a still view's JPEG blocks up to 29, which the share test below and
#: the spot search's confirmation (:meth:`SpotTracker.relocate`) refuse (RESULTS.md, safety,
#: 2026-12-24 (closing)).
_MOVED_Z = 12.0
#: Peaks of the appeared light tried, strongest first.
_MOVED_CANDIDATES = 8
#: The share of what stands out at the light that came (went) in the frame after (before) that
#: the change must account for.
_MOVED_SHARE = 0.5


def find_moved_spot(before: np.ndarray, after: np.ndarray, spot_diameter_px: float, moved_px,
                    still_xy=None, tolerance_px: float | None = None,
                    max_motion_px: float | None = None) -> SpotMeasurement | None:
    """The laser spot found by its motion: the spot-sized light that went from one place in
    ``before`` and appeared in ``after`` displaced by about ``moved_px`` ((dx, dy) pixels, the
    image motion the drive was told to give the spot between the two frames), or None.

    It needs nothing of the beam's colour or of the tissue: a spot moved by the drive is the one
    light in a still view that moves with the commands. A steering that sees the spot it measures
    stand still while the drive is told to move it (a glint or a white blob taken for the spot)
    asks where the light that did move is. The view must be still between the two frames (shift
    ``before`` first where the tissue moved). ``still_xy``: the spot that did not move (nothing
    within one spot diameter of it is taken). ``tolerance_px``: how far the light that went may lie
    from where ``moved_px`` puts it (default: the larger of d and half the motion: the model's
    gain may be off, and two overlapping discs' difference peaks farther apart than they are).
    The motion should be at least about d: a smaller one leaves little light that went or came.
    ``moved_px`` None: the motion is not known (a drive not yet identified), only that it is at
    most ``max_motion_px`` (default 8 d) and at least half the spot's diameter; the light that
    went is then looked for anywhere in that ring round the light that came.

    Returns the spot in ``after``: its centre (the centroid of the light that appeared, pixels),
    the appeared light's contrast as ``score``, method 'motion', and as ``colour`` the beam
    colour whose channel carries the light that appeared (``'white'`` where no channel does: a
    clipped surgical spot, or another beam's colour than :data:`SPOT_COLOURS`).
    """
    if not isinstance(before, np.ndarray) or not isinstance(after, np.ndarray) or before.shape != after.shape:
        raise ImageError("find_moved_spot needs two frames of the same shape (H, W, 3)")
    a, b = _as_float_bgr(after), _as_float_bgr(before)
    d = float(spot_diameter_px)
    if moved_px is None:
        # Round the light that came, out to the longest motion, less the spot's own half width.
        moved = np.zeros(2)
        tol = 8.0 * d if max_motion_px is None else float(max_motion_px)
        inner = 0.5 * d
    else:
        moved = np.asarray(moved_px, float).reshape(2)
        tol = max(d, 0.5 * float(np.hypot(*moved))) if tolerance_px is None else float(tolerance_px)
        inner = -1.0
    diff = a - b
    sigma = max(0.8, d / 4)
    came = cv2.GaussianBlur(channel_max(np.maximum(diff, 0.0)), (0, 0), sigma)
    went = cv2.GaussianBlur(channel_max(np.maximum(-diff, 0.0)), (0, 0), sigma)
    lit = channel_max(a[::3, ::3]) > _LIT_MIN
    # Half a grey level: two frames of a JPEG camera agree to the bit over most of a still view,
    # and a spread of nought would make any change stand out without bound.
    z_came, z_went = _robust_z(came, lit, floor=0.5 / 255), _robust_z(went, lit, floor=0.5 / 255)
    # The light that came must be the most of what stands out there in ``after``, lighter or darker
    # (and the light that went of what stood out in ``before``): a spot that moved brings all its
    # contrast, while a JPEG camera's blocks round a glint or a spot that stood still change by a
    # fraction of the glint's (held-out looks: 20 grey levels beside a glint, z up to 29).
    bk = int(2 * np.ceil(2 * d) + 1)
    own_after = cv2.GaussianBlur(channel_max(np.abs(a - cv2.blur(a, (bk, bk)))), (0, 0), sigma)
    own_before = cv2.GaussianBlur(channel_max(np.abs(b - cv2.blur(b, (bk, bk)))), (0, 0), sigma)
    k = max(3, int(round(2 * d)) | 1)
    peaks = np.flatnonzero((came >= cv2.dilate(came, np.ones((k, k), np.uint8))) & (z_came(came) >= _MOVED_Z))
    if not len(peaks):
        return None
    h, w = came.shape
    best = None
    for i in peaks[np.argsort(-came.flat[peaks])[:_MOVED_CANDIDATES]]:
        iy, ix = divmod(int(i), w)
        if still_xy is not None and np.hypot(ix - still_xy[0], iy - still_xy[1]) <= d:
            continue
        qx, qy = ix - moved[0], iy - moved[1]
        r = int(np.ceil(tol))
        ya, yb = max(0, int(round(qy)) - r), min(h, int(round(qy)) + r + 1)
        xa, xb = max(0, int(round(qx)) - r), min(w, int(round(qx)) + r + 1)
        if yb <= ya or xb <= xa:
            continue
        yy, xx = np.arange(ya, yb)[:, None], np.arange(xa, xb)[None, :]
        r2 = (xx - qx) ** 2 + (yy - qy) ** 2
        win = np.where((r2 <= tol * tol) & (r2 >= inner * abs(inner)), went[ya:yb, xa:xb], 0.0)
        j = int(np.argmax(win))
        jy, jx = divmod(j, xb - xa)
        whole = (came.flat[i] >= _MOVED_SHARE * own_after.flat[i]
                 and win.flat[j] >= _MOVED_SHARE * own_before[ya + jy, xa + jx])
        z = min(float(z_came(came.flat[i])), float(z_went(win.flat[j])))
        if whole and z >= _MOVED_Z and (best is None or z > best[0]):
            best = (z, iy, ix)
    if best is None:
        return None
    _, iy, ix = best
    rad = int(np.ceil(d)) + 1
    ya, yb, xa, xb = max(0, iy - rad), min(h, iy + rad + 1), max(0, ix - rad), min(w, ix + rad + 1)
    win = came[ya:yb, xa:xb]
    wts = np.clip(win - 0.2 * float(win.max()), 0, None)
    total = float(wts.sum())
    yy, xx = np.arange(ya, yb)[:, None], np.arange(xa, xb)[None, :]
    x, y = float((wts * xx).sum() / total), float((wts * yy).sum() / total)
    # The beam's colour: the channel that carries the light that came, where the others do not.
    rise = np.clip(diff[ya:yb, xa:xb], 0, None).reshape(-1, 3).sum(axis=0)
    c = int(np.argmax(rise))
    others = max(float(rise[j]) for j in range(3) if j != c)
    names = {v: n for n, v in SPOT_COLOURS.items()}
    pure = float(rise[c]) > 0 and (float(rise[c]) - others) >= _MIN_PURITY * float(rise[c])
    colour = names[c] if pure else "white"
    return SpotMeasurement((x, y), float(came[iy, ix]), None, False, colour, "motion", float(best[0]))


def fill_spot(image: np.ndarray, spot_xy, spot_diameter_px: float = 5.0) -> np.ndarray:
    """``image`` with the laser spot's disc (radius d around ``spot_xy``, pixels) filled in from the
    tissue round it (``cv2.inpaint``), for the residue detector; ``image`` itself when ``spot_xy``
    is None.

    The spot is the laser's, not the tissue's: a green aiming spot inside a residue took the
    candidate's second-stage score from 0.99 to 0.49 (a re-detection while the steering waited for
    a lost region, the aiming beam parked on it: the region was never found again and was
    skipped). Filled in over the spot's diameter the score is 0.99 again; over 1.8 d the fill
    starts to eat the residue (0.72-0.74).
    """
    if spot_xy is None:
        return image
    r = int(np.ceil(spot_diameter_px))
    mask = np.zeros(image.shape[:2], np.uint8)
    cv2.circle(mask, (int(round(spot_xy[0])), int(round(spot_xy[1]))), r, 1, -1)
    return cv2.inpaint(image, mask, 3, cv2.INPAINT_TELEA)


def detect_spot(image: np.ndarray, near=None, spot_diameter_px: float = 5.0,
                config: DetectorConfig = DetectorConfig()) -> tuple[float, float] | None:
    """Laser spot centre (x, y) in pixels with sub-pixel precision, or None when there is no spot."""
    m = find_spot(image, near, spot_diameter_px, config)
    return None if m is None else m.xy

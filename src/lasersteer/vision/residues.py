"""Residue detection, learned by default, with confidences, instruments and the reasons for every verdict.

``detect(image)`` runs the per-pixel classifier (:mod:`.learned`; the default), whose
candidates the convolutional detector (:mod:`.cnn`, a small U-Net) must also find
(``DetectorConfig.cnn_veto``), or the U-Net alone (``method="cnn"``), or the hand-set
classic rules (:mod:`.detect`, ``method="classic"``), and returns a
:class:`Detection`: the residues kept as planner regions (each with a score, the
mean residue probability over it), every candidate with its score and why it
was kept or dropped (too small, too thin or too long, mostly glint, on an
instrument, under the confidence threshold), and the instruments and the tube
(the model's third class), which the planner turns into keep-out zones: the
laser never plans on an instrument and transits go round it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..regions import Region, label_components, regions_from_labels, regions_to_labels
from .detect import DetectorConfig, _shape_ok, region_mask

__all__ = ["Candidate", "Detection", "detect", "detect_regions", "METHODS", "candidate_features",
           "CANDIDATE_FEATURES"]

#: What the second stage sees of a whole candidate (see :func:`candidate_features`).
CANDIDATE_FEATURES = ("mean residue probability", "low residue probability (25 %)", "log area", "solidity",
                      "elongation", "thickness / sqrt(area)", "whiteness contrast to ring", "brightness to ring",
                      "texture inside", "residue probability at the edge", "glint share", "instrument probability",
                      "edge sharpness", "variation inside along the depth", "variation inside across the depth")

#: A candidate with more than this share of its pixels on an instrument is dropped.
_MAX_ON_INSTRUMENT = 0.3

#: Detector methods: the per-pixel model with the U-Net's second opinion (default), the U-Net
#: alone, the hand-set rules.
METHODS = ("learned", "cnn", "classic")


@dataclass(frozen=True)
class Candidate:
    """One candidate region: where (x, y px), how big (px), its score (0-1), kept or not, and why."""

    centroid: tuple[float, float]
    area_px: float
    score: float
    kept: bool
    reason: str


@dataclass(frozen=True, eq=False)
class Detection:
    """What the detector saw in one frame.

    regions: the residues kept (ids 1..n in reading order, each with ``score``);
    candidates: every candidate, kept or dropped, with the reason; instruments: (H, W) bool mask of
    instruments and the tube (empty for the classic method); residue_probability: (H, W) float32
    (None for the classic method); method: 'learned' | 'cnn' | 'classic'.
    """

    regions: list[Region]
    candidates: list[Candidate]
    instruments: np.ndarray
    residue_probability: np.ndarray | None = None
    method: str = "learned"
    info: dict = field(default_factory=dict)


def _lit(image: np.ndarray, config: DetectorConfig) -> np.ndarray:
    b, g, r = cv2.split(image)
    return cv2.max(cv2.max(b, g), r) > int(round(255 * config.dark_level * 0.5))


def _glints(image: np.ndarray, config: DetectorConfig) -> np.ndarray:
    b, g, r = cv2.split(image)
    return cv2.min(cv2.min(b, g), r) >= int(round(255 * config.glint_min_channel))


def _components(mask: np.ndarray):
    return label_components(mask)


def detect(image: np.ndarray, config: DetectorConfig = DetectorConfig(), model=None,
           method: str | None = None, min_confidence: float | None = None, veto_model=None) -> Detection:
    """Detect residues (and, learned, instruments) in a BGR uint8 frame; see the module docstring.

    ``model``: a :class:`lasersteer.vision.learned.PixelModel` or an ``.npz`` file, a
    :class:`lasersteer.vision.cnn.CnnModel` or an ``.onnx`` file (default: the shipped model of
    ``method``); ``method``: 'learned' (default, the per-pixel model with the U-Net's veto),
    'cnn' (the U-Net alone) or 'classic'; ``min_confidence``: drop candidates whose score is
    under this (default ``config.min_confidence``); ``veto_model``: the U-Net whose second
    opinion the per-pixel model's candidates need (default: the shipped one with the shipped
    per-pixel model, none with a model of the user's; ``config.cnn_veto`` 0 turns it off).
    A frame whose area lies outside the sizes the model learnt from is detected resampled to
    them and the result returned in the frame's own pixels (:func:`work_scale`).
    """
    from ..io import as_color_image

    image = as_color_image(image)
    method = method or config.method
    if method not in METHODS:
        from ..errors import InputError

        raise InputError(f"unknown detector method {method!r}; choose one of: {', '.join(METHODS)}")
    threshold = config.min_confidence if min_confidence is None else float(min_confidence)
    shipped = model is None
    if method != "classic":
        from .learned import default_model, load_model

        if model is None:
            if method == "cnn":
                from .cnn import default_cnn

                model = default_cnn()
            else:
                model = default_model()
        elif not hasattr(model, "probabilities"):
            model = load_model(model)
    h, w = image.shape[:2]
    g = work_scale((h, w), config, model)
    if g == 1.0:
        return _detect(image, config, model, method, threshold, shipped, veto_model)
    # Every size the detector knows (its features' radii, its areas, the U-Net's reach) is in
    # pixels of the frames it learnt from: a frame of another size is judged at theirs.
    size = (max(1, int(round(w * g))), max(1, int(round(h * g))))
    work = cv2.resize(image, size, interpolation=cv2.INTER_AREA if g < 1 else cv2.INTER_LINEAR)
    return _to_frame(_detect(work, config, model, method, threshold, shipped, veto_model), image, g, config)


#: Frame areas (px) the shipped models learnt from: the real frames' 512x512 and the synthetic 768x576.
SHIPPED_WORK_AREA_PX = (512.0 * 512.0, 768.0 * 576.0)


def work_scale(shape_hw: tuple[int, int], config: DetectorConfig = DetectorConfig(), model=None) -> float:
    """The factor by which a frame of ``shape_hw`` is resampled for detection (1.0: as it is).

    Frames whose area lies within ``config.work_area_px`` (default: the model's record of its
    training frames' areas, else :data:`SHIPPED_WORK_AREA_PX`) are judged as they are; a larger or
    smaller one is resampled to the nearest end of that range.
    """
    band = config.work_area_px
    if band is None:
        band = (getattr(model, "info", None) or {}).get("work_area_px") or SHIPPED_WORK_AREA_PX
    lo, hi = float(band[0]), float(band[1])
    area = float(shape_hw[0]) * float(shape_hw[1])
    if lo <= area <= hi:
        return 1.0
    return float(np.sqrt((lo if area < lo else hi) / area))


def _to_frame(det: Detection, image: np.ndarray, g: float, config: DetectorConfig) -> Detection:
    """A detection made on ``image`` resampled by ``g``, in the pixels of ``image`` itself."""
    import dataclasses

    h, w = image.shape[:2]
    interp = cv2.INTER_LINEAR if g < 1 else cv2.INTER_AREA

    def back(mask: np.ndarray) -> np.ndarray:
        return cv2.resize(mask.astype(np.float32), (w, h), interpolation=interp) >= 0.5

    regions: list[Region] = []
    if det.regions:
        work_hw = det.instruments.shape
        lab = np.zeros((h, w), np.int32)
        for r in det.regions:
            lab[back(regions_to_labels([r.with_id(1)], work_hw) > 0)] = r.id
        mask = lab > 0
        if config.refine_edges and g < 1 and mask.any():
            # Mapped back from a smaller image, an outline is only as sharp as that image: it
            # moves to the frame's own half-contrast edge (areas in the frame's pixels).
            mask = refine_outlines(mask, image, _glints(image, config), _lit(image, config),
                                   dataclasses.replace(config, min_area_px=config.min_area_px / g ** 2))
        if mask.any():
            # Each pixel keeps the id of the region it came from, or, where the refinement grew an
            # outline (by at most its band), of the region beside it: regions that touch stay apart.
            k = 2 * int(config.edge_band_px) + 1
            near = cv2.dilate(lab.astype(np.uint16), np.ones((k, k), np.uint8)).astype(np.int32)
            ids = np.where(mask, np.where(lab > 0, lab, near), 0)
            score = {r.id: r.score for r in det.regions}
            for q in regions_from_labels(ids) if ids.any() else []:
                src = np.bincount(_component_ids(q, ids)).argmax()
                regions.append(dataclasses.replace(q, score=score.get(int(src))))
    cands = [dataclasses.replace(c, centroid=((c.centroid[0] + 0.5) / g - 0.5, (c.centroid[1] + 0.5) / g - 0.5),
                                 area_px=c.area_px / g ** 2) for c in det.candidates]
    prob = None if det.residue_probability is None else \
        cv2.resize(det.residue_probability, (w, h), interpolation=interp)
    return Detection(regions, cands, back(det.instruments), prob, det.method, {**det.info, "work_scale": g})


def _detect(image: np.ndarray, config: DetectorConfig, model, method: str, threshold: float, shipped: bool,
            veto_model) -> Detection:
    """:func:`detect` on a frame of a size the detector knows."""
    h, w = image.shape[:2]
    if method == "classic":
        mask = region_mask(image, config)
        regions = regions_from_labels(mask.astype(np.uint8)) if mask.any() else []
        cands = [Candidate((float(r.centroid[0]), float(r.centroid[1])), r.area_px, 1.0, True, "classic rules")
                 for r in regions]
        return Detection([r for r in regions], cands, np.zeros((h, w), bool), None, "classic")
    from .cnn import CnnModel
    from .learned import load_model

    method = "cnn" if isinstance(model, CnnModel) else "learned"
    filled, p_res, p_ins, glint, instruments = pixel_stage(image, model, config)
    lit = _lit(image, config)
    n, lab, stats, cents = _components(filled)
    area = stats[:, cv2.CC_STAT_AREA].astype(float)
    shape = _shape_ok(filled, lab, n, area, config) if n > 1 else np.zeros(n, bool)
    score = np.bincount(lab.ravel(), weights=p_res.ravel(), minlength=n) / np.maximum(area, 1.0)
    feats = candidate_features(image, lab, stats, p_res, p_ins, min_area_px=config.min_area_px)
    second = model.candidate_scores(feats[1:]) if n > 1 else None
    if second is not None:
        big = area[1:] >= config.min_area_px  # the rest are dropped for their size: their mean probability stays
        score[1:] = np.where(big, second, score[1:])
    fg = lab > 0  # the background's shares are never read
    glint_share = np.bincount(lab[fg], weights=glint[fg], minlength=n) / np.maximum(area, 1)
    on_tool = np.bincount(lab[fg], weights=instruments[fg], minlength=n) / np.maximum(area, 1)
    # Saturated is not glint by itself (a white residue in strong light saturates too), nor is a
    # residue against an instrument on it (the instrument mask is grown into its edge). The
    # second stage sees both shares; where it is sure, the candidate stays, the U-Net must still
    # agree, and the instrument itself stays keep-out for the planner.
    sure = score >= config.sure_score if second is not None else np.zeros(n, bool)
    glinty = (glint_share > config.max_glint_share) & ~sure
    on_instrument = (on_tool > _MAX_ON_INSTRUMENT) & ~sure
    second_opinion = None
    # A lab's own model answers for itself unless it brings its own second opinion.
    if method == "learned" and config.cnn_veto > 0 and n > 1 and (shipped or veto_model is not None):
        from .cnn import default_cnn

        veto = default_cnn() if veto_model is None else (veto_model if hasattr(veto_model, "probabilities")
                                                         else load_model(veto_model))
        # Only the candidates that passed every other test need the second opinion.
        asked = np.flatnonzero((area >= config.min_area_px) & ~glinty &
                               ~on_instrument & shape & (score >= threshold))
        asked = asked[asked > 0]
        second_opinion = np.ones(n)
        if len(asked):
            if isinstance(veto, CnnModel):
                p_cnn = veto.probabilities(image, boxes=[tuple(stats[i, :4]) for i in asked])[..., 1]
            else:
                p_cnn = veto.probabilities(image)[..., 1]
            second_opinion = np.bincount(lab[fg], weights=p_cnn[fg], minlength=n) / np.maximum(area, 1)
    keep = np.zeros(n, bool)
    cands = []
    for i in range(1, n):
        c = (float(cents[i][0]), float(cents[i][1]))
        if area[i] < config.min_area_px:
            reason = f"too small ({area[i]:.0f} px < {config.min_area_px:.0f})"
        elif glinty[i]:
            reason = f"mostly glint ({100 * glint_share[i]:.0f} %)"
        elif on_instrument[i]:
            reason = "on an instrument"
        elif not shape[i]:
            reason = "too thin or too long for a residue"
        elif score[i] < threshold:
            reason = f"score {score[i]:.2f} under {threshold:.2f}"
        elif second_opinion is not None and second_opinion[i] < config.cnn_veto:
            reason = f"the convolutional model disagrees ({second_opinion[i]:.2f} < {config.cnn_veto:.2f})"
        else:
            reason = "kept"
            keep[i] = True
        if area[i] >= 0.25 * config.min_area_px:
            cands.append(Candidate(c, float(area[i]), float(score[i]), bool(keep[i]), reason))
    keep[0] = False
    mask = keep[lab]
    if config.refine_edges and mask.any():
        # The probability map is made at half size and is soft at the edge.
        mask = refine_outlines(mask, image, glint, lit, config)
    regions: list[Region] = []
    if mask.any():
        import dataclasses

        regions = regions_from_labels(mask.astype(np.uint8))
        # Each region takes the score of the component most of its pixels came from.
        regions = [dataclasses.replace(r, score=float(score[np.bincount(_component_ids(r, lab)).argmax()]))
                   for r in regions]
    return Detection(regions, cands, instruments, p_res, method,
                     {"model": getattr(model, "info", {}).get("name", "custom")})


def refine_outlines(mask: np.ndarray, image: np.ndarray, glint: np.ndarray, lit: np.ndarray,
                    config: DetectorConfig) -> np.ndarray:
    """Each outline of ``mask`` moved to where the whiteness is halfway between the residue's inside
    and the tissue around it (within ``config.edge_band_px``), never out into a glint's glare."""
    from .detect import _as_float_bgr, _half_contrast_edges

    im = _as_float_bgr(image)
    white_raw = (im[..., 1] + im[..., 0]) / (2 * im[..., 2] + 0.02)
    refined = _half_contrast_edges(mask, white_raw, lit & ~glint, config)
    # The refinement may only move an outline, not merge or drop residues, and never out into
    # the glare round a glint: where a glint crosses the edge the halfway level is lost in it,
    # and the outline followed the glint onto healthy tissue (a 3 px bulge, bench seed 102).
    ell5 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    glare = cv2.dilate(glint.astype(np.uint8), ell5) > 0
    refined = refined & ~(glare & ~mask)
    # Slivers the glare cut off a residue are not residues of their own; a residue the
    # refinement would lose altogether keeps its first outline.
    _, lab_r, stats_r, _ = _components(refined)
    big = stats_r[:, cv2.CC_STAT_AREA] >= config.min_area_px
    big[0] = False
    refined = big[lab_r]
    n_m, lab_m, _, _ = _components(mask)
    kept = np.bincount(lab_m[refined], minlength=n_m) > 0
    refined = refined | ((~kept)[lab_m] & (lab_m > 0))
    return refined if refined.any() else mask


def pixel_stage(image: np.ndarray, model, config: DetectorConfig = DetectorConfig()):
    """The learned detector's first stage: (candidate mask, residue and instrument probabilities,
    glints, instruments mask), all (H, W)."""
    P = model.probabilities(image)
    p_res, p_ins = P[..., 1], P[..., 2]
    h, w = image.shape[:2]
    glint = _glints(image, config)
    lit = _lit(image, config)
    residue = (p_res >= config.residue_threshold) & (p_res >= p_ins) & lit
    # A glint on a residue has no trustworthy colour: where a closing of the residue covers it, it
    # is residue; a glint alone never is.
    ell = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    closed = cv2.morphologyEx(residue.astype(np.uint8), cv2.MORPH_CLOSE, ell) > 0
    residue = residue | (closed & glint)
    residue = cv2.morphologyEx(residue.astype(np.uint8), cv2.MORPH_OPEN, cv2.getStructuringElement(
        cv2.MORPH_ELLIPSE, (3, 3))) > 0
    contours, _ = cv2.findContours(residue.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros((h, w), np.uint8)
    cv2.drawContours(filled, contours, -1, 1, -1)
    return filled, p_res, p_ins, glint, _instruments(p_ins, lit, config)


def candidate_features(image: np.ndarray, lab: np.ndarray, stats: np.ndarray, p_res: np.ndarray,
                       p_ins: np.ndarray, ring_px: int = 8, min_area_px: float = 20.0) -> np.ndarray:
    """(n, len(CANDIDATE_FEATURES)) features of every component of ``lab`` (row 0, the background, zeros).

    Whole-candidate evidence that a pixel cannot give: its size and shape (solid and compact, or a
    streak), and how it stands out from the tissue right around it.
    """
    n = len(stats)
    out = np.zeros((n, len(CANDIDATE_FEATURES)))
    if n <= 1:
        return out

    def colour(crop):
        # Per pixel, so a candidate's box gives what the whole frame would (at a tenth the cost).
        b, g, r = cv2.split(crop.astype(np.float32) * (1.0 / 255.0))
        return (g + b) / (2 * r + 0.05), cv2.max(cv2.max(b, g), r), cv2.min(cv2.min(b, g), r) >= 0.85

    whole = []  # the frame's own (only for a candidate without a ring of tissue round it)
    depth = cv2.distanceTransform((lab > 0).astype(np.uint8), cv2.DIST_L2, 3)
    h, w = lab.shape
    k = 2 * ring_px + 1
    for i in range(1, n):
        x, y, bw, bh, area = stats[i]
        if area < min_area_px:
            continue  # dropped for its size whatever its features
        pad = ring_px + 2
        x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(w, x + bw + pad), min(h, y + bh + pad)
        own = lab[y0:y1, x0:x1] == i
        own8 = own.astype(np.uint8)
        ring = (cv2.dilate(own8, np.ones((k, k), np.uint8)) > 0) & ~own & (lab[y0:y1, x0:x1] == 0)
        edge = (cv2.dilate(own8, np.ones((3, 3), np.uint8)) > 0) & ~(cv2.erode(own8, np.ones((3, 3), np.uint8)) > 0)
        pr = p_res[y0:y1, x0:x1][own]
        wv, vv, gl = colour(image[y0:y1, x0:x1])
        # A glint on a residue is the light's, not the tissue's: its colour, brightness and
        # texture are read off the rest (a glint streak across a residue made its "texture inside"
        # three times a residue's: fault matrix seed 2, score 0.30). A candidate that is mostly
        # glint is read whole (its glint share says what it is).
        body = own & ~gl
        if body.sum() < 0.5 * area:
            body = own
        grad = cv2.morphologyEx(cv2.GaussianBlur(vv, (0, 0), 1.0), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
        cnts, _ = cv2.findContours(own8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        hull = cv2.convexHull(np.vstack(cnts)) if cnts else None
        hull_area = float(cv2.contourArea(hull)) if hull is not None else float(area)
        d_own = depth[y0:y1, x0:x1][own]
        thick = float(d_own.max())
        if not ring.any() and not whole:
            whole[:] = colour(image)[:2]
        ring_w = float(wv[ring].mean()) if ring.any() else float(np.median(whole[0]))
        ring_v = float(vv[ring].mean()) if ring.any() else float(np.median(whole[1])) + 1e-3
        out[i] = [float(pr.mean()), float(np.percentile(pr, 25)), float(np.log(area + 1.0)),
                  float(area) / max(hull_area, 1.0), float(area) / (np.pi * max(thick, 0.5) ** 2),
                  thick / np.sqrt(max(area, 1.0)), float(wv[body].mean()) - ring_w, float(vv[body].mean()) / ring_v,
                  float(vv[body].std()) / (float(vv[body].mean()) + 1e-3),
                  float(p_res[y0:y1, x0:x1][edge].mean()) if edge.any() else 0.0,
                  float(gl[own].mean()), float(p_ins[y0:y1, x0:x1][own].mean()),
                  float(grad[edge].mean()) / (ring_v + 1e-3) if edge.any() else 0.0,
                  *_depth_split(vv[body], depth[y0:y1, x0:x1][body])]
    return out


def _depth_split(value: np.ndarray, depth_px: np.ndarray) -> tuple[float, float]:
    """A candidate's brightness variation (its coefficient of variation) split into the part that
    follows the distance to its edge (rings one pixel deep) and the rest: a smooth bump varies
    along the depth, a mottled surface across it. Measured on the second stage's material: a
    residue's variation is mostly its blurred rim (along), a cluster of soft glints' is across,
    and a large mottled residue's, which "texture inside" alone took for glints, across only
    (RESULTS.md, vision, 2026-12-18)."""
    mean = float(value.mean()) + 1e-3
    total = float(((value - value.mean()) ** 2).sum())
    if total <= 1e-12 * value.size:  # flat: no variation to split
        return 0.0, 0.0
    ring = np.minimum(np.round(depth_px).astype(int), 64)  # rings one pixel deep
    n = np.bincount(ring)
    means = np.bincount(ring, weights=value) / np.maximum(n, 1)
    along = float((n * (means - value.mean()) ** 2).sum()) / total  # share of the variance between rings
    cv = float(value.std()) / mean
    return cv * along, cv * (1.0 - along)


def _component_ids(region: Region, lab: np.ndarray) -> np.ndarray:
    """The component labels (of ``lab``) under a region's pixels, rasterised in its own box."""
    from ..regions import rasterise_region

    pts = np.round(np.asarray(region.contour, float).reshape(-1, 2)).astype(np.int64)
    h, w = lab.shape
    x0, y0 = np.clip(pts.min(axis=0), 0, [w - 1, h - 1])
    x1, y1 = np.clip(pts.max(axis=0) + 1, 1, [w, h])
    inside = rasterise_region(region.contour, region.holes, (y1 - y0, x1 - x0), offset_xy=(x0, y0)) > 0
    return lab[y0:y1, x0:x1][inside]


def _instruments(p_ins: np.ndarray, lit: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """Instruments and the tube: large confident components of the third class, grown a little."""
    m = ((p_ins >= config.instrument_threshold) & lit).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n, lab, stats, _ = _components(m)
    big = stats[:, cv2.CC_STAT_AREA] >= config.min_instrument_area_px
    big[0] = False
    m = big[lab].astype(np.uint8)
    r = int(config.instrument_grow_px)
    if r > 0 and m.any():
        m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return m > 0


def detect_regions(image: np.ndarray, config: DetectorConfig = DetectorConfig(), model=None,
                   method: str | None = None, min_confidence: float | None = None) -> list[Region]:
    """Residues in ``image`` as planner regions (ids 1..n in reading order, each with a ``score``);
    [] when there is none. See :func:`detect`."""
    return detect(image, config, model, method, min_confidence).regions

"""Detect, then plan: the one layer that joins vision and planning.

:mod:`lasersteer.planning` plans from regions it is given and never imports
:mod:`lasersteer.vision`; :func:`plan_scan` is where an endoscope frame becomes
regions, a start point and a keep-out zone, and then a plan.
"""

from __future__ import annotations

import logging

import numpy as np

from .errors import MaskError, PlanningError
from .planning.plan import Plan, apply_small_region_policy, plan_from_regions
from .regions import regions_from_labels

__all__ = ["plan_scan", "plan_with_detection", "check_plan"]

log = logging.getLogger("lasersteer")

#: Plans for a closed loop: passes overlap by a quarter of the spot, and the outer pass runs a
#: quarter pixel closer to the edge than d/2 (chosen on held-out seeds 200-209).
CLOSED_LOOP_OVERLAP = 0.25
CLINICAL_MARGIN_PX = 0.25


def plan_scan(image: np.ndarray | None = None, *, labels: np.ndarray | None = None, start=None,
              spot_diameter_px: float = 5.0, mm_per_px: float = 0.12, pattern: str = "contour",
              order: str = "auto", overlap: float = CLOSED_LOOP_OVERLAP, edge_offset_px: float = CLINICAL_MARGIN_PX,
              no_fire: np.ndarray | None = None, small_regions: str = "error", detector=None,
              min_confidence: float | None = None, detector_config=None, dose_plan: bool = True,
              spot_profile: str = "top-hat") -> Plan:
    """Plan a laser scan of every region (paper §II-B and §II-C).

    Args:
        image: the endoscope frame (H, W, 3) uint8 BGR; needed unless both
            ``labels`` and ``start`` are given.
        labels: (H, W) label image; every connected component of a non-zero value
            is a region. None: detect the regions in ``image`` (the learned detector by default).
        start: laser spot position (x, y) in pixels. None: detect the spot in ``image``.
            A start outside the image is an error; one in the black border outside the
            endoscope's lit view is warned about (``logging``, logger ``lasersteer``).
        spot_diameter_px, mm_per_px, pattern, order: see
            :func:`lasersteer.planning.plan.plan_from_regions`.
        overlap: share of d by which neighbouring passes overlap; the default leaves room for a
            closed loop's tracking error (an open-loop plan needs less).
        edge_offset_px: the clinical margin: how far (px) the spot's rim may reach beyond a
            region's edge, 0 <= m < d/2 (the outer pass runs d/2 - m inside the outline). The
            default was chosen on held-out seeds 200-209 (benchmarks/RESULTS.md).
        no_fire: (H, W) mask of tissue the surgical laser must never touch (non-zero = no fire).
            It is grown by d/2 into the keep-out zone, which is cut out of the regions. The
            detector's instruments and tube join it.
        small_regions: what to do with a region whose area is under the spot's (pi d^2 / 4):
            'error' (default: it cannot be lased without burning healthy tissue around it),
            'skip' (leave it out) or 'treat' (one shot at its centroid).
        detector: a detector model (:class:`lasersteer.vision.learned.PixelModel`) or its file;
            None: the shipped one. ``detector_config``: :class:`lasersteer.vision.DetectorConfig`
            (its ``method`` 'classic' selects the hand-set rules).
        min_confidence: keep detected residues scoring at least this (default: the config's).
        dose_plan, spot_profile: give every scan a power profile (0-1 per point) for an even dose
            with a spot of that profile ('top-hat' or 'gaussian'; :mod:`lasersteer.planning.dose`);
            the steering follows it where the laser's power can be set. False: full power.

    Raises:
        MaskError: labels empty, all foreground, of another size than the image, or a region
            smaller than the spot with ``small_regions='error'``.
        PlanningError: no region detected (or left outside the no-fire zone), no laser spot,
            or a start outside the image.
    """
    return plan_with_detection(image, labels=labels, start=start, spot_diameter_px=spot_diameter_px,
                               mm_per_px=mm_per_px, pattern=pattern, order=order, overlap=overlap,
                               edge_offset_px=edge_offset_px, no_fire=no_fire, small_regions=small_regions,
                               detector=detector, min_confidence=min_confidence,
                               detector_config=detector_config, dose_plan=dose_plan,
                               spot_profile=spot_profile)[0]


def plan_with_detection(image: np.ndarray | None = None, *, labels: np.ndarray | None = None, start=None,
                        spot_diameter_px: float = 5.0, mm_per_px: float = 0.12, pattern: str = "contour",
                        order: str = "auto", overlap: float = CLOSED_LOOP_OVERLAP,
                        edge_offset_px: float = CLINICAL_MARGIN_PX,
                        no_fire: np.ndarray | None = None, small_regions: str = "error", detector=None,
                        min_confidence: float | None = None, detector_config=None, dose_plan: bool = True,
                        spot_profile: str = "top-hat"):
    """:func:`plan_scan`, and the :class:`lasersteer.vision.Detection` it planned from (None with labels)."""
    from .io import as_color_image
    from .vision.detect import DetectorConfig

    cfg = detector_config or DetectorConfig()
    detection = None
    if image is not None:
        image = as_color_image(image)
    elif labels is None or start is None:
        raise PlanningError("without labels= and start= the image is needed to detect regions and the spot")
    forbidden = None if no_fire is None else np.asarray(no_fire) > 0
    shape = (image if image is not None else np.asarray(labels)).shape[:2]
    if forbidden is not None and (forbidden.ndim != 2 or forbidden.shape != shape):
        raise MaskError(f"no-fire mask has shape {forbidden.shape} but the image is {shape[1]}x{shape[0]}; "
                        "give a mask of the image's size")
    spot = None
    if labels is None:
        from .vision.detect import detect_spot, fill_spot
        from .vision.residues import detect

        # The aiming beam parked on a residue hides it from the detector: filled in first (fill_spot).
        # Searched as the start has always been (default settings), so that it serves as the start too.
        spot = detect_spot(image, spot_diameter_px=spot_diameter_px)
        detection = detect(fill_spot(image, spot, spot_diameter_px), cfg, detector, min_confidence=min_confidence)
        regions = detection.regions
        if not regions:
            raise PlanningError("no residual region detected in the image; pass labels= (--labels) to give them, "
                                "or lower min_confidence (--min-confidence)")
        h, w = image.shape[:2]
        if detection.instruments.any():
            # Instruments and the tube are keep-out, like a no-fire mask.
            forbidden = detection.instruments if forbidden is None else (forbidden | detection.instruments)
    else:
        labels = np.asarray(labels)
        if image is not None and labels.shape[:2] != image.shape[:2]:
            raise MaskError(f"label mask is {labels.shape[1]}x{labels.shape[0]} but the image is "
                            f"{image.shape[1]}x{image.shape[0]}; give a mask of the image's size")
        regions = regions_from_labels(labels)
        h, w = labels.shape[:2]
    keep_geom = None
    if forbidden is not None and forbidden.any():
        from .planning.zones import keep_out_mask, mask_geometry
        from .regions import regions_to_labels

        keep = keep_out_mask(forbidden, spot_diameter_px, (h, w))
        cut = regions_to_labels(regions, (h, w))
        scores = {r.id: r.score for r in regions}
        cut[keep] = 0
        keep_geom = mask_geometry(keep)
        if not cut.any():
            raise PlanningError("every region lies inside the no-fire zone (grown by d/2); nothing may be treated")
        pieces = regions_from_labels(cut)
        # A region cut in pieces keeps its detector score.
        import dataclasses

        regions = [dataclasses.replace(p, score=scores.get(int(np.bincount(
            cut[np.round(p.contour[:, 1]).astype(int), np.round(p.contour[:, 0]).astype(int)]).argmax())))
            for p in pieces]
    regions = apply_small_region_policy(regions, spot_diameter_px, small_regions)
    if start is None:
        if labels is None:
            start = spot  # the frame was searched for the spot above: no second search
        else:
            from .vision.detect import detect_spot

            start = detect_spot(image, spot_diameter_px=spot_diameter_px)
        if start is None:
            raise PlanningError("no laser spot found in the image; switch the aiming laser on or pass "
                                "start=(x, y) (--start X,Y)")
    plan = plan_from_regions(regions, start, (w, h), spot_diameter_px=spot_diameter_px, mm_per_px=mm_per_px,
                             pattern=pattern, order=order, overlap=overlap, edge_offset_px=edge_offset_px,
                             no_fire=keep_geom, dose_plan=dose_plan, spot_profile=spot_profile)
    if image is not None:
        from .vision.view import lit_view_mask

        x, y = int(round(plan.start[0])), int(round(plan.start[1]))
        if not lit_view_mask(image)[min(max(y, 0), h - 1), min(max(x, 0), w - 1)]:
            log.warning("start (%.1f, %.1f) lies in the black border outside the endoscope's lit view; "
                        "the spot cannot be seen there", plan.start[0], plan.start[1])
    return plan, detection


def check_plan(plan: Plan, image: np.ndarray | None = None) -> list[str]:
    """What is wrong with a plan that reads (its format is checked on reading): [] when nothing.

    Checks the safety of what it asks for: every scan point lies strictly inside its region's
    pixel polygon and outside the keep-out zone; the path is continuous from the start; every
    region is scanned; the spot diameter is at least a pixel; with ``image``, that the image
    has the plan's size and the start lies in the endoscope's lit view.
    """
    import shapely

    problems: list[str] = []
    if plan.spot_diameter_px < 1.0:
        problems.append(f"spot_diameter_px is {plan.spot_diameter_px:g}: under one pixel the camera cannot "
                        "see the spot")
    if plan.segments and np.hypot(*(plan.segments[0].points[0] - plan.start)) > 0.5:
        problems.append("the path does not begin at the start point")
    for i, (a, b) in enumerate(zip(plan.segments, plan.segments[1:]), start=1):
        gap = float(np.hypot(*(a.points[-1] - b.points[0])))
        if gap > 0.5:
            problems.append(f"segments[{i}] begins {gap:.2f} px from where segments[{i - 1}] ends (a jump)")
    scanned = set()
    for i, seg in enumerate(plan.segments):
        if seg.kind != "scan":
            continue
        scanned.add(seg.region)
        poly = plan.region(seg.region).polygon
        inside = shapely.contains_xy(poly, seg.points[:, 0], seg.points[:, 1])
        if not inside.all():
            x, y = seg.points[int(np.argmin(inside))]
            problems.append(f"segments[{i}] (scan, region {seg.region}) has the point ({x:.2f}, {y:.2f}) outside "
                            "its region: the surgical laser would burn healthy tissue")
        if plan.no_fire is not None:
            hit = shapely.intersects_xy(plan.no_fire, seg.points[:, 0], seg.points[:, 1])
            if hit.any():
                x, y = seg.points[int(np.argmax(hit))]
                problems.append(f"segments[{i}] (scan, region {seg.region}) has the point ({x:.2f}, {y:.2f}) in the "
                                "keep-out zone")
    for r in plan.regions:
        if r.id not in scanned:
            problems.append(f"region {r.id} has no scan segment: it would not be treated")
    if image is not None:
        from .io import as_color_image

        img = as_color_image(image)
        h, w = img.shape[:2]
        if (w, h) != tuple(plan.image_size):
            problems.append(f"the image is {w}x{h} but the plan is for {plan.image_size[0]}x{plan.image_size[1]}")
        else:
            from .vision.view import lit_view_mask

            lit = lit_view_mask(img)
            x, y = int(round(plan.start[0])), int(round(plan.start[1]))
            if not lit[min(max(y, 0), h - 1), min(max(x, 0), w - 1)]:
                problems.append(f"the start ({plan.start[0]:.1f}, {plan.start[1]:.1f}) lies outside the endoscope's "
                                "lit view")
    return problems

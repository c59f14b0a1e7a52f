"""Detect, then plan: the one layer that joins vision and planning.

:mod:`lasersteer.planning` plans from regions it is given and never imports
:mod:`lasersteer.vision`; :func:`plan_scan` is where an endoscope frame becomes
regions, a start point and a keep-out zone, and then a plan.
"""

from __future__ import annotations

import logging

import numpy as np

from .errors import MaskError, PlanningError
from .planning.patterns import DEFAULT_OVERLAP
from .planning.plan import Plan, apply_small_region_policy, plan_from_regions
from .planning.regions import regions_from_labels

__all__ = ["plan_scan", "check_plan"]

log = logging.getLogger("lasersteer")


def plan_scan(image: np.ndarray | None = None, *, labels: np.ndarray | None = None, start=None,
              spot_diameter_px: float = 5.0, mm_per_px: float = 0.12, pattern: str = "contour",
              order: str = "auto", overlap: float = DEFAULT_OVERLAP, edge_offset_px: float = 0.0,
              no_fire: np.ndarray | None = None, small_regions: str = "error") -> Plan:
    """Plan a laser scan of every region (paper §II-B and §II-C).

    Args:
        image: the endoscope frame (H, W, 3) uint8 BGR; needed unless both
            ``labels`` and ``start`` are given.
        labels: (H, W) label image; every connected component of a non-zero value
            is a region. None: detect the regions in ``image``.
        start: laser spot position (x, y) in pixels. None: detect the spot in ``image``.
            A start outside the image is an error; one in the black border outside the
            endoscope's lit view is warned about (``logging``, logger ``lasersteer``).
        spot_diameter_px, mm_per_px, pattern, order, overlap, edge_offset_px: see
            :func:`lasersteer.planning.plan.plan_from_regions`.
        no_fire: (H, W) mask of tissue the surgical laser must never touch (non-zero = no fire).
            It is grown by d/2 into the keep-out zone, which is cut out of the regions.
        small_regions: what to do with a region whose area is under the spot's (pi d^2 / 4):
            'error' (default: it cannot be lased without burning healthy tissue around it),
            'skip' (leave it out) or 'treat' (one shot at its centroid).

    Raises:
        MaskError: labels empty, all foreground, of another size than the image, or a region
            smaller than the spot with ``small_regions='error'``.
        PlanningError: no region detected (or left outside the no-fire zone), no laser spot,
            or a start outside the image.
    """
    from .io import as_color_image

    if image is not None:
        image = as_color_image(image)
    elif labels is None or start is None:
        raise PlanningError("without labels= and start= the image is needed to detect regions and the spot")
    if labels is None:
        from .vision.detect import detect_regions

        regions = detect_regions(image)
        if not regions:
            raise PlanningError("no residual region detected in the image; pass labels= (--labels) to give them")
        h, w = image.shape[:2]
    else:
        labels = np.asarray(labels)
        if image is not None and labels.shape[:2] != image.shape[:2]:
            raise MaskError(f"label mask is {labels.shape[1]}x{labels.shape[0]} but the image is "
                            f"{image.shape[1]}x{image.shape[0]}; give a mask of the image's size")
        regions = regions_from_labels(labels)
        h, w = labels.shape[:2]
    keep_geom = None
    if no_fire is not None:
        from .planning.regions import regions_to_labels
        from .planning.zones import keep_out_mask, mask_geometry

        keep = keep_out_mask(no_fire, spot_diameter_px, (h, w))
        cut = regions_to_labels(regions, (h, w))
        cut[keep] = 0
        keep_geom = mask_geometry(keep)
        if not cut.any():
            raise PlanningError("every region lies inside the no-fire zone (grown by d/2); nothing may be treated")
        regions = regions_from_labels(cut)
    regions = apply_small_region_policy(regions, spot_diameter_px, small_regions)
    if start is None:
        from .vision.detect import detect_spot

        start = detect_spot(image, spot_diameter_px=spot_diameter_px)
        if start is None:
            raise PlanningError("no laser spot found in the image; switch the aiming laser on or pass "
                                "start=(x, y) (--start X,Y)")
    plan = plan_from_regions(regions, start, (w, h), spot_diameter_px=spot_diameter_px, mm_per_px=mm_per_px,
                             pattern=pattern, order=order, overlap=overlap, edge_offset_px=edge_offset_px,
                             no_fire=keep_geom)
    if image is not None:
        from .vision.view import lit_view_mask

        x, y = int(round(plan.start[0])), int(round(plan.start[1]))
        if not lit_view_mask(image)[min(max(y, 0), h - 1), min(max(x, 0), w - 1)]:
            log.warning("start (%.1f, %.1f) lies in the black border outside the endoscope's lit view; "
                        "the spot cannot be seen there", plan.start[0], plan.start[1])
    return plan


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

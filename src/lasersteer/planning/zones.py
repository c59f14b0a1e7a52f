"""No-fire zones (ossicles, facial nerve, ...): where the surgical laser must never burn.

The surgeon gives a no-fire mask (H, W) of the image. The planner grows it by the
spot's radius, d/2 rounded up to whole pixels, into the *keep-out* zone: a spot
centred outside it does not reach a no-fire pixel with its rim. The keep-out zone
is removed from the regions before their patterns are planned, the gate refuses
the surgical laser in it (whatever the plan says), and transits between regions
go round it where they can (the aiming laser may cross it when there is no way
round, e.g. when the start point lies inside).
"""

from __future__ import annotations

import cv2
import numpy as np
import shapely
import shapely.geometry.polygon
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from shapely.geometry import LineString, Point

from ..errors import MaskError

__all__ = ["keep_out_mask", "mask_geometry", "route_transit"]


def keep_out_mask(no_fire: np.ndarray, spot_diameter_px: float, shape_hw: tuple[int, int] | None = None) -> np.ndarray:
    """The no-fire mask grown by ceil(d/2) pixels (a disc), as a bool (H, W) array."""
    m = np.asarray(no_fire)
    if m.ndim != 2 or m.size == 0:
        raise MaskError(f"no-fire mask must be a non-empty (H, W) array, got shape {m.shape}")
    if shape_hw is not None and m.shape != tuple(shape_hw):
        raise MaskError(f"no-fire mask is {m.shape[1]}x{m.shape[0]} but the image is {shape_hw[1]}x{shape_hw[0]}; "
                        "give a mask of the image's size")
    m = m > 0
    if m.all():
        raise MaskError("the no-fire mask covers the whole image; nothing could be treated")
    r = int(np.ceil(spot_diameter_px / 2))
    if r <= 0 or not m.any():
        return m
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(m.astype(np.uint8), disc) > 0


def mask_geometry(mask: np.ndarray):
    """The mask's pixels as one shapely geometry (the union of their pixel squares), or None if empty."""
    m = np.asarray(mask) > 0
    if not m.any():
        return None
    # Row runs of pixels as boxes: exact, and far fewer shapes than pixels.
    boxes = []
    for y in np.flatnonzero(m.any(axis=1)):
        row = np.r_[False, m[y], False].astype(np.int8)
        d = np.diff(row)
        for x0, x1 in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
            boxes.append(shapely.box(x0 - 0.5, y - 0.5, x1 - 0.5, y + 0.5))
    geom = shapely.union_all(boxes).buffer(0)
    shapely.prepare(geom)
    return geom


def route_transit(a, b, obstacle, clearance_px: float = 1.0, bounds=None) -> np.ndarray:
    """Shortest polyline from ``a`` to ``b`` that keeps ``clearance_px`` off ``obstacle``.

    A visibility graph over the corners of the obstacle grown by the clearance,
    searched with Dijkstra; ``bounds`` (x0, y0, x1, y1) keeps the route inside the
    image (the spot must stay in view). Straight when the segment is clear, when
    there is no obstacle, when an end point lies inside the grown obstacle, or when
    there is no way round inside the bounds: the aiming laser then crosses.
    Returns (N, 2) points, ``a`` first.
    """
    a = np.asarray(a, float).reshape(2)
    b = np.asarray(b, float).reshape(2)
    straight = np.vstack([a, b])
    if obstacle is None or obstacle.is_empty:
        return straight
    grown = obstacle.buffer(clearance_px, join_style="mitre")
    if not LineString(straight).intersects(grown) or grown.contains(Point(a)) or grown.contains(Point(b)):
        return straight
    corners = _corners(obstacle, clearance_px)
    if bounds is not None:
        x0, y0, x1, y1 = bounds
        corners = corners[(corners[:, 0] >= x0) & (corners[:, 0] <= x1) & (corners[:, 1] >= y0) & (corners[:, 1] <= y1)]
    pts = np.vstack([a, b, corners])
    n = len(pts)
    i, j = np.triu_indices(n, 1)
    lines = shapely.linestrings(np.stack([pts[i], pts[j]], axis=1))
    clear = ~shapely.intersects(lines, grown)
    length = np.hypot(*(pts[i] - pts[j]).T)
    graph = csr_matrix((length[clear], (i[clear], j[clear])), shape=(n, n))
    dist, pred = dijkstra(graph, directed=False, indices=0, return_predecessors=True)
    if not np.isfinite(dist[1]):
        return straight
    route = [1]
    while route[-1] != 0:
        route.append(int(pred[route[-1]]))
    return pts[route[::-1]]


def _corners(obstacle, clearance_px: float, simplify_px: float = 1.0, convex_only: bool = True) -> np.ndarray:
    """(N, 2) the corners a shortest route round ``obstacle`` may bend at: those of the obstacle
    grown by the clearance and a little more, simplified by ``simplify_px``.

    A shortest path bends only at corners that are convex seen from outside the obstacle, and a
    mask's outline is a pixel staircase with a corner every pixel: all of them at 0.5 px, an
    instrument's outline gave ~1000 corners and half a million candidate edges (26 s per transit,
    a plan of three residues beside two instruments took a minute). Its convex corners at 1 px:
    ~140, 0.3 s, routes the same or up to 0.5 % longer than the full graph's. The extra growth (0.25 px beyond the
    simplification) keeps edges along the outline clear of the obstacle grown by the clearance,
    which every edge is still tested against."""
    outer = obstacle.buffer(clearance_px + simplify_px + 0.25, join_style="mitre").simplify(simplify_px)
    corners = []
    for poly in getattr(outer, "geoms", [outer]):
        # Exterior counter-clockwise, holes clockwise: the obstacle is on the left of every ring,
        # and a corner is convex seen from outside where the ring turns left.
        poly = shapely.geometry.polygon.orient(poly, 1.0)
        for ring in [poly.exterior, *poly.interiors]:
            c = np.asarray(ring.coords)[:-1]
            if not convex_only or len(c) < 3:
                corners.append(c)
                continue
            u, w = c - np.roll(c, 1, axis=0), np.roll(c, -1, axis=0) - c
            corners.append(c[u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0] > 1e-12])
    return np.concatenate(corners).reshape(-1, 2) if corners else np.zeros((0, 2))

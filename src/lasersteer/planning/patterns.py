"""Intra-region coverage patterns (paper §II-B eq. 4-5, then better ones).

Every pattern turns one region into a list of :class:`Piece` s: ``scan``
pieces, where the surgical laser is on, alternating with intra-region
``transit`` pieces (aiming laser only). Whatever a pattern proposes, the
surgical laser is on only where the spot centre lies inside the region's
pixel polygon: :func:`gate_path` enforces it for every pattern, so it is an
invariant of the planner, not a property each pattern must remember.

Patterns (``PATTERNS``):

``sinusoid``
    The paper's curve y' = h sin(2 pi x' / d_laser), x' running from the entry
    node to the exit node along the first principal axis, in the PCA frame,
    mapped back with p = A^T p' + p_c. The paper's Fig. 2(c) draws the wave
    filling the region from one side to the other, so its ``h`` is the
    *half*-width: we use amplitude h = width_px / 2 (peak to peak = region width).
``raster``
    A boundary pass at d/2 inside the outline, then boustrophedon lines
    perpendicular to the principal axis (so the sweep progresses from the entry
    node to the exit node, like the paper's wave), clipped to the region,
    spaced ``(1 - overlap) * d``.
``contour``
    Contour-parallel offsets (pocketing): rings at d/2, d/2 + s, ... inside the
    outline, outermost first, and a final shot at the deepest point if the
    innermost ring leaves it uncovered. No sharp turns, which suits a spot
    driven through friction-prone wires.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, Point

from ..errors import PlanningError
from ..geometry import polyline_length, resample_polyline
from ..regions import Region

__all__ = ["Piece", "PATTERNS", "scan_region", "gate_path", "DEFAULT_OVERLAP"]

#: Share of the spot diameter by which neighbouring passes overlap (s = (1 - overlap) d).
DEFAULT_OVERLAP = 0.05
# The spot centre may stray this far into a region from its outline before a pass risks
# lasing healthy pixels; a hair less than d/2 so that rounding does not cost coverage.
_EDGE_TOL_PX = 0.3
# Rings are smoothed at this scale (px of arc): the pixel grid's, whatever the camera (_smooth_ring).
_RING_SMOOTH_PX = 0.5


@dataclass(frozen=True, eq=False)
class Piece:
    """A stretch of path inside one region: ``kind`` is 'scan' (surgical laser on) or 'transit'."""

    kind: str
    points: np.ndarray

    @property
    def length_px(self) -> float:
        return polyline_length(self.points)


def _rings(geom, smooth_px: float = 0.0) -> list[np.ndarray]:
    """The closed rings (first point == last) of a polygon or multipolygon, each smoothed by
    :func:`_smooth_ring` when ``smooth_px`` > 0."""
    rings = []
    for poly in getattr(geom, "geoms", [geom]):
        if poly.is_empty or poly.geom_type != "Polygon":
            continue
        rings.append(np.asarray(poly.exterior.coords, float))
        rings.extend(np.asarray(i.coords, float) for i in poly.interiors)
    return [_smooth_ring(r, smooth_px) for r in rings] if smooth_px > 0 else rings


def _smooth_ring(ring: np.ndarray, sigma_px: float) -> np.ndarray:
    """A closed ring low-passed along its arc length (Gaussian, ``sigma_px`` of arc).

    An offset of a pixel outline is scalloped: arcs round each of the staircase's inner corners,
    meeting in cusps, ~0.1 px deep and 1-1.4 px apart on a diagonal edge. No loop at a camera's
    frame rate follows that (a scan moves ~1.3 px per frame), and the reference's curvature limit
    read each cusp as a bend and slowed there (15 % of a procedure's time). Smoothed at half a
    pixel the wiggle is gone (a 1.4 px wave keeps 8 % of its depth), while a ring's own bends
    (radius 3 px and more) move by under 0.05 px.
    """
    body = resample_polyline(ring, 0.25)[:-1]
    if len(body) < 8:
        return ring
    seg = np.hypot(*np.diff(np.vstack([body, body[:1]]), axis=0).T)
    step = float(seg.mean())
    from scipy.ndimage import gaussian_filter1d

    sm = gaussian_filter1d(body, sigma_px / max(step, 1e-9), axis=0, mode="wrap")
    return np.vstack([sm, sm[:1]])


def _start_ring_near(ring: np.ndarray, p: np.ndarray) -> np.ndarray:
    """A closed ring (first == last point) re-started at its vertex nearest p."""
    body = ring[:-1]
    i = int(np.argmin(np.hypot(*(body - p).T)))
    body = np.roll(body, -i, axis=0)
    return np.vstack([body, body[:1]])


def gate_path(points: np.ndarray, allowed, step_px: float) -> list[Piece]:
    """Split a continuous desired path into scan runs inside ``allowed`` and transits outside.

    The path is sampled every ``step_px``; a sample is laser-on when it lies in
    ``allowed`` (a shapely geometry). Transit pieces share their end points with
    the neighbouring scans, so the pieces join into one continuous path.
    """
    pts = resample_polyline(points, step_px)
    # Strictly inside: a point on a pixel edge could round to a healthy pixel.
    inside = shapely.contains_xy(allowed, pts[:, 0], pts[:, 1])
    if len(pts) > 1:
        # A chord between two inside samples can still cut a concave pixel corner; such a
        # step ends the scan run (its far sample starts a transit).
        both = inside[:-1] & inside[1:]
        idx = np.flatnonzero(both)
        if len(idx):
            segs = shapely.linestrings(np.stack([pts[idx], pts[idx + 1]], axis=1))
            bad = idx[~shapely.within(segs, allowed)]
            inside = inside.copy()
            inside[bad + 1] = False
    pieces: list[Piece] = []
    i = 0
    n = len(pts)
    while i < n:
        j = i
        while j + 1 < n and inside[j + 1] == inside[i]:
            j += 1
        if inside[i]:
            pieces.append(Piece("scan", pts[i : j + 1]))
        else:
            lo, hi = max(i - 1, 0), min(j + 1, n - 1)
            pieces.append(Piece("transit", pts[lo : hi + 1]))
        i = j + 1
    # The laser path must start and end on a scan: drop leading/trailing transits.
    while pieces and pieces[0].kind == "transit":
        pieces.pop(0)
    while pieces and pieces[-1].kind == "transit":
        pieces.pop()
    return pieces


def _join(parts: list[tuple[str, np.ndarray]]) -> list[Piece]:
    """Merge consecutive parts of the same kind into pieces; parts must chain end to start."""
    out: list[tuple[str, list[np.ndarray]]] = []
    for kind, pts in parts:
        pts = np.asarray(pts, float).reshape(-1, 2)
        if len(pts) == 0:
            continue
        if out and out[-1][0] == kind:
            prev = out[-1][1][-1][-1]
            rest = pts[1:] if np.allclose(prev, pts[0]) else pts
            if len(rest):
                out[-1][1].append(rest)
        else:
            out.append((kind, [pts]))
    return [Piece(k, np.vstack(chunks)) for k, chunks in out]


def _single_shot(region: Region) -> list[Piece]:
    poly = region.polygon
    c = Point(*region.centroid)
    p = c if poly.contains(c) else poly.representative_point()
    return [Piece("scan", np.array([[p.x, p.y]]))]


def _thin(region: Region, d: float, forward: bool) -> list[Piece]:
    """Regions narrower than the spot everywhere: one pass along the principal axis."""
    if region.length_px <= d or region.area_px <= np.pi * d * d / 4:
        return _single_shot(region)
    r = d / 2
    u = region.axis
    t = (region.contour - region.centroid) @ u
    # Ends stop half a radius short of the tips: the tip's corner pixels stay within reach.
    a = region.centroid + (t.min() + r / 2) * u
    b = region.centroid + (t.max() - r / 2) * u
    if np.dot(b - a, u) <= 0:
        return _single_shot(region)
    path = np.vstack([a, b]) if forward else np.vstack([b, a])
    pieces = gate_path(path, region.polygon, d / 8)
    return pieces or _single_shot(region)


def _sinusoid(region: Region, d: float, forward: bool, overlap: float, edge_offset_px: float = 0.0) -> list[Piece]:
    n_in, n_out = (region.nodes[0], region.nodes[1]) if forward else (region.nodes[1], region.nodes[0])
    span = float(np.linalg.norm(n_out - n_in))
    if span < 1e-9:
        return _single_shot(region)
    direction = (n_out - n_in) / span
    normal = np.array([-direction[1], direction[0]])
    h = region.width_px / 2.0
    # Sample finely along the arc (the wave is steep: slope up to 2 pi h / d), so that the
    # gate below never has to interpolate a chord that leaves the curve.
    step_x = (d / 16) / np.sqrt(1.0 + (2 * np.pi * h / d) ** 2)
    x = np.linspace(0.0, span, max(2, int(np.ceil(span / step_x)) + 1))
    y = h * np.sin(2 * np.pi * x / d)
    curve = n_in + x[:, None] * direction + y[:, None] * normal
    return gate_path(curve, region.polygon, d / 16) or _single_shot(region)


class _Sweep:
    """Shared machinery of the boundary-following patterns."""

    def __init__(self, region: Region, d: float, overlap: float, edge_offset_px: float = 0.0):
        self.region = region
        self.d = d
        self.r = d / 2
        self.spacing = (1.0 - overlap) * d
        poly = region.polygon
        self.poly = poly
        # The outer pass runs d/2 inside the outline, or a little closer when a closed loop's
        # tracking error would otherwise leave the outermost pixels unburnt.
        self.inset = poly.buffer(-(self.r - edge_offset_px))
        # Moves whose every point lies in here burn no healthy pixel: laser stays on.
        self.on_zone = poly.buffer(-(self.r - _EDGE_TOL_PX))

    def chain(self, start: np.ndarray, items: list[np.ndarray], closed: list[bool]) -> list[tuple[str, np.ndarray]]:
        """Visit every item (a polyline, or a ring that may start anywhere) greedily from ``start``."""
        parts: list[tuple[str, np.ndarray]] = []
        cur = np.asarray(start, float)
        todo = list(range(len(items)))
        first = True
        while todo:
            best = None
            for idx in todo:
                pts = items[idx]
                if closed[idx]:
                    body = pts[:-1] if len(pts) > 1 else pts
                    dist = np.hypot(*(body - cur).T)
                    j = int(np.argmin(dist))
                    cand = (dist[j], idx, _start_ring_near(pts, cur) if len(pts) > 1 else pts)
                else:
                    da, db = np.hypot(*(pts[0] - cur)), np.hypot(*(pts[-1] - cur))
                    cand = (da, idx, pts) if da <= db else (db, idx, pts[::-1])
                if best is None or cand[0] < best[0]:
                    best = cand
            _, idx, pts = best
            todo.remove(idx)
            if not first:
                link = np.vstack([cur, pts[0]])
                kind = "scan" if self.on_zone.covers(LineString(link)) or np.allclose(link[0], link[1]) else "transit"
                parts.append((kind, link))
            parts.append(("scan", pts))
            cur = pts[-1]
            first = False
        return parts

    def residual(self, paths: list[np.ndarray]) -> list[np.ndarray]:
        """Spines or shots for what ``paths`` leave uncovered: tips thinner than the spot, medial slivers."""
        swept = shapely.union_all([LineString(p).buffer(self.r) if len(p) > 1 else Point(p[0]).buffer(self.r)
                                   for p in paths]) if paths else shapely.Polygon()
        residual = self.poly.difference(swept)
        if residual.is_empty:
            return []
        # Only pixel centres count: look for the region's pixel centres left in the residual.
        x0, y0, x1, y1 = residual.bounds
        gx, gy = np.meshgrid(np.arange(np.ceil(x0), np.floor(x1) + 1), np.arange(np.ceil(y0), np.floor(y1) + 1))
        gx, gy = gx.ravel(), gy.ravel()
        out = []
        for piece in _parts(residual):
            hit = shapely.contains_xy(piece, gx, gy)
            if hit.any():
                out.append(_spine(self.poly, np.column_stack([gx[hit], gy[hit]]), self.r))
        return out

    def splice(self, parts: list[tuple[str, np.ndarray]], extras: list[np.ndarray]) -> list[np.ndarray]:
        """Insert each short extra path as an out-and-back detour into the nearest scan part.

        Residual shots sit next to a ring; a detour of a few pixels there is far
        shorter than visiting them in a greedy chain. Returns the extras that
        could not be spliced with the laser kept inside the region.
        """
        left = []
        for ex in extras:
            best = None
            for pi, (kind, pts) in enumerate(parts):
                if kind != "scan":
                    continue
                d = np.hypot(*(pts - ex[0]).T)
                j = int(np.argmin(d))
                cost = d[j] + np.hypot(*(pts[j] - ex[-1])) + polyline_length(ex)
                if best is None or cost < best[0]:
                    best = (cost, pi, j)
            if best is None:
                left.append(ex)
                continue
            _, pi, j = best
            kind, pts = parts[pi]
            detour = np.vstack([pts[j], ex, pts[j]])
            # A tip thinner than the spot cannot be swept without some collateral; the detour
            # only has to keep the spot centre on the region.
            if not self.poly.covers(LineString(detour)):
                left.append(ex)
                continue
            parts[pi] = (kind, np.vstack([pts[: j + 1], ex, pts[j:]]))
        return left

    def finish(self, parts: list[tuple[str, np.ndarray]], extras: list[np.ndarray]):
        """Splice the residual extras into ``parts``; chain what cannot be spliced at the end."""
        extras = self.splice(parts, extras)
        if extras:
            cur = parts[-1][1][-1]
            more = self.chain(cur, extras, [False] * len(extras))
            parts += [("transit", np.vstack([cur, more[0][1][0]]))] + more
        return parts

    def entry_point(self, forward: bool) -> np.ndarray:
        return self.region.nodes[0] if forward else self.region.nodes[1]


def _raster(region: Region, d: float, forward: bool, overlap: float, edge_offset_px: float = 0.0) -> list[Piece]:
    sw = _Sweep(region, d, overlap, edge_offset_px)
    if sw.inset.is_empty or sw.inset.area < 1e-6:
        return _thin(region, d, forward)
    rings = _rings(sw.inset, _RING_SMOOTH_PX)
    # The boundary pass covers a band 2r deep; lines run a little into it so that the
    # corners between a line's end and the pass leave no gap.
    core = region.polygon.buffer(-1.5 * sw.r)
    band_inner = region.polygon.buffer(-2.0 * sw.r)
    lines: list[np.ndarray] = []
    if not core.is_empty and not band_inner.is_empty:
        A, c = region.axes, region.centroid
        # shapely affine matrix [a, b, d, e, xoff, yoff]: x' = a x + b y + xoff.
        to_pca = [A[0, 0], A[0, 1], A[1, 0], A[1, 1], -A[0] @ c, -A[1] @ c]
        core_p = affinity.affine_transform(core, to_pca)
        x0, _, x1, _ = affinity.affine_transform(band_inner, to_pca).bounds
        _, y0, _, y1 = core_p.bounds
        n = max(1, int(np.ceil((x1 - x0) / sw.spacing)))
        xs = x0 + (np.arange(n) + 0.5) * (x1 - x0) / n
        if not forward:
            xs = xs[::-1]
        for xv in xs:
            cut = LineString([(xv, y0 - 1), (xv, y1 + 1)]).intersection(core_p)
            for g in getattr(cut, "geoms", [cut]):
                if g.is_empty:
                    continue
                pts = np.asarray(shapely.get_coordinates(g), float)
                lines.append(region.from_pca(pts[[0, -1]] if len(pts) > 1 else pts))
    extra = sw.residual(rings + lines)
    parts = sw.chain(sw.entry_point(forward), rings, [True] * len(rings))
    cur = parts[-1][1][-1]
    if lines:
        line_parts = sw.chain(cur, lines, [False] * len(lines))
        link = np.vstack([cur, line_parts[0][1][0]])
        kind = "scan" if sw.on_zone.covers(LineString(link)) else "transit"
        parts += [(kind, link)] + line_parts
    return _gated(_join(sw.finish(parts, extra)), region, d)


def _contour(region: Region, d: float, forward: bool, overlap: float, edge_offset_px: float = 0.0) -> list[Piece]:
    sw = _Sweep(region, d, overlap, edge_offset_px)
    if sw.inset.is_empty or sw.inset.area < 1e-6:
        return _thin(region, d, forward)
    rings: list[np.ndarray] = []
    geom = sw.inset
    while not geom.is_empty and geom.area >= 1e-6:
        rings.extend(_rings(geom, _RING_SMOOTH_PX))
        # Eroding the previous offset equals eroding the outline by the summed depth (disks
        # compose), and the smoothed offset is far cheaper to buffer than the pixel staircase.
        geom = geom.buffer(-sw.spacing)
    # Each ring covers r either side of itself; what no ring reaches (inside the innermost ring
    # of each lobe, tips thinner than the spot) gets a short spine or a single shot.
    extra = sw.residual(rings)
    parts = sw.chain(sw.entry_point(forward), rings, [True] * len(rings))
    return _gated(_join(sw.finish(parts, extra)), region, d)


def _parts(geom) -> list:
    return [g for g in getattr(geom, "geoms", [geom]) if g.geom_type == "Polygon" and not g.is_empty]


def _deepest_shot(region_poly, centres: np.ndarray, r: float) -> np.ndarray | None:
    """The spot position that reaches every one of ``centres`` and lies deepest in the region.

    Deepest means furthest from healthy tissue, so a tip thinner than the spot
    costs as little collateral as it can. None if no position reaches them all.
    """
    c = centres.mean(axis=0)
    g = np.arange(-r, r + 1e-9, 0.25)
    cand = (c + np.stack(np.meshgrid(g, g), -1).reshape(-1, 2))
    reach = np.hypot(*(cand[:, None, :] - centres[None, :, :]).transpose(2, 0, 1)).max(axis=1) <= r - 1e-6
    cand = cand[reach]
    cand = cand[shapely.contains_xy(region_poly, cand[:, 0], cand[:, 1])] if len(cand) else cand
    if len(cand) == 0:
        return None
    depth = shapely.distance(region_poly.boundary, shapely.points(cand))
    return cand[int(np.argmax(depth))]


def _spine(region_poly, centres: np.ndarray, r: float) -> np.ndarray:
    """A short path that sweeps the uncovered pixel ``centres`` of one residual piece.

    One shot, as deep in the region as can be, if they fit in the spot; else the
    chord along their principal axis.
    """
    c = centres.mean(axis=0)
    if len(centres) > 2:
        u = np.linalg.eigh(np.cov((centres - c).T))[1][:, -1]
    else:
        u = np.array([1.0, 0.0]) if len(centres) == 1 else (centres[-1] - centres[0]) / np.linalg.norm(centres[-1] - centres[0])
    t = (centres - c) @ u
    if t.max() - t.min() <= 2 * r:
        shot = _deepest_shot(region_poly, centres, r)
        if shot is not None:
            return shot[None]
    return np.vstack([c + (t.min() + r / 2) * u, c + (t.max() - r / 2) * u])


def _gated(pieces: list[Piece], region: Region, d: float) -> list[Piece]:
    """Run every scan piece through the region gate; transits stay transits."""
    parts: list[tuple[str, np.ndarray]] = []
    for p in pieces:
        if p.kind == "transit":
            parts.append(("transit", p.points))
            continue
        if len(p.points) == 1:
            if shapely.contains_xy(region.polygon, *p.points[0]):
                parts.append(("scan", p.points))
            continue
        gated = gate_path(p.points, region.polygon, d / 16)
        if not gated:
            parts.append(("transit", p.points))
        for g in gated:
            parts.append((g.kind, g.points))
    pieces = _join(_bridge(parts))
    while pieces and pieces[0].kind == "transit":
        pieces.pop(0)
    while pieces and pieces[-1].kind == "transit":
        pieces.pop()
    return pieces or _single_shot(region)


def _bridge(parts):
    """Make consecutive parts continuous by inserting transits where one ends away from the next."""
    out = []
    for kind, pts in parts:
        if out and not np.allclose(out[-1][1][-1], pts[0]):
            out.append(("transit", np.vstack([out[-1][1][-1], pts[0]])))
        out.append((kind, pts))
    return out


_PATTERN_FUNCS: dict[str, Callable[..., list[Piece]]] = {
    "sinusoid": _sinusoid,
    "raster": _raster,
    "contour": _contour,
}
#: Names accepted by ``pattern=`` (and ``--pattern``), paper's first.
PATTERNS: tuple[str, ...] = tuple(_PATTERN_FUNCS)


def scan_region(region: Region, pattern: str, spot_diameter_px: float, forward: bool = True,
                overlap: float = DEFAULT_OVERLAP, edge_offset_px: float = 0.0) -> list[Piece]:
    """Coverage path for one region.

    Args:
        region: the region to sweep.
        pattern: one of :data:`PATTERNS`.
        spot_diameter_px: laser spot diameter d in pixels.
        forward: enter near node 2k-1 and progress towards node 2k (False: the reverse).
        overlap: share of d by which neighbouring passes overlap (raster, contour).
        edge_offset_px: how much closer than d/2 the outer pass runs to the outline
            (raster, contour; 0 in open loop, a little more to absorb tracking error).

    Returns:
        Pieces alternating scan/transit, starting and ending with a scan; the
        surgical laser is on only on scan pieces, whose points all lie in the region.
    """
    if pattern not in _PATTERN_FUNCS:
        raise PlanningError(f"unknown pattern {pattern!r}; choose one of: {', '.join(PATTERNS)}")
    if not (spot_diameter_px > 0 and np.isfinite(spot_diameter_px)):
        raise PlanningError(f"spot diameter must be a positive number of pixels, got {spot_diameter_px}")
    if not 0.0 <= overlap < 1.0:
        raise PlanningError(f"overlap must be in [0, 1), got {overlap}")
    if not 0.0 <= edge_offset_px < spot_diameter_px / 2:
        raise PlanningError(f"edge offset must be in [0, d/2), got {edge_offset_px}")
    if region.length_px < spot_diameter_px and region.width_px < spot_diameter_px:
        return _single_shot(region)
    return _PATTERN_FUNCS[pattern](region, float(spot_diameter_px), forward, overlap, float(edge_offset_px))

"""The scan plan: regions, order and the laser path, and its JSON contract ``lasersteer.plan/1``.

Segments alternate transit -> scan -> transit ... from the start point. The
surgical laser is on exactly on ``scan`` segments; transits carry the aiming
laser only. Inter-region transits have ``region = None``; a transit inside a
region's pattern (between two pieces of a non-convex region, say) carries
that region's id.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import MaskError, OrderingError, PlanFormatError, PlanningError
from ..geometry import polyline_length
from .ordering import OrderResult, sequence_to_tour, solve_order
from .patterns import DEFAULT_OVERLAP, PATTERNS, scan_region
from ..regions import Region, region_from_contour, regions_from_labels

__all__ = ["Segment", "Plan", "plan_from_regions", "apply_small_region_policy", "SMALL_REGION_POLICIES",
           "SCHEMA"]

SCHEMA = "lasersteer.plan/1"


@dataclass(frozen=True, eq=False)
class Segment:
    """One stretch of the laser path: ``kind`` is 'transit' or 'scan'; ``points`` is (N, 2) pixels.

    ``power``: on a scan, the surgical laser's power share (0-1) at each point, planned for an even
    dose (:func:`lasersteer.planning.dose.plan_power`); None: full power.
    """

    kind: str
    region: int | None
    points: np.ndarray
    power: np.ndarray | None = None

    @property
    def length_px(self) -> float:
        return polyline_length(self.points)

    @property
    def surgical(self) -> bool:
        """True where the surgical laser is on."""
        return self.kind == "scan"


@dataclass(frozen=True, eq=False)
class Plan:
    """A complete laser scan plan in image pixels (see the module docstring for the contract)."""

    image_size: tuple[int, int]
    mm_per_px: float
    spot_diameter_px: float
    pattern: str
    start: np.ndarray
    regions: tuple[Region, ...]
    order: tuple[int, ...]
    segments: tuple[Segment, ...]
    order_method: str = "exact"
    #: keep-out zone (shapely geometry, pixels): the no-fire mask grown by d/2, or None.
    no_fire: Any = None
    #: How the scans were made (:func:`lasersteer.planning.patterns.scan_region`'s ``overlap`` and
    #: ``edge_offset_px``), and the spot profile their power was planned for (None: full power), so
    #: that a region's path made again mid-procedure (:meth:`with_region_parts`) is made alike.
    overlap: float = DEFAULT_OVERLAP
    edge_offset_px: float = 0.0
    spot_profile: str | None = None

    @property
    def transit_length_px(self) -> float:
        return float(sum(s.length_px for s in self.segments if s.kind == "transit"))

    @property
    def scan_length_px(self) -> float:
        return float(sum(s.length_px for s in self.segments if s.kind == "scan"))

    @property
    def path(self) -> np.ndarray:
        """The whole desired path as one (N, 2) polyline, start first."""
        chunks = [self.start[None]]
        for s in self.segments:
            pts = s.points
            if np.allclose(chunks[-1][-1], pts[0]):
                pts = pts[1:]
            if len(pts):
                chunks.append(pts)
        return np.vstack(chunks)

    def translated(self, dx_px: float, dy_px: float) -> "Plan":
        """The same plan moved by (dx, dy) pixels (the tissue moved rigidly in the image)."""
        import shapely.affinity

        d = np.array([dx_px, dy_px], float)
        return dataclasses.replace(
            self, start=self.start + d, regions=tuple(r.translated(dx_px, dy_px) for r in self.regions),
            segments=tuple(Segment(s.kind, s.region, s.points + d, s.power) for s in self.segments),
            no_fire=None if self.no_fire is None else shapely.affinity.translate(self.no_fire, dx_px, dy_px))

    def started_from(self, start_xy) -> "Plan":
        """The same plan with its opening transit re-routed to begin at ``start_xy`` (x, y pixels).

        For a spot that is no longer where the plan was made (the start-up identification
        moved it): the spot then travels the opening transit at transit speed, round the
        keep-out zone, instead of being pulled straight back to the old start point. The order
        of the regions is kept (it was solved from the old start; re-solving it would reverse
        patterns mid-plan for a gain of a few pixels of transit).
        """
        start = np.asarray(start_xy, float).reshape(2)
        if not np.all(np.isfinite(start)):
            raise PlanningError(f"start point must be finite (x, y) pixels, got {start_xy}")
        first = self.segments[0]
        if first.kind != "transit":
            raise PlanFormatError("a plan's first segment must be the opening transit")
        route = self._route(start, first.points[-1])
        return dataclasses.replace(self, start=start,
                                   segments=(Segment("transit", first.region, route),) + self.segments[1:])

    def without_region(self, region_id: int) -> "Plan":
        """The same plan with region ``region_id``'s path left out: the transit into it, its
        scans and the transit out of it become one transit, routed round the keep-out zone, from
        where the first began to where the second ended (a region left last: the path ends before
        it). For a region found untreatable before the spot set off for it (a residue the camera
        clips). The region stays in :attr:`regions` and :attr:`order`: it is still the surgeon's, to be
        reported untreated. Raises :class:`PlanningError` where nothing of the path would be left."""
        segs = list(self.segments)
        into, i1 = self._entered(region_id)
        rest = segs[i1 + 1:]
        if rest and rest[0].kind == "transit" and rest[0].region is None and len(rest) > 1:
            joined = Segment("transit", None, self._route(segs[into].points[0], rest[0].points[-1]))
            segs = segs[:into] + [joined] + rest[1:]
        else:
            segs = segs[:into]
        if not any(g.kind == "scan" for g in segs):
            raise PlanningError(f"without region {region_id} the plan treats nothing")
        return dataclasses.replace(self, segments=tuple(segs))

    def leaving_region(self, region_id: int, at_xy) -> "Plan":
        """The same plan with the rest of region ``region_id``'s path, from the point of it nearest
        ``at_xy`` (x, y px: where the reference is), left out: the path runs to that point and on
        by one transit, routed round the keep-out zone, to where the transit out of the region
        ended (a region left last: the path ends there). For a region begun whose rest cannot be
        treated (the spot lost on it again and again). The region stays in :attr:`regions`.
        Raises :class:`PlanningError` where the plan has no path in it."""
        segs = list(self.segments)
        own = self._own(region_id)
        at = np.asarray(at_xy, float).reshape(2)
        best = None
        # The region's own segments first: on a tie (its first point), it has begun.
        for i in list(range(own[0], own[-1] + 1)) + ([own[0] - 1] if own[0] > 0 else []):
            pts = np.asarray(segs[i].points, float)
            if len(pts) == 1:
                cand = (float(np.hypot(*(pts[0] - at))), i, 0, 0.0)
            else:
                a, ab = pts[:-1], np.diff(pts, axis=0)
                t = np.clip(np.einsum("ij,ij->i", at - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
                dist = np.hypot(*(a + t[:, None] * ab - at).T)
                j = int(np.argmin(dist))
                cand = (float(dist[j]), i, j, float(t[j]))
            if best is None or cand[0] < best[0] - 1e-9:
                best = cand
        _, i, j, t = best
        seg = segs[i]
        pts = np.asarray(seg.points, float)
        cut = pts[0] if len(pts) == 1 else pts[j] + t * (pts[j + 1] - pts[j])
        head = np.vstack([pts[:j + 1], cut[None]]) if len(pts) > 1 else pts
        power = None
        if seg.power is not None and len(pts) > 1:
            power = np.append(np.asarray(seg.power, float)[:j + 1], seg.power[j] + t * (seg.power[j + 1] - seg.power[j]))
        rest = segs[own[-1] + 1:]
        out = segs[:i]
        if seg.kind == "scan" or len(pts) == 1:
            out.append(Segment(seg.kind, seg.region, head, power))
            lead = np.empty((0, 2))
        else:
            lead = head[:-1]  # a transit cut: it runs on into the transit out
        if rest and rest[0].kind == "transit" and rest[0].region is None:
            route = self._route(cut, rest[0].points[-1])
            out.append(Segment("transit", None, np.vstack([lead, route]) if len(lead) else route))
            out += rest[1:]
        elif len(lead):
            out.append(Segment("transit", seg.region, np.vstack([lead, cut[None]])))
        if not any(g.kind == "scan" for g in out):
            raise PlanningError(f"leaving region {region_id} there, the plan treats nothing")
        return dataclasses.replace(self, segments=tuple(out))

    def with_region_parts(self, region_id: int, parts: Sequence[Region]) -> "Plan":
        """The same plan with region ``region_id``'s path made again over ``parts`` only (regions
        inside it, in this plan's pixels; their ids are not used): each part swept with this plan's
        pattern, overlap and edge offset (its power planned for an even dose where this plan's is),
        the parts in nearest-first order from where the transit into the region begins, a transit
        between them, and the transits into and out of the region routed to the new ends round
        the keep-out zone. For a region of which only some can be treated (the part a camera can
        show the aiming beam on). The region itself stays in :attr:`regions`: it is still the
        surgeon's, and what lies outside ``parts`` is to be reported untreated. Raises
        :class:`PlanningError` where ``parts`` is empty or the region's path is not entered by a transit."""
        parts = list(parts)
        if not parts:
            raise PlanningError(f"no part of region {region_id} to plan; leave it out instead (without_region)")
        segs = list(self.segments)
        into, i1 = self._entered(region_id)
        cur = segs[into].points[0]
        todo = [(p, scan_region(p, self.pattern, self.spot_diameter_px, forward=True, overlap=self.overlap,
                                edge_offset_px=self.edge_offset_px),
                 scan_region(p, self.pattern, self.spot_diameter_px, forward=False, overlap=self.overlap,
                             edge_offset_px=self.edge_offset_px)) for p in parts]
        path: list[Segment] = []
        swept: list[tuple[Region, list[int]]] = []  # each part, and the indices in path of its scans
        while todo:
            # The nearest start next, in whichever direction starts nearer.
            k, pieces = min(((k, pc) for k, t in enumerate(todo) for pc in t[1:]),
                            key=lambda kp: float(np.hypot(*(kp[1][0].points[0] - cur))))
            swept.append((todo.pop(k)[0], []))
            first = pieces[0].points[0]
            if path:
                path.append(Segment("transit", region_id, self._route(cur, first)))
            for pc in pieces:
                if pc.kind == "scan":
                    swept[-1][1].append(len(path))
                path.append(Segment(pc.kind, region_id, pc.points))
            cur = pieces[-1].points[-1]
        head = Segment("transit", None, self._route(segs[into].points[0], path[0].points[0]))
        rest = segs[i1 + 1:]
        if rest and rest[0].kind == "transit" and rest[0].region is None:
            rest = [Segment("transit", None, self._route(cur, rest[0].points[-1]))] + rest[1:]
        if self.spot_profile is not None:
            path = self._powered(path, swept)
        return dataclasses.replace(self, segments=tuple(segs[:into]) + (head,) + tuple(path) + tuple(rest))

    def _powered(self, path: list[Segment], swept: list[tuple[Region, list[int]]]) -> list[Segment]:
        """``path`` with its scans' power planned for an even dose over the part each sweeps
        (``swept``: each part, and the indices in ``path`` of its scans)."""
        from .dose import plan_power

        path = list(path)
        for part, idx in swept:
            mini = dataclasses.replace(self, regions=(part.with_id(1),),
                                       segments=tuple(dataclasses.replace(path[i], region=1) for i in idx))
            for i, seg in zip(idx, plan_power(mini, profile=self.spot_profile).segments):
                path[i] = dataclasses.replace(path[i], power=seg.power)
        return path

    def _own(self, region_id: int) -> list[int]:
        """The indices of region ``region_id``'s segments; PlanningError where it has none."""
        own = [i for i, g in enumerate(self.segments) if g.region == region_id]
        if not own:
            raise PlanningError(f"the plan has no path in region {region_id}")
        return own

    def _entered(self, region_id: int) -> tuple[int, int]:
        """(the index of the transit into region ``region_id``, the index of its last segment);
        PlanningError where it has no path or its path is not entered by an inter-region transit."""
        own = self._own(region_id)
        i0 = own[0]
        if i0 == 0 or self.segments[i0 - 1].kind != "transit" or self.segments[i0 - 1].region is not None:
            raise PlanningError(f"region {region_id}'s path is not entered by a transit")
        return i0 - 1, own[-1]

    def _route(self, a, b) -> np.ndarray:
        """A transit from ``a`` to ``b`` (x, y px) round this plan's keep-out zone, inside its image."""
        from .zones import route_transit

        return route_transit(a, b, self.no_fire, clearance_px=0.5, bounds=_transit_bounds(self.image_size))

    def region(self, region_id: int) -> Region:
        for r in self.regions:
            if r.id == region_id:
                return r
        raise KeyError(region_id)

    def entry_exit(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """For each region id, its (entry, exit) node points in the chosen order."""
        out = {}
        s = self.order
        for i in range(1, len(s), 2):
            k = (s[i] + 1) // 2
            reg = self.region(k)
            a = reg.nodes[(s[i] - 1) % 2]
            b = reg.nodes[(s[i + 1] - 1) % 2]
            out[k] = (a, b)
        return out

    # -- JSON -----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The plan as ``lasersteer.plan/1`` data; coordinates rounded to 0.01 px."""
        ee = self.entry_exit()
        regions = []
        for r in self.regions:
            a, b = ee[r.id]
            n1, n2 = r.node_ids
            regions.append({
                "id": r.id,
                "centroid": _pt(r.centroid),
                "axis": [round(float(r.axis[0]), 6), round(float(r.axis[1]), 6)],
                "nodes": {str(n1): _pt(r.nodes[0]), str(n2): _pt(r.nodes[1])},
                "entry": _pt(a),
                "exit": _pt(b),
                "length_px": _r(r.length_px),
                "width_px": _r(r.width_px),
                "area_px": _r(r.area_px),
                "score": None if r.score is None else round(float(r.score), 4),
                "contour": _pts(r.contour),
                "holes": [_pts(h) for h in r.holes],
            })
        return {
            "schema": SCHEMA,
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "mm_per_px": self.mm_per_px,
            "spot_diameter_px": self.spot_diameter_px,
            "pattern": self.pattern,
            "order_method": self.order_method,
            "start": _pt(self.start),
            "order": list(self.order),
            # Lengths of the points as written (rounded), so that a file reads back to itself.
            "transit_length_px": _r(sum(polyline_length(np.round(s.points, 2)) for s in self.segments
                                        if s.kind == "transit")),
            "scan_length_px": _r(sum(polyline_length(np.round(s.points, 2)) for s in self.segments
                                     if s.kind == "scan")),
            "regions": regions,
            "segments": [_segment_dict(s) for s in self.segments],
            "no_fire": _geometry_to_json(self.no_fire),
            "overlap": self.overlap,
            "edge_offset_px": self.edge_offset_px,
            "spot_profile": self.spot_profile,
        }

    def to_json(self) -> str:
        """Compact ``lasersteer.plan/1`` JSON: one line per field, region, segment and keep-out polygon."""
        d = self.to_dict()
        lines = []
        for key, value in d.items():
            if key in ("regions", "segments", "no_fire") and value:
                inner = ",\n".join("  " + json.dumps(v, separators=(", ", ": ")) for v in value)
                lines.append(f" {json.dumps(key)}: [\n{inner}\n ]")
            else:
                lines.append(f" {json.dumps(key)}: {json.dumps(value)}")
        return "{\n" + ",\n".join(lines) + "\n}\n"

    @classmethod
    def from_dict(cls, data: Any) -> "Plan":
        """Read ``lasersteer.plan/1`` data; raises PlanFormatError naming the first field that is wrong."""
        return _plan_from_dict(data)

    @classmethod
    def from_json(cls, text: str | bytes) -> "Plan":
        """Parse ``lasersteer.plan/1`` JSON; raises PlanFormatError naming what is wrong."""
        try:
            data = json.loads(text)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            raise PlanFormatError(f"plan is not valid JSON ({exc}); give a file written by 'lasersteer plan'") from exc
        return _plan_from_dict(data)

    def save(self, path: str | Path) -> Path:
        """Write the plan as JSON, atomically."""
        from ..io import write_json

        return write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "Plan":
        """Read and check a plan file (PlanFormatError names what is wrong)."""
        p = Path(path)
        if p.is_dir():
            raise PlanFormatError(f"plan path {p} is a folder; give the plan's JSON file")
        try:
            text = p.read_bytes()
        except OSError as exc:
            raise PlanFormatError(f"cannot read plan file {p}: {exc.strerror}") from exc
        return cls.from_json(text)


def _segment_dict(s: Segment) -> dict[str, Any]:
    d: dict[str, Any] = {"kind": s.kind, "region": s.region, "points": _pts(s.points)}
    if s.power is not None:
        d["power"] = np.round(np.asarray(s.power, float), 3).tolist()
    return d


def _r(v: float) -> float:
    return round(float(v), 2)


def _pt(p) -> list[float]:
    return [round(float(p[0]), 2), round(float(p[1]), 2)]


def _pts(a) -> list[list[float]]:
    return np.round(np.asarray(a, float).reshape(-1, 2), 2).tolist()


def _need(d: dict, key: str, where: str):
    if not isinstance(d, dict) or key not in d:
        raise PlanFormatError(f"plan is missing field '{key}' in {where}")
    return d[key]


def _need_list(data: dict, key: str) -> list:
    value = _need(data, key, "the plan")
    if not isinstance(value, list):
        raise PlanFormatError(f"plan field {key} must be a list")
    return value


def _num(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise PlanFormatError(f"plan field {what} must be a finite number, got {v!r}")
    return float(v)


def _positive(v, what: str) -> float:
    x = _num(v, what)
    if x <= 0:
        raise PlanFormatError(f"plan field {what} must be positive, got {v!r}")
    return x


def _arr(v, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError, OverflowError) as exc:
        raise PlanFormatError(f"plan field {what} must be a list of [x, y] points") from exc
    if a.size == 0 and what.endswith("holes"):
        return a.reshape(0, 2)
    if a.ndim == 1 and a.shape == (2,):
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 2 or len(a) == 0:
        raise PlanFormatError(f"plan field {what} must be a non-empty list of [x, y] points")
    if not np.all(np.isfinite(a)):
        raise PlanFormatError(f"plan field {what} holds NaN or infinite coordinates")
    return a


class _Bounds:
    """The image's extent: pixel centres 0..W-1, so coordinates lie in [-0.5, W - 0.5]."""

    def __init__(self, w: int, h: int):
        self.w, self.h = w, h

    def check(self, pts: np.ndarray, what: str) -> np.ndarray:
        p = np.asarray(pts, float).reshape(-1, 2)
        tol = 1e-6
        bad = (p[:, 0] < -0.5 - tol) | (p[:, 0] > self.w - 0.5 + tol) | (p[:, 1] < -0.5 - tol) | \
              (p[:, 1] > self.h - 0.5 + tol)
        if bad.any():
            x, y = p[np.argmax(bad)]
            raise PlanFormatError(f"plan field {what} has the point ({x:g}, {y:g}) outside the plan's "
                                  f"{self.w}x{self.h} image")
        return pts


def _geometry_to_json(geom) -> list[dict]:
    if geom is None or geom.is_empty:
        return []
    return [{"exterior": _pts(np.asarray(p.exterior.coords)), "holes": [_pts(np.asarray(r.coords)) for r in p.interiors]}
            for p in getattr(geom, "geoms", [geom])]


def _geometry_from_json(value, bounds: _Bounds) -> Any:
    import shapely
    from shapely.geometry import Polygon

    if value is None or value == []:
        return None
    if not isinstance(value, list):
        raise PlanFormatError("plan field no_fire must be a list of polygons")
    polys = []
    for i, pd in enumerate(value):
        where = f"no_fire[{i}]"
        ext = bounds.check(_arr(_need(pd, "exterior", where), f"{where}.exterior"), f"{where}.exterior")
        holes = pd.get("holes", [])
        if not isinstance(holes, list):
            raise PlanFormatError(f"plan field {where}.holes must be a list")
        if len(ext) < 3:
            raise PlanFormatError(f"plan field {where}.exterior needs at least 3 points")
        hs = [bounds.check(_arr(h, f"{where}.holes"), f"{where}.holes") for h in holes]
        polys.append(Polygon(ext, [h for h in hs if len(h) >= 3]).buffer(0))
    geom = shapely.union_all(polys)
    shapely.prepare(geom)
    return geom


def _region_from_dict(rd: Any, where: str, bounds: _Bounds) -> Region:
    rid = _num(_need(rd, "id", where), f"{where}.id")
    if rid != int(rid) or rid < 1:
        raise PlanFormatError(f"plan field {where}.id must be a positive integer, got {rid:g}")
    rid = int(rid)
    contour = bounds.check(_arr(_need(rd, "contour", where), f"{where}.contour"), f"{where}.contour")
    raw_holes = rd.get("holes", [])
    if not isinstance(raw_holes, list):
        raise PlanFormatError(f"plan field {where}.holes must be a list of contours")
    holes = [bounds.check(_arr(hh, f"{where}.holes"), f"{where}.holes") for hh in raw_holes]
    area = _positive(_need(rd, "area_px", where), f"{where}.area_px")
    reg = region_from_contour(rid, contour, holes, area)
    centroid = bounds.check(_arr(_need(rd, "centroid", where), f"{where}.centroid"), f"{where}.centroid")[0]
    lo, hi = contour.min(axis=0) - 1.0, contour.max(axis=0) + 1.0
    if not (np.all(centroid >= lo) and np.all(centroid <= hi)):
        raise PlanFormatError(f"plan field {where}.centroid ({centroid[0]:g}, {centroid[1]:g}) lies outside the "
                              "region's contour")
    axis = _arr(_need(rd, "axis", where), f"{where}.axis")[0]
    norm = float(np.hypot(*axis))
    if abs(norm - 1.0) > 0.01:
        raise PlanFormatError(f"plan field {where}.axis must be a unit vector, got length {norm:g}")
    u = axis if abs(norm - 1.0) < 1e-4 else axis / norm  # as written, so that a file reads back to itself
    length = _num(_need(rd, "length_px", where), f"{where}.length_px")
    width = _num(_need(rd, "width_px", where), f"{where}.width_px")
    if length < 0 or width < 0:
        raise PlanFormatError(f"plan field {where}.length_px and width_px must not be negative")
    nodes = _need(rd, "nodes", where)
    n1, n2 = str(2 * rid - 1), str(2 * rid)
    if not isinstance(nodes, dict) or n1 not in nodes or n2 not in nodes:
        raise PlanFormatError(f"plan field {where}.nodes must map '{n1}' and '{n2}' to points")
    pts = np.vstack([_arr(nodes[n1], f"{where}.nodes"), _arr(nodes[n2], f"{where}.nodes")])
    bounds.check(pts, f"{where}.nodes")
    for key in ("entry", "exit"):
        p = bounds.check(_arr(_need(rd, key, where), f"{where}.{key}"), f"{where}.{key}")[0]
        if min(np.hypot(*(pts - p).T)) > 0.05:
            raise PlanFormatError(f"plan field {where}.{key} ({p[0]:g}, {p[1]:g}) is not one of the region's nodes")
    score = rd.get("score")
    if score is not None:
        score = _num(score, f"{where}.score")
        if not 0.0 <= score <= 1.0:
            raise PlanFormatError(f"plan field {where}.score must be a confidence in [0, 1], got {score:g}")
    # The file's geometry is authoritative (another tool may have written it): its centroid,
    # axis and extents are used as they are, once checked.
    return dataclasses.replace(reg, nodes=pts, centroid=centroid.astype(float), axes=np.vstack([u, [-u[1], u[0]]]),
                               length_px=length, width_px=width, score=score)


def _power(raw, kind: str, n: int, where: str) -> np.ndarray | None:
    """A segment's optional power profile: one share in [0, 1] per point, on scans only."""
    if raw is None:
        return None
    if kind != "scan":
        raise PlanFormatError(f"plan field {where}.power is given on a transit; the surgical laser is off there")
    if (not isinstance(raw, list) or len(raw) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in raw)):
        raise PlanFormatError(f"plan field {where}.power must be a list of {n} numbers, one per point")
    p = np.asarray(raw, float)
    if not np.all(np.isfinite(p)) or np.any(p < 0) or np.any(p > 1):
        raise PlanFormatError(f"plan field {where}.power must hold shares of the laser's power in [0, 1]")
    return p


def _plan_from_dict(data: Any) -> Plan:
    if not isinstance(data, dict):
        raise PlanFormatError("plan JSON must be an object; give a file written by 'lasersteer plan'")
    schema = _need(data, "schema", "the plan")
    if schema != SCHEMA:
        raise PlanFormatError(f"plan schema is {schema!r}, this lasersteer reads {SCHEMA!r}; re-plan with this version")
    size = _need(data, "image_size", "the plan")
    if not (isinstance(size, list) and len(size) == 2):
        raise PlanFormatError("plan field image_size must be [width, height]")
    w, h = (_num(v, "image_size") for v in size)
    if w != int(w) or h != int(h) or not (1 <= w <= 100_000 and 1 <= h <= 100_000):
        raise PlanFormatError(f"plan field image_size must be two positive whole numbers of pixels, got {size}")
    w, h = int(w), int(h)
    bounds = _Bounds(w, h)
    mm_per_px = _positive(_need(data, "mm_per_px", "the plan"), "mm_per_px")
    spot = _positive(_need(data, "spot_diameter_px", "the plan"), "spot_diameter_px")
    pattern = _need(data, "pattern", "the plan")
    if not isinstance(pattern, str):
        raise PlanFormatError(f"plan field pattern must be a string, got {pattern!r}")
    regions = [_region_from_dict(rd, f"regions[{i}]", bounds) for i, rd in enumerate(_need_list(data, "regions"))]
    ids = sorted(r.id for r in regions)
    if ids != list(range(1, len(regions) + 1)):
        raise PlanFormatError(f"plan region ids must be 1..n, got {ids}")
    order = _need(data, "order", "the plan")
    if not isinstance(order, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in order):
        raise PlanFormatError("plan field order must be a list of node numbers")
    if len(order) != 2 * len(regions) + 1:
        raise PlanFormatError(f"plan field order holds {len(order)} nodes; {len(regions)} regions need "
                              f"{2 * len(regions) + 1}")
    try:
        sequence_to_tour(order)
    except OrderingError as exc:
        raise PlanFormatError(f"plan field order is not a tour of the plan's regions: {exc}") from exc
    segments = []
    region_ids = set(ids)
    for i, sd in enumerate(_need_list(data, "segments")):
        where = f"segments[{i}]"
        kind = _need(sd, "kind", where)
        if kind not in ("transit", "scan"):
            raise PlanFormatError(f"plan field {where}.kind must be 'transit' or 'scan', got {kind!r}")
        region = sd.get("region")
        if region is not None:
            region = _num(region, f"{where}.region")
            if region != int(region):
                raise PlanFormatError(f"plan field {where}.region must be a region id, got {region:g}")
            region = int(region)
        if kind == "scan" and region is None:
            raise PlanFormatError(f"plan field {where} is a scan without a region")
        if region is not None and region not in region_ids:
            raise PlanFormatError(f"plan field {where}.region is {region}, which is not one of the plan's regions")
        pts = bounds.check(_arr(_need(sd, "points", where), f"{where}.points"), f"{where}.points")
        segments.append(Segment(kind, region, pts, _power(sd.get("power"), kind, len(pts), where)))
    if regions and not segments:
        raise PlanFormatError("plan field segments is empty, but the plan has regions to treat")
    start = bounds.check(_arr(_need(data, "start", "the plan"), "start"), "start")[0]
    plan = Plan(
        image_size=(w, h), mm_per_px=mm_per_px, spot_diameter_px=spot, pattern=pattern, start=start,
        regions=tuple(sorted(regions, key=lambda r: r.id)), order=tuple(order), segments=tuple(segments),
        order_method=str(data.get("order_method", "unknown")),
        no_fire=_geometry_from_json(data.get("no_fire"), bounds),
        **_making(data, segments),
    )
    for r in plan.regions:
        a, b = plan.entry_exit()[r.id]
        # entry/exit in the file must be the nodes the order enters and leaves by.
        for key, p in (("entry", a), ("exit", b)):
            rd = next(x for x in data["regions"] if int(x["id"]) == r.id)
            q = np.asarray(rd[key], float)
            if np.hypot(*(q - p)) > 0.05:
                raise PlanFormatError(f"plan field regions[{r.id - 1}].{key} does not match the node the order "
                                      f"{'enters' if key == 'entry' else 'leaves'} region {r.id} by")
    return plan


def _making(data: dict, segments: list[Segment]) -> dict[str, Any]:
    """How the plan's scans were made (:attr:`Plan.overlap`, ``edge_offset_px``, ``spot_profile``),
    from its file; a file written before they were recorded gets the defaults, and a powered
    plan the default profile."""
    from .dose import SPOT_PROFILES

    overlap = _num(data.get("overlap", DEFAULT_OVERLAP), "overlap")
    if not 0.0 <= overlap < 1.0:
        raise PlanFormatError(f"plan field overlap must be in [0, 1), got {overlap:g}")
    edge = _num(data.get("edge_offset_px", 0.0), "edge_offset_px")
    if edge < 0:
        raise PlanFormatError(f"plan field edge_offset_px must be >= 0, got {edge:g}")
    powered = any(s.power is not None for s in segments)
    profile = data.get("spot_profile", SPOT_PROFILES[0] if powered else None)
    if profile is not None and profile not in SPOT_PROFILES:
        raise PlanFormatError(f"plan field spot_profile must be one of {', '.join(SPOT_PROFILES)} or null, "
                              f"got {profile!r}")
    return {"overlap": overlap, "edge_offset_px": edge, "spot_profile": profile}


def plan_from_regions(regions: Sequence[Region], start_xy, image_size: tuple[int, int], *,
                      spot_diameter_px: float = 5.0, mm_per_px: float = 0.12, pattern: str = "contour",
                      order: str = "auto", overlap: float = DEFAULT_OVERLAP, edge_offset_px: float = 0.0,
                      no_fire=None, dose_plan: bool = True, spot_profile: str = "top-hat") -> Plan:
    """Plan the laser path through already extracted regions.

    Args:
        regions: regions with ids 1..n.
        start_xy: laser spot position (x, y), pixels (node 0).
        image_size: (width, height) in pixels.
        spot_diameter_px: laser spot diameter d, pixels.
        mm_per_px: scale on the tissue, millimetres per pixel (recorded in the plan).
        pattern: intra-region coverage pattern, one of :data:`PATTERNS`.
        order: ordering method, one of ``auto|exact|brute|heuristic|ortools``.
        overlap: share of d by which neighbouring passes overlap.
        edge_offset_px: how much closer than d/2 to the outline the outer pass runs.
        no_fire: keep-out zone (shapely geometry, pixels; see :mod:`lasersteer.planning.zones`):
            transits go round it where they can, and it is recorded in the plan for the gate.
            The regions must already exclude it (:func:`lasersteer.pipeline.plan_scan` does that).
        dose_plan: give every scan a power profile for an even dose (:mod:`lasersteer.planning.dose`)
            for a spot of profile ``spot_profile`` ('top-hat' or 'gaussian'); False: full power.
    """
    from .zones import route_transit

    regions = list(regions)
    if not regions:
        raise PlanningError("no region to treat; nothing to plan")
    ids = sorted(r.id for r in regions)
    if ids != list(range(1, len(regions) + 1)):
        raise PlanningError(f"region ids must be 1..n, got {ids}")
    regions.sort(key=lambda r: r.id)
    start = np.asarray(start_xy, float).reshape(2)
    if not np.all(np.isfinite(start)):
        raise PlanningError(f"start point must be finite (x, y) pixels, got {start_xy}")
    w_img, h_img = int(image_size[0]), int(image_size[1])
    if not (-0.5 <= start[0] <= w_img - 0.5 and -0.5 <= start[1] <= h_img - 0.5):
        raise PlanningError(f"start point ({start[0]:g}, {start[1]:g}) lies outside the {w_img}x{h_img} image; "
                            "give the laser spot's position in image pixels (x right, y down)")
    if pattern not in PATTERNS:
        raise PlanningError(f"unknown pattern {pattern!r}; choose one of: {', '.join(PATTERNS)}")
    if not (math.isfinite(mm_per_px) and mm_per_px > 0):
        raise PlanningError(f"mm_per_px must be a positive number, got {mm_per_px}")
    nodes = np.stack([r.nodes for r in regions])
    result: OrderResult = solve_order(start, nodes, order)
    bounds = _transit_bounds(image_size)
    segments: list[Segment] = []
    cur = start
    for k, flip in zip(result.perm, result.flip):
        reg = regions[k]
        pieces = scan_region(reg, pattern, spot_diameter_px, forward=not flip, overlap=overlap,
                             edge_offset_px=edge_offset_px)
        first = pieces[0].points[0]
        segments.append(Segment("transit", None, route_transit(cur, first, no_fire, clearance_px=0.5, bounds=bounds)))
        for p in pieces:
            segments.append(Segment(p.kind, reg.id, p.points))
        cur = pieces[-1].points[-1]
    plan = Plan((int(image_size[0]), int(image_size[1])), float(mm_per_px), float(spot_diameter_px), pattern,
                start, tuple(regions), result.sequence, tuple(segments), result.method, no_fire,
                float(overlap), float(edge_offset_px), spot_profile if dose_plan else None)
    if dose_plan:
        from .dose import plan_power

        plan = plan_power(plan, profile=spot_profile)
    return plan


def _transit_bounds(image_size) -> tuple[float, float, float, float]:
    """Transits that go round a no-fire zone stay 20 px inside the image: the spot must stay in view."""
    return 20.0, 20.0, float(image_size[0]) - 21.0, float(image_size[1]) - 21.0


SMALL_REGION_POLICIES = ("error", "skip", "treat")


def apply_small_region_policy(regions: list[Region], spot_diameter_px: float, policy: str) -> list[Region]:
    """Regions smaller than the spot (area under pi d^2 / 4): 'error' raises MaskError, 'skip'
    drops them (the rest renumbered 1..n), 'treat' keeps them (they get a single shot)."""
    if policy not in SMALL_REGION_POLICIES:
        raise PlanningError(f"unknown small-region policy {policy!r}; choose one of: {', '.join(SMALL_REGION_POLICIES)}")
    spot_area = math.pi * spot_diameter_px**2 / 4
    small = [r for r in regions if r.area_px < spot_area]
    if not small or policy == "treat":
        return regions
    if policy == "error":
        r = small[0]
        raise MaskError(f"{len(small)} region(s) are smaller than the laser spot (region {r.id} at "
                        f"({r.centroid[0]:.0f}, {r.centroid[1]:.0f}) has {r.area_px:.0f} px, the spot covers "
                        f"{spot_area:.0f} px): lasing them burns healthy tissue around them; remove them from "
                        "the mask, or choose small_regions='skip' or 'treat' (--small-regions)")
    kept = [r for r in regions if r.area_px >= spot_area]
    if not kept:
        raise PlanningError("every region is smaller than the laser spot; nothing to plan")
    return [r.with_id(i + 1) for i, r in enumerate(kept)]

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
from .regions import Region, region_from_contour, regions_from_labels

__all__ = ["Segment", "Plan", "plan_scan", "plan_from_regions", "SCHEMA"]

SCHEMA = "lasersteer.plan/1"


@dataclass(frozen=True, eq=False)
class Segment:
    """One stretch of the laser path: ``kind`` is 'transit' or 'scan'; ``points`` is (N, 2) pixels."""

    kind: str
    region: int | None
    points: np.ndarray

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
            segments=tuple(Segment(s.kind, s.region, s.points + d) for s in self.segments),
            no_fire=None if self.no_fire is None else shapely.affinity.translate(self.no_fire, dx_px, dy_px))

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
        ee = self.entry_exit()
        regions = []
        for r in self.regions:
            a, b = ee[r.id]
            n1, n2 = r.node_ids
            regions.append({
                "id": r.id,
                "contour": _pts(r.contour),
                "holes": [_pts(h) for h in r.holes],
                "centroid": _pt(r.centroid),
                "axis": _pt(r.axis),
                "nodes": {str(n1): _pt(r.nodes[0]), str(n2): _pt(r.nodes[1])},
                "entry": _pt(a),
                "exit": _pt(b),
                "length_px": r.length_px,
                "width_px": r.width_px,
                "area_px": r.area_px,
            })
        return {
            "schema": SCHEMA,
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "mm_per_px": self.mm_per_px,
            "spot_diameter_px": self.spot_diameter_px,
            "pattern": self.pattern,
            "order_method": self.order_method,
            "start": _pt(self.start),
            "regions": regions,
            "order": list(self.order),
            "segments": [{"kind": s.kind, "region": s.region, "points": _pts(s.points)} for s in self.segments],
            "transit_length_px": self.transit_length_px,
            "scan_length_px": self.scan_length_px,
            "no_fire": _geometry_to_json(self.no_fire),
        }

    def to_json(self, indent: int | None = 1) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, data: Any) -> "Plan":
        return _plan_from_dict(data)

    @classmethod
    def from_json(cls, text: str | bytes) -> "Plan":
        """Parse ``lasersteer.plan/1`` JSON; raises PlanFormatError naming what is wrong."""
        try:
            data = json.loads(text)
        except (ValueError, UnicodeDecodeError) as exc:
            raise PlanFormatError(f"plan is not valid JSON ({exc}); give a file written by 'lasersteer plan'") from exc
        return _plan_from_dict(data)

    def save(self, path: str | Path) -> Path:
        from ..io import write_json

        return write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "Plan":
        p = Path(path)
        try:
            text = p.read_bytes()
        except OSError as exc:
            raise PlanFormatError(f"cannot read plan file {p}: {exc.strerror}") from exc
        return cls.from_json(text)


def _pt(p) -> list[float]:
    return [float(p[0]), float(p[1])]


def _pts(a) -> list[list[float]]:
    return np.asarray(a, float).reshape(-1, 2).tolist()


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


def _arr(v, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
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


def _geometry_to_json(geom) -> list[dict]:
    if geom is None or geom.is_empty:
        return []
    return [{"exterior": _pts(np.asarray(p.exterior.coords)), "holes": [_pts(np.asarray(r.coords)) for r in p.interiors]}
            for p in getattr(geom, "geoms", [geom])]


def _geometry_from_json(value) -> Any:
    import shapely
    from shapely.geometry import Polygon

    if value is None or value == []:
        return None
    if not isinstance(value, list):
        raise PlanFormatError("plan field no_fire must be a list of polygons")
    polys = []
    for i, pd in enumerate(value):
        where = f"no_fire[{i}]"
        ext = _arr(_need(pd, "exterior", where), f"{where}.exterior")
        holes = pd.get("holes", [])
        if not isinstance(holes, list):
            raise PlanFormatError(f"plan field {where}.holes must be a list")
        if len(ext) < 3:
            raise PlanFormatError(f"plan field {where}.exterior needs at least 3 points")
        polys.append(Polygon(ext, [_arr(h, f"{where}.holes") for h in holes if len(h) >= 3]).buffer(0))
    geom = shapely.union_all(polys)
    shapely.prepare(geom)
    return geom


def _plan_from_dict(data: Any) -> Plan:
    if not isinstance(data, dict):
        raise PlanFormatError("plan JSON must be an object; give a file written by 'lasersteer plan'")
    schema = _need(data, "schema", "the plan")
    if schema != SCHEMA:
        raise PlanFormatError(f"plan schema is {schema!r}, this lasersteer reads {SCHEMA!r}; re-plan with this version")
    size = _need(data, "image_size", "the plan")
    if not (isinstance(size, list) and len(size) == 2):
        raise PlanFormatError("plan field image_size must be [width, height]")
    w, h = (int(_num(v, "image_size")) for v in size)
    regions = []
    for i, rd in enumerate(_need_list(data, "regions")):
        where = f"regions[{i}]"
        rid = int(_num(_need(rd, "id", where), f"{where}.id"))
        contour = _arr(_need(rd, "contour", where), f"{where}.contour")
        raw_holes = rd.get("holes", [])
        if not isinstance(raw_holes, list):
            raise PlanFormatError(f"plan field {where}.holes must be a list of contours")
        holes = [_arr(hh, f"{where}.holes") for hh in raw_holes]
        area = _num(_need(rd, "area_px", where), f"{where}.area_px")
        reg = region_from_contour(rid, contour, holes, area)
        nodes = _need(rd, "nodes", where)
        n1, n2 = str(2 * rid - 1), str(2 * rid)
        if not isinstance(nodes, dict) or n1 not in nodes or n2 not in nodes:
            raise PlanFormatError(f"plan field {where}.nodes must map '{n1}' and '{n2}' to points")
        pts = np.vstack([_arr(nodes[n1], f"{where}.nodes"), _arr(nodes[n2], f"{where}.nodes")])
        # The file's node points are authoritative (another tool may have written them).
        regions.append(dataclasses.replace(reg, nodes=pts))
    order = _need(data, "order", "the plan")
    if not isinstance(order, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in order):
        raise PlanFormatError("plan field order must be a list of node numbers")
    segments = []
    for i, sd in enumerate(_need_list(data, "segments")):
        where = f"segments[{i}]"
        kind = _need(sd, "kind", where)
        if kind not in ("transit", "scan"):
            raise PlanFormatError(f"plan field {where}.kind must be 'transit' or 'scan', got {kind!r}")
        region = sd.get("region")
        if region is not None:
            region = int(_num(region, f"{where}.region"))
        if kind == "scan" and region is None:
            raise PlanFormatError(f"plan field {where} is a scan without a region")
        if region is not None and region not in {r.id for r in regions}:
            raise PlanFormatError(f"plan field {where}.region is {region}, which is not one of the plan's regions")
        segments.append(Segment(kind, region, _arr(_need(sd, "points", where), f"{where}.points")))
    ids = sorted(r.id for r in regions)
    if ids != list(range(1, len(regions) + 1)):
        raise PlanFormatError(f"plan region ids must be 1..n, got {ids}")
    try:
        sequence_to_tour(order)
    except OrderingError as exc:
        raise PlanFormatError(f"plan field order is not a tour of the plan's regions: {exc}") from exc
    if len(order) != 2 * len(regions) + 1:
        raise PlanFormatError(f"plan field order holds {len(order)} nodes; {len(regions)} regions need "
                              f"{2 * len(regions) + 1}")
    return Plan(
        image_size=(w, h),
        mm_per_px=_num(_need(data, "mm_per_px", "the plan"), "mm_per_px"),
        spot_diameter_px=_num(_need(data, "spot_diameter_px", "the plan"), "spot_diameter_px"),
        pattern=str(_need(data, "pattern", "the plan")),
        start=_arr(_need(data, "start", "the plan"), "start")[0],
        regions=tuple(regions),
        order=tuple(order),
        segments=tuple(segments),
        order_method=str(data.get("order_method", "unknown")),
        no_fire=_geometry_from_json(data.get("no_fire")),
    )


def plan_from_regions(regions: Sequence[Region], start_xy, image_size: tuple[int, int], *,
                      spot_diameter_px: float = 5.0, mm_per_px: float = 0.12, pattern: str = "contour",
                      order: str = "auto", overlap: float = DEFAULT_OVERLAP, edge_offset_px: float = 0.0,
                      no_fire=None) -> Plan:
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
            The regions must already exclude it (:func:`plan_scan` does that).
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
    if pattern not in PATTERNS:
        raise PlanningError(f"unknown pattern {pattern!r}; choose one of: {', '.join(PATTERNS)}")
    if not (math.isfinite(mm_per_px) and mm_per_px > 0):
        raise PlanningError(f"mm_per_px must be a positive number, got {mm_per_px}")
    nodes = np.stack([r.nodes for r in regions])
    result: OrderResult = solve_order(start, nodes, order)
    # Transits that go round a no-fire zone stay 20 px inside the image: the spot must stay in view.
    bounds = (20.0, 20.0, float(image_size[0]) - 21.0, float(image_size[1]) - 21.0)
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
    return Plan((int(image_size[0]), int(image_size[1])), float(mm_per_px), float(spot_diameter_px), pattern,
                start, tuple(regions), result.sequence, tuple(segments), result.method, no_fire)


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
        spot_diameter_px, mm_per_px, pattern, order, overlap, edge_offset_px: see :func:`plan_from_regions`.
        no_fire: (H, W) mask of tissue the surgical laser must never touch (non-zero = no fire).
            It is grown by d/2 into the keep-out zone, which is cut out of the regions.
        small_regions: what to do with a region whose area is under the spot's (pi d^2 / 4):
            'error' (default: it cannot be lased without burning healthy tissue around it),
            'skip' (leave it out) or 'treat' (one shot at its centroid).

    Raises:
        MaskError: labels empty, all foreground, of another size than the image, or a region
            smaller than the spot with ``small_regions='error'``.
        PlanningError: no region detected (or left outside the no-fire zone), or no laser spot.
    """
    from ..io import as_color_image

    if image is not None:
        image = as_color_image(image)
    elif labels is None or start is None:
        raise PlanningError("without labels= and start= the image is needed to detect regions and the spot")
    if labels is None:
        from ..vision.detect import detect_regions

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
        from ..vision.evaluate import regions_to_labels
        from .zones import keep_out_mask, mask_geometry

        keep = keep_out_mask(no_fire, spot_diameter_px, (h, w))
        cut = regions_to_labels(regions, (h, w))
        cut[keep] = 0
        keep_geom = mask_geometry(keep)
        if not cut.any():
            raise PlanningError("every region lies inside the no-fire zone (grown by d/2); nothing may be treated")
        regions = regions_from_labels(cut)
    regions = _small_region_policy(regions, spot_diameter_px, small_regions)
    if start is None:
        from ..vision.detect import detect_spot

        start = detect_spot(image, spot_diameter_px=spot_diameter_px)
        if start is None:
            raise PlanningError("no laser spot found in the image; switch the aiming laser on or pass "
                                "start=(x, y) (--start X,Y)")
    return plan_from_regions(regions, start, (w, h), spot_diameter_px=spot_diameter_px, mm_per_px=mm_per_px,
                             pattern=pattern, order=order, overlap=overlap, edge_offset_px=edge_offset_px,
                             no_fire=keep_geom)


SMALL_REGION_POLICIES = ("error", "skip", "treat")


def _small_region_policy(regions: list[Region], spot_diameter_px: float, policy: str) -> list[Region]:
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

"""Figures in the paper's style, from plain arrays: paths over the image (Fig. 2, 5, 7), error decay (Fig. 6).

Nothing here reads a simulator: every function takes a plan, an image and NumPy
arrays (:func:`trajectory_arrays` turns a run's rows into them), and returns a
picture (BGR uint8) or PNG bytes; :mod:`lasersteer.io` writes them.

Overlays are drawn with OpenCV at twice the camera's resolution, so that a
path followed to a tenth of a pixel still shows the desired line (magenta, wide)
under the performed one (green, thin), and text stays legible. Colours follow
the paper: desired path magenta, performed green.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import arc_length, distance_to_path, resample_polyline
from .planning.plan import Plan

__all__ = ["RunArrays", "trajectory_arrays", "draw_plan", "draw_run", "label_picture", "error_figure", "review_picture",
           "dose_figure", "video_frame", "write_video", "run_title", "power_colour", "MAGENTA"]

MAGENTA = (255, 0, 255)  # BGR
AIM_PINK = (230, 170, 255)  # the plan's aiming-only stretches: pale, dotted
GREEN = (0, 210, 0)
YELLOW = (0, 220, 255)
KEEP_OUT = (40, 40, 230)
WHITE = (255, 255, 255)
_SHIFT = 4  # sub-pixel drawing: coordinates in 1/16 px
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True, eq=False)
class RunArrays:
    """A run's per-frame record as arrays (N frames).

    t_s (N,) seconds; true_px, measured_px, desired_px (N, 2) pixels (NaN where absent);
    laser (N,) 'off'|'aim'|'surgical'; phase (N,); detected (N,) ';'-joined fault names.
    """

    t_s: np.ndarray
    true_px: np.ndarray
    measured_px: np.ndarray
    desired_px: np.ndarray
    laser: np.ndarray
    phase: np.ndarray
    detected: np.ndarray


def _xy(rows, kx: str, ky: str) -> np.ndarray:
    return np.array([[np.nan, np.nan] if r.get(kx) is None else [r[kx], r[ky]] for r in rows], float).reshape(-1, 2)


def trajectory_arrays(rows: list[dict]) -> RunArrays:
    """Arrays of the trajectory rows (``lasersteer.io.TRAJECTORY_COLUMNS``)."""
    return RunArrays(np.array([r["t_s"] for r in rows], float), _xy(rows, "true_x", "true_y"),
                     _xy(rows, "measured_x", "measured_y"), _xy(rows, "desired_x", "desired_y"),
                     np.array([r.get("laser", "off") for r in rows], dtype=object),
                     np.array([r.get("phase", "") for r in rows], dtype=object),
                     np.array([r.get("detected", "") or "" for r in rows], dtype=object))


# -- drawing helpers -----------------------------------------------------------------------------

class _Canvas:
    """A picture at ``scale`` times the image, with drawing in image pixel coordinates."""

    def __init__(self, image: np.ndarray | None, size_wh: tuple[int, int], scale: float = 2.0,
                 origin_xy=(0.0, 0.0), crop_wh: tuple[int, int] | None = None):
        self.scale = float(scale)
        self.origin = np.asarray(origin_xy, float)
        w, h = crop_wh or size_wh
        out_wh = (int(round(w * self.scale)), int(round(h * self.scale)))
        if image is None:
            self.img = np.full((out_wh[1], out_wh[0], 3), 40, np.uint8)
        elif self.scale == 1.0 and crop_wh is None:
            self.img = np.ascontiguousarray(image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)).copy()
        else:
            src = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            x0, y0 = int(round(self.origin[0])), int(round(self.origin[1]))
            src = src[y0:y0 + h, x0:x0 + w]
            interp = cv2.INTER_NEAREST if self.scale >= 3 else cv2.INTER_CUBIC
            self.img = cv2.resize(np.ascontiguousarray(src), out_wh, interpolation=interp)

    def to_px(self, pts) -> np.ndarray:
        """Image coordinates (pixel centres) to canvas coordinates (pixel centres)."""
        p = np.asarray(pts, float).reshape(-1, 2)
        return (p - self.origin + 0.5) * self.scale - 0.5

    def poly(self, pts, color, thickness: int = 1, closed: bool = False) -> None:
        p = self.to_px(pts)
        if len(p) == 0:
            return
        q = np.round(p * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(self.img, [q], closed, color, thickness, cv2.LINE_AA, _SHIFT)

    def dotted(self, pts, color, thickness: int = 1, dash_px: float = 2.0, gap_px: float = 2.0) -> None:
        """A dashed line with dashes of ``dash_px`` image pixels."""
        dense = resample_polyline(np.asarray(pts, float).reshape(-1, 2), 0.25)
        if len(dense) < 2:
            return
        s = arc_length(dense)
        on = (s % (dash_px + gap_px)) < dash_px
        start = None
        for i, flag in enumerate(on):
            if flag and start is None:
                start = i
            if (not flag or i == len(on) - 1) and start is not None:
                if i > start:
                    self.poly(dense[start:i + 1], color, thickness)
                start = None

    def disc(self, xy, radius_img_px: float, color, filled: bool = True) -> None:
        c = self.to_px(xy)[0]
        r = max(1, int(round(radius_img_px * self.scale)))
        cv2.circle(self.img, (int(round(c[0])), int(round(c[1]))), r, color, -1 if filled else 1, cv2.LINE_AA)

    def fill(self, ring, color, alpha: float) -> None:
        q = np.round(self.to_px(ring)).astype(np.int32).reshape(-1, 1, 2)
        layer = self.img.copy()
        cv2.fillPoly(layer, [q], color)
        self.img[:] = cv2.addWeighted(layer, alpha, self.img, 1 - alpha, 0)


def _text(img, text: str, org, scale: float = 0.5, color=WHITE, thickness: int = 1, box: bool = False) -> tuple:
    """Text with a dark outline (legible on any tissue); with ``box`` on a dark panel. Returns its box."""
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, thickness)
    x, y = int(org[0]), int(org[1])
    if box:
        x0, y0, x1, y1 = x - 4, y - th - 4, x + tw + 4, y + base + 3
        sub = img[max(0, y0):max(0, y1), max(0, x0):max(0, x1)]
        sub[:] = (sub * 0.35).astype(np.uint8)
    if not box:
        # A dark outline from offset copies (a thicker stroke would change the glyphs' advance).
        for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (1, 1), (-1, 1), (1, -1)):
            cv2.putText(img, text, (x + dx, y + dy), _FONT, scale, (0, 0, 0), thickness, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), _FONT, scale, color, thickness, cv2.LINE_AA)
    return x, y - th, x + tw, y + base


def _nice_bar_mm(width_px: float, mm_per_px: float) -> float:
    target = width_px / 6 * mm_per_px
    for v in (0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50):
        if v >= target * 0.6:
            return float(v)
    return 50.0


def _scale_bar(cv: _Canvas, mm_per_px: float, corner_xy) -> None:
    """A scale bar in millimetres at canvas position ``corner_xy`` (bottom-left of the bar)."""
    w = cv.img.shape[1] / cv.scale
    mm = _nice_bar_mm(w, mm_per_px)
    length = mm / mm_per_px * cv.scale
    x, y = int(corner_xy[0]), int(corner_xy[1])
    x1 = int(round(x + length))
    sub = cv.img[y - 26:y + 8, x - 6:x1 + 6]
    sub[:] = (sub * 0.35).astype(np.uint8)
    cv2.rectangle(cv.img, (x, y - 4), (x1, y), WHITE, -1)
    label = f"{mm:g} mm" if mm >= 1 else f"{mm * 1000:g} um"
    _text(cv.img, label, (x, y - 9), 0.45)


def _legend(img, items: list[tuple[str, str, tuple]], corner: str = "tr") -> None:
    """A legend panel: (kind, text, colour) with kind 'line' | 'dots' | 'wide' | 'fill' | 'mark' | 'ramp'
    (the scans' shades of power, 0 -> 100 %)."""
    scale = 0.45
    sizes = [cv2.getTextSize(t, _FONT, scale, 1)[0] for _, t, _ in items]
    row_h = max(s[1] for s in sizes) + 10
    w = 44 + max(s[0] for s in sizes) + 12
    h = row_h * len(items) + 10
    H, W = img.shape[:2]
    x0 = W - w - 10 if "r" in corner else 10
    y0 = 10 if "t" in corner else H - h - 10
    sub = img[y0:y0 + h, x0:x0 + w]
    sub[:] = (sub * 0.3).astype(np.uint8)
    for i, (kind, text, color) in enumerate(items):
        yc = y0 + 5 + row_h * i + row_h // 2
        a, b = (x0 + 8, yc), (x0 + 36, yc)
        if kind == "line":
            cv2.line(img, a, b, color, 2, cv2.LINE_AA)
        elif kind == "wide":
            cv2.line(img, a, b, color, 5, cv2.LINE_AA)
            cv2.line(img, a, b, GREEN, 1, cv2.LINE_AA)
        elif kind == "ramp":
            for xs in range(a[0], b[0] + 1):
                cv2.line(img, (xs, yc - 3), (xs, yc + 3), power_colour((xs - a[0]) / max(b[0] - a[0], 1)), 1)
        elif kind == "dots":
            for xs in range(a[0], b[0], 7):
                cv2.line(img, (xs, yc), (xs + 3, yc), color, 1, cv2.LINE_AA)
        elif kind == "fill":
            cv2.rectangle(img, (a[0], yc - 5), (b[0], yc + 5), color, -1)
        elif kind == "outline":
            cv2.rectangle(img, (a[0], yc - 5), (b[0], yc + 5), color, 1, cv2.LINE_AA)
        elif kind == "mark":
            cv2.circle(img, ((a[0] + b[0]) // 2, yc), 4, color, -1, cv2.LINE_AA)
            cv2.circle(img, ((a[0] + b[0]) // 2, yc), 4, (0, 0, 0), 1, cv2.LINE_AA)
        _text(img, text, (x0 + 44, yc + sizes[i][1] // 2), scale)


#: The darkest shade of a scan (power share 0): dim, but still magenta on any tissue.
_DIM_SHARE = 0.3


def power_colour(share: float) -> tuple[int, int, int]:
    """The desired path's colour (BGR) where the plan sets the surgical laser at ``share`` (0-1) of
    its power: full magenta at 1, darker towards 0."""
    k = _DIM_SHARE + (1.0 - _DIM_SHARE) * float(np.clip(share, 0.0, 1.0))
    return tuple(int(round(c * k)) for c in MAGENTA)


def _shaded_scan(cv: _Canvas, points: np.ndarray, power: np.ndarray, thickness: int, levels: int = 10) -> None:
    """A scan drawn in runs of one shade each (``levels`` shades): the plan's power along it."""
    pts = np.asarray(points, float)
    p = np.asarray(power, float)
    # Each piece between two points takes their mean share, quantised so a run is one polyline.
    q = np.round(np.clip(0.5 * (p[:-1] + p[1:]), 0.0, 1.0) * (levels - 1)).astype(int)
    cuts = np.flatnonzero(np.diff(q)) + 1
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(q)]):
        cv.poly(pts[a:b + 1], power_colour(q[a] / (levels - 1)), thickness)


def _has_power_plan(plan: Plan) -> bool:
    return any(s.power is not None for s in plan.segments if s.kind == "scan")


def _overlaps(a, b) -> bool:
    return not (a[2] < b[0] or b[2] < a[0] or a[3] < b[1] or b[3] < a[1])


def _busiest_region(plan: Plan):
    """The region with the most laser path per unit area: where the inset helps most."""
    if not plan.regions:
        return None
    length = {r.id: 0.0 for r in plan.regions}
    for s in plan.segments:
        if s.region is not None:
            length[s.region] = length.get(s.region, 0.0) + s.length_px
    return max(plan.regions, key=lambda r: (length.get(r.id, 0.0) / max(r.area_px, 1.0) ** 0.5, r.area_px))


def _draw_paths(cv: _Canvas, plan: Plan, performed: np.ndarray | None, laser: np.ndarray | None,
                node_labels: bool, occupied: list) -> None:
    """Keep-out, outlines, desired path (lasing solid, aiming dotted), performed path, nodes."""
    if plan.no_fire is not None:
        for poly in getattr(plan.no_fire, "geoms", [plan.no_fire]):
            ring = np.asarray(poly.exterior.coords)
            cv.fill(ring, KEEP_OUT, 0.4)
            cv.poly(ring, KEEP_OUT, 1, closed=True)
    for r in plan.regions:
        cv.poly(r.contour, YELLOW, 1, closed=True)
        for hole in r.holes:
            cv.poly(hole, YELLOW, 1, closed=True)
    wide = max(3, int(round(1.6 * cv.scale)))
    for s in plan.segments:
        if s.kind == "scan":
            if len(s.points) == 1:
                cv.disc(s.points[0], 0.9, power_colour(1.0 if s.power is None else float(s.power[0])))
            elif s.power is None:
                cv.poly(s.points, MAGENTA, wide)
            else:
                _shaded_scan(cv, s.points, s.power, wide)
        else:
            cv.dotted(s.points, AIM_PINK, 1, dash_px=2.0 if s.region is not None else 4.0)
    if performed is not None and len(performed) > 1:
        ok = np.isfinite(performed).all(axis=1)
        pts = performed[ok]
        if len(pts) > 1:
            cv.poly(pts, GREEN, 1)
            if laser is not None:
                # Where the surgical laser fired: a brighter, thicker green on top.
                on = np.asarray(laser)[ok] == "surgical"
                idx = np.flatnonzero(on)
                if len(idx):
                    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
                    for run in runs:
                        if len(run) > 1:
                            cv.poly(pts[run[0]:run[-1] + 2], (60, 255, 60), max(1, int(cv.scale // 2)))
    if not node_labels:
        return
    cv.disc(plan.start, 2.0, (255, 255, 0))
    _place_label(cv, "0", plan.start, np.array([0.0, 1.0]), (255, 255, 0), occupied)
    for r in plan.regions:
        for node_id, p in zip(r.node_ids, r.nodes):
            cv.disc(p, 1.2, WHITE)
            cv.disc(p, 0.8, MAGENTA)
            out = (p - r.centroid)
            out = out / max(np.hypot(*out), 1e-9)
            _place_label(cv, str(node_id), p, out, WHITE, occupied)


def _place_label(cv: _Canvas, text: str, anchor_xy, outward, color, occupied: list, scale: float = 0.5) -> None:
    """Put ``text`` near ``anchor_xy``, outward first, where it overlaps no earlier label."""
    (tw, th), _ = cv2.getTextSize(text, _FONT, scale, 1)
    a = cv.to_px(anchor_xy)[0]
    base = np.arctan2(outward[1], outward[0])
    H, W = cv.img.shape[:2]
    for dist in (8, 14, 22):
        for turn in (0, 0.6, -0.6, 1.2, -1.2, 1.9, -1.9, np.pi):
            ang = base + turn
            c = a + dist * np.array([np.cos(ang), np.sin(ang)]) + np.array([np.cos(ang) * tw / 2, np.sin(ang) * th / 2])
            box = (c[0] - tw / 2 - 2, c[1] - th / 2 - 2, c[0] + tw / 2 + 2, c[1] + th / 2 + 2)
            if box[0] < 0 or box[1] < 0 or box[2] >= W or box[3] >= H:
                continue
            if any(_overlaps(box, o) for o in occupied):
                continue
            occupied.append(box)
            _text(cv.img, text, (box[0] + 2, box[3] - 2), scale, color)
            return
    _text(cv.img, text, (a[0] + 4, a[1] - 4), scale, color)


def _region_labels(cv: _Canvas, plan: Plan, occupied: list) -> None:
    for r in plan.regions:
        lo = r.contour.min(axis=0)
        hi = r.contour.max(axis=0)
        # Above-left of the region's box first, then the other corners.
        (tw, th), _ = cv2.getTextSize(f"R{r.id}", _FONT, 0.5, 1)
        cands = [(lo[0], lo[1]), (hi[0], lo[1]), (lo[0], hi[1]), (hi[0], hi[1])]
        placed = False
        for cx, cy in cands:
            p = cv.to_px([cx, cy])[0]
            for dx, dy in ((-tw - 4, -6), (4, -6), (-tw - 4, th + 6), (4, th + 6)):
                box = (p[0] + dx, p[1] + dy - th, p[0] + dx + tw, p[1] + dy + 3)
                H, W = cv.img.shape[:2]
                if box[0] < 0 or box[1] < 0 or box[2] >= W or box[3] >= H or any(_overlaps(box, o) for o in occupied):
                    continue
                occupied.append(box)
                _text(cv.img, f"R{r.id}", (box[0], box[3] - 3), 0.5, YELLOW)
                placed = True
                break
            if placed:
                break


def _inset(main: _Canvas, plan: Plan, image, performed, laser, occupied: list) -> None:
    """A zoomed view of the busiest region in the corner that hides the least of the plan."""
    reg = _busiest_region(plan)
    if reg is None or image is None:
        return
    lo, hi = reg.contour.min(axis=0), reg.contour.max(axis=0)
    pad = 6.0
    w_img, h_img = plan.image_size
    side = float(max(hi - lo)) + 2 * pad
    side = max(side, 24.0)
    c = (lo + hi) / 2
    x0 = float(np.clip(c[0] - side / 2, 0, max(0, w_img - side)))
    y0 = float(np.clip(c[1] - side / 2, 0, max(0, h_img - side)))
    crop = int(min(side, w_img, h_img))
    target = 0.36 * min(main.img.shape[:2])
    zoom = target / crop
    if zoom < 1.2 * main.scale:
        return  # the region is large already: no inset
    ins = _Canvas(image, plan.image_size, scale=zoom, origin_xy=(round(x0), round(y0)), crop_wh=(crop, crop))
    _draw_paths(ins, plan, performed, laser, node_labels=False, occupied=[])
    _text(ins.img, f"R{reg.id} x{zoom / main.scale:.0f}", (6, 18), 0.45, YELLOW)
    H, W = main.img.shape[:2]
    s = ins.img.shape[0]
    # The corner with the fewest path points under it.
    pts = main.to_px(np.vstack([seg.points for seg in plan.segments])) if plan.segments else np.zeros((0, 2))
    best = None
    for corner in ((W - s - 10, H - s - 10), (10, H - s - 10), (W - s - 10, 40), (10, 40)):
        box = (corner[0], corner[1], corner[0] + s, corner[1] + s)
        under = int(((pts[:, 0] >= box[0]) & (pts[:, 0] <= box[2]) & (pts[:, 1] >= box[1]) & (pts[:, 1] <= box[3])).sum())
        clash = sum(_overlaps(box, o) for o in occupied)
        key = (clash > 0, under)
        if best is None or key < best[0]:
            best = (key, box)
    bx0, by0, bx1, by1 = best[1]
    main.img[by0:by1, bx0:bx1] = ins.img
    cv2.rectangle(main.img, (bx0, by0), (bx1 - 1, by1 - 1), YELLOW, 1)
    a = main.to_px([x0, y0])[0]
    b = main.to_px([x0 + crop, y0 + crop])[0]
    cv2.rectangle(main.img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), YELLOW, 1, cv2.LINE_AA)
    occupied.append(best[1])


def _compose(plan: Plan, image, performed, laser, title: str | None, legend_items, scale: float = 2.0) -> np.ndarray:
    if _has_power_plan(plan):
        legend_items = [legend_items[0], ("ramp", "planned laser power, 0 -> 100 %", MAGENTA), *legend_items[1:]]
    cv = _Canvas(image, plan.image_size, scale)
    occupied: list = []
    _draw_paths(cv, plan, performed, laser, node_labels=True, occupied=occupied)
    _region_labels(cv, plan, occupied)
    _inset(cv, plan, image, performed, laser, occupied)
    _legend(cv.img, legend_items, "tr")
    H = cv.img.shape[0]
    _scale_bar(cv, plan.mm_per_px, (16, H - 16))
    if title:
        _text(cv.img, title, (12, 24), 0.55, WHITE, box=True)
    return cv.img


def draw_plan(plan: Plan, image: np.ndarray | None = None, performed: np.ndarray | None = None,
              title: str | None = None, scale: float = 2.0) -> np.ndarray:
    """The plan drawn over ``image`` (BGR uint8; a dark canvas when None), at ``scale`` x its size.

    Region outlines yellow; the desired path magenta, wide where the surgical laser is planned
    on (darker where the plan's dose profile turns its power down: :func:`power_colour`), pale and
    dotted where only the aiming laser is (transits, and a sinusoid's excursions
    out of the region); the keep-out zone red; node numbers beside small marks (0 is the start);
    a legend, a scale bar in millimetres, and a zoomed inset of the busiest region.
    ``performed`` (N, 2), if given, is drawn in green over the desired path like the paper's Fig. 5.
    """
    items = [("wide", "desired path, surgical laser", MAGENTA), ("dots", "desired path, aiming laser only", AIM_PINK),
             ("outline", "region outline", YELLOW), ("mark", "nodes (0: start)", MAGENTA)]
    if performed is not None:
        items.insert(2, ("line", "performed (spot)", GREEN))
    if plan.no_fire is not None:
        items.append(("fill", "keep-out zone", KEEP_OUT))
    if title is None:
        title = (f"{len(plan.regions)} regions, {plan.pattern} pattern, order S = ({', '.join(map(str, plan.order))}); "
                 f"scan {plan.scan_length_px:.0f} px, transit {plan.transit_length_px:.0f} px")
    return _compose(plan, image, performed, None, title, items, scale)


def draw_run(plan: Plan, image: np.ndarray | None, run: RunArrays, title: str | None = None,
             scale: float = 2.0) -> np.ndarray:
    """The paper's Fig. 5: desired path (magenta) and performed path (green; bright where lasing)."""
    items = [("wide", "desired, surgical laser", MAGENTA), ("dots", "desired, aiming laser only", AIM_PINK),
             ("line", "performed (true spot)", GREEN), ("line", "performed, surgical laser on", (60, 255, 60)),
             ("outline", "region outline (planned)", YELLOW), ("mark", "nodes (0: start)", MAGENTA)]
    if plan.no_fire is not None:
        items.append(("fill", "keep-out zone", KEEP_OUT))
    return _compose(plan, image, run.true_px, run.laser, title, items, scale)


def run_title(metrics: dict) -> str:
    """A one-line title for a run's figures."""
    def f(key, fmt):
        v = metrics.get(key)
        return "-" if v is None else format(v, fmt)

    return (f"{metrics.get('controller', '?')} / {metrics.get('jacobian', '?')} Jacobian, seed {metrics.get('seed', '?')}: "
            f"error {f('mean_error_um', '.1f')} um, cover {f('coverage_pct', '.2f')} %, "
            f"collateral {f('collateral_pct', '.2f')} %, {f('procedure_time_s', '.1f')} s")


def label_picture(labels: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
    """A visible picture of a label map: each id its own colour (0 transparent over a dimmed image)."""
    lab = np.asarray(labels)
    h, w = lab.shape
    base = np.zeros((h, w, 3), np.uint8) if image is None else (np.asarray(image, np.float32) * 0.45).astype(np.uint8)
    n = int(lab.max())
    if n == 0:
        return base
    hues = (np.arange(1, n + 1) * 0.618034) % 1.0
    hsv = np.stack([hues * 179, np.full(n, 200), np.full(n, 255)], axis=1).astype(np.uint8)[None]
    colors = np.vstack([[0, 0, 0], cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]]).astype(np.uint8)
    out = base.copy()
    m = lab > 0
    out[m] = (0.35 * base[m] + 0.65 * colors[lab[m]]).astype(np.uint8)
    for k in range(1, n + 1):
        ys, xs = np.nonzero(lab == k)
        if len(xs):
            _text(out, str(k), (int(xs.mean()) - 4, int(ys.min()) - 3), 0.4, tuple(int(c) for c in colors[k]))
    return out


# -- error figure (matplotlib) -------------------------------------------------------------------

_FAULT_COLORS = ("tab:orange", "tab:blue", "tab:brown", "tab:olive", "tab:cyan", "tab:pink", "tab:gray", "tab:purple")


def _windows(t: np.ndarray, flag: np.ndarray) -> list[tuple[float, float]]:
    idx = np.flatnonzero(flag)
    if not len(idx):
        return []
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.04
    return [(float(t[r[0]]), float(t[r[-1]] + dt)) for r in runs]


def error_figure(plan: Plan, run: RunArrays, metrics: dict | None = None) -> bytes:
    """Path-following error vs time (the paper's Fig. 6) as PNG bytes.

    The error is the distance of the spot to the desired path (the run's metric), from the
    end of start-up identification on. Fault windows the monitor reported are shaded per
    fault; when the axis clips large errors (a knock, a re-identification), the title of the
    axis says where and how many frames lie above it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = metrics or {}
    keep = np.array([p not in ("identify", "done", "stopped") for p in run.phase], bool)
    um = plan.mm_per_px * 1000.0
    t = run.t_s[keep]
    true_err = distance_to_path(plan.path, run.true_px[keep]) * um if keep.any() else np.zeros(0)
    meas = run.measured_px[keep]
    ok = np.isfinite(meas).all(axis=1)
    meas_err = np.full(len(t), np.nan)
    if ok.any():
        meas_err[ok] = distance_to_path(plan.path, meas[ok]) * um
    lasing = run.laser[keep] == "surgical"
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=120)
    ax.plot(t, true_err, lw=0.6, color="tab:green", label="true spot to desired path")
    ax.plot(t, meas_err, lw=0.4, color="tab:purple", alpha=0.55, label="measured spot to desired path")
    for a, b in _windows(t, lasing):
        ax.axvspan(a, b, ymin=0, ymax=0.04, color="tab:red", alpha=0.6, lw=0)
    ax.plot([], [], color="tab:red", lw=4, alpha=0.6, label="surgical laser on (bar)")
    detected = run.detected[keep]
    kinds = sorted({k for d in detected for k in str(d).split(";") if k})
    for i, kind in enumerate(kinds):
        flag = np.array([kind in str(d).split(";") for d in detected])
        col = _FAULT_COLORS[i % len(_FAULT_COLORS)]
        for j, (a, b) in enumerate(_windows(t, flag)):
            ax.axvspan(a, b, color=col, alpha=0.18, lw=0, label=f"fault: {kind}" if j == 0 else None)
    ax.axhline(um, color="k", lw=0.6, ls="--", label="1 px (paper's threshold)")
    ax.set_xlabel("time since identification ended (s)" if metrics.get("identification_time_s") else "time (s)")
    ax.set_ylabel("error norm (µm)")
    top = float(np.nanpercentile(true_err, 99.5)) * 1.3 if len(true_err) else 3 * um
    top = max(1.5 * um, top)
    ax.set_ylim(0, top)
    above = int(np.sum(true_err > top))
    title = run_title(metrics) if metrics else "path-following error"
    if above:
        title += f"\naxis clipped at {top:.0f} µm: {above} frames above it (max {np.nanmax(true_err):.0f} µm)"
    ax.set_title(title, fontsize=8.5)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    fig.tight_layout()
    buf = __import__("io").BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def dose_figure(dose, labels: np.ndarray, plan: Plan) -> bytes:
    """The dose map (J/mm²) over the residue outlines, with its histogram on the residue, as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = np.asarray(dose.map_j_mm2)
    region = np.asarray(labels) > 0
    ys, xs = np.nonzero(region | (d > 0))
    if len(xs) == 0:
        ys, xs = np.array([0, d.shape[0] - 1]), np.array([0, d.shape[1] - 1])
    pad = 10
    x0, x1 = max(0, xs.min() - pad), min(d.shape[1], xs.max() + pad)
    y0, y1 = max(0, ys.min() - pad), min(d.shape[0], ys.max() + pad)
    fig, (ax, hx) = plt.subplots(1, 2, figsize=(10, 4.2), dpi=120, gridspec_kw={"width_ratios": [1.6, 1]})
    vmax = float(np.percentile(d[region], 99.5)) if region.any() else float(d.max() or 1.0)
    im = ax.imshow(d[y0:y1, x0:x1], cmap="inferno", vmin=0, vmax=max(vmax, 1e-9),
                   extent=(x0 - 0.5, x1 - 0.5, y1 - 0.5, y0 - 0.5))
    for r in plan.regions:
        c = np.vstack([r.contour, r.contour[:1]])
        ax.plot(c[:, 0], c[:, 1], color="cyan", lw=0.5)
    ax.set_title("dose (J/mm²), planned outlines in cyan", fontsize=9)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    fig.colorbar(im, ax=ax, shrink=0.8)
    vals = d[region]
    med = float(np.median(vals)) if len(vals) else 0.0
    hx.hist(vals, bins=60, color="tab:orange", alpha=0.8, label="residue pixels")
    healthy = d[~region & (d > 0)]
    if len(healthy):
        hx.hist(healthy, bins=60, color="tab:blue", alpha=0.5, label="healthy pixels dosed")
    hx.axvspan(0.75 * med, 1.25 * med, color="tab:green", alpha=0.15, label="±25 % of the median")
    hx.set_xlabel("dose (J/mm²)")
    hx.set_ylabel("pixels")
    hx.set_title(f"within ±25 %: {dose.uniform_pct:.1f} % of the residue; peak {dose.max_j_mm2:.2f} J/mm²",
                 fontsize=9)
    hx.legend(fontsize=7)
    fig.tight_layout()
    buf = __import__("io").BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


# -- video -------------------------------------------------------------------------------------

def _plan_layer(plan: Plan, size_wh) -> tuple[np.ndarray, np.ndarray]:
    """The plan drawn once on black, and where it was drawn: pasted onto every video frame."""
    w, h = size_wh
    cv = _Canvas(np.zeros((h, w, 3), np.uint8), plan.image_size, 1.0)
    _draw_paths(cv, plan, None, None, node_labels=False, occupied=[])
    return cv.img, cv.img.any(axis=2)


def video_frame(plan: Plan, frame: np.ndarray, trail: np.ndarray, row: dict, layer=None) -> np.ndarray:
    """One video frame: the camera image, the plan, the path performed so far, and a status panel.

    ``layer``: :func:`_plan_layer`'s output, to draw the plan once for a whole video.
    """
    layer = _plan_layer(plan, (frame.shape[1], frame.shape[0])) if layer is None else layer
    img = np.ascontiguousarray(frame.copy())
    img[layer[1]] = layer[0][layer[1]]
    cv = _Canvas(None, plan.image_size, 1.0)
    cv.img = img
    trail = np.asarray(trail, float).reshape(-1, 2)
    ok = np.isfinite(trail).all(axis=1)
    if ok.sum() > 1:
        cv.poly(trail[ok], GREEN, 1)
    laser = row.get("laser", "off")
    color = {"surgical": (80, 80, 255), "aim": (80, 255, 80)}.get(laser, (200, 200, 200))
    detected = row.get("detected") or ""
    text = f"t = {row['t_s']:6.2f} s   {row.get('phase', '')}   laser: {laser}"
    x0, y0, x1, y1 = _text(img, text, (12, 24), 0.5, WHITE, box=True)
    cv2.circle(img, (x1 + 14, (y0 + y1) // 2), 6, color, -1, cv2.LINE_AA)
    if detected:
        _text(img, f"fault: {detected}", (12, 48), 0.5, (120, 200, 255), box=True)
    return img


def write_video(path: str, plan: Plan, frames, rows: list[dict], fps: float = 25.0) -> None:
    """Encode the run as H.264 MP4 at ``path`` (imageio-ffmpeg; the ``[video]`` extra)."""
    from .errors import NotAvailableError

    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the encoder itself)
    except ImportError as exc:
        raise NotAvailableError("video.mp4 needs the video extra: pip install 'lasersteer[video]'") from exc
    frames = list(frames)
    if not frames:
        raise ValueError("no frames to encode")
    layer = _plan_layer(plan, (frames[0].shape[1], frames[0].shape[0]))
    writer = imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=16, format="FFMPEG")
    try:
        trail = np.array([[r["true_x"], r["true_y"]] for r in rows], float).reshape(-1, 2)
        for k, (frame, row) in enumerate(zip(frames, rows)):
            writer.append_data(video_frame(plan, frame, trail[:k + 1], row, layer)[:, :, ::-1])
    finally:
        writer.close()


def review_picture(image: np.ndarray, detection, plan: Plan | None = None, scale: float = 2.0) -> np.ndarray:
    """For the surgeon: every candidate with its score, kept (green) or dropped (red) and why; the
    instruments and tube (blue, keep-out); the planned regions (yellow). ``detection`` is a
    :class:`lasersteer.vision.Detection`."""
    h, w = image.shape[:2]
    cv = _Canvas(image, (w, h), scale)
    if detection.instruments is not None and detection.instruments.any():
        cnts, _ = cv2.findContours(detection.instruments.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        for c in cnts:
            cv.fill(c.reshape(-1, 2), (230, 120, 40), 0.35)
            cv.poly(c.reshape(-1, 2), (230, 120, 40), 1, closed=True)
    if plan is not None:
        for r in plan.regions:
            cv.poly(r.contour, YELLOW, 1, closed=True)
    occupied: list = []
    for c in sorted(detection.candidates, key=lambda c: -c.area_px):
        color = (60, 220, 60) if c.kept else (60, 60, 240)
        rad = max(2.0, np.sqrt(c.area_px / np.pi))
        cv.disc(c.centroid, rad, color, filled=False)
        label = f"{c.score:.2f}" + ("" if c.kept else f" {c.reason}")
        _place_label(cv, label, c.centroid, np.array([0.0, -1.0]), color, occupied, 0.45)
    kept = sum(c.kept for c in detection.candidates)
    title = (f"{detection.method} detector: {kept} kept of {len(detection.candidates)} candidates"
             + (f"; instruments and tube (blue) are keep-out" if detection.instruments.any() else ""))
    _text(cv.img, title, (12, 24), 0.55, WHITE, box=True)
    _legend(cv.img, [("mark", "kept (score)", (60, 220, 60)), ("mark", "dropped (score, why)", (60, 60, 240)),
                     ("fill", "instrument / tube: keep-out", (230, 120, 40)), ("outline", "planned region", YELLOW)],
            "tr")
    return cv.img
